//! Choosing the burn device at run time.

use burn::prelude::Device;

/// The device a backend name stands for.
pub fn device_for(backend: &str, index: usize) -> anyhow::Result<Device> {
    match backend {
        "cpu" => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(index))),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => {
            let _ = index;
            anyhow::bail!("this build has no wgpu backend: build with `--features wgpu`")
        }
        other => anyhow::bail!("unknown backend `{other}`: expected `cpu` or `wgpu`"),
    }
}
