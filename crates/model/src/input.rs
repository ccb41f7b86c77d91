//! A batch's arrays as tensors on a device.

use burn::prelude::*;
use scenemotion_samples::{Array, BatchRef, LayoutError};

/// The model's inputs and targets for `n` views.
#[derive(Clone, Debug)]
pub struct Inputs {
    pub views: usize,
    pub scenes: usize,
    pub focal_cont: Tensor<3>,
    pub focal_valid: Tensor<2, Bool>,
    pub focal_type: Tensor<1, Int>,
    pub other_cont: Tensor<3>,
    pub other_valid: Tensor<2, Bool>,
    pub other_type: Tensor<2, Int>,
    pub light_cont: Tensor<3>,
    pub light_valid: Tensor<2, Bool>,
    pub light_state: Tensor<2, Int>,
    pub map_cont: Tensor<3>,
    pub map_valid: Tensor<2, Bool>,
    pub map_class: Tensor<2, Int>,
    pub ref_pos: Tensor<2>,
    pub ref_rot: Tensor<2>,
    pub view_valid: Tensor<1, Bool>,
    pub targets: Targets,
}

/// What the loss compares the outputs with.
#[derive(Clone, Debug)]
pub struct Targets {
    pub scenes: usize,
    /// Future positions in each view's frame [N, future, 2], and their validity [N, future].
    pub target: Tensor<3>,
    pub target_valid: Tensor<2, Bool>,
    /// Views that get loss: a role, and the view valid.
    pub has_role: Tensor<1, Bool>,
}

fn floats<const D: usize>(values: &[f32], shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values.to_vec(), shape), device)
}

fn bools<const D: usize>(values: &[u8], shape: [usize; D], device: &Device) -> Tensor<D, Bool> {
    Tensor::from_data(TensorData::new(values.iter().map(|&v| v != 0).collect::<Vec<bool>>(), shape), device)
}

fn ints<const D: usize>(values: &[u8], shape: [usize; D], device: &Device) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(values.iter().map(|&v| i64::from(v)).collect::<Vec<i64>>(), shape), device)
}

impl Inputs {
    pub fn from_batch(b: &BatchRef<'_>, device: &Device) -> Result<Self, LayoutError> {
        let d = b.dims;
        let n = b.scenes * d.views;
        let (h, o, l, p, k, f) = (d.history, d.others, d.lights, d.polylines, d.nodes, d.future);
        let roles = b.u8s(Array::Roles);
        let view_valid = b.u8s(Array::ViewValid);
        let has_role: Vec<u8> =
            (0..n).map(|v| u8::from(view_valid[v] == 1 && roles[3 * v..3 * v + 3].contains(&1))).collect();
        Ok(Inputs {
            views: n,
            scenes: b.scenes,
            focal_cont: floats(b.f32s(Array::FocalCont)?, [n, h, 12], device),
            focal_valid: bools(b.u8s(Array::FocalMask), [n, h], device),
            focal_type: ints(b.u8s(Array::FocalType), [n], device),
            other_cont: floats(b.f32s(Array::OtherCont)?, [n, o * h, 12], device),
            other_valid: bools(b.u8s(Array::OtherMask), [n, o * h], device),
            other_type: ints(b.u8s(Array::OtherType), [n, o], device),
            light_cont: floats(b.f32s(Array::LightCont)?, [n, h * l, 7], device),
            light_valid: bools(b.u8s(Array::LightMask), [n, h * l], device),
            light_state: ints(b.u8s(Array::LightState), [n, h * l], device),
            map_cont: floats(b.f32s(Array::MapCont)?, [n, p * k, 7], device),
            map_valid: bools(b.u8s(Array::MapMask), [n, p * k], device),
            map_class: ints(b.u8s(Array::MapClass), [n, p], device),
            ref_pos: floats(b.f32s(Array::RefPos)?, [n, 2], device),
            ref_rot: floats(b.f32s(Array::RefRot)?, [n, 4], device),
            view_valid: bools(view_valid, [n], device),
            targets: Targets {
                scenes: b.scenes,
                target: floats(b.f32s(Array::Target)?, [n, f, 2], device),
                target_valid: bools(b.u8s(Array::TargetMask), [n, f], device),
                has_role: bools(&has_role, [n], device),
            },
        })
    }
}
