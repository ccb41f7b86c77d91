//! Matrix products on the CPU through gemm, for the CPU kernels of attention and dense layers.

/// The vector instructions the CPU kernels' matrix products and softmax take on this processor
/// with this build: gemm's own choice, which AVX-512 joins only with the `avx512` feature.
pub fn vector_kernels() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        #[cfg(feature = "avx512")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "AVX-512";
        }
        if std::arch::is_x86_feature_detected!("fma") {
            return if cfg!(feature = "avx512") { "AVX2" } else { "AVX2 (built without the avx512 feature)" };
        }
    }
    #[cfg(target_arch = "aarch64")]
    if std::arch::is_aarch64_feature_detected!("neon") {
        return "NEON";
    }
    "scalar"
}

/// A matrix operand: its first element, row stride and column stride.
pub type Operand = (*const f32, isize, isize);

/// `dst = [accumulate] dst + lhs rhs` for [m, k] x [k, n] matrices given by pointer, row stride
/// and column stride (dst's column stride is 1), on the calling thread: the kernels spread
/// their work over threads themselves.
///
/// # Safety
/// Every pointer must address its whole matrix with the strides given.
pub unsafe fn product(
    [m, n, k]: [usize; 3],
    (dst, dst_row, accumulate): (*mut f32, isize, bool),
    (lhs, lhs_row, lhs_col): Operand,
    (rhs, rhs_row, rhs_col): Operand,
) {
    // SAFETY: forwarded to the caller.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_row,
            accumulate,
            lhs,
            lhs_col,
            lhs_row,
            rhs,
            rhs_col,
            rhs_row,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}
