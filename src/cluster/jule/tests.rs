use super::*;
use crate::cluster::agglomerative::{AgglomerativeParams, Linkage};
use crate::metrics::Scores;
use rand_distr::{Distribution, Normal};

/// Two interleaved half-moons, a ring and the blob inside it: groups that are not convex,
/// which ward cuts wrongly. They are drawn near the pole of a sphere in 24 dimensions (the
/// plane at height 8, turned by a random rotation), so that JULE's comparison of rows by
/// direction sees the same shapes.
fn moons_and_rings(per: usize, seed: u64) -> (Array2<f64>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut plane = Vec::new();
    let mut truth = Vec::new();
    for i in 0..per {
        let t = std::f64::consts::PI * i as f64 / per as f64;
        let mut j = || rng.random_range(-0.05..0.05);
        plane.push([t.cos() + j(), t.sin() + j()]);
        truth.push(0);
        plane.push([1.0 - t.cos() + j(), 0.5 - t.sin() + j()]);
        truth.push(1);
    }
    for i in 0..per {
        let t = 2.0 * std::f64::consts::PI * i as f64 / per as f64;
        let r = 1.5 + rng.random_range(-0.05..0.05);
        plane.push([5.0 + r * t.cos(), r * t.sin()]);
        truth.push(2);
        plane.push([
            5.0 + rng.random_range(-0.2..0.2),
            rng.random_range(-0.2..0.2),
        ]);
        truth.push(3);
    }
    let dim = 24;
    // A random orthonormal frame for the three coordinates (Gram-Schmidt).
    let normal = Normal::new(0.0, 1.0).unwrap();
    let mut frame: Vec<Vec<f64>> = Vec::new();
    while frame.len() < 3 {
        let mut v: Vec<f64> = (0..dim).map(|_| normal.sample(&mut rng)).collect();
        for u in &frame {
            let dot: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= dot * b);
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        frame.push(v.into_iter().map(|a| a / norm).collect());
    }
    let mut x = Array2::<f64>::zeros((plane.len(), dim));
    for (r, p) in plane.iter().enumerate() {
        let coords = [p[0] - 2.5, p[1], 8.0];
        for (c, u) in coords.iter().zip(&frame) {
            for k in 0..dim {
                x[[r, k]] += c * u[k];
            }
        }
    }
    (x, truth)
}

fn quick(k: usize, seed: u64) -> JuleParams {
    JuleParams {
        neighbours: 10,
        eta: 0.5,
        epochs: 3,
        ..JuleParams::defaults(k, seed)
    }
}

#[test]
fn jule_follows_groups_that_ward_cuts_wrongly() {
    let (x, truth) = moons_and_rings(100, 1);
    let out = quick(4, 7).fit_until(x.view(), &Stop::never()).unwrap();
    let ward = AgglomerativeParams {
        k: 4,
        linkage: Linkage::Ward,
    }
    .fit_until(x.view(), &Stop::never())
    .unwrap();
    let j = Scores::compute(&truth, &out.labels).nmi;
    let w = Scores::compute(&truth, &ward).nmi;
    assert!(j > 0.95, "jule {j}");
    assert!(w < 0.85, "ward {w}");
    assert_eq!(out.embedding.dim(), (400, OUTPUT));
    assert!(out.initial_clusters > 4 && out.initial_clusters <= 200);
    assert!(!out.history.is_empty());
    assert!(
        out.history
            .iter()
            .all(|h| h.triplets > 0 && h.mean_loss.is_finite())
    );
    // Each period merged down by eta, the last to k.
    for h in &out.history {
        assert_eq!(
            h.clusters_after,
            quick(4, 7).next_clusters(h.clusters_before)
        );
    }
    assert_eq!(out.history.last().unwrap().clusters_after, 4);
    // Rows of the embedding are unit vectors.
    for row in out.embedding.rows() {
        assert!((row.dot(&row) - 1.0).abs() < 1e-4);
    }
}

