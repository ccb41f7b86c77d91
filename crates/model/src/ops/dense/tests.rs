//! The fused dense operation (`x W + b`, optional ReLU) against burn's linear and ReLU: outputs
//! and the gradients of x, W and b, for row counts that do and do not divide into blocks, a
//! strided input and a transposed weight view, and an input that needs no gradient.

use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::relu;
use scenemotion_model::Compute;
use scenemotion_model::ops::dense::with_weights;

#[path = "../../../tests/common/mod.rs"]
mod common;
use common::{assert_close, values};

/// Of the largest magnitude: the two forms differ by summation order only.
const TOLERANCE: f32 = 1e-5;

type Gradients = (Vec<f32>, Option<Vec<f32>>, Vec<f32>, Vec<f32>);

/// x [2, rows, inputs] (read through swapped strides when `strided_x`), W [inputs, outputs] (a
/// transposed view of a [outputs, inputs] tensor when `transposed_w`).
fn case(
    rows: usize,
    inputs: usize,
    outputs: usize,
    with_relu: bool,
    strided_x: bool,
    transposed_w: bool,
    x_grad: bool,
) {
    let device = Device::flex().autodiff();
    device.seed(11);
    let x = if strided_x {
        Tensor::<3>::random([2, inputs, rows], Distribution::Normal(0.0, 1.0), &device).swap_dims(1, 2)
    } else {
        Tensor::<3>::random([2, rows, inputs], Distribution::Normal(0.0, 1.0), &device)
    };
    let w_shape = if transposed_w { [outputs, inputs] } else { [inputs, outputs] };
    let w = Tensor::<2>::random(w_shape, Distribution::Normal(0.0, 0.3), &device);
    let b = Tensor::<1>::random([outputs], Distribution::Normal(0.0, 0.5), &device);
    let weights = Tensor::<3>::random([2, rows, outputs], Distribution::Normal(0.0, 1.0), &device);

    let run = |fused: bool| -> Gradients {
        let x = if x_grad { x.clone().require_grad() } else { x.clone() };
        let (w_leaf, b) = (w.clone().require_grad(), b.clone().require_grad());
        let w = if transposed_w { w_leaf.clone().transpose() } else { w_leaf.clone() };
        let out = if fused {
            with_weights(x.clone(), w, b.clone(), with_relu, &Compute::default())
        } else {
            let out = burn::tensor::module::linear(x.clone(), w, Some(b.clone()));
            if with_relu { relu(out) } else { out }
        };
        let grads = (out.clone() * weights.clone()).sum().backward();
        let dx = x_grad.then(|| values(x.grad(&grads).expect("x's gradient")));
        (
            values(out),
            dx,
            values(w_leaf.grad(&grads).expect("W's gradient")),
            values(b.grad(&grads).expect("b's gradient")),
        )
    };
    let (out, dx, dw, db) = run(true);
    let (want_out, want_dx, want_dw, want_db) = run(false);
    let label = format!(
        "rows {rows}, {inputs} -> {outputs}, relu {with_relu}, strided x {strided_x}, transposed W {transposed_w}"
    );
    if with_relu {
        assert!(out.contains(&0.0) && out.iter().all(|&v| v >= 0.0), "{label}: ReLU applied");
    }
    assert_close(&format!("{label}: output"), out, want_out, TOLERANCE);
    match (dx, want_dx) {
        (Some(dx), Some(want_dx)) => assert_close(&format!("{label}: dx"), dx, want_dx, TOLERANCE),
        (None, None) => {}
        _ => panic!("{label}: x's gradient present in one run only"),
    }
    assert_close(&format!("{label}: dW"), dw, want_dw, TOLERANCE);
    assert_close(&format!("{label}: db"), db, want_db, TOLERANCE);
}

#[test]
fn dense_matches_linear_then_relu_with_its_gradients() {
    // 300 rows per batch entry: 600 rows in blocks that do not divide them evenly.
    case(300, 40, 24, true, false, false, true);
    case(300, 40, 24, false, false, false, true);
    // A single block, smaller than the thread count's share.
    case(3, 5, 7, true, false, false, true);
}

#[test]
fn dense_reads_strided_inputs_and_transposed_weights() {
    case(130, 16, 32, true, true, false, true);
    case(130, 16, 32, false, false, true, true);
    case(130, 16, 32, true, true, true, true);
}

#[test]
fn dense_skips_the_input_gradient_where_none_is_needed() {
    case(70, 12, 64, true, false, false, false);
}

#[test]
fn dense_keeps_a_nan_a_nan() {
    let device = Device::flex();
    let x = Tensor::<2>::from_floats([[f32::NAN, 1.0], [-2.0, 1.0]], &device);
    let w = Tensor::<2>::from_floats([[1.0], [1.0]], &device);
    let out = values(with_weights(x, w, Tensor::<1>::zeros([1], &device), true, &Compute::default()));
    assert!(out[0].is_nan(), "a NaN input stays NaN through the ReLU, got {}", out[0]);
    assert_eq!(out[1], 0.0);
}
