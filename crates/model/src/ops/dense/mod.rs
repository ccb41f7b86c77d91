//! A dense layer, `x W + b` with an optional ReLU, as one backend operation with its own
//! backward pass, so that the CPU backend writes each output once (`cpu`) instead of a
//! product, a bias pass and a ReLU pass, and sums the bias gradient on every thread.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::nn::Linear;
use burn::prelude::*;
use burn::tensor::activation;

use crate::compute::Compute;
use crate::kernels::cpu_tensors::contiguous;
use crate::precision::{Precision, operand, result};

mod cpu;
#[cfg(feature = "wgpu")]
mod gpu;

/// `x W + b`, then ReLU when `relu`: x [..., in], W [in, out], b [out]. `compute` gives the
/// CPU kernel's product count.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait DenseBackend: Backend {
    fn dense(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
        _compute: Compute,
    ) -> FloatTensor<Self> {
        composed_dense::<Self>(x, weight, bias, relu)
    }
}

/// burn's linear, then its ReLU.
fn composed_dense<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: FloatTensor<B>,
    relu: bool,
) -> FloatTensor<B> {
    let out = B::linear(x, weight, Some(bias));
    if relu { B::relu(out) } else { out }
}

impl DenseBackend for Flex {
    fn dense(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
        compute: Compute,
    ) -> FloatTensor<Self> {
        let x = contiguous(x);
        match cpu::dense(&x, &weight, &bias, relu, compute.product_count.as_ref()) {
            Some(out) => out,
            None => composed_dense::<Self>(x, weight, bias, relu),
        }
    }
}

#[cfg(feature = "wgpu")]
impl DenseBackend for burn::backend::Cube {
    fn dense(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
        _compute: Compute,
    ) -> FloatTensor<Self> {
        if gpu::supports(&x, &weight, &bias) {
            let product = <Self as burn::backend::ops::ModuleOps<Self>>::linear(x, weight, None);
            gpu::add_bias(product, bias, relu)
        } else {
            composed_dense::<Self>(x, weight, bias, relu)
        }
    }
}

/// The gradients of x (when `want_x`), W and b of a dense layer given x, W, the output when a
/// ReLU followed, and the output's gradient, computing as the forward pass did; by default out
/// of burn's linear backward passes.
pub trait DenseGradients: Backend {
    fn dense_gradients(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        relu_out: Option<FloatTensor<Self>>,
        grad_out: FloatTensor<Self>,
        want_x: bool,
        _compute: &Compute,
    ) -> (Option<FloatTensor<Self>>, FloatTensor<Self>, FloatTensor<Self>) {
        composed_gradients::<Self>(x, weight, relu_out, grad_out, want_x)
    }
}

fn composed_gradients<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    relu_out: Option<FloatTensor<B>>,
    grad_out: FloatTensor<B>,
    want_x: bool,
) -> (Option<FloatTensor<B>>, FloatTensor<B>, FloatTensor<B>) {
    let grad = match relu_out {
        Some(out) => B::relu_backward(out, grad_out),
        None => grad_out,
    };
    let grad_x = want_x.then(|| B::linear_x_backward(weight, grad.clone()));
    let grad_weight = B::linear_weight_backward(x, grad.clone());
    (grad_x, grad_weight, B::linear_bias_backward(grad))
}

impl DenseGradients for Flex {
    fn dense_gradients(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        relu_out: Option<FloatTensor<Self>>,
        grad_out: FloatTensor<Self>,
        want_x: bool,
        compute: &Compute,
    ) -> (Option<FloatTensor<Self>>, FloatTensor<Self>, FloatTensor<Self>) {
        let grad_out = contiguous(grad_out);
        let count = compute.product_count.as_ref();
        match cpu::dense_gradients(&x, &weight, relu_out.as_ref(), &grad_out, want_x, count) {
            Some(grads) => grads,
            None => composed_gradients::<Self>(x, weight, relu_out, grad_out, want_x),
        }
    }
}

#[cfg(feature = "wgpu")]
impl DenseGradients for burn::backend::Cube {}

#[derive(Debug)]
struct DenseGradient;

impl<B: Backend + DenseGradients> Backward<B, 3> for DenseGradient {
    /// x, W, the output when a ReLU followed, and how the forward pass computed.
    type State = (FloatTensor<B>, FloatTensor<B>, Option<FloatTensor<B>>, Compute);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (x, weight, relu_out, compute) = ops.state;
        let grad_out = grads.consume::<B>(&ops.node);
        let [x_node, weight_node, bias_node] = ops.parents;
        let (grad_x, grad_weight, grad_bias) =
            B::dense_gradients(x, weight, relu_out, grad_out, x_node.is_some(), &compute);
        if let (Some(node), Some(grad)) = (x_node, grad_x) {
            grads.register::<B>(node.id, grad);
        }
        if let Some(node) = weight_node {
            grads.register::<B>(node.id, grad_weight);
        }
        if let Some(node) = bias_node {
            grads.register::<B>(node.id, grad_bias);
        }
    }
}

impl<B: Backend + DenseBackend + DenseGradients, C: CheckpointStrategy> DenseBackend for Autodiff<B, C> {
    fn dense(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        relu: bool,
        compute: Compute,
    ) -> FloatTensor<Self> {
        match DenseGradient.prepare::<C>([x.node(), weight.node(), bias.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, weight) = (x.into_primitive(), weight.into_primitive());
                let out = B::dense(x.clone(), weight.clone(), bias.into_primitive(), relu, compute.clone());
                prep.finish((x, weight, relu.then(|| out.clone()), compute), out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::dense(x.into_primitive(), weight.into_primitive(), bias.into_primitive(), relu, compute))
            }
        }
    }
}

/// `linear.forward(x)`, then ReLU when `relu`, as one operation.
pub fn dense<const D: usize>(linear: &Linear, x: Tensor<D>, relu: bool, compute: &Compute) -> Tensor<D> {
    match &linear.bias {
        Some(bias) => with_weights(x, linear.weight.val(), bias.val(), relu, compute),
        None => {
            let precision = compute.precision;
            let out =
                burn::tensor::module::linear(operand(precision, x), operand(precision, linear.weight.val()), None);
            let out = result(out);
            if relu { activation::relu(out) } else { out }
        }
    }
}

/// `x W + b`, then ReLU when `relu`, as one operation: W [in, out], b [out].
pub fn with_weights<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Tensor<1>,
    relu: bool,
    compute: &Compute,
) -> Tensor<D> {
    if compute.precision == Precision::F16Mixed {
        // The product in f16 operands, its bias and ReLU in f32 (burn's operations: the fused
        // ones take f32).
        let (x, weight) = (operand(Precision::F16Mixed, x), operand(Precision::F16Mixed, weight));
        let product = result(burn::tensor::module::linear(x, weight, None));
        let out = product + bias.unsqueeze::<D>();
        return if relu { activation::relu(out) } else { out };
    }
    Tensor::from_dispatch(<Dispatch as DenseBackend>::dense(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        relu,
        compute.clone(),
    ))
}