#[test]
fn a_resumed_run_ends_as_an_uninterrupted_one() {
    let (x, _) = moons_and_rings(60, 2);
    let params = quick(4, 11);
    let whole = params.fit_until(x.view(), &Stop::never()).unwrap();
    let mut run = JuleRun::new(&params, x.view(), None).unwrap();
    run.period(&Stop::never()).unwrap();
    let saved = serde_json::to_string(run.state()).unwrap();
    drop(run);
    let state: JuleState = serde_json::from_str(&saved).unwrap();
    let mut run = JuleRun::new(&params, x.view(), Some(state)).unwrap();
    while !run.merged() {
        run.period(&Stop::never()).unwrap();
    }
    let resumed = run.finish(&Stop::never()).unwrap();
    assert_eq!(resumed.labels, whole.labels);
    assert_eq!(resumed.network, whole.network);
    assert_eq!(resumed.history.len(), whole.history.len());
}

#[test]
fn the_thesis_negatives_and_retraining_also_give_k_clusters() {
    let (x, _) = moons_and_rings(50, 3);
    let params = JuleParams {
        negatives: Negatives::MostAffine,
        retrain: true,
        ..quick(4, 5)
    };
    let out = params.fit_until(x.view(), &Stop::never()).unwrap();
    let mut seen = out.labels.clone();
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(seen, vec![0, 1, 2, 3]);
    assert_eq!(out.history.len(), params.periods(out.initial_clusters));
}

#[test]
fn bad_parameters_name_their_rule() {
    let x = Array2::<f64>::from_elem((30, 3), 1.0);
    let name = |p: JuleParams| match p.check(x.nrows()) {
        Err(ClusterError::InvalidParam { name, .. }) => name,
        Err(ClusterError::InvalidK { .. }) => "k",
        other => panic!("{other:?}"),
    };
    let base = JuleParams::defaults(3, 1);
    assert_eq!(
        name(JuleParams {
            k: 1,
            ..base.clone()
        }),
        "k"
    );
    assert_eq!(
        name(JuleParams {
            k: 31,
            ..base.clone()
        }),
        "k"
    );
    assert_eq!(
        name(JuleParams {
            eta: 1.0,
            ..base.clone()
        }),
        "eta"
    );
    assert_eq!(
        name(JuleParams {
            eta: 0.0,
            ..base.clone()
        }),
        "eta"
    );
    assert_eq!(
        name(JuleParams {
            neighbours: 30,
            ..base.clone()
        }),
        "neighbours"
    );
    assert_eq!(
        name(JuleParams {
            epochs: 0,
            ..base.clone()
        }),
        "epochs"
    );
    assert_eq!(
        name(JuleParams {
            batch: 1,
            ..base.clone()
        }),
        "batch"
    );
    assert_eq!(
        name(JuleParams {
            learning_rate: f64::NAN,
            ..base.clone()
        }),
        "learning_rate"
    );
    assert_eq!(
        name(JuleParams {
            gamma: -1.0,
            ..base.clone()
        }),
        "gamma"
    );
    assert_eq!(
        name(JuleParams {
            margin: 5.0,
            ..base.clone()
        }),
        "margin"
    );
    assert_eq!(
        name(JuleParams {
            affine_clusters: 0,
            ..base
        }),
        "affine_clusters"
    );
}

#[test]
fn the_period_count_follows_the_unfolding_rate() {
    let p = JuleParams {
        eta: 0.2,
        ..JuleParams::defaults(20, 1)
    };
    // 160 -> 128 -> 102 -> 81 -> 64 -> 51 -> 40 -> 32 -> 25 -> 20.
    assert_eq!(p.periods(160), 9);
    let p = JuleParams::defaults(100, 1);
    // 2000 -> 200 -> 100.
    assert_eq!(p.periods(2000), 2);
    // Even a tiny rate merges at least one cluster per period.
    let p = JuleParams {
        eta: 0.01,
        ..JuleParams::defaults(5, 1)
    };
    assert_eq!(p.periods(10), 5);
}
