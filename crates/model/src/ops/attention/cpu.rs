//! Attention on flex tensors: blocks of queries against every key, one matrix product for the
//! scores, a vectorised softmax, one matrix product for the output. q, k and v are read
//! through their strides, so the [B, L, heads, d] -> [B, heads, L, d] views the model makes
//! cost no copies, and the output and gradients are written in [B, L, heads, d] order and
//! returned as [B, heads, L, d] views, so the model's way back to [B, L, hidden] costs none
//! either. Masked keys enter as -inf; a query with no visible key outputs 0.

use burn::tensor::{DType, Shape, TensorData};
use burn_flex::FlexTensor;
use rayon::prelude::*;

use crate::compute::ProductCount;
use crate::kernels::cpu_gemm::product;

/// Scores of a block of queries, in floats (2 MB, a core's L2 cache on the machines measured).
/// A block takes all 128 queries of a reduction layer (2,985 keys on the real scene): against
/// 1 MB blocks (80 queries, two blocks) its attention ran 10 % faster forward and 8 % faster
/// backward, which passes over dK and dV once per block.
const BLOCK_SCORES: usize = 512 * 1024;

/// A [B, h, L, d] f32 tensor read in place: its storage and the strides of its first three
/// dimensions (the last is contiguous).
struct Strided<'a> {
    data: &'a [f32],
    offset: usize,
    batch: usize,
    head: usize,
    row: usize,
}

impl<'a> Strided<'a> {
    fn of(t: &'a FlexTensor) -> Option<Self> {
        let layout = t.layout();
        let s = layout.strides();
        if t.dtype() != DType::F32 || s.len() != 4 || s[3] != 1 || s[..3].iter().any(|&s| s < 0) {
            return None;
        }
        Some(Strided {
            data: t.storage::<f32>(),
            offset: layout.start_offset(),
            batch: s[0] as usize,
            head: s[1] as usize,
            row: s[2] as usize,
        })
    }

    fn index(&self, b: usize, h: usize, row: usize) -> usize {
        self.offset + b * self.batch + h * self.head + row * self.row
    }

    fn start(&self, b: usize, h: usize, row: usize) -> *const f32 {
        self.data[self.index(b, h, row)..].as_ptr()
    }
}

/// The shapes of one attention: q [B, h, Lq, d], k [B, h, Lk, d], v [B, h, Lk, dv], read in place.
struct Problem<'a> {
    q: Strided<'a>,
    k: Strided<'a>,
    v: Strided<'a>,
    batch: usize,
    heads: usize,
    lq: usize,
    lk: usize,
    d: usize,
    dv: usize,
    /// Masked keys as an additive term, 0 or -inf: [B, Lk].
    key_bias: Option<Vec<f32>>,
    /// Queries per block.
    block: usize,
    /// Where the products' operations go.
    count: Option<&'a ProductCount>,
}

impl<'a> Problem<'a> {
    fn new(
        q: &'a FlexTensor,
        k: &'a FlexTensor,
        v: &'a FlexTensor,
        hidden_keys: Option<&[u8]>,
        count: Option<&'a ProductCount>,
    ) -> Option<Self> {
        let [batch, heads, lq, d] = dims(q)?;
        let [_, _, lk, _] = dims(k)?;
        let [_, _, _, dv] = dims(v)?;
        if dims(k)? != [batch, heads, lk, d] || dims(v)? != [batch, heads, lk, dv] || lk == 0 || lq == 0 {
            return None;
        }
        let key_bias = match hidden_keys {
            Some(hidden) if hidden.len() == batch * lk => {
                Some(hidden.iter().map(|&h| if h != 0 { f32::NEG_INFINITY } else { 0.0 }).collect())
            }
            Some(_) => return None,
            None => None,
        };
        let block = (BLOCK_SCORES / lk / 16 * 16).max(64).min(lq).max(1);
        let (q, k, v) = (Strided::of(q)?, Strided::of(k)?, Strided::of(v)?);
        Some(Problem { q, k, v, batch, heads, lq, lk, d, dv, key_bias, block, count })
    }

    /// exp(q k^T - max) of queries `first..first + rows` of pair (b, h) into `scores`
    /// [rows, Lk], and each row's sum into `sums`.
    fn exponentiated_scores(&self, b: usize, h: usize, first: usize, scores: &mut [f32], sums: &mut [f32]) {
        let rows = sums.len();
        // SAFETY: q holds rows x d elements from `first` and k holds lk x d, with these strides;
        // scores holds rows x lk.
        unsafe {
            product(
                [rows, self.lk, self.d],
                (scores.as_mut_ptr(), self.lk as isize, false),
                (self.q.start(b, h, first), self.q.row as isize, 1),
                (self.k.start(b, h, 0), 1, self.k.row as isize),
                self.count,
            );
        }
        let bias = self.key_bias.as_ref().map(|bias| &bias[b * self.lk..(b + 1) * self.lk]);
        for (row, sum) in scores.chunks_exact_mut(self.lk).zip(sums.iter_mut()) {
            *sum = exponentiate_row(row, bias);
        }
    }

