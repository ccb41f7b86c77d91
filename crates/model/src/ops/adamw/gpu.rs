//! AdamW's update on the GPU backend in one pass instead of burn's dozen: a kernel reads each
//! parameter, its gradient and both moments and writes the three results in place, with the
//! arithmetic of burn's AdamW (and of the CPU kernel) in the same order. In place, because new
//! buffers for the three results raised a step's peak reservation by a tenth. One launch takes
//! as many parameters as the device binds storage buffers for, four each (`update_all`): a
//! Vulkan adapter binds thousands, where WebGPU's default is 8, which holds one parameter.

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

/// Parameters in one launch at most: each count compiles a kernel of its own, unrolled over them.
const MOST_IN_A_LAUNCH: usize = 32;

/// Storage buffers a launch needs besides the four of each parameter (the skip flag, metadata,
/// scalars).
const BINDINGS_BESIDES: u32 = 3;

/// The update of several parameters in one launch: the threads cover every parameter's
/// elements in turn, and each thread updates the element of the one it falls in.
#[cube(launch, address_type = "dynamic")]
fn update_group_kernel(
    params: &mut Sequence<OwnedTensor<f32>>,
    grads: &Sequence<OwnedTensor<f32>>,
    moments_1: &mut Sequence<OwnedTensor<f32>>,
    moments_2: &mut Sequence<OwnedTensor<f32>>,
    skip: &Tensor<f32>,
    s: &StepScalars,
) {
    if skip[0] != 0.0 {
        terminate!();
    }
    let position = ABSOLUTE_POS;
    let mut start = 0usize;
    #[unroll]
    for k in 0..params.len() {
        let len = params.index(k).len();
        if position >= start && position < start + len {
            let i = position - start;
            let g = grads.index(k)[i];
            let moment_1 = moments_1.index_mut(k);
            let m = moment_1[i] * s.beta_1 + g * s.rest_1;
            moment_1[i] = m;
            let moment_2 = moments_2.index_mut(k);
            let v = moment_2[i] * s.beta_2 + (g * g) * s.rest_2;
            moment_2[i] = v;
            let delta = (m / s.correction_1) / ((v / s.correction_2).sqrt() + s.epsilon);
            let param = params.index_mut(k);
            param[i] = param[i] * s.keep - delta * s.learning_rate;
        }
        start += len;
    }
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
        scalars(s),
    );
    (param, moment_1, moment_2)
}

fn scalars(s: AdamWStep) -> StepScalarsLaunch {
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
    )
}

/// How many parameters one launch of `update_all` takes on `like`'s device.
pub fn group_size(like: &FloatTensor<Cube>) -> usize {
    let bindings = like.client.properties().hardware.max_bindings;
    (bindings.saturating_sub(BINDINGS_BESIDES) / 4).clamp(1, MOST_IN_A_LAUNCH as u32) as usize
}

/// (parameter, first moment, second moment) after the step of every slot, for slots `supports`
/// takes: one launch per `group_size` of them. Each launch leaves its tensors as they were when
/// `skip`, one f32 on the device, is not 0.
pub fn update_all(
    slots: Vec<[FloatTensor<Cube>; 4]>,
    s: AdamWStep,
    skip: Option<FloatTensor<Cube>>,
) -> Vec<(FloatTensor<Cube>, FloatTensor<Cube>, FloatTensor<Cube>)> {
    let Some(first) = slots.first() else { return Vec::new() };
    let group = group_size(&first[0]);
    let never = || {
        let like = &first[0];
        burn_cubecl::ops::numeric::zeros_client(
            like.client.clone(),
            like.device.clone(),
            [1].into(),
            burn::tensor::DType::F32,
        )
    };
    let skip = into_contiguous(skip.unwrap_or_else(never));
    let mut updated = Vec::with_capacity(slots.len());
    let mut slots = slots.into_iter().peekable();
    while slots.peek().is_some() {
        let launch: Vec<[FloatTensor<Cube>; 4]> =
            slots.by_ref().take(group).map(|[p, g, m, v]| [owned(p), into_contiguous(g), owned(m), owned(v)]).collect();
        let client = launch[0][0].client.clone();
        let items = launch.iter().map(|[p, ..]| p.meta.shape().num_elements()).sum();
        let (count, dim) = elementwise_launch(&launch[0][0], items);
        let address = address_type(&launch.iter().flatten().collect::<Vec<_>>());
        let [mut params, mut grads, mut moments_1, mut moments_2] = [(); 4].map(|_| SequenceArg::new());
        for [p, g, m, v] in &launch {
            params.push(p.clone().into_tensor_arg());
            grads.push(g.clone().into_tensor_arg());
            moments_1.push(m.clone().into_tensor_arg());
            moments_2.push(v.clone().into_tensor_arg());
        }
        let flag = skip.clone().into_tensor_arg();
        update_group_kernel::launch(
            &client,
            count,
            dim,
            address,
            params,
            grads,
            moments_1,
            moments_2,
            flag,
            scalars(s),
        );
        updated.extend(launch.into_iter().map(|[p, _, m, v]| (p, m, v)));
    }
    updated
}
