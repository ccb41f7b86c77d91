//! The fused operations the network is built from. Each folder holds one operation: `mod.rs`
//! declares it as a burn backend extension, implements it on flex, on the Cube (wgpu) backend
//! and under autodiff (its backward pass), and calls its kernels; `cpu.rs` and `gpu.rs` are
//! those kernels and import nothing from the operation but the types it gives them. Each
//! operation's tests are in its folder too (`tests.rs`, a test target of its own).

pub mod adamw;
pub mod attention;
pub mod dense;
pub mod dropout;
pub mod norm;
