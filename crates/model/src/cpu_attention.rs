//! Attention on flex tensors: blocks of queries against every key, one matrix product for the
//! scores, a vectorised softmax, one matrix product for the output. q, k and v are read
//! through their strides, so the [B, L, heads, d] -> [B, heads, L, d] views the model makes
//! cost no copies; masked keys enter as -inf, a query with no visible key outputs 0.

use burn::tensor::{DType, Shape, TensorData};
use burn_flex::FlexTensor;
use rayon::prelude::*;

/// Scores of a block of queries, in floats: 1 MB keeps a block in the core's L2 cache.
const BLOCK_SCORES: usize = 256 * 1024;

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

    fn start(&self, b: usize, h: usize, row: usize) -> *const f32 {
        self.data[self.offset + b * self.batch + h * self.head + row * self.row..].as_ptr()
    }
}

/// `softmax(q k^T) v` for f32 tensors whose last dimension is contiguous; `hidden_keys` is
/// [B, Lk], 1 where a key is masked. None where the tensors are not of that form.
pub fn attention(q: &FlexTensor, k: &FlexTensor, v: &FlexTensor, hidden_keys: Option<&[u8]>) -> Option<FlexTensor> {
    let (qs, ks, vs) = (Strided::of(q)?, Strided::of(k)?, Strided::of(v)?);
    let [batch, heads, lq, d] = dims(q)?;
    let [_, _, lk, _] = dims(k)?;
    let [_, _, _, dv] = dims(v)?;
    if dims(k)? != [batch, heads, lk, d] || dims(v)? != [batch, heads, lk, dv] {
        return None;
    }
    // Masked keys as an additive term: 0 or -inf.
    let key_bias: Option<Vec<f32>> = match hidden_keys {
        Some(hidden) if hidden.len() == batch * lk => {
            Some(hidden.iter().map(|&h| if h != 0 { f32::NEG_INFINITY } else { 0.0 }).collect())
        }
        Some(_) => return None,
        None => None,
    };
    let block = (BLOCK_SCORES / lk.max(1) / 16 * 16).max(64).min(lq).max(1);
    let mut out = vec![0.0f32; batch * heads * lq * dv];
    if out.is_empty() || lk == 0 {
        return Some(FlexTensor::from_data(TensorData::new(out, Shape::new([batch, heads, lq, dv]))));
    }
    out.par_chunks_mut(lq * dv).enumerate().for_each_init(
        || (vec![0.0f32; block * lk], vec![0.0f32; block]),
        |(scores, sums), (pair, out)| {
            let (b, h) = (pair / heads, pair % heads);
            let bias = key_bias.as_ref().map(|bias| &bias[b * lk..(b + 1) * lk]);
            for first in (0..lq).step_by(block) {
                let rows = block.min(lq - first);
                let scores = &mut scores[..rows * lk];
                // SAFETY: the pointers address rows x d (q), lk x d (k), lk x dv (v) and
                // rows x lk (scores) elements inside their buffers, with the strides given.
                unsafe {
                    gemm::gemm(
                        rows,
                        lk,
                        d,
                        scores.as_mut_ptr(),
                        1,
                        lk as isize,
                        false,
                        qs.start(b, h, first),
                        1,
                        qs.row as isize,
                        ks.start(b, h, 0),
                        ks.row as isize,
                        1,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                for (row, sum) in scores.chunks_exact_mut(lk).zip(sums.iter_mut()) {
                    *sum = exponentiate_row(row, bias);
                }
                let out = &mut out[first * dv..(first + rows) * dv];
                // SAFETY: as above, and out holds rows x dv elements.
                unsafe {
                    gemm::gemm(
                        rows,
                        dv,
                        lk,
                        out.as_mut_ptr(),
                        1,
                        dv as isize,
                        false,
                        scores.as_ptr(),
                        1,
                        lk as isize,
                        vs.start(b, h, 0),
                        1,
                        vs.row as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                for (row, &sum) in out.chunks_exact_mut(dv).zip(sums.iter()) {
                    let scale = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                    row.iter_mut().for_each(|x| *x *= scale);
                }
            }
        },
    );
    Some(FlexTensor::from_data(TensorData::new(out, Shape::new([batch, heads, lq, dv]))))
}

fn dims(t: &FlexTensor) -> Option<[usize; 4]> {
    let shape = t.layout().shape();
    (shape.num_dims() == 4).then(|| [shape[0], shape[1], shape[2], shape[3]])
}

/// Replaces a row of scores by `exp(score + bias - max)` and returns their sum (0 when every
/// key is masked, the row then all zeros). Picks the widest vector instructions the CPU has.
fn exponentiate_row(row: &mut [f32], bias: Option<&[f32]>) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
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

#[cfg(target_arch = "x86_64")]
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
    let n = (clamped * LOG2_E + ROUND) - ROUND;
    let r = clamped - n * LN2_HIGH - n * LN2_LOW;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let e = p * (r * r) + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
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
