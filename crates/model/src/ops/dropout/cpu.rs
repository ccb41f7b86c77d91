//! The dropout mask on flex tensors: one seed drawn from flex's generator (so `device.seed` fixes
//! every mask), then every element, already scaled, from a hash of (seed, element index), on
//! every thread.

use burn::backend::Flex;
use burn::backend::TensorMetadata;
use burn::backend::ops::FloatTensorOps;
use burn::tensor::{Distribution, FloatDType, TensorData};
use burn_flex::FlexTensor;

use crate::kernels::cpu_tensors::filled_in_blocks;

/// Elements per task of the mask fill.
const CHUNK: usize = 1 << 16;

/// A tensor of x's shape holding `scale` where an element's hash falls below `threshold` and 0
/// elsewhere.
pub fn mask(x: &FlexTensor, threshold: u32, scale: f32) -> FlexTensor {
    let shape = x.shape();
    let seed = mask_seed(x);
    let mask = filled_in_blocks(shape.num_elements(), 1, CHUNK, |first, values| {
        for (i, value) in (first as u32..).zip(values.iter_mut()) {
            value.write(if element_hash(seed, i) < threshold { scale } else { 0.0 });
        }
    });
    FlexTensor::from_data(TensorData::new(mask, shape))
}

/// 64 bits for one mask, drawn from flex's generator on x's device.
fn mask_seed(x: &FlexTensor) -> [u32; 2] {
    let drawn = Flex::float_random([4].into(), Distribution::Default, &x.device(), FloatDType::F32);
    let bits: Vec<u32> = drawn.storage::<f32>().iter().map(|v| v.to_bits()).collect();
    [mix(bits[0] ^ mix(bits[1])), mix(bits[2] ^ mix(bits[3]))]
}

/// The mask's random bits for element `index`: two rounds of a 32-bit integer hash.
#[inline(always)]
fn element_hash([low, high]: [u32; 2], index: u32) -> u32 {
    mix(mix(index ^ low) ^ high)
}

/// A bijective 32-bit finaliser with low bias (the "lowbias32" constants of Wellons' hash
/// prospector).
#[inline(always)]
fn mix(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}
