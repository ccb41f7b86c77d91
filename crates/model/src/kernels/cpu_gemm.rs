//! Matrix products on the CPU through gemm, for the CPU kernels of attention and dense layers.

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
