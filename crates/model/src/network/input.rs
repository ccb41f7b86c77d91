//! A batch's arrays as tensors on a device, with each view's invalid tokens left out.

use burn::prelude::*;
use scenemotion_samples::layout::{AGENT_FEATURES, GEO_FEATURES};
use scenemotion_samples::{Array, BatchRef, LayoutError};

/// One token set (focal history, other agents, traffic lights or map nodes) of `n` views.
///
/// A view's valid tokens come first, in their batch order, and the rows after them up to the
/// batch's longest view are padding: zero features, masked. Masked keys change nothing in
/// attention (MODEL.md), so leaving the invalid tokens out is exact and spares the encoder,
/// the reduction decoder's key and value projections and its scores their work: 11 % of the
/// tokens of the real WOMD scene, and the history dropout's 15 % of the rest in training.
#[derive(Clone, Debug)]
pub struct TokenSet {
    /// Continuous features [n, T, F].
    pub features: Tensor<3>,
    /// Class of each token [n, T]: agent type, light state or polyline class.
    pub class: Tensor<2, Int>,
    /// Position of each token in its set [n, T]: history step or node index.
    pub position: Tensor<2, Int>,
    /// [n, T]: false on padding.
    pub valid: Tensor<2, Bool>,
}

/// How one batch array of tokens maps to a token set.
struct TokenSource<'a, C: Fn(usize, usize) -> u8, P: Fn(usize) -> usize> {
    /// [n, per_view, features] in batch order.
    features: &'a [f32],
    feature_count: usize,
    /// [n, per_view], 1 where the token is valid.
    valid: &'a [u8],
    per_view: usize,
    /// Class of token `j` of view `v`.
    class: C,
    /// Position of token `j` in its set.
    position: P,
}

impl<C: Fn(usize, usize) -> u8, P: Fn(usize) -> usize> TokenSource<'_, C, P> {
    fn compact(&self, n: usize, device: &Device) -> TokenSet {
        let t = self.per_view;
        let counts: Vec<usize> =
            (0..n).map(|v| self.valid[v * t..(v + 1) * t].iter().filter(|&&m| m == 1).count()).collect();
        // One row at least: a set with no valid token in the whole batch is one masked row.
        let longest = counts.iter().copied().max().unwrap_or(0).max(1);
        let f = self.feature_count;
        let mut features = vec![0.0f32; n * longest * f];
        let mut class = vec![0i64; n * longest];
        let mut position = vec![0i64; n * longest];
        let mut valid = vec![false; n * longest];
        for v in 0..n {
            let kept = (0..t).filter(|&j| self.valid[v * t + j] == 1);
            for (row, j) in (v * longest..).zip(kept) {
                let from = (v * t + j) * f;
                features[row * f..(row + 1) * f].copy_from_slice(&self.features[from..from + f]);
                class[row] = i64::from((self.class)(v, j));
                position[row] = (self.position)(j) as i64;
                valid[row] = true;
            }
        }
        TokenSet {
            features: Tensor::from_data(TensorData::new(features, [n, longest, f]), device),
            class: Tensor::from_data(TensorData::new(class, [n, longest]), device),
            position: Tensor::from_data(TensorData::new(position, [n, longest]), device),
            valid: Tensor::from_data(TensorData::new(valid, [n, longest]), device),
        }
    }
}

/// The model's inputs and targets for `n` views.
#[derive(Clone, Debug)]
pub struct Inputs {
    pub views: usize,
    pub scenes: usize,
    pub focal: TokenSet,
    pub other: TokenSet,
    pub light: TokenSet,
    pub map: TokenSet,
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

impl Inputs {
    pub fn from_batch(b: &BatchRef<'_>, device: &Device) -> Result<Self, LayoutError> {
        let d = b.dims;
        let n = b.scenes * d.views;
        let (h, o, l, p, k, f) = (d.history, d.others, d.lights, d.polylines, d.nodes, d.future);
        let roles = b.u8s(Array::Roles);
        let view_valid = b.u8s(Array::ViewValid);
        let has_role: Vec<u8> =
            (0..n).map(|v| u8::from(view_valid[v] == 1 && roles[3 * v..3 * v + 3].contains(&1))).collect();
        let (focal_type, other_type) = (b.u8s(Array::FocalType), b.u8s(Array::OtherType));
        let (light_state, map_class) = (b.u8s(Array::LightState), b.u8s(Array::MapClass));
        let focal = TokenSource {
            features: b.f32s(Array::FocalCont)?,
            feature_count: AGENT_FEATURES,
            valid: b.u8s(Array::FocalMask),
            per_view: h,
            class: |v, _| focal_type[v],
            position: |j| j,
        };
        // Other agents are agent-major (agent, step); lights step-major (step, light); map
        // nodes polyline-major (polyline, node).
        let other = TokenSource {
            features: b.f32s(Array::OtherCont)?,
            feature_count: AGENT_FEATURES,
            valid: b.u8s(Array::OtherMask),
            per_view: o * h,
            class: |v, j| other_type[v * o + j / h],
            position: |j| j % h,
        };
        let light = TokenSource {
            features: b.f32s(Array::LightCont)?,
            feature_count: GEO_FEATURES,
            valid: b.u8s(Array::LightMask),
            per_view: h * l,
            class: |v, j| light_state[v * h * l + j],
            position: |j| j / l,
        };
        let map = TokenSource {
            features: b.f32s(Array::MapCont)?,
            feature_count: GEO_FEATURES,
            valid: b.u8s(Array::MapMask),
            per_view: p * k,
            class: |v, j| map_class[v * p + j / k],
            position: |j| j % k,
        };
        Ok(Inputs {
            views: n,
            scenes: b.scenes,
            focal: focal.compact(n, device),
            other: other.compact(n, device),
            light: light.compact(n, device),
            map: map.compact(n, device),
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
