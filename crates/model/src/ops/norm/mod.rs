//! Layer normalisation as one backend operation with its own backward pass. The forward pass is
//! flex's fused kernel on the CPU and ours on the GPU (`gpu`); burn's autodiff would
//! instead record it as nine tensor operations and keep each of their outputs, which for the
//! reduction decoder's context is nine [views, 3363, 256] tensors. The backward pass keeps only
//! the input and gamma.

use burn::backend::TensorMetadata;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::prelude::*;

use crate::kernels::cpu_tensors::contiguous;

mod cpu;
#[cfg(feature = "wgpu")]
mod gpu;

/// `gamma (x - mean) / sqrt(var + epsilon) + beta` over x's last dimension.
#[backend_extension(Flex, Autodiff, Cube: cfg(feature = "wgpu"))]
pub trait NormBackend: Backend {
    fn normalise(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        <Self as ModuleOps<Self>>::layer_norm(x, gamma, Some(beta), epsilon)
    }
}

impl NormBackend for Flex {}

#[cfg(feature = "wgpu")]
impl NormBackend for burn::backend::Cube {
    fn normalise(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        if gpu::supports(&x, &gamma) {
            gpu::normalise(x, gamma, beta, epsilon)
        } else {
            <Self as ModuleOps<Self>>::layer_norm(x, gamma, Some(beta), epsilon)
        }
    }
}

/// The gradients of x, gamma and beta of `normalise` given x, gamma and the output's gradient;
/// by default out of tensor operations.
pub trait NormGradients: Backend {
    fn normalise_gradients(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        epsilon: f64,
    ) -> [FloatTensor<Self>; 3] {
        composed_gradients::<Self>(x, gamma, grad_out, epsilon)
    }
}

/// With x^ the normalised input and r = 1 / sqrt(var + epsilon): dx = r (dy gamma -
/// mean(dy gamma) - x^ mean(dy gamma x^)), dgamma = sum dy x^, dbeta = sum dy.
fn composed_gradients<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    grad_out: FloatTensor<B>,
    epsilon: f64,
) -> [FloatTensor<B>; 3] {
    let shape = x.shape();
    let last = shape.num_dims() - 1;
    let width = shape[last];
    let rows = shape.num_elements() / width;
    let mean = B::float_mean_dim(x.clone(), last);
    let centered = B::float_sub(x, mean);
    let var = B::float_mean_dim(B::float_mul(centered.clone(), centered.clone()), last);
    let r = B::float_recip(B::float_sqrt(B::float_add_scalar(var, epsilon.into())));
    let normalised = B::float_mul(centered, r.clone());
    let mut gamma_shape = vec![1; last];
    gamma_shape.push(width);
    let scaled = B::float_mul(grad_out.clone(), B::float_reshape(gamma, Shape::from(gamma_shape)));
    let mean_scaled = B::float_mean_dim(scaled.clone(), last);
    let mean_scaled_normalised = B::float_mean_dim(B::float_mul(scaled.clone(), normalised.clone()), last);
    let grad_x = B::float_mul(
        r,
        B::float_sub(B::float_sub(scaled, mean_scaled), B::float_mul(normalised.clone(), mean_scaled_normalised)),
    );
    let column_sums = |t: FloatTensor<B>| {
        B::float_reshape(B::float_sum_dim(B::float_reshape(t, Shape::new([rows, width])), 0), Shape::new([width]))
    };
    let grad_gamma = column_sums(B::float_mul(grad_out.clone(), normalised));
    [grad_x, grad_gamma, column_sums(grad_out)]
}

impl NormGradients for Flex {
    fn normalise_gradients(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        epsilon: f64,
    ) -> [FloatTensor<Self>; 3] {
        let x = contiguous(x);
        let grad_out = contiguous(grad_out);
        match cpu::layer_norm_gradients(&x, &gamma, &grad_out, epsilon) {
            Some(grads) => grads,
            None => composed_gradients::<Self>(x, gamma, grad_out, epsilon),
        }
    }
}

#[cfg(feature = "wgpu")]
impl NormGradients for burn::backend::Cube {
    fn normalise_gradients(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        grad_out: FloatTensor<Self>,
        epsilon: f64,
    ) -> [FloatTensor<Self>; 3] {
        if gpu::supports(&x, &gamma) {
            gpu::gradients(x, gamma, grad_out, epsilon)
        } else {
            composed_gradients::<Self>(x, gamma, grad_out, epsilon)
        }
    }
}

#[derive(Debug)]
struct NormGradient {
    epsilon: f64,
}

impl<B: Backend + NormGradients> Backward<B, 3> for NormGradient {
    /// x and gamma.
    type State = (FloatTensor<B>, FloatTensor<B>);

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let (x, gamma) = ops.state;
        let grad_out = grads.consume::<B>(&ops.node);
        let gradients = B::normalise_gradients(x, gamma, grad_out, self.epsilon);
        for (node, grad) in ops.parents.into_iter().zip(gradients) {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: Backend + NormBackend + NormGradients, C: CheckpointStrategy> NormBackend for Autodiff<B, C> {
    fn normalise(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> FloatTensor<Self> {
        let backward = NormGradient { epsilon };
        match backward.prepare::<C>([x.node(), gamma.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, gamma) = (x.into_primitive(), gamma.into_primitive());
                let out = B::normalise(x.clone(), gamma.clone(), beta.into_primitive(), epsilon);
                prep.finish((x, gamma), out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::normalise(x.into_primitive(), gamma.into_primitive(), beta.into_primitive(), epsilon))
            }
        }
    }
}

/// `gamma (x - mean) / sqrt(var + epsilon) + beta` over x's last dimension, as one operation.
pub fn normalise<const D: usize>(x: Tensor<D>, gamma: Tensor<1>, beta: Tensor<1>, epsilon: f64) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as NormBackend>::normalise(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        epsilon,
    ))
}
