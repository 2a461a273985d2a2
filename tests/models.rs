//! The provisioned EfficientNet-Lite models classify real photographs correctly: proof that the
//! conversion (weights layout, batch-norm folding, SAME padding) and the preprocessing are
//! right. Runs when `make models` has provisioned `var/` and `../shared/datasets` is present.

use crate::common;

use std::path::{Path, PathBuf};

use ursa::features::ModelRegistry;
use ursa::features::onnx::{OnnxRuntime, Picture, find_library};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The registry of the provisioned models, or None (with a message) when not provisioned.
fn provisioned() -> Option<ModelRegistry> {
    let Some(lib) = find_library(&root().join("var/onnxruntime")) else {
        common::skip("ONNX Runtime not provisioned in var/onnxruntime (run `make models`)");
        return None;
    };
    let runtime = OnnxRuntime::load(&lib).expect("the provisioned library loads");
    let registry = ModelRegistry::open(&root().join("var/models"), Ok(runtime), 2);
    if registry.list().len() < 3 {
        common::skip("models not provisioned in var/models (run `make models`)");
        return None;
    }
    Some(registry)
}

fn top5(logits: &[f32]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..logits.len()).collect();
    order.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]));
    order.truncate(5);
    order
}

#[test]
fn each_default_model_puts_an_expected_class_in_its_top5() {
    let Some(registry) = provisioned() else {
        return;
    };
    let samples = root().join("../shared/datasets/imagenet-samples");
    if !samples.is_dir() {
        common::skip(&format!("{} is absent", samples.display()));
        return;
    }
    // From that folder's README: acceptable ImageNet classes of each photograph.
    let expected: [(&str, &[usize]); 3] = [
        ("chelsea.png", &[281, 282, 285]),
        ("coffee.png", &[967, 968, 504]),
        ("rocket.jpg", &[657, 744, 812]),
    ];
    let files: Vec<Vec<u8>> = expected
        .iter()
        .map(|(f, _)| std::fs::read(Path::new(&samples).join(f)).unwrap())
        .collect();
    let pictures: Vec<Picture> = expected
        .iter()
        .zip(&files)
        .map(|((name, _), bytes)| Picture { name, bytes })
        .collect();
    for name in [
        "efficientnet-lite0",
        "efficientnet-lite1",
        "efficientnet-lite2",
    ] {
        let model = registry.load(name).unwrap();
        let out = model.extract(&pictures, 2, &mut |_| true).unwrap();
        assert_eq!(out.dim, 1280);
        assert_eq!(out.features.len(), 3 * 1280);
        let logits = out.logits.expect("the models export logits");
        assert_eq!(out.n_classes, 1000);
        for (i, (file, classes)) in expected.iter().enumerate() {
            let top = top5(&logits[i * 1000..(i + 1) * 1000]);
            eprintln!("{name} {file}: top-5 {top:?}");
            assert!(
                top.iter().any(|c| classes.contains(c)),
                "{name} {file}: top-5 {top:?} has none of {classes:?}"
            );
        }
    }
}
