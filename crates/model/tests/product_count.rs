//! The CPU kernels' count of their matrix products' operations, from which `bench model` prints
//! the least time a pass's products take: exact for a dense layer's and an attention's pass and
//! their gradients, and kept to the model whose compute holds the count.

use burn::backend::Dispatch;
use burn::prelude::*;
use burn::tensor::Distribution;
use scenemotion_model::ops::attention::AttentionBackend;
use scenemotion_model::ops::dense::with_weights;
use scenemotion_model::{Compute, Inputs, ModelConfig, ProductCount, SceneMotion};
use scenemotion_samples::BatchRef;

mod scenes;

use scenes::{batch_bytes, real_scenario};

#[test]
fn a_dense_layers_products_are_counted_exactly_in_the_forward_and_backward_pass() {
    let device = Device::flex().autodiff();
    device.seed(3);
    // Rows of more than one block, so the count sums the blocks that the threads share.
    let (rows, inputs, outputs) = (1500, 48, 40);
    let x = Tensor::<3>::random([2, rows, inputs], Distribution::Normal(0.0, 1.0), &device).require_grad();
    let w = Tensor::<2>::random([inputs, outputs], Distribution::Normal(0.0, 0.3), &device).require_grad();
    let b = Tensor::<1>::random([outputs], Distribution::Normal(0.0, 0.5), &device).require_grad();

    let count = ProductCount::default();
    let compute = Compute::default().counting_into(count.clone());
    let out = with_weights(x.clone(), w.clone(), b.clone(), true, &compute);
    let forward = count.flops();
    assert_eq!(forward, (2 * 2 * rows * inputs * outputs) as u64);

    let grads = out.sum().backward();
    // x's gradient and W's, each a product of the forward's size; b's is a column sum.
    assert_eq!(count.flops() - forward, 2 * forward);
    assert!(x.grad(&grads).is_some() && w.grad(&grads).is_some());

    let uncounted = with_weights(x, w, b, true, &Compute::default());
    uncounted.sum().backward();
    assert_eq!(count.flops(), 3 * forward, "a pass computing without the count adds nothing to it");
}

#[test]
fn an_attentions_products_are_counted_exactly_in_the_forward_and_backward_pass() {
    let device = Device::flex().autodiff();
    device.seed(4);
    let (batch, heads, lq, lk, d) = (2, 3, 70, 90, 16);
    let random = |l: usize| Tensor::<4>::random([batch, heads, l, d], Distribution::Normal(0.0, 0.5), &device);
    let (q, k, v) = (random(lq).require_grad(), random(lk).require_grad(), random(lk).require_grad());

    let count = ProductCount::default();
    let compute = Compute::default().counting_into(count.clone());
    let out = Tensor::<4>::from_dispatch(<Dispatch as AttentionBackend>::unmasked_attention(
        q.clone().into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        compute,
    ));
    // q k^T, then the weights times v: two products of lq x lk x d per batch entry and head.
    let product = (2 * batch * heads * lq * lk * d) as u64;
    assert_eq!(count.flops(), 2 * product);

    let grads = out.sum().backward();
    // The scores again, dV, dP, dQ and dK.
    assert_eq!(count.flops(), 7 * product);
    assert!(q.grad(&grads).is_some());
}

/// The trainer computes with a model that it steps, validates through `valid()` and loads
/// weights into: the model's compute goes through each, and another model's passes count nothing.
#[test]
fn a_models_compute_is_its_own_and_survives_stepping_validation_and_loading_weights() {
    use burn::optim::GradientsParams;
    use scenemotion_model::network::loss::{Winner, loss};
    use scenemotion_model::ops::adamw::FusedAdamW;

    let Some(scenario) =
        real_scenario("a_models_compute_is_its_own_and_survives_stepping_validation_and_loading_weights")
    else {
        return;
    };
    let bytes = batch_bytes(&scenario);
    let batch = BatchRef::parse(bytes.as_slice()).unwrap();
    let config = ModelConfig::tiny();
    let device = Device::flex().autodiff();
    device.seed(5);
    let count = ProductCount::default();
    let mut model = SceneMotion::new(&config, &device).with_compute(Compute::default().counting_into(count.clone()));
    let plain = SceneMotion::new(&config, &device);

    let x = Inputs::from_batch(&batch, &device).unwrap();
    plain.forward(&x, &config);
    assert_eq!(count.flops(), 0, "a model without the count adds nothing to it");
    let total = loss(&model.forward(&x, &config), &x.targets, Winner::Joint).total;
    let one_pass = count.flops();
    assert!(one_pass > 0);
    let grads = GradientsParams::from_grads(total.backward(), &model);
    FusedAdamW::new(0.01).init().step(1e-3, &mut model, grads, None);

    let folder = tempfile::tempdir().unwrap();
    let record = folder.path().join("model.mpk");
    scenemotion_model::weights::save_record(&plain, &record).unwrap();
    scenemotion_model::weights::load_record(&mut model, &record).unwrap();
    let before = count.flops();
    let valid = model.valid();
    valid.forward(&Inputs::from_batch(&batch, &Device::flex()).unwrap(), &config);
    assert_eq!(count.flops() - before, one_pass, "the stepped, reloaded model's validation pass counts as before");
}
