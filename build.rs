//! Compiles `proto/` with `protox` (a pure-Rust protobuf compiler), so building ursa needs no
//! `protoc` on the machine, and writes the descriptor set that gRPC reflection serves.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "proto/ursa/v1/datasets.proto",
        "proto/ursa/v1/clustering.proto",
        "proto/ursa/v1/images.proto",
        "proto/ursa/v1/models.proto",
        "proto/ursa/v1/learning.proto",
        "proto/ursa/v1/localization.proto",
        "proto/ursa/v1/job_kinds.proto",
        "proto/ursa/v1/jobs.proto",
        "proto/ursa/v1/sorting.proto",
        "proto/ursa/v1/views.proto",
    ];
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(protos, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("ursa_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
