//! Helpers shared by the model's tests.

use burn::prelude::*;

pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Every element within `tolerance` of the largest magnitude of `want`, both sides finite.
pub fn assert_close(what: &str, got: Vec<f32>, want: Vec<f32>, tolerance: f32) {
    let worst = scenemotion_testkit::largest_difference(what, &got, &want);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    assert!(worst <= tolerance * scale, "{what}: worst difference {worst} against scale {scale}");
}

mod assert_close_fails {
    #[test]
    #[should_panic(expected = "expected value 1 is NaN")]
    fn on_a_nan_in_the_expected_values() {
        super::assert_close("nan", vec![1.0, 2.0], vec![1.0, f32::NAN], 1e-3);
    }

    #[test]
    #[should_panic(expected = "value 0 is inf")]
    fn on_an_infinite_value() {
        super::assert_close("inf", vec![f32::INFINITY], vec![1.0], 1e-3);
    }
}
