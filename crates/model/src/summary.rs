//! Parameter counts per module, as `scenemotion model summary` prints them.

use burn::module::Module;
use serde::Serialize;

use crate::SceneMotion;

#[derive(Debug, Serialize, PartialEq, Eq)]
pub struct Summary {
    pub local_encoder: usize,
    pub reference_tokens: usize,
    pub reduction_decoder: usize,
    pub latent_context: usize,
    pub motion_decoder_layers_and_anchors: usize,
    pub motion_heads: usize,
    pub motion_decoder: usize,
    pub total: usize,
}

impl Summary {
    pub fn of(m: &SceneMotion) -> Self {
        let count =
            |layers: &[crate::network::layers::DecoderLayer]| layers.iter().map(|l| l.num_params()).sum::<usize>();
        let reduction = count(&m.reduction) + m.red_tokens.num_params();
        let context: usize = m.context.iter().map(|l| l.num_params()).sum();
        let motion_layers = count(&m.motion) + m.anchors.num_params();
        let heads = m.pred.num_params() + m.conf.num_params();
        Summary {
            local_encoder: m.encoder.num_params(),
            reference_tokens: m.ref_pos.num_params() + m.ref_rot.num_params(),
            reduction_decoder: reduction,
            latent_context: context,
            motion_decoder_layers_and_anchors: motion_layers,
            motion_heads: heads,
            motion_decoder: motion_layers + heads,
            total: m.num_params(),
        }
    }
}
