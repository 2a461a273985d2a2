//! `ursa bench scorer-training`: the view scorer's MLP (SV-net with a frozen backbone,
//! `src/semantic/scorers/mlp.rs`, a hand-written backward pass) against the same network,
//! loss and optimiser on candle (autodiff, candle-nn's Adam), trained on the same generated
//! scenes in one run; prints the time per training step of each and the ratio.
//!
//! Issue 18 asks to move the scorer onto the autodiff crate unless it is more than 1.25x
//! slower; this is the measurement that decides.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::semantic::scorers::{
    ANGLE_INPUTS, MlpParams, MlpScorer, TrainingScene, encode_angles, scenes_per_batch,
};

#[derive(Debug, Clone, clap::Args)]
pub struct ScorerTrainingBench {
    /// Generated training scenes (each a reference picture and its views).
    #[arg(long, default_value_t = 2_000)]
    pub scenes: usize,
    /// Views per scene.
    #[arg(long, default_value_t = 24)]
    pub views: usize,
    /// Feature dimension of the generated pictures.
    #[arg(long, default_value_t = 1_280)]
    pub dim: usize,
    /// Training epochs, on both sides.
    #[arg(long, default_value_t = 5)]
    pub epochs: usize,
    /// Seed of the generated scenes and the networks.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn scenes(b: &ScorerTrainingBench) -> Vec<TrainingScene> {
    let mut rng = ChaCha8Rng::seed_from_u64(b.seed);
    (0..b.scenes)
        .map(|i| {
            let reference: Vec<f32> = (0..b.dim)
                .map(|_| rng.sample::<f32, _>(StandardNormal).max(0.0))
                .collect();
            let bias = reference[0] as f64;
            let views = (0..b.views)
                .map(|v| {
                    let theta = 15.0 * v as f64;
                    let phi = rng.random_range(0.0..90.0);
                    let y = (0.5 + 0.3 * (theta.to_radians() + bias).sin()).clamp(0.0, 1.0);
                    (theta, phi, y)
                })
                .collect::<Vec<_>>();
            TrainingScene {
                category: i % 50,
                reference,
                raw: views.iter().map(|v| v.2).collect(),
                views,
            }
        })
        .collect()
}

