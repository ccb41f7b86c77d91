//! What the kernels of several operations share: matrix products on the CPU (`cpu_gemm`),
//! flex tensors read and written in place (`cpu_tensors`) and Cube tensors made and launched
//! over (`gpu_tensors`). Knows no operation.

pub mod cpu_gemm;
pub mod cpu_tensors;
#[cfg(feature = "wgpu")]
pub mod gpu_tensors;
