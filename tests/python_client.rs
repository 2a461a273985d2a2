//! A Python client generated from `proto/` with grpcio-tools drives the main flows of a live
//! server (`tests/python/integrator.py`): what a cell integrator does first, with nothing but
//! the protos.

use crate::common;

#[tokio::test(flavor = "multi_thread")]
async fn a_python_client_generated_from_the_protos_drives_the_main_flows() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    if !common::tool(
        "python3",
        &["-c", "import grpc_tools, grpc"],
        "grpcio-tools is not installed (make python-deps)",
    ) {
        return;
    }
    let models = common::provisioned_models().is_some();
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(dir.path());
    config.max_image_bytes = 1 << 20;
    let s = common::start_server(&config).await;
    let grpc = s.grpc.trim_start_matches("http://").to_string();
    let script = root.join("tests/python/integrator.py");
    let proto = root.join("proto");
    let out = tokio::task::spawn_blocking(move || {
        let mut cmd = std::process::Command::new("python3");
        cmd.arg(script)
            .arg("--grpc")
            .arg(grpc)
            .arg("--proto")
            .arg(proto);
        if models {
            cmd.arg("--models");
        }
        cmd.output().unwrap()
    })
    .await
    .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(text.contains("ok: dataset"), "{text}");
    eprintln!("{text}");
    s.shutdown().await;
}
