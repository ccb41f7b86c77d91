//! SceneMotion (MODEL.md section 2): local encoder, reduction decoder, global reference tokens,
//! the view-to-scene rearrangement, the latent context module, the motion decoder and heads.

use burn::module::Param;
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::prelude::*;

use super::encoder::LocalEncoder;
use super::input::Inputs;
use super::layers::{Context, CrossLayer, DecoderLayer};
use crate::ops::dense::dense;
use crate::{Compute, ModelConfig};

/// An MLP head: hidden -> head_hidden -> head_hidden -> out, ReLU between layers.
#[derive(Module, Debug)]
pub struct Head {
    pub fc1: Linear,
    pub fc2: Linear,
    pub fc3: Linear,
}

impl Head {
    fn new(c: &ModelConfig, out: usize, device: &Device) -> Self {
        Head {
            fc1: LinearConfig::new(c.hidden, c.head_hidden).init(device),
            fc2: LinearConfig::new(c.head_hidden, c.head_hidden).init(device),
            fc3: LinearConfig::new(c.head_hidden, out).init(device),
        }
    }

    fn forward(&self, x: Tensor<3>, compute: &Compute) -> Tensor<3> {
        let hidden = dense(&self.fc2, dense(&self.fc1, x, true, compute), true, compute);
        dense(&self.fc3, hidden, false, compute)
    }
}

#[derive(Module, Debug)]
pub struct SceneMotion {
    pub encoder: LocalEncoder,
    pub red_tokens: Param<Tensor<2>>,
    pub reduction: Vec<DecoderLayer>,
    pub ref_pos: Linear,
    pub ref_rot: Linear,
    pub context: Vec<CrossLayer>,
    pub anchors: Param<Tensor<2>>,
    pub motion: Vec<DecoderLayer>,
    pub pred: Head,
    pub conf: Head,
    /// How its forward passes compute (not a parameter: records and optimizers pass it by).
    #[module(skip)]
    compute: Compute,
}

/// Raw outputs for N views: means and Cholesky terms [N, modes, future, 5] (mu_x, mu_y,
/// sigma_x, sigma_y, c after the clamps) and mode logits [N, modes]; zero for invalid views.
#[derive(Clone, Debug)]
pub struct Output {
    pub trajectories: Tensor<4>,
    pub logits: Tensor<2>,
}

/// Learned tokens as the reference draws them: `xavier_normal_` on a [1, rows, hidden] tensor,
/// times 5. PyTorch takes a 3-d tensor's fans as (rows x hidden, 1 x hidden), so the standard
/// deviation is 5 sqrt(2 / (hidden (rows + 1))), not that of a [rows, hidden] matrix.
fn tokens(rows: usize, c: &ModelConfig, device: &Device) -> Param<Tensor<2>> {
    Initializer::XavierNormal { gain: 5.0 }.init_with([rows, c.hidden], Some(rows * c.hidden), Some(c.hidden), device)
}

/// Touches every parameter, which draws the lazily initialised ones, and numbers them in
/// module order: burn's ids are random, and they are written into records, so the same
/// weights would otherwise give different checkpoint bytes in every process.
#[derive(Default)]
struct Materialise {
    next_id: u64,
}

impl burn::module::ModuleMapper for Materialise {
    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let _ = param.val();
        param.id = burn::module::ParamId::from(self.next_id);
        self.next_id += 1;
        param
    }
}

impl SceneMotion {
    /// A model with fresh weights from the device's generator. Every parameter is drawn here,
    /// in module order (burn otherwise draws lazily, on first use, so the weights would depend
    /// on which code touched them first).
    pub fn new(c: &ModelConfig, device: &Device) -> Self {
        let model = SceneMotion {
            encoder: LocalEncoder::new(c, device),
            red_tokens: tokens(c.red_tokens, c, device),
            reduction: (0..c.reduction_layers).map(|_| DecoderLayer::new(c, device)).collect(),
            ref_pos: LinearConfig::new(2, c.hidden).init(device),
            ref_rot: LinearConfig::new(4, c.hidden).init(device),
            context: (0..c.context_layers).map(|_| CrossLayer::new(c, device)).collect(),
            anchors: tokens(c.modes, c, device),
            motion: (0..c.motion_layers).map(|_| DecoderLayer::new(c, device)).collect(),
            pred: Head::new(c, c.future * 5, device),
            conf: Head::new(c, 1, device),
            compute: Compute::default(),
        };
        model.map(&mut Materialise::default())
    }

    /// The model computing as `compute` says from now on (f32 and default tiles when new).
    pub fn with_compute(self, compute: Compute) -> Self {
        SceneMotion { compute, ..self }
    }

    pub fn compute(&self) -> &Compute {
        &self.compute
    }

    pub fn forward(&self, x: &Inputs, c: &ModelConfig) -> Output {
        let compute = &self.compute;
        let n = x.views;
        let scenes = x.scenes;
        let a = n / scenes;
        let hidden = c.hidden;
        let view_valid = x.view_valid.clone().float();

        let (tokens, valid) = self.encoder.forward(x, compute);

        // Reduction decoder: RED tokens (zero for invalid views) read the view's tokens.
        let mut red = self.red_tokens.val().reshape([1, c.red_tokens, hidden]).repeat_dim(0, n)
            * view_valid.clone().reshape([n, 1, 1]);
        let view_context = Context::new(tokens, Some(valid));
        for layer in &self.reduction {
            red = layer.forward(red, &view_context, compute);
        }

        // Two global reference tokens give each view its pose in the scene.
        let pos = dense(&self.ref_pos, x.ref_pos.clone(), false, compute).reshape([n, 1, hidden]);
        let rot = dense(&self.ref_rot, x.ref_rot.clone(), false, compute).reshape([n, 1, hidden]);
        let per_view = c.red_tokens + 2;
        let view_tokens = Tensor::cat(vec![red, pos, rot], 1);

        // Views to scenes: agent-major, A * 130 tokens a scene, no mask.
        let scene_input = view_tokens.reshape([scenes, a * per_view, hidden]);
        let mut scene = scene_input.clone();
        let scene_context = Context::new(scene_input, None);
        for layer in &self.context {
            scene = layer.forward(scene, &scene_context, compute);
        }
        let context = scene.reshape([n, per_view, hidden]);

        // Motion decoder: anchors (zero for invalid views) read the 130 tokens.
        let mut modes =
            self.anchors.val().reshape([1, c.modes, hidden]).repeat_dim(0, n) * view_valid.clone().reshape([n, 1, 1]);
        let motion_context = Context::new(context, None);
        for layer in &self.motion {
            modes = layer.forward(modes, &motion_context, compute);
        }

        let raw = self.pred.forward(modes.clone(), compute).reshape([n, c.modes, c.future, 5]);
        let mu = raw.clone().narrow(3, 0, 2);
        let sigma = raw.clone().narrow(3, 2, 2).clamp(-1.609, 5.0).exp();
        let corr = raw.narrow(3, 4, 1).clamp(-5.0, 5.0);
        let mask4 = view_valid.clone().reshape([n, 1, 1, 1]);
        let trajectories = Tensor::cat(vec![mu, sigma, corr], 3) * mask4;
        let logits = self.conf.forward(modes, compute).reshape([n, c.modes]) * view_valid.reshape([n, 1]);
        Output { trajectories, logits }
    }
}
