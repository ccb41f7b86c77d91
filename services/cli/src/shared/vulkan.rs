//! What cubecl-wgpu's SPIR-V route needs of a Vulkan adapter, read from its driver: the
//! conditions under which the runtime compiles to SPIR-V (its `backend/vulkan/features.rs`), and
//! the extension without which that route's shared-memory kernels are invalid.
//!
//! cubecl-spirv 0.11 declares a kernel's shared memory, where the device has no
//! VK_KHR_workgroup_memory_explicit_layout, as a variable holding a pointer to the array rather
//! than the array (docs/gpu.md has the SPIR-V): spirv-val rejects it and Mesa's lavapipe crashes
//! creating the pipeline. Every matrix product, reduction, attention and layer normalisation
//! kernel uses shared memory, so such a device is refused with this explanation, not left to
//! crash.

use cubecl::wgpu::wgpu;

/// Every adapter of every graphics API wgpu was built with, asked once on this thread.
pub fn adapters() -> Vec<wgpu::Adapter> {
    let descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
    let backends = descriptor.backends;
    let instance = wgpu::Instance::new(descriptor);
    cubecl::future::block_on(instance.enumerate_adapters(backends))
}

/// An adapter on which the runtime compiles to SPIR-V.
pub struct SpirvSupport {
    /// VK_KHR_workgroup_memory_explicit_layout with its feature on.
    pub explicit_workgroup_layout: bool,
}

impl SpirvSupport {
    pub fn describe(&self) -> String {
        let base = "a Vulkan adapter with the memory model, buffer device addresses and SPIR-V 1.3";
        if self.explicit_workgroup_layout {
            base.to_string()
        } else {
            format!(
                "{base}, but no VK_KHR_workgroup_memory_explicit_layout: cubecl-spirv's shared memory is invalid SPIR-V there, so the device is refused (docs/gpu.md)"
            )
        }
    }
}

/// Ok where the runtime compiles to SPIR-V on this adapter; what it lacks otherwise.
#[cfg(feature = "vulkan")]
pub fn spirv_support(adapter: &wgpu::Adapter) -> Result<SpirvSupport, String> {
    use ash::vk;
    use wgpu::hal;
    // SAFETY: the hal adapter is only read, while `adapter` is alive.
    let Some(vulkan) = (unsafe { adapter.as_hal::<hal::api::Vulkan>() }) else {
        return Err("not a Vulkan adapter: WGSL through naga".into());
    };
    let capabilities = vulkan.physical_device_capabilities();
    let version = capabilities.properties().api_version;
    let (major, minor) = (vk::api_version_major(version), vk::api_version_minor(version));
    if version < vk::API_VERSION_1_1 {
        return Err(format!("Vulkan {major}.{minor}, below 1.1 (SPIR-V 1.3): WGSL through naga"));
    }
    let core_1_2 = version >= vk::API_VERSION_1_2;
    let has_model = core_1_2 || capabilities.supports_extension(vk::KHR_VULKAN_MEMORY_MODEL_NAME);
    let has_address = core_1_2 || capabilities.supports_extension(vk::KHR_BUFFER_DEVICE_ADDRESS_NAME);
    let has_layout = capabilities.supports_extension(vk::KHR_WORKGROUP_MEMORY_EXPLICIT_LAYOUT_NAME);
    let mut memory_model = vk::PhysicalDeviceVulkanMemoryModelFeatures::default();
    let mut device_address = vk::PhysicalDeviceBufferDeviceAddressFeatures::default();
    let mut layout = vk::PhysicalDeviceWorkgroupMemoryExplicitLayoutFeaturesKHR::default();
    let mut features = vk::PhysicalDeviceFeatures2::default();
    if has_model {
        features = features.push_next(&mut memory_model);
    }
    if has_address {
        features = features.push_next(&mut device_address);
    }
    if has_layout {
        features = features.push_next(&mut layout);
    }
    // SAFETY: a query into structures this function owns, each one the device knows, on the
    // adapter's own instance.
    unsafe {
        vulkan
            .shared_instance()
            .raw_instance()
            .get_physical_device_features2(vulkan.raw_physical_device(), &mut features)
    };
    let mut missing = Vec::new();
    if memory_model.vulkan_memory_model != vk::TRUE {
        missing.push("vulkanMemoryModel");
    }
    if memory_model.vulkan_memory_model_device_scope != vk::TRUE {
        missing.push("vulkanMemoryModelDeviceScope");
    }
    if device_address.buffer_device_address != vk::TRUE {
        missing.push("bufferDeviceAddress");
    }
    if !missing.is_empty() {
        return Err(format!("Vulkan {major}.{minor} without {}: WGSL through naga", missing.join(", ")));
    }
    Ok(SpirvSupport { explicit_workgroup_layout: layout.workgroup_memory_explicit_layout == vk::TRUE })
}

#[cfg(not(feature = "vulkan"))]
pub fn spirv_support(_adapter: &wgpu::Adapter) -> Result<SpirvSupport, String> {
    Err("this build has no `vulkan` feature (burn's SPIR-V route): WGSL through naga".into())
}

/// Refuses a device whose kernels would go to SPIR-V without the explicit workgroup layout.
pub fn check_usable(device: &burn::prelude::Device) -> anyhow::Result<()> {
    let Some(route) = scenemotion_model::gpu::route(device) else { return Ok(()) };
    if route.compiler() != "spirv" {
        return Ok(());
    }
    let lacking = adapters()
        .iter()
        .filter(|a| a.get_info().name == route.adapter)
        .any(|a| spirv_support(a).is_ok_and(|s| !s.explicit_workgroup_layout));
    anyhow::ensure!(
        !lacking,
        "{} takes the SPIR-V route without VK_KHR_workgroup_memory_explicit_layout, where cubecl-spirv 0.11 writes shared memory as invalid SPIR-V and the driver crashes on the first matrix product (docs/gpu.md): use a build with `--features wgpu` alone, which compiles to WGSL",
        route.adapter
    );
    Ok(())
}
