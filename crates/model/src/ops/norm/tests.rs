//! The fused layer normalisation against burn's: outputs and the gradients of x, gamma and
//! beta, for row counts that do and do not split evenly over the threads, and a strided input.

use burn::prelude::*;
use burn::tensor::Distribution;
use scenemotion_model::ops::norm::normalise;

#[path = "../../../tests/common/mod.rs"]
mod common;
use common::{assert_close, values};

/// Of the largest magnitude: the two forms differ by summation order only.
const TOLERANCE: f32 = 2e-5;

fn case(rows: usize, width: usize, strided: bool) {
    let device = Device::flex().autodiff();
    device.seed(13);
    let x = if strided {
        Tensor::<3>::random([2, width, rows], Distribution::Normal(1.0, 3.0), &device).swap_dims(1, 2)
    } else {
        Tensor::<3>::random([2, rows, width], Distribution::Normal(1.0, 3.0), &device)
    };
    let gamma = Tensor::<1>::random([width], Distribution::Normal(1.0, 0.5), &device);
    let beta = Tensor::<1>::random([width], Distribution::Normal(0.0, 0.5), &device);
    let weights = Tensor::<3>::random([2, rows, width], Distribution::Normal(0.0, 1.0), &device);
    let run = |fused: bool| {
        let (x, gamma, beta) = (x.clone().require_grad(), gamma.clone().require_grad(), beta.clone().require_grad());
        let out = if fused {
            normalise(x.clone(), gamma.clone(), beta.clone(), 1e-5)
        } else {
            burn::tensor::module::layer_norm(x.clone(), gamma.clone(), Some(beta.clone()), 1e-5)
        };
        let grads = (out.clone() * weights.clone()).sum().backward();
        let grad = |g: Option<Tensor<1>>| values(g.expect("a gradient"));
        (values(out), values(x.grad(&grads).expect("x's gradient")), grad(gamma.grad(&grads)), grad(beta.grad(&grads)))
    };
    let (out, dx, dgamma, dbeta) = run(true);
    let (want_out, want_dx, want_dgamma, want_dbeta) = run(false);
    let label = format!("rows {rows}, width {width}, strided {strided}");
    assert_close(&format!("{label}: output"), out, want_out, TOLERANCE);
    assert_close(&format!("{label}: dx"), dx, want_dx, TOLERANCE);
    assert_close(&format!("{label}: dgamma"), dgamma, want_dgamma, TOLERANCE);
    assert_close(&format!("{label}: dbeta"), dbeta, want_dbeta, TOLERANCE);
}

#[test]
fn layer_norm_matches_burns_with_its_gradients() {
    case(150, 32, false);
    case(3, 8, false);
    case(77, 16, true);
}
