//! Every dimension and count of the model; the default is the paper's configuration.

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

    pub fn check(&self) -> Result<(), crate::ModelError> {
        if self.heads == 0 || !self.hidden.is_multiple_of(self.heads) {
            return Err(crate::ModelError::Config(format!(
                "hidden size {} must be a multiple of the {} heads",
                self.hidden, self.heads
            )));
        }
        if self.modes == 0 || self.future == 0 || self.views_per_scene == 0 {
            return Err(crate::ModelError::Config("modes, future and views_per_scene must be positive".into()));
        }
        Ok(())
    }
}
