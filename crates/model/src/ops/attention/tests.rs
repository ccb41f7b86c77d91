//! The fused attention operation against attention written out of burn's tensor operations:
//! outputs and the gradients of q, k and v, masked and unmasked, on inputs in the model's
//! strided layout and contiguous, with query blocks that divide the queries and that do not.

use burn::backend::Dispatch;
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::softmax;
use scenemotion_model::Compute;
use scenemotion_model::ops::attention::AttentionBackend;

#[path = "../../../tests/common/mod.rs"]
mod common;
use common::{assert_close, values};

/// Of the largest magnitude: the two forms differ by summation order only.
const TOLERANCE: f32 = 2e-5;

fn reference(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, hidden: Option<Tensor<4, Bool>>) -> Tensor<4> {
    let scores = q.matmul(k.transpose());
    match hidden {
        Some(hidden) => {
            let seen = hidden.clone().bool_not().any_dim(3).float();
            softmax(scores.mask_fill(hidden, -1.0e9), 3).matmul(v) * seen
        }
        None => softmax(scores, 3).matmul(v),
    }
}

fn fused(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, hidden: Option<Tensor<4, Bool>>) -> Tensor<4> {
    let (q, k, v) = (q.into_dispatch(), k.into_dispatch(), v.into_dispatch());
    Tensor::from_dispatch(match hidden {
        Some(hidden) => {
            <Dispatch as AttentionBackend>::masked_attention(q, k, v, hidden.into_dispatch(), Compute::default())
        }
        None => <Dispatch as AttentionBackend>::unmasked_attention(q, k, v, Compute::default()),
    })
}

/// Random q, k, v of [batch, heads, lq or lk, 16] (or [batch, lq or lk, heads, 16] seen with
/// heads second, as the model hands them over); the first batch entry sees no key at all when
/// masked, the others a random two thirds of them.
fn case(lq: usize, lk: usize, masked: bool, heads_second: bool) {
    let device = Device::flex().autodiff();
    device.seed(7);
    let (batch, heads, d) = (3, 2, 16);
    let random = |l: usize, std: f64| {
        let shape = if heads_second { [batch, heads, l, d] } else { [batch, l, heads, d] };
        let t = Tensor::<4>::random(shape, Distribution::Normal(0.0, std), &device);
        if heads_second { t } else { t.swap_dims(1, 2) }
    };
    let (q, k, v) = (random(lq, 0.5), random(lk, 0.5), random(lk, 1.0));
    let hidden = masked.then(|| {
        let keep = Tensor::<4>::random([batch, 1, 1, lk], Distribution::Uniform(0.0, 1.0), &device).lower_elem(0.67);
        let first = Tensor::<1, Int>::arange(0..batch as i64, &device).equal_elem(0).reshape([batch, 1, 1, 1]);
        keep.bool_not().bool_or(first.expand([batch, 1, 1, lk]))
    });
    let weights = Tensor::<4>::random([batch, heads, lq, d], Distribution::Normal(0.0, 1.0), &device);

    let run = |attend: fn(Tensor<4>, Tensor<4>, Tensor<4>, Option<Tensor<4, Bool>>) -> Tensor<4>| {
        let (q, k, v) = (q.clone().require_grad(), k.clone().require_grad(), v.clone().require_grad());
        let out = attend(q.clone(), k.clone(), v.clone(), hidden.clone());
        let grads = (out.clone() * weights.clone()).sum().backward();
        let grad = |t: &Tensor<4>| values(t.grad(&grads).expect("a gradient"));
        (values(out), grad(&q), grad(&k), grad(&v))
    };
    let (out, dq, dk, dv) = run(fused);
    let (want_out, want_dq, want_dk, want_dv) = run(reference);
    let label = format!("lq {lq}, lk {lk}, masked {masked}, heads second {heads_second}");
    if masked {
        let first = heads * lq * d;
        assert!(out[..first].iter().all(|&v| v == 0.0), "{label}: a query without keys outputs 0");
        assert!(dq[..first].iter().all(|&v| v == 0.0), "{label}: and passes no gradient back");
    }
    assert_close(&format!("{label}: output"), out, want_out, TOLERANCE);
    assert_close(&format!("{label}: dq"), dq, want_dq, TOLERANCE);
    assert_close(&format!("{label}: dk"), dk, want_dk, TOLERANCE);
    assert_close(&format!("{label}: dv"), dv, want_dv, TOLERANCE);
}

#[test]
fn fused_attention_matches_attention_from_tensor_operations() {
    for masked in [false, true] {
        for heads_second in [false, true] {
            case(6, 130, masked, heads_second);
            case(130, 2_100, masked, heads_second);
            case(300, 1_040, masked, heads_second);
        }
    }
}

#[test]
fn gpu_tiles_are_read_as_rows_by_columns_and_anything_else_is_refused() {
    use scenemotion_model::ops::attention::GpuTiles;

    assert_eq!("64x32".parse::<GpuTiles>().unwrap(), GpuTiles { rows: 64, cols: 32 });
    assert_eq!("1x1024".parse::<GpuTiles>().unwrap(), GpuTiles { rows: 1, cols: 1024 });
    assert_eq!(GpuTiles::DEFAULT.to_string().parse::<GpuTiles>().unwrap(), GpuTiles::DEFAULT);
    for bad in ["64", "64x", "x32", "0x32", "64x2048", "64*32", "ax32", ""] {
        let error = bad.parse::<GpuTiles>().unwrap_err().to_string();
        assert!(error.contains(&format!("`{bad}`")) && error.contains("ROWSxCOLS"), "{bad}: {error}");
    }
    // In a run config, as a string.
    #[derive(serde::Deserialize)]
    struct Backend {
        attention_tiles: GpuTiles,
    }
    let backend: Backend = toml::from_str("attention_tiles = \"128x16\"").unwrap();
    assert_eq!(backend.attention_tiles, GpuTiles { rows: 128, cols: 16 });
    let error = toml::from_str::<Backend>("attention_tiles = \"128\"").err().unwrap().to_string();
    assert!(error.contains("ROWSxCOLS"), "{error}");
}