    fn blocks(&self) -> impl Iterator<Item = (usize, usize)> + use<> {
        let (lq, block) = (self.lq, self.block);
        (0..lq).step_by(block).map(move |first| (first, block.min(lq - first)))
    }
}

/// A [B, L, h, w] buffer that the threads fill by (batch, head) pair: a pair owns the w-wide
/// slice of each of its rows, so no two pairs write the same element. The kernels write every
/// element (the first block of queries without accumulating), so the buffer starts unwritten.
#[derive(Clone, Copy)]
struct PairRows {
    start: *mut f32,
    rows: usize,
    heads: usize,
    width: usize,
}

// SAFETY: the threads write through the pointer only at their own pairs' elements.
unsafe impl Send for PairRows {}
// SAFETY: as above.
unsafe impl Sync for PairRows {}

impl PairRows {
    /// Over the spare capacity of `buffer`, which must hold the whole shape.
    fn over(buffer: &mut Vec<f32>, [batch, rows, heads, width]: [usize; 4]) -> Self {
        let spare = buffer.spare_capacity_mut();
        assert!(spare.len() >= batch * rows * heads * width, "the buffer holds the shape");
        PairRows { start: spare.as_mut_ptr().cast(), rows, heads, width }
    }

    /// Row `row` of pair (b, h).
    fn at(self, b: usize, h: usize, row: usize) -> *mut f32 {
        // SAFETY: within the buffer for every b, h and row of its shape.
        unsafe { self.start.add(((b * self.rows + row) * self.heads + h) * self.width) }
    }

    fn stride(self) -> usize {
        self.heads * self.width
    }

    /// Divides row `first + i` of pair (b, h) by `sums[i]` (0 where the sum is 0).
    ///
    /// # Safety
    /// The calling thread owns pair (b, h).
    unsafe fn divide_rows(self, b: usize, h: usize, first: usize, sums: &[f32]) {
        for (i, &sum) in sums.iter().enumerate() {
            // SAFETY: one row of the caller's pair.
            let row = unsafe { std::slice::from_raw_parts_mut(self.at(b, h, first + i), self.width) };
            divide_rows(row, self.width, &[sum]);
        }
    }
}

/// An empty buffer with room for `shape`, for `PairRows::over`.
fn unwritten(shape: [usize; 4]) -> Vec<f32> {
    Vec::with_capacity(shape.iter().product())
}

/// A [B, L, h, w] buffer as the [B, h, L, w] tensor it holds.
///
/// # Safety
/// Every element of the shape must have been written through `PairRows::over(&mut values, ..)`.
unsafe fn heads_view(mut values: Vec<f32>, shape @ [batch, rows, heads, width]: [usize; 4]) -> FlexTensor {
    // SAFETY: the caller wrote all of them, within the capacity `unwritten` reserved.
    unsafe { values.set_len(shape.iter().product()) };
    FlexTensor::from_data(TensorData::new(values, Shape::new([batch, rows, heads, width]))).transpose(1, 2)
}

/// `softmax(q k^T) v` for f32 tensors whose last dimension is contiguous; `hidden_keys` is
/// [B, Lk], 1 where a key is masked. None where the tensors are not of that form. The
/// products' operations go to `count`.
pub fn attention(
    q: &FlexTensor,
    k: &FlexTensor,
    v: &FlexTensor,
    hidden_keys: Option<&[u8]>,
    count: Option<&ProductCount>,
) -> Option<FlexTensor> {
    let p = Problem::new(q, k, v, hidden_keys, count)?;
    let (lq, lk, dv) = (p.lq, p.lk, p.dv);
    let shape = [p.batch, lq, p.heads, dv];
    let mut out = unwritten(shape);
    let rows_out = PairRows::over(&mut out, shape);
    (0..p.batch * p.heads).into_par_iter().for_each_init(
        || (vec![0.0f32; p.block * lk], vec![0.0f32; p.block]),
        |(scores, sums), pair| {
            let (b, h) = (pair / p.heads, pair % p.heads);
            for (first, rows) in p.blocks() {
                let (scores, sums) = (&mut scores[..rows * lk], &mut sums[..rows]);
                p.exponentiated_scores(b, h, first, scores, sums);
                // SAFETY: this thread owns pair (b, h) of the output; scores holds rows x lk
                // and v lk x dv elements.
                unsafe {
                    product(
                        [rows, dv, lk],
                        (rows_out.at(b, h, first), rows_out.stride() as isize, false),
                        (scores.as_ptr(), lk as isize, 1),
                        (p.v.start(b, h, 0), p.v.row as isize, 1),
                        count,
                    );
                    rows_out.divide_rows(b, h, first, sums);
                }
            }
        },
    );
    // SAFETY: the blocks of every pair cover all its queries (lq >= 1), each written whole.
    Some(unsafe { heads_view(out, shape) })
}

