//! The compute devices this build can use: the CPU backend, and every adapter wgpu finds on
//! each graphics API (a GPU's driver, or Mesa's software Vulkan) with the compiler route its
//! kernels take and why, and the indices that `--device-index` and `backend.device_index` take,
//! each with the route its runtime took, the cooperative-matrix shapes it found and whether the
//! device is refused.

use std::path::PathBuf;

use clap::Parser;

#[derive(Parser)]
pub struct Args {
    /// Also write the list to this file as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Fail (exit status 1) unless wgpu finds at least one GPU, software adapters not counted.
    #[arg(long)]
    require_gpu: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let threads = rayon::current_num_threads();
    println!("cpu: flex, {threads} threads");
    let adapters = wgpu_adapters();
    let gpus = adapters.iter().filter(|a| a["device_type"] != "Cpu").count();
    match &adapters {
        list if list.is_empty() => println!(
            "wgpu: {}",
            if cfg!(feature = "wgpu") {
                "no adapter found (no Vulkan loader, no ICD, or no driver behind it)"
            } else {
                "not in this build (build with `--features wgpu`)"
            }
        ),
        list => {
            for a in list {
                println!(
                    "wgpu adapter: {} ({}, {}), driver {} {}, vendor {:#06x} device {:#06x}",
                    a["name"].as_str().unwrap_or_default(),
                    a["device_type"].as_str().unwrap_or_default(),
                    a["api"].as_str().unwrap_or_default(),
                    a["driver"].as_str().unwrap_or_default(),
                    a["driver_info"].as_str().unwrap_or_default(),
                    a["vendor_id"].as_u64().unwrap_or_default(),
                    a["device_id"].as_u64().unwrap_or_default(),
                );
                println!(
                    "  kernels compiled to {} ({}); f16 in shaders (f16-mixed): {}; largest storage binding {} MB",
                    if a["compiler"] == "spirv" { "SPIR-V" } else { "WGSL" },
                    a["compiler_reason"].as_str().unwrap_or_default(),
                    if a["shader_f16"].as_bool().unwrap_or_default() { "yes" } else { "no" },
                    a["max_storage_buffer_binding_bytes"].as_u64().unwrap_or_default() >> 20,
                );
            }
        }
    }
    let indices = device_indices();
    for (index, device) in indices.iter().enumerate() {
        println!(
            "--device-index {index}: {}, runtime {}, cooperative-matrix (tensor-core) shapes: {}{}",
            device["device"].as_str().unwrap_or_default(),
            device["runtime"].as_str().unwrap_or_default(),
            match device["cooperative_matrix_shapes"].as_array() {
                Some(shapes) if !shapes.is_empty() =>
                    shapes.iter().filter_map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
                _ => "none".to_string(),
            },
            device["refused"].as_str().map(|why| format!("; refused: {why}")).unwrap_or_default(),
        );
    }
    if let Some(path) = &args.json {
        let report = serde_json::json!({
            "cpu_threads": threads,
            "wgpu_built": cfg!(feature = "wgpu"),
            "wgpu_adapters": adapters,
            "device_indices": indices,
        });
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    anyhow::ensure!(
        !args.require_gpu || gpus > 0,
        "no GPU adapter: wgpu finds {} adapter(s), none a GPU",
        adapters.len()
    );
    Ok(())
}

/// Every adapter of every graphics API wgpu was built with, described.
#[cfg(feature = "wgpu")]
fn wgpu_adapters() -> Vec<serde_json::Value> {
    use cubecl::wgpu::wgpu;
    crate::shared::vulkan::adapters()
        .iter()
        .map(|adapter| {
            let info = adapter.get_info();
            let route = crate::shared::vulkan::spirv_support(adapter);
            serde_json::json!({
                "name": info.name,
                "device_type": format!("{:?}", info.device_type),
                "api": format!("{:?}", info.backend),
                "driver": info.driver,
                "driver_info": info.driver_info,
                "vendor_id": info.vendor,
                "device_id": info.device,
                "max_buffer_size_bytes": adapter.limits().max_buffer_size,
                "max_storage_buffer_binding_bytes": adapter.limits().max_storage_buffer_binding_size,
                // f16-mixed needs f16 arithmetic in shaders.
                "shader_f16": adapter.features().contains(wgpu::Features::SHADER_F16),
                "compiler": if route.is_ok() { "spirv" } else { "wgsl" },
                "compiler_reason": match &route {
                    Ok(support) => support.describe(),
                    Err(missing) => missing.clone(),
                },
                // Without it cubecl-spirv's shared-memory kernels are invalid SPIR-V, and the
                // device is refused (docs/gpu.md).
                "workgroup_memory_explicit_layout": route.as_ref().ok().map(|s| s.explicit_workgroup_layout),
            })
        })
        .collect()
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_adapters() -> Vec<serde_json::Value> {
    Vec::new()
}

/// What each `--device-index` addresses (the burn devices of the graphics API wgpu settles on),
/// each opened to read the route its runtime took and the cooperative-matrix shapes it found.
#[cfg(feature = "wgpu")]
fn device_indices() -> Vec<serde_json::Value> {
    burn::prelude::Device::enumerate(burn::tensor::DeviceType::Wgpu)
        .into_vec()
        .iter()
        .map(|device| {
            let route = scenemotion_model::gpu::route(device);
            serde_json::json!({
                "device": format!("{device:?}"),
                "runtime": route.as_ref().map(|r| r.runtime),
                "compiler": route.as_ref().map(|r| r.compiler()),
                "storage_buffers_per_kernel": route.as_ref().map(|r| r.storage_buffers),
                "cooperative_matrix_shapes": route.map(|r| r.cooperative_matrix).unwrap_or_default(),
                // Why training and inference refuse this device, if they do.
                "refused": crate::shared::vulkan::check_usable(device).err().map(|e| e.to_string()),
            })
        })
        .collect()
}

#[cfg(not(feature = "wgpu"))]
fn device_indices() -> Vec<serde_json::Value> {
    Vec::new()
}
