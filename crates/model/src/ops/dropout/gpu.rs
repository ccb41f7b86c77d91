//! Dropout masks on the GPU backend in one kernel: the mask's seed is drawn on the device by
//! its generator (so `device.seed` fixes every mask and nothing is read back to the host), and
//! each element's value, already scaled, comes from the hash of (seed, element index) that the
//! CPU kernel uses (`cpu`), where burn draws a Bernoulli tensor and scales it in a second
//! pass.

use burn::backend::Cube;
use burn::backend::TensorMetadata;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::tensor::{Distribution, FloatDType};
use cubecl::prelude::*;

use crate::kernels::gpu_tensors::{address_type, elementwise_launch, empty_f32};

/// The "lowbias32" finaliser of the CPU kernel's `mix`.
#[cube]
fn mix(value: u32) -> u32 {
    let mut x = value;
    x ^= x >> 16u32;
    x *= 0x7feb_352du32;
    x ^= x >> 15u32;
    x *= 0x846c_a68bu32;
    x ^ (x >> 16u32)
}

#[cube(launch, address_type = "dynamic")]
fn mask_kernel(drawn: &Tensor<f32>, mask: &mut Tensor<f32>, threshold: u32, scale: f32) {
    let i = ABSOLUTE_POS;
    if i >= mask.len() {
        terminate!();
    }
    let low = mix(u32::reinterpret(drawn[0]) ^ mix(u32::reinterpret(drawn[1])));
    let high = mix(u32::reinterpret(drawn[2]) ^ mix(u32::reinterpret(drawn[3])));
    let hash = mix(mix(u32::cast_from(i) ^ low) ^ high);
    if hash < threshold {
        mask[i] = scale;
    } else {
        mask[i] = 0.0f32;
    }
}

/// A tensor of x's shape holding `scale` where an element's hash falls below `threshold` and 0
/// elsewhere.
pub fn mask(x: &FloatTensor<Cube>, threshold: u32, scale: f32) -> FloatTensor<Cube> {
    let drawn = Cube::float_random([4].into(), Distribution::Default, &x.device(), FloatDType::F32);
    let client = x.client.clone();
    let mask = empty_f32(x, x.shape());
    let len = mask.meta.shape().num_elements();
    let (count, dim) = elementwise_launch(&mask, len);
    let address = address_type(&[&mask]);
    mask_kernel::launch(
        &client,
        count,
        dim,
        address,
        drawn.into_tensor_arg(),
        mask.clone().into_tensor_arg(),
        threshold,
        scale,
    );
    mask
}