/// The gradients of q, k and v of `attention` given its output and the output's gradient,
/// block by block: per block of queries the weights P, then dV += P^T dO, dS = P * (dO v^T -
/// rowsum(dO * O)), dQ = dS k, dK += dS^T q. A query with no visible key gets no gradient.
pub fn attention_gradients(
    q: &FlexTensor,
    k: &FlexTensor,
    v: &FlexTensor,
    out: &FlexTensor,
    grad_out: &FlexTensor,
    hidden_keys: Option<&[u8]>,
    count: Option<&ProductCount>,
) -> Option<[FlexTensor; 3]> {
    let p = Problem::new(q, k, v, hidden_keys, count)?;
    let (lq, lk, d, dv) = (p.lq, p.lk, p.d, p.dv);
    let (o, g) = (Strided::of(out)?, Strided::of(grad_out)?);
    if dims(out)? != [p.batch, p.heads, lq, dv] || dims(grad_out)? != [p.batch, p.heads, lq, dv] {
        return None;
    }
    let shapes = [[p.batch, lq, p.heads, d], [p.batch, lk, p.heads, d], [p.batch, lk, p.heads, dv]];
    let [mut grad_q, mut grad_k, mut grad_v] = shapes.map(unwritten);
    let (rows_q, rows_k, rows_v) = (
        PairRows::over(&mut grad_q, shapes[0]),
        PairRows::over(&mut grad_k, shapes[1]),
        PairRows::over(&mut grad_v, shapes[2]),
    );
    (0..p.batch * p.heads).into_par_iter().for_each_init(
        || (vec![0.0f32; p.block * lk], vec![0.0f32; p.block * lk], vec![0.0f32; p.block]),
        |(weights, grad_scores, sums), pair| {
            let (b, h) = (pair / p.heads, pair % p.heads);
            for (first, rows) in p.blocks() {
                let (weights, grad_scores) = (&mut weights[..rows * lk], &mut grad_scores[..rows * lk]);
                let sums = &mut sums[..rows];
                p.exponentiated_scores(b, h, first, weights, sums);
                divide_rows(weights, lk, sums);
                let grad_out_rows = (g.start(b, h, first), g.row as isize);
                // SAFETY (every product below): each pointer addresses its matrix whole
                // — blocks of rows x lk (weights, grad_scores), rows x dv of dO, lk x dv
                // of v and dV, lk x d of k and dK, rows x d of q and dQ — and this thread
                // owns pair (b, h) of dQ, dK and dV.
                unsafe {
                    // dV += P^T dO (the first block writes dV)
                    product(
                        [lk, dv, rows],
                        (rows_v.at(b, h, 0), rows_v.stride() as isize, first > 0),
                        (weights.as_ptr(), 1, lk as isize),
                        (grad_out_rows.0, grad_out_rows.1, 1),
                        count,
                    );
                    // dP = dO v^T
                    product(
                        [rows, lk, dv],
                        (grad_scores.as_mut_ptr(), lk as isize, false),
                        (grad_out_rows.0, grad_out_rows.1, 1),
                        (p.v.start(b, h, 0), 1, p.v.row as isize),
                        count,
                    );
                }
                for (i, (grad_row, weight_row)) in
                    grad_scores.chunks_exact_mut(lk).zip(weights.chunks_exact(lk)).enumerate()
                {
                    let row = first + i;
                    let o_row = &o.data[o.index(b, h, row)..][..dv];
                    let g_row = &g.data[g.index(b, h, row)..][..dv];
                    let row_dot: f32 = o_row.iter().zip(g_row).map(|(o, g)| o * g).sum();
                    grad_row.iter_mut().zip(weight_row).for_each(|(ds, &w)| *ds = w * (*ds - row_dot));
                }
                // SAFETY: as above.
                unsafe {
                    // dQ = dS k
                    product(
                        [rows, d, lk],
                        (rows_q.at(b, h, first), rows_q.stride() as isize, false),
                        (grad_scores.as_ptr(), lk as isize, 1),
                        (p.k.start(b, h, 0), p.k.row as isize, 1),
                        count,
                    );
                    // dK += dS^T q (the first block writes dK)
                    product(
                        [lk, d, rows],
                        (rows_k.at(b, h, 0), rows_k.stride() as isize, first > 0),
                        (grad_scores.as_ptr(), 1, lk as isize),
                        (p.q.start(b, h, first), p.q.row as isize, 1),
                        count,
                    );
                }
            }
        },
    );
    // SAFETY: every pair's blocks write all its rows of dQ, and its first block all of its dK
    // and dV (lq >= 1).
    Some(unsafe { [heads_view(grad_q, shapes[0]), heads_view(grad_k, shapes[1]), heads_view(grad_v, shapes[2])] })
}

