//! Helpers shared by the model's tests.

use burn::prelude::*;

pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Every element within `tolerance` of the largest magnitude of `want`, and finite.
pub fn assert_close(what: &str, got: Vec<f32>, want: Vec<f32>, tolerance: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst <= tolerance * scale, "{what}: worst difference {worst} against scale {scale}");
    assert!(got.iter().all(|v| v.is_finite()), "{what}: non-finite values");
}
