//! Every dimension and count of the model; the default is the paper's configuration.

use scenemotion_samples::Dims;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub hidden: usize,
    pub heads: usize,
    pub feed_forward: usize,
    pub dropout: f64,
    /// Tokens of one view.
    pub history: usize,
    pub others: usize,
    pub lights: usize,
    pub polylines: usize,
    pub nodes: usize,
    pub red_tokens: usize,
    pub reduction_layers: usize,
    pub context_layers: usize,
    pub motion_layers: usize,
    pub modes: usize,
    pub future: usize,
    pub head_hidden: usize,
    pub views_per_scene: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            hidden: 256,
            heads: 4,
            feed_forward: 1024,
            dropout: 0.1,
            history: 11,
            others: 48,
            lights: 24,
            polylines: 128,
            nodes: 20,
            red_tokens: 128,
            reduction_layers: 4,
            context_layers: 6,
            motion_layers: 8,
            modes: 6,
            future: 80,
            head_hidden: 512,
            views_per_scene: 8,
        }
    }
}

impl ModelConfig {
    /// A small configuration for tests and quick runs on a CPU.
    pub fn tiny() -> Self {
        ModelConfig {
            hidden: 32,
            heads: 2,
            feed_forward: 64,
            dropout: 0.0,
            red_tokens: 8,
            reduction_layers: 1,
            context_layers: 1,
            motion_layers: 1,
            head_hidden: 64,
            ..ModelConfig::default()
        }
    }

    pub fn tokens_per_view(&self) -> usize {
        self.history + self.others * self.history + self.history * self.lights + self.polylines * self.nodes
    }

    pub fn from_toml(text: &str) -> Result<Self, crate::ModelError> {
        let config: ModelConfig = toml::from_str(text).map_err(|e| crate::ModelError::Config(e.to_string()))?;
        config.check()?;
        Ok(config)
    }

    /// Refuses what the network cannot be built from: a width, token count, mode or step count
    /// of 0 (burn would panic on an empty weight), heads that do not divide the hidden size, a
    /// dropout probability outside [0, 1). Layer counts may be 0 (a stack left out).
    pub fn check(&self) -> Result<(), crate::ModelError> {
        let sizes = [
            ("hidden", self.hidden),
            ("heads", self.heads),
            ("feed_forward", self.feed_forward),
            ("history", self.history),
            ("others", self.others),
            ("lights", self.lights),
            ("polylines", self.polylines),
            ("nodes", self.nodes),
            ("red_tokens", self.red_tokens),
            ("modes", self.modes),
            ("future", self.future),
            ("head_hidden", self.head_hidden),
            ("views_per_scene", self.views_per_scene),
        ];
        if let Some((name, _)) = sizes.iter().find(|(_, size)| *size == 0) {
            return Err(crate::ModelError::Config(format!("model.{name} is 0: it must be at least 1")));
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return Err(crate::ModelError::Config(format!(
                "hidden size {} must be a multiple of the {} heads",
                self.hidden, self.heads
            )));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(crate::ModelError::Config(format!(
                "model.dropout is {}: it must be a probability from 0 up to, not including, 1",
                self.dropout
            )));
        }
        Ok(())
    }

    /// Refuses views of other token counts than the model's: its positional embeddings have
    /// `history` and `nodes` rows, and a longer history or polyline would silently lose its
    /// positions past them.
    pub fn reads(&self, dims: &Dims) -> Result<(), crate::ModelError> {
        let pairs = [
            ("history", self.history, dims.history),
            ("others", self.others, dims.others),
            ("lights", self.lights, dims.lights),
            ("polylines", self.polylines, dims.polylines),
            ("nodes", self.nodes, dims.nodes),
        ];
        let differ: Vec<String> = pairs
            .iter()
            .filter(|(_, model, data)| model != data)
            .map(|(name, model, data)| format!("model.{name} = {model} where the data has {data}"))
            .collect();
        if differ.is_empty() {
            return Ok(());
        }
        Err(crate::ModelError::Config(format!(
            "the model's token counts differ from the data's views: {}",
            differ.join(", ")
        )))
    }
}
