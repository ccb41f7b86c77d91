//! What a wgpu device's runtime chose for our kernels and burn's: the compiler route (SPIR-V or
//! WGSL), the cooperative-matrix (tensor-core) shapes it registered, which only the SPIR-V
//! route offers to burn's matrix product, and how many storage buffers a kernel may bind.

use burn::backend::DispatchDevice;
use burn::prelude::Device;

/// A wgpu device's route, read off its runtime.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Route {
    /// The runtime's own name for itself: `wgpu<spirv>` or `wgpu<wgsl>`.
    pub runtime: &'static str,
    /// The adapter's name, as its driver gives it.
    pub adapter: String,
    /// Each cooperative-matrix configuration, as `a x b -> c mxnxk`.
    pub cooperative_matrix: Vec<String>,
    /// Storage buffers one kernel may bind, which sets how many parameters one launch of AdamW
    /// updates (four buffers each).
    pub storage_buffers: u32,
}

impl Route {
    /// `spirv` or `wgsl`.
    pub fn compiler(&self) -> &'static str {
        if self.runtime.contains("spirv") { "spirv" } else { "wgsl" }
    }
}

/// The route of `device`, which this opens; `None` for a device that is not a GPU runtime's.
pub fn route(device: &Device) -> Option<Route> {
    match device.as_dispatch() {
        DispatchDevice::Cube(cube) => {
            let client = cube.client();
            let cooperative_matrix = client
                .properties()
                .features
                .matmul
                .cmma
                .iter()
                .map(|c| format!("{} x {} -> {} {}x{}x{}", c.a_type, c.b_type, c.cd_type, c.m, c.n, c.k))
                .collect();
            let adapter = client.properties().identity.name.clone();
            let storage_buffers = client.properties().hardware.max_bindings;
            Some(Route { runtime: client.name(), adapter, cooperative_matrix, storage_buffers })
        }
        _ => None,
    }
}