/// The same SV-net on candle: layer 1 on each scene's reference, repeated for its views
/// with dropout, beside the angles' encoding; layer 2, layer 3, sigmoid; MSE plus the L2
/// term (Adam on `g + wd w`, as the hand-written one).
fn candle_fit(scenes: &[TrainingScene], p: MlpParams) -> candle_core::Result<(usize, f64)> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let d = scenes[0].reference.len();
    let refs: Vec<f32> = scenes
        .iter()
        .flat_map(|s| s.reference.iter().copied())
        .collect();
    let refs = Tensor::from_vec(refs, (scenes.len(), d), &dev)?;
    let layer = |i: usize, o: usize, rng: &mut ChaCha8Rng| -> candle_core::Result<(Var, Var)> {
        let s = (2.0 / i as f64).sqrt();
        let w: Vec<f32> = (0..i * o)
            .map(|_| (rng.sample::<f64, _>(StandardNormal) * s) as f32)
            .collect();
        Ok((
            Var::from_vec(w, (i, o), &dev)?,
            Var::zeros(o, DType::F32, &dev)?,
        ))
    };
    let (w1, b1) = layer(d, p.hidden_features, &mut rng)?;
    let (w2, b2) = layer(p.hidden_features + ANGLE_INPUTS, p.hidden_joint, &mut rng)?;
    let (w3, b3) = layer(p.hidden_joint, 1, &mut rng)?;
    let vars = vec![
        w1.clone(),
        b1.clone(),
        w2.clone(),
        b2.clone(),
        w3.clone(),
        b3.clone(),
    ];
    let mut adam = AdamW::new(
        vars,
        ParamsAdamW {
            lr: p.learning_rate,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let pairs: usize = scenes.iter().map(|s| s.views.len()).sum();
    let per_batch = scenes_per_batch(p.batch, pairs, scenes.len());
    let mut order: Vec<u32> = (0..scenes.len() as u32).collect();
    let (mut steps, mut last) = (0, 0.0);
    let keep = 1.0 - p.dropout as f32;
    for _ in 0..p.epochs {
        order.shuffle(&mut rng);
        for batch in order.chunks(per_batch) {
            let mut owner = Vec::new();
            let mut angles = Vec::new();
            let mut targets = Vec::new();
            for (k, &i) in batch.iter().enumerate() {
                for &(theta, phi, y) in &scenes[i as usize].views {
                    owner.push(k as u32);
                    let mut enc = [0f32; ANGLE_INPUTS];
                    encode_angles(theta, phi, &mut enc);
                    angles.extend_from_slice(&enc);
                    targets.push(y as f32);
                }
            }
            let b = owner.len();
            let x = refs.index_select(&Tensor::from_slice(batch, batch.len(), &dev)?, 0)?;
            let a1 = x
                .matmul(w1.as_tensor())?
                .broadcast_add(b1.as_tensor())?
                .relu()?;
            let mask: Vec<f32> = (0..b * p.hidden_features)
                .map(|_| {
                    if rng.random::<f32>() < keep {
                        1.0 / keep
                    } else {
                        0.0
                    }
                })
                .collect();
            let a1 = (a1.index_select(&Tensor::from_vec(owner, b, &dev)?, 0)?
                * Tensor::from_vec(mask, (b, p.hidden_features), &dev)?)?;
            let joint = Tensor::cat(&[a1, Tensor::from_vec(angles, (b, ANGLE_INPUTS), &dev)?], 1)?;
            let a2 = joint
                .matmul(w2.as_tensor())?
                .broadcast_add(b2.as_tensor())?
                .relu()?;
            let y = candle_nn::ops::sigmoid(
                &a2.matmul(w3.as_tensor())?.broadcast_add(b3.as_tensor())?,
            )?;
            let t = Tensor::from_vec(targets, (b, 1), &dev)?;
            let mse = (y - t)?.sqr()?.mean_all()?;
            let l2 = ((w1.as_tensor().sqr()?.sum_all()? + w2.as_tensor().sqr()?.sum_all()?)?
                + w3.as_tensor().sqr()?.sum_all()?)?;
            let loss = (&mse + (l2 * (0.5 * p.weight_decay))?)?;
            adam.backward_step(&loss)?;
            last = mse.to_scalar::<f32>()? as f64;
            steps += 1;
        }
    }
    Ok((steps, last))
}

pub fn run_scorer_training(b: &ScorerTrainingBench) -> anyhow::Result<()> {
    let scenes = scenes(b);
    let params = MlpParams {
        epochs: b.epochs,
        ..MlpParams::default()
    };
    let pairs: usize = scenes.iter().map(|s| s.views.len()).sum();
    let steps = b.epochs
        * scenes
            .len()
            .div_ceil(scenes_per_batch(params.batch, pairs, scenes.len()));
    // Warm both up once (page faults, thread pools), then time.
    let _ = MlpScorer::fit(
        &scenes[..scenes.len().min(50)],
        MlpParams {
            epochs: 1,
            ..params
        },
    );
    let _ = candle_fit(
        &scenes[..scenes.len().min(50)],
        MlpParams {
            epochs: 1,
            ..params
        },
    )?;
    let t = Instant::now();
    let hand = MlpScorer::fit(&scenes, params);
    let hand_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (candle_steps, candle_mse) = candle_fit(&scenes, params)?;
    let candle_s = t.elapsed().as_secs_f64();
    println!(
        "scorer MLP training, {} scenes x {} views, {}-d features, {} epochs ({steps} steps), {} threads",
        b.scenes,
        b.views,
        b.dim,
        b.epochs,
        rayon::current_num_threads()
    );
    println!(
        "hand-written backward (ndarray): {:.2} ms per step, last-epoch MSE {:.4}",
        hand_s * 1e3 / steps as f64,
        hand.train_mse
    );
    println!(
        "candle autodiff + candle-nn Adam: {:.2} ms per step, last-batch MSE {:.4} ({candle_steps} steps)",
        candle_s * 1e3 / candle_steps.max(1) as f64,
        candle_mse
    );
    println!("candle / hand-written: {:.2}x", candle_s / hand_s);
    Ok(())
}
