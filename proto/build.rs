//! Generates the prost messages and tonic client/server of `wmunit/v1/world_model.proto`, and the
//! file descriptor set that server reflection serves. Uses the vendored `protoc`, so no system
//! package is needed.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("wmunit_v1_descriptor.bin"))
        .compile_with_config(
            config,
            &[PathBuf::from("wmunit/v1/world_model.proto")],
            &[PathBuf::from("."), protoc_bin_vendored::include_path()?],
        )?;
    println!("cargo:rerun-if-changed=wmunit/v1/world_model.proto");
    Ok(())
}
