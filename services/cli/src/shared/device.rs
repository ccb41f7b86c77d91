//! Choosing the burn device at run time.

use burn::prelude::Device;

/// The device a backend name stands for.
pub fn device_for(backend: &str, index: usize) -> anyhow::Result<Device> {
    match backend {
        "cpu" => Ok(Device::flex()),
        // The index-th adapter wgpu finds (GPUs, or a software Vulkan where that is all there
        // is), so that a missing device is an error here and not a panic in the runtime.
        #[cfg(feature = "wgpu")]
        "wgpu" => {
            let devices = Device::enumerate(burn::tensor::DeviceType::Wgpu).into_vec();
            let found = devices.len();
            devices.into_iter().nth(index).ok_or_else(|| {
                anyhow::anyhow!(
                    "no wgpu device {index}: wgpu finds {found} on this machine (a GPU driver, or Mesa's software Vulkan, provides them)"
                )
            })
        }
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => {
            let _ = index;
            anyhow::bail!("this build has no wgpu backend: build with `--features wgpu`")
        }
        other => anyhow::bail!("unknown backend `{other}`: expected `cpu` or `wgpu`"),
    }
}
