//! AdamW's update on the GPU backend in one pass instead of burn's dozen: a kernel reads the
//! parameter, its gradient and both moments and writes the three results in place, with the
//! arithmetic of burn's AdamW (and of the CPU kernel) in the same order. In place, because new
//! buffers for the three results raised a step's peak reservation by a tenth; it also keeps the
//! kernel within wgpu's 8 storage buffers (metadata and scalars included), which seven tensors
//! would not be.

use burn::backend::Cube;
use burn::backend::tensor::FloatTensor;
use burn_cubecl::kernel::into_contiguous;
use cubecl::prelude::*;

use super::step::AdamWStep;
use crate::kernels::gpu_tensors::{address_type, elementwise_launch, owned};

#[derive(CubeLaunch, CubeType)]
struct StepScalars {
    beta_1: f32,
    beta_2: f32,
    /// 1 - beta_1 and 1 - beta_2, rounded to f32 as burn's scalar operations round them.
    rest_1: f32,
    rest_2: f32,
    correction_1: f32,
    correction_2: f32,
    epsilon: f32,
    keep: f32,
    learning_rate: f32,
}

#[cube(launch, address_type = "dynamic")]
fn update_kernel(
    param: &mut Tensor<f32>,
    grad: &Tensor<f32>,
    moment_1: &mut Tensor<f32>,
    moment_2: &mut Tensor<f32>,
    s: &StepScalars,
) {
    let i = ABSOLUTE_POS;
    if i >= param.len() {
        terminate!();
    }
    let g = grad[i];
    let m = moment_1[i] * s.beta_1 + g * s.rest_1;
    let v = moment_2[i] * s.beta_2 + (g * g) * s.rest_2;
    let delta = (m / s.correction_1) / ((v / s.correction_2).sqrt() + s.epsilon);
    param[i] = param[i] * s.keep - delta * s.learning_rate;
    moment_1[i] = m;
    moment_2[i] = v;
}

/// Whether the kernel takes these tensors: f32, all of one shape.
pub fn supports(tensors: [&FloatTensor<Cube>; 4]) -> bool {
    let shape = tensors[0].meta.shape();
    tensors.iter().all(|t| t.meta.shape() == shape && t.dtype == burn::tensor::DType::F32)
}

/// (parameter, first moment, second moment) after the step, for tensors `supports` takes.
pub fn update(
    param: FloatTensor<Cube>,
    grad: FloatTensor<Cube>,
    moment_1: FloatTensor<Cube>,
    moment_2: FloatTensor<Cube>,
    s: AdamWStep,
) -> (FloatTensor<Cube>, FloatTensor<Cube>, FloatTensor<Cube>) {
    // A gradient may be a strided slice of a larger one: every input is made contiguous. The
    // parameter and the moments are updated in place, as burn's operations would be; one that
    // something else still holds is copied first.
    let (param, moment_1, moment_2) = (owned(param), owned(moment_1), owned(moment_2));
    let grad = into_contiguous(grad);
    let client = param.client.clone();
    let len = param.meta.shape().num_elements();
    let (count, dim) = elementwise_launch(&param, len);
    let address = address_type(&[&param, &grad, &moment_1, &moment_2]);
    update_kernel::launch(
        &client,
        count,
        dim,
        address,
        param.clone().into_tensor_arg(),
        grad.into_tensor_arg(),
        moment_1.clone().into_tensor_arg(),
        moment_2.clone().into_tensor_arg(),
        StepScalarsLaunch::new(
            s.beta_1,
            s.beta_2,
            1.0 - s.beta_1,
            1.0 - s.beta_2,
            s.correction_1,
            s.correction_2,
            s.epsilon,
            s.keep,
            s.learning_rate,
        ),
    );
    (param, moment_1, moment_2)
}
