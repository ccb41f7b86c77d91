//! The fused layer normalisation against burn's: outputs and the gradients of x, gamma and
//! beta, for row counts that do and do not split evenly over the threads, and a strided input.

use burn::prelude::*;
use burn::tensor::Distribution;
use scenemotion_model::norm::normalise;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn assert_close(what: &str, got: Vec<f32>, want: Vec<f32>) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= 2e-5 * scale, "{what}: worst difference {worst} against scale {scale}");
}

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
    assert_close(&format!("{label}: output"), out, want_out);
    assert_close(&format!("{label}: dx"), dx, want_dx);
    assert_close(&format!("{label}: dgamma"), dgamma, want_dgamma);
    assert_close(&format!("{label}: dbeta"), dbeta, want_dbeta);
}

#[test]
fn layer_norm_matches_burns_with_its_gradients() {
    case(150, 32, false);
    case(3, 8, false);
    case(77, 16, true);
}