/// Divides each row of `width` values by its sum; a row whose sum is 0 (no visible key) becomes 0.
fn divide_rows(rows: &mut [f32], width: usize, sums: &[f32]) {
    for (row, &sum) in rows.chunks_exact_mut(width).zip(sums) {
        let scale = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        row.iter_mut().for_each(|x| *x *= scale);
    }
}

fn dims(t: &FlexTensor) -> Option<[usize; 4]> {
    let shape = t.layout().shape();
    (shape.num_dims() == 4).then(|| [shape[0], shape[1], shape[2], shape[3]])
}

/// Replaces a row of scores by `exp(score + bias - max)` and returns their sum (0 when every
/// key is masked, the row then all zeros). Picks the widest vector instructions the CPU has
/// (and the build allows: see the `avx512` feature).
fn exponentiate_row(row: &mut [f32], bias: Option<&[f32]>) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        #[cfg(feature = "avx512")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { exponentiate_row_avx512(row, bias) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { exponentiate_row_avx2(row, bias) };
        }
    }
    exponentiate_row_portable(row, bias)
}

#[cfg(all(target_arch = "x86_64", feature = "avx512"))]
#[target_feature(enable = "avx512f")]
fn exponentiate_row_avx512(row: &mut [f32], bias: Option<&[f32]>) -> f32 {
    exponentiate_row_portable(row, bias)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn exponentiate_row_avx2(row: &mut [f32], bias: Option<&[f32]>) -> f32 {
    exponentiate_row_portable(row, bias)
}

/// Lanes of the loops below, written so the compiler turns them into vector instructions.
const LANES: usize = 16;

#[inline(always)]
fn exponentiate_row_portable(row: &mut [f32], bias: Option<&[f32]>) -> f32 {
    if let Some(bias) = bias {
        row.iter_mut().zip(bias).for_each(|(x, b)| *x += b);
    }
    let mut maxima = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (m, &x) in maxima.iter_mut().zip(chunk) {
            *m = if x > *m { x } else { *m };
        }
    }
    let max = chunks.remainder().iter().chain(&maxima).fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
    if max == f32::NEG_INFINITY {
        row.fill(0.0);
        return 0.0;
    }
    let mut sums = [0.0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for chunk in &mut chunks {
        for (s, x) in sums.iter_mut().zip(chunk.iter_mut()) {
            *x = exp(*x - max);
            *s += *x;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for x in chunks.into_remainder() {
        *x = exp(*x - max);
        sum += *x;
    }
    sum
}

/// e^x for x <= 0 (a softmax's shifted scores), within 2 ulp; 0 below e^-87 and for -inf.
/// Cody-Waite reduction x = n ln 2 + r, Cephes' polynomial for e^r, 2^n through the exponent.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HIGH: f32 = 0.693_359_4;
    const LN2_LOW: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer with plain arithmetic.
    const ROUND: f32 = 12_582_912.0;
    let clamped = x.max(-87.0);
    let shifted = clamped * LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = clamped - n * LN2_HIGH - n * LN2_LOW;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * (r * r) + r + 1.0;
    // n sits in the low mantissa bits of `shifted`: 2^n without a float-to-integer conversion
    // (whose saturating semantics keep the compiler from vectorising it).
    let exponent = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32) + 127;
    let scale = f32::from_bits((exponent as u32) << 23);
    if x < -87.0 { 0.0 } else { e * scale }
}

#[cfg(test)]
mod tests {
    use super::exp;

    #[test]
    fn exp_matches_the_standard_library_over_a_softmaxs_range() {
        let mut worst = 0.0f32;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let (got, want) = (exp(x), x.exp());
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }
}
