//! Matrix products on the CPU through gemm, for the CPU kernels of attention and dense layers,
//! and what benches measure of them: their operations, and the rate the machine gives them.

use std::sync::{Mutex, PoisonError};
use std::time::Instant;

use crate::compute::ProductCount;

/// The rate (FLOP/s) of the kernels' matrix products with every thread of rayon's pool
/// multiplying at once: [256, 256] x [256, 256], the common shape of the dense layers' blocks,
/// with operands in cache; the best round of a quarter of a second's (a round is milliseconds,
/// and the host may hold back a virtual CPU for some). No product of the model runs faster, so
/// a pass's operations over this rate is the least time its products can take here.
pub fn product_rate() -> f64 {
    const SIDE: usize = 256;
    const PRODUCTS_PER_ROUND: usize = 16;
    let threads = rayon::current_num_threads();
    let operand = vec![0.5f32; SIDE * SIDE];
    // One output per thread, written before the clock starts.
    let outputs: Vec<Mutex<Vec<f32>>> = (0..threads).map(|_| Mutex::new(vec![0.0f32; SIDE * SIDE])).collect();
    let mut best = f64::INFINITY;
    let measuring = Instant::now();
    while measuring.elapsed().as_secs_f64() < 0.25 {
        let started = Instant::now();
        rayon::broadcast(|thread| {
            let mut dst = outputs[thread.index()].lock().unwrap_or_else(PoisonError::into_inner);
            let square = (operand.as_ptr(), SIDE as isize, 1);
            for _ in 0..PRODUCTS_PER_ROUND {
                // SAFETY: every operand is a whole SIDE x SIDE row-major matrix.
                unsafe { product([SIDE; 3], (dst.as_mut_ptr(), SIDE as isize, false), square, square, None) };
            }
        });
        best = best.min(started.elapsed().as_secs_f64());
    }
    let flops = 2 * SIDE.pow(3) * PRODUCTS_PER_ROUND * threads;
    flops as f64 / best
}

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
/// their work over threads themselves. Its operations are added to `count` when one is given.
///
/// # Safety
/// Every pointer must address its whole matrix with the strides given.
pub unsafe fn product(
    [m, n, k]: [usize; 3],
    (dst, dst_row, accumulate): (*mut f32, isize, bool),
    (lhs, lhs_row, lhs_col): Operand,
    (rhs, rhs_row, rhs_col): Operand,
    count: Option<&ProductCount>,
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
    if let Some(count) = count {
        count.add_product([m, n, k]);
    }
}
