//! Dropout masks. Alone in this test binary: burn's generator is one per process, and a test
//! drawing from it on another thread would change the masks between two seeds.

use burn::prelude::*;

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// On flex, and with the `wgpu` feature on wgpu too (its own kernel), one after the other.
#[test]
fn dropout_keeps_its_share_scaled_repeats_under_a_seed_and_passes_the_mask_back() {
    check_dropout(Device::flex());
    #[cfg(feature = "wgpu")]
    check_dropout(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice));
}

fn check_dropout(plain_device: Device) {
    use burn::nn::DropoutConfig;
    use scenemotion_model::ops::dropout::dropout;
    let device = plain_device.clone().autodiff();
    let layer = DropoutConfig::new(0.15).init();
    let x = Tensor::<3>::ones([4, 300, 256], &device).require_grad();
    device.seed(11);
    let out = dropout(&layer, x.clone());
    let first = values(out.clone());
    let second = values(dropout(&layer, x.clone()));
    device.seed(11);
    assert!(values(dropout(&layer, x.clone())) == first, "the same seed, the same mask");
    assert!(first != second, "a fresh mask per call");
    let scale = (1.0 / (1.0 - 0.15f64)) as f32;
    assert!(first.iter().all(|&v| v == 0.0 || v == scale), "kept elements are scaled by 1 / (1 - p)");
    // 76,800 elements a slab: the kept share's standard deviation is 0.0013.
    for (i, slab) in first.chunks(300 * 256).enumerate() {
        let kept = slab.iter().filter(|&&v| v != 0.0).count() as f64 / slab.len() as f64;
        assert!((kept - 0.85).abs() < 0.01, "slab {i}: kept share {kept}");
    }
    let grads = out.sum().backward();
    assert!(values(x.grad(&grads).expect("a gradient")) == first, "the gradient of x is the mask");
    let plain = Tensor::<3>::ones([2, 3, 4], &plain_device);
    assert!(values(dropout(&layer, plain.clone())) == values(plain), "no dropout outside training");
}
