//! The `--device cpu|wgpu` option shared by `serve` and the trainers.

use anyhow::bail;
use burn::tensor::Device;

/// The burn device named on the command line: `cpu` (Flex, always built) or `wgpu` (only in a
/// build with the `wgpu` feature; any adapter wgpu finds, a software Vulkan device included).
pub fn device(name: &str) -> anyhow::Result<Device> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        "wgpu" | "gpu" => wgpu_device(),
        other => bail!("--device `{other}`: expected cpu or wgpu"),
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> anyhow::Result<Device> {
    // Named explicitly: `Device::default()` would let BURN_DEVICE silently pick another backend.
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device() -> anyhow::Result<Device> {
    bail!(
        "--device wgpu: this wmunit was built without the `wgpu` feature (cargo build -p wmunit-cli --features wgpu)"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_option_and_the_choices() {
        assert!(device("cpu").is_ok());
        let err = device("tpu").unwrap_err().to_string();
        assert!(
            err.contains("--device `tpu`") && err.contains("cpu or wgpu"),
            "{err}"
        );
    }

    #[cfg(not(feature = "wgpu"))]
    #[test]
    fn wgpu_without_the_feature_says_how_to_build_it() {
        let err = device("wgpu").unwrap_err().to_string();
        assert!(err.contains("--features wgpu"), "{err}");
    }
}
