use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::prelude::Device;
use scenemotion_model::SceneMotion;
use scenemotion_model::summary::Summary;
use scenemotion_training::checkpoint::{self, Checkpoint};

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
    /// Check checkpoints against their digests (SHA256SUMS): a checkpoint folder, or a run's
    /// `checkpoints/` folder (each one in it). Fails if any is damaged or incomplete.
    Verify {
        /// A checkpoint folder, or a folder of them.
        dir: PathBuf,
    },
}

pub fn run(command: Model) -> anyhow::Result<()> {
    match command {
        Model::Verify { dir } => verify(&dir),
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

/// Verifies `dir`, or each checkpoint in it, printing a line each.
fn verify(dir: &Path) -> anyhow::Result<()> {
    let folders: Vec<PathBuf> = if dir.join(checkpoint::STATE_FILE).is_file() {
        vec![dir.to_owned()]
    } else {
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("step-")))
            .collect();
        found.sort();
        found
    };
    anyhow::ensure!(!folders.is_empty(), "{} holds no checkpoint", dir.display());
    let mut damaged = 0;
    for folder in &folders {
        match Checkpoint::open(folder).and_then(|c| c.verify()) {
            Ok(true) => println!("{}: ok", folder.display()),
            Ok(false) => println!("{}: written without digests (format 1), not verified", folder.display()),
            Err(e) => {
                damaged += 1;
                println!("{}: {e}", folder.display());
            }
        }
    }
    anyhow::ensure!(damaged == 0, "{damaged} of {} checkpoints are damaged or incomplete", folders.len());
    Ok(())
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
