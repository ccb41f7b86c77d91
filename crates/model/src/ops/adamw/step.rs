//! The scalars of one AdamW update, shared by the CPU and GPU kernels.

/// The scalars of one update, computed as burn's AdamW computes them.
#[derive(Clone, Copy, Debug)]
pub struct AdamWStep {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    /// 1 - lr * weight decay.
    pub keep: f32,
    pub learning_rate: f32,
    /// 1 - beta^t for the step t being taken.
    pub correction_1: f32,
    pub correction_2: f32,
}
