use std::path::PathBuf;

use burn::prelude::Device;
use scenemotion_model::SceneMotion;
use scenemotion_model::summary::Summary;

use crate::shared::device::{load_checkpoint, load_config};

#[derive(clap::Subcommand)]
pub enum Model {
    /// Parameter counts per module and in total.
    Summary {
        /// A model config (TOML); the paper's configuration if absent.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Export a checkpoint's weights as safetensors in PyTorch's layout (names in docs/model.md).
    Export {
        /// A checkpoint folder written by `scenemotion train`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The safetensors file to write.
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(command: Model) -> anyhow::Result<()> {
    match command {
        Model::Export { checkpoint, out } => {
            let model = load_checkpoint(&checkpoint, "cpu")?.model;
            scenemotion_model::weights::export_safetensors(&model, &out)?;
            println!(
                "wrote {} ({} parameters, from {})",
                out.display(),
                burn::module::Module::num_params(&model),
                checkpoint.display()
            );
            Ok(())
        }
        Model::Summary { config, json } => {
            let config = load_config(config.as_ref())?;
            let s = Summary::of(&SceneMotion::new(&config, &Device::flex()));
            if json {
                println!("{}", serde_json::to_string_pretty(&s)?);
                return Ok(());
            }
            let rows = [
                ("local encoder", s.local_encoder),
                ("reference-token linears", s.reference_tokens),
                ("reduction decoder", s.reduction_decoder),
                ("latent context", s.latent_context),
                ("motion decoder", s.motion_decoder),
                ("  layers and anchors", s.motion_decoder_layers_and_anchors),
                ("  heads", s.motion_heads),
                ("total", s.total),
            ];
            for (name, count) in rows {
                println!("{name:<26} {:>12}", thousands(count));
            }
            Ok(())
        }
    }
}

fn thousands(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, ch) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}
