//! Choosing the burn device at run time, and what is loaded onto it: a model configuration and a
//! checkpoint's model.

use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::prelude::Device;
use scenemotion_evaluation::Model;
use scenemotion_model::ops::attention::GpuTiles;
use scenemotion_model::precision::Precision;
use scenemotion_model::{Compute, ModelConfig};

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
            let device = devices.into_iter().nth(index).ok_or_else(|| {
                anyhow::anyhow!(
                    "no wgpu device {index}: wgpu finds {found} on this machine (a GPU driver, or Mesa's software Vulkan, provides them)"
                )
            })?;
            crate::shared::vulkan::check_usable(&device)?;
            Ok(device)
        }
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => {
            let _ = index;
            anyhow::bail!("this build has no wgpu backend: build with `--features wgpu`")
        }
        other => anyhow::bail!("unknown backend `{other}`: expected `cpu` or `wgpu`"),
    }
}

/// The runtime a device's kernels run on: `wgpu<spirv>` or `wgpu<wgsl>` for a GPU device (which
/// this opens), `flex` for the CPU backend.
pub fn runtime_name(device: &Device) -> &'static str {
    #[cfg(feature = "wgpu")]
    if let Some(route) = scenemotion_model::gpu::route(device) {
        return route.runtime;
    }
    let _ = device;
    "flex"
}

/// How a model on `backend` computes; f16-mixed needs the GPU backend.
pub fn compute_for(backend: &str, precision: Precision, attention_tiles: GpuTiles) -> anyhow::Result<Compute> {
    if precision == Precision::F16Mixed && backend != "wgpu" {
        anyhow::bail!(
            "precision f16-mixed needs the wgpu backend (`--backend wgpu`): the `{backend}` backend computes in f32 only"
        );
    }
    Ok(Compute::new(precision, attention_tiles))
}

/// The model of a checkpoint on a backend's device, computing as `compute` says.
pub fn load_checkpoint(checkpoint: &Path, backend: &str, compute: Compute) -> anyhow::Result<Model> {
    let device = device_for(backend, 0)?;
    let mut model =
        Model::load(checkpoint, device).with_context(|| format!("loading checkpoint {}", checkpoint.display()))?;
    model.model = model.model.with_compute(compute);
    Ok(model)
}

/// A model configuration from a TOML file, or the paper's without one.
pub fn load_config(path: Option<&PathBuf>) -> anyhow::Result<ModelConfig> {
    match path {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            Ok(ModelConfig::from_toml(&text).with_context(|| format!("in {}", path.display()))?)
        }
        None => Ok(ModelConfig::default()),
    }
}
