//! The CPU kernels' count of their matrix products' operations, from which `bench model` prints
//! the least time a pass's products take: exact for a dense layer's pass and its gradients.
//! The only test of its binary, as the count takes in every thread of the process.

use burn::prelude::*;
use burn::tensor::Distribution;
use scenemotion_model::count_cpu_product_flops;
use scenemotion_model::ops::dense::with_weights;

#[test]
fn a_dense_layers_products_are_counted_exactly_in_the_forward_and_backward_pass() {
    let device = Device::flex().autodiff();
    device.seed(3);
    // Rows of more than one block, so the count sums the blocks that the threads share.
    let (rows, inputs, outputs) = (1500, 48, 40);
    let x = Tensor::<3>::random([2, rows, inputs], Distribution::Normal(0.0, 1.0), &device).require_grad();
    let w = Tensor::<2>::random([inputs, outputs], Distribution::Normal(0.0, 0.3), &device).require_grad();
    let b = Tensor::<1>::random([outputs], Distribution::Normal(0.0, 0.5), &device).require_grad();

    let (out, forward) = count_cpu_product_flops(|| with_weights(x.clone(), w.clone(), b.clone(), true));
    assert_eq!(forward, (2 * 2 * rows * inputs * outputs) as u64);

    let (grads, backward) = count_cpu_product_flops(|| out.sum().backward());
    // x's gradient and W's, each a product of the forward's size; b's is a column sum.
    assert_eq!(backward, 2 * forward);
    assert!(x.grad(&grads).is_some() && w.grad(&grads).is_some());

    let (_, outside) = count_cpu_product_flops(|| x.clone().sum().into_scalar::<f32>());
    assert_eq!(outside, 0, "work without products counts none");
}
