use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::prelude::Device;
use scenemotion_checkpoint::{self as checkpoint, Checkpoint};
use scenemotion_model::reference::{ReferenceLayout, infer_config, unsupported_variants};
use scenemotion_model::summary::Summary;
use scenemotion_model::weights::{self, Container, WeightsError};
use scenemotion_model::{ModelConfig, SceneMotion};
use scenemotion_training::TrainConfig;
use scenemotion_training::config::DatasetName;

use crate::shared::device::{load_checkpoint, load_config};

#[derive(clap::Subcommand)]
pub enum Model {
    /// Parameter counts per module and in total.
    Summary {
        /// A model config (TOML); the paper's configuration if absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The counts as one JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Export a checkpoint's weights as safetensors in PyTorch's layout, under our module
    /// names or the authors' PyTorch model's (docs/model.md).
    Export {
        /// A checkpoint folder written by `scenemotion train` or `model import`.
        #[arg(long)]
        checkpoint: PathBuf,
        /// The safetensors file to write.
        #[arg(long)]
        out: PathBuf,
        /// `scenemotion` (our module paths) or `reference` (the state dict of the authors'
        /// `SceneMotion`, which loads it with `load_state_dict(..., strict=True)`).
        #[arg(long, value_enum, default_value = "scenemotion")]
        names: Names,
    },
    /// Import the weights of the authors' PyTorch SceneMotion (KIT-MRT/future-motion) as a
    /// checkpoint that eval, submit, render, bench, model export and `train --resume`
    /// (fine-tuning) take.
    Import {
        /// A state dict (`torch.save(model.state_dict())`, .pt), a PyTorch Lightning checkpoint
        /// (.ckpt) or safetensors under the reference's names.
        #[arg(long = "from")]
        from: PathBuf,
        /// The checkpoint folder to write; it must not exist.
        #[arg(long)]
        out: PathBuf,
        /// The model configuration (TOML, as configs/model-default.toml) the weights must fit.
        /// Without it, every size is read off the tensors; the heads and the token counts,
        /// which the weights do not fix, are then the paper's.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The prefix of the model's tensors in the state dict (`model.` in the authors'
        /// Lightning module); found by itself where absent.
        #[arg(long)]
        prefix: Option<String>,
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
        Model::Export { checkpoint, out, names } => {
            let loaded = load_checkpoint(&checkpoint, "cpu", scenemotion_model::Compute::default())?;
            match names {
                Names::Scenemotion => weights::export_safetensors(&loaded.model, &out)?,
                Names::Reference => {
                    let ours = weights::named_tensors(&loaded.model)?;
                    let reference = ReferenceLayout::new(&loaded.config)
                        .to_reference(&ours)
                        .map_err(|mismatch| anyhow::anyhow!("{}: {mismatch}", checkpoint.display()))?;
                    // `format: pt` is what PyTorch's own safetensors writer records.
                    weights::write_safetensors(&out, &reference, "pt")?;
                    let c = &loaded.config;
                    if c.feed_forward != 4 * c.hidden || c.head_hidden != 2 * c.hidden {
                        println!(
                            "note: the authors' SceneMotion builds feed-forward layers of 4 x hidden and head layers of 2 x hidden ({} and {} here); this model's are {} and {}, so their code cannot build a model that loads these weights",
                            4 * c.hidden,
                            2 * c.hidden,
                            c.feed_forward,
                            c.head_hidden
                        );
                    }
                }
            }
            println!(
                "wrote {} ({} parameters, {} names, from {})",
                out.display(),
                burn::module::Module::num_params(&loaded.model),
                match names {
                    Names::Scenemotion => "scenemotion",
                    Names::Reference => "reference",
                },
                checkpoint.display()
            );
            Ok(())
        }
        Model::Import { from, out, config, prefix } => import(&from, &out, config.as_ref(), prefix.as_deref()),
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

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Names {
    Scenemotion,
    Reference,
}

/// `model import`: the reference's tensors, checked against the configuration, as a
/// weights-only checkpoint.
fn import(from: &Path, out: &Path, config: Option<&PathBuf>, prefix: Option<&str>) -> anyhow::Result<()> {
    let found = weights::read_reference(from, prefix)?;
    let base = load_config(config)?;
    let inferred = infer_config(&found.tensors, &base);
    // With --config, that configuration; without, the one read off the tensors, or, where none
    // fits, the paper's, against which the refusal names what differs.
    let model_config = match (config, &inferred) {
        (None, Some(c)) => c.clone(),
        _ => base.clone(),
    };
    let ours = ReferenceLayout::new(&model_config).from_reference(&found.tensors).map_err(|mismatch| {
        let mut fits = match &inferred {
            Some(c) if *c != model_config => format!(
                "\n  they fit this model configuration{} (give it with --config):\n{}",
                if *c == ModelConfig::default() { ", the paper's (configs/model-default.toml)" } else { "" },
                toml::to_string(c).expect("a config serialises")
            ),
            _ => String::new(),
        };
        let unsupported = unsupported_variants(&found.tensors);
        if !unsupported.is_empty() {
            fits.push_str(&format!(
                "\n  the model was built with what scenemotion does not build: {}",
                unsupported.join("; ")
            ));
        }
        WeightsError::Mismatch { path: from.display().to_string(), mismatch: Box::new(mismatch), fits }
    })?;
    let mut model = SceneMotion::new(&model_config, &Device::flex());
    weights::load_named(&mut model, &ours, from)?;

    let container = match found.container {
        Container::StateDict => "a PyTorch state dict",
        Container::Lightning => "a Lightning checkpoint",
        Container::Safetensors => "safetensors",
    };
    let prefix_note = if found.prefix.is_empty() { String::new() } else { format!(", prefix `{}`", found.prefix) };
    let origin = format!("the authors' SceneMotion, {} ({container}{prefix_note})", from.display());
    let dataset = match model_config.future {
        60 => DatasetName::Av2,
        _ => DatasetName::Womd,
    };
    let mut run = TrainConfig { model: model_config.clone(), ..TrainConfig::default() };
    run.data.dataset = dataset;
    scenemotion_training::trainer::save_weights_checkpoint(out, &run, &model, &origin)?;

    println!(
        "wrote checkpoint {} from {} ({container}{prefix_note}): {} tensors, {} parameters",
        out.display(),
        from.display(),
        found.tensors.len(),
        burn::module::Module::num_params(&model)
    );
    if let Some(dtype) = &found.converted_from {
        println!("the weights were stored as {dtype}; they are f32 now");
    }
    if !found.ignored.is_empty() {
        println!(
            "left out {} tensors of the state dict outside the model's prefix: {}",
            found.ignored.len(),
            found.ignored.join(", ")
        );
    }
    if found.other_state > 0 {
        println!(
            "not read: {} tensors of the checkpoint besides its state dict (optimizer state); fine-tuning starts a fresh optimizer",
            found.other_state
        );
    }
    if config.is_none() {
        println!(
            "model: every size read off the tensors; {} heads and the token counts are the paper's, which the weights do not fix (give --config if the model had others)",
            model_config.heads
        );
    }
    Ok(())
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
