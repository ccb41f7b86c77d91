//! The compute devices this build can use: the CPU backend, and every adapter wgpu finds on
//! each graphics API (a GPU's driver, or Mesa's software Vulkan), with the indices that
//! `--device-index` and `backend.device_index` take.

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
                    "  kernels compiled to {} ({}); cooperative-matrix shapes: none; f16 in shaders (f16-mixed): {}; largest storage binding {} MB",
                    a["compiler"].as_str().unwrap_or_default().to_uppercase(),
                    a["compiler_reason"].as_str().unwrap_or_default(),
                    if a["shader_f16"].as_bool().unwrap_or_default() { "yes" } else { "no" },
                    a["max_storage_buffer_binding_bytes"].as_u64().unwrap_or_default() >> 20,
                );
            }
        }
    }
    let indices = device_indices();
    for (index, name) in indices.iter().enumerate() {
        println!("--device-index {index}: {name}");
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

/// Every adapter of every graphics API wgpu was built with, asked once on this thread.
#[cfg(feature = "wgpu")]
fn wgpu_adapters() -> Vec<serde_json::Value> {
    use cubecl::wgpu::wgpu;
    let descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
    let backends = descriptor.backends;
    let instance = wgpu::Instance::new(descriptor);
    cubecl::future::block_on(instance.enumerate_adapters(backends))
        .iter()
        .map(|adapter| {
            let info = adapter.get_info();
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
                // This build compiles every kernel to WGSL (burn's SPIR-V route, its `vulkan`
                // feature, is not built), and only that route registers cooperative-matrix
                // (tensor-core) tile shapes.
                "compiler": "wgsl",
                "compiler_reason": "this build has no `vulkan` feature (burn's SPIR-V route): kernels go through WGSL and naga",
                "cooperative_matrix_shapes": [],
            })
        })
        .collect()
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_adapters() -> Vec<serde_json::Value> {
    Vec::new()
}

/// What each `--device-index` addresses: the burn devices of the graphics API wgpu settles on.
#[cfg(feature = "wgpu")]
fn device_indices() -> Vec<String> {
    burn::prelude::Device::enumerate(burn::tensor::DeviceType::Wgpu)
        .into_vec()
        .iter()
        .map(|device| format!("{device:?}"))
        .collect()
}

#[cfg(not(feature = "wgpu"))]
fn device_indices() -> Vec<String> {
    Vec::new()
}
