//! The dense layer's epilogue on the GPU backend: burn's matrix product, then one kernel that
//! adds the bias and applies the ReLU in place, where burn's linear and ReLU make two more
//! passes over the output (and, for a product that cannot be changed in place, a new buffer).

use burn::backend::Cube;
use burn::backend::tensor::FloatTensor;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::prelude::*;

use crate::kernels::gpu_tensors::{address_type, elementwise_launch, owned};

#[cube(launch, address_type = "dynamic")]
fn bias_kernel(out: &mut Tensor<f32>, bias: &Tensor<f32>, #[comptime] relu: bool) {
    let i = ABSOLUTE_POS;
    if i >= out.len() {
        terminate!();
    }
    let value = out[i] + bias[i % bias.len()];
    if relu {
        out[i] = value.max(0.0f32);
    } else {
        out[i] = value;
    }
}

/// Whether the epilogue takes this layer: f32 throughout, W [in, out] and b [out].
pub fn supports(x: &FloatTensor<Cube>, weight: &FloatTensor<Cube>, bias: &FloatTensor<Cube>) -> bool {
    let f32 = |t: &CubeTensor| t.dtype == burn::tensor::DType::F32;
    let (w, b) = (weight.meta.shape(), bias.meta.shape());
    [x, weight, bias].into_iter().all(f32) && w.num_dims() == 2 && b.num_dims() == 1 && w[1] == b[0] && b[0] > 0
}

/// `product + bias`, then ReLU when `relu`, written over the product (a product something else
/// still holds is copied first).
pub fn add_bias(product: FloatTensor<Cube>, bias: FloatTensor<Cube>, relu: bool) -> FloatTensor<Cube> {
    let product = owned(product);
    let bias = into_contiguous(bias);
    let client = product.client.clone();
    let len = product.meta.shape().num_elements();
    let (count, dim) = elementwise_launch(&product, len);
    let address = address_type(&[&product]);
    bias_kernel::launch(&client, count, dim, address, product.clone().into_tensor_arg(), bias.into_tensor_arg(), relu);
    product
}
