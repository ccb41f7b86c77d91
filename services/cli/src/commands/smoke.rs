//! `scenemotion smoke`: the whole pipeline in one process on a fresh machine: a generated
//! scenario set, samples built in process, a small model trained on the CPU with checkpoints
//! and metrics, validation at the end against a constant-velocity baseline, and a report.

use std::path::{Path, PathBuf};

use anyhow::Context;
use scenemotion_checkpoint as checkpoint;

use crate::shared::generated::{write_av2_set, write_set};
use scenemotion_training::run::FromCheckpoint;

use crate::shared::training::{mean, train};

/// The smoke run's config, built into the binary so that the command needs no files.
const SMOKE_CONFIG: &str = include_str!("../../../../configs/smoke.toml");
const SHARDS: usize = 4;

#[derive(clap::Args)]
pub struct Args {
    /// Run folder: the generated set goes to `<out>/data`, checkpoints to `<out>/checkpoints`
    /// (checkpoints of an earlier smoke run there are removed first).
    #[arg(long, default_value = "runs/smoke")]
    out: PathBuf,
    /// Generated training scenarios (default 256; AV2: 320).
    #[arg(long)]
    train_scenarios: Option<u64>,
    /// Generated held-out scenarios, another seed, so other worlds (default 64; AV2: 128, as
    /// AV2's 2 m miss rate needs more scenes to be measured well).
    #[arg(long)]
    val_scenarios: Option<u64>,
    /// `womd` (the generated set as WOMD shards) or `av2` (the same world's scenes in
    /// Argoverse 2's layout: 60 future steps, AV2's metrics).
    #[arg(long, default_value = "womd")]
    dataset: String,
    /// Overrides of the built-in smoke config (configs/smoke.toml), e.g. `schedule.joint_epochs=2`.
    overrides: Vec<String>,
}

/// Writes a generated split unless all its shards are there.
fn ensure_set(dir: &Path, split: &str, scenarios: u64, seed: u64) -> anyhow::Result<String> {
    let shards = (scenarios as usize).clamp(1, SHARDS);
    let present = (0..shards).all(|s| scenemotion_synth::shard_path(dir, split, s, shards).is_file());
    if !present {
        tracing::info!(scenarios, "generating the {split} set in {}", dir.display());
        write_set(dir, split, scenarios, shards, seed, None)?;
    }
    Ok(dir.join(format!("{split}.tfrecord-*-of-{shards:05}")).display().to_string())
}

/// Writes a generated split in the AV2 layout unless it has its scenes; returns its folder.
fn ensure_av2_set(dir: &Path, split: &str, scenarios: u64, seed: u64) -> anyhow::Result<String> {
    let folder = dir.join(split);
    let present = std::fs::read_dir(&folder).map(|d| d.count() as u64).unwrap_or(0);
    if present != scenarios {
        if folder.exists() {
            std::fs::remove_dir_all(&folder).with_context(|| format!("removing {}", folder.display()))?;
        }
        tracing::info!(scenarios, "generating the {split} set in {} (AV2 layout)", dir.display());
        let (_, skipped) = write_av2_set(dir, split, scenarios, seed, None)?;
        tracing::info!(skipped, "generated scenes without a fully observed track to predict were left out");
    }
    Ok(folder.display().to_string())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let av2 = match args.dataset.as_str() {
        "womd" => false,
        "av2" => true,
        other => anyhow::bail!("unknown dataset `{other}`: expected womd or av2"),
    };
    let train_scenarios = args.train_scenarios.unwrap_or(if av2 { 320 } else { 256 });
    let val_scenarios = args.val_scenarios.unwrap_or(if av2 { 128 } else { 64 });
    anyhow::ensure!(train_scenarios > 0 && val_scenarios > 0, "the smoke run needs scenarios");
    let (train_glob, val_glob) = if av2 {
        let data = args.out.join("data-av2");
        (ensure_av2_set(&data, "train", train_scenarios, 0)?, ensure_av2_set(&data, "val", val_scenarios, 1)?)
    } else {
        let data = args.out.join("data");
        (ensure_set(&data, "training", train_scenarios, 0)?, ensure_set(&data, "validation", val_scenarios, 1)?)
    };
    let checkpoints = args.out.join("checkpoints");
    if checkpoints.exists() {
        std::fs::remove_dir_all(&checkpoints).with_context(|| format!("removing {}", checkpoints.display()))?;
    }
    let mut overrides = vec![
        format!("run.out={:?}", args.out.display().to_string()),
        format!("data.train=[{train_glob:?}]"),
        format!("data.val=[{val_glob:?}]"),
    ];
    if av2 {
        // A higher rate: AV2's shorter targets train as far in the same steps with it.
        overrides.extend(["data.dataset=\"av2\"", "model.future=60", "optim.lr=2e-3"].map(str::to_owned));
    }
    overrides.extend(args.overrides.iter().cloned());
    let outcome =
        train(SMOKE_CONFIG, &overrides, "none", FromCheckpoint::Resume, &std::sync::atomic::AtomicBool::new(false))?;

    let t = &outcome.trainer;
    let first = outcome.first_loss.context("no step was trained")?;
    let last = mean(&outcome.last_losses).context("no step was trained")?;
    let v = t.last_validation.as_ref().context("the run ended without a validation")?;
    println!(
        "smoke run: {} steps, {} scenes in {:.0} s ({:.2} scenes/s, {:.2} samples/s)",
        outcome.steps,
        outcome.scenes,
        outcome.seconds,
        outcome.scenes as f64 / outcome.seconds.max(1e-9),
        (outcome.scenes * t.config.model.views_per_scene as u64) as f64 / outcome.seconds.max(1e-9)
    );
    println!(
        "  training loss: {first:.3} at the first step, {last:.3} over the last {} steps",
        outcome.last_losses.len()
    );
    println!(
        "  validation ({} held-out scenes, {} agents): loss {:.3}, minADE {:.2} m, minFDE {:.2} m",
        v.scenes, v.agents, v.loss, v.min_ade, v.min_fde
    );
    println!(
        "  constant-velocity baseline:       ADE {:.2} m, FDE {:.2} m",
        v.constant_velocity_ade, v.constant_velocity_fde
    );
    let checkpoint = checkpoint::latest(t.checkpoint_root())?.context("the run wrote no checkpoint")?;
    // The official metrics of the final checkpoint and of constant velocity on the same scenes.
    let held_out = crate::shared::evaluation::GroundTruth { data: vec![val_glob], dataset: None };
    let margins =
        if av2 { av2_margins(&checkpoint.dir, &held_out)? } else { womd_margins(&checkpoint.dir, &held_out)? };
    let lead: Vec<String> = margins.iter().map(|(name, by, unit)| format!("{name} {by:+.3}{unit}")).collect();
    println!("    the model's lead over constant velocity: {}", lead.join(", "));
    println!("  checkpoint: {}", checkpoint.dir.display());
    println!("  {}", crate::shared::training::history_line(&t.config.run.out));
    if let Some(addr) = outcome.metrics_addr {
        println!("  metrics were served at http://{addr}/metrics (the endpoint closes with the run)");
    }
    let loss_fell = last < first - 0.25 * first.abs().max(1.0);
    let beats_baseline = margins.iter().all(|(_, by, _)| *by > 0.0);
    let names: Vec<&str> = margins.iter().map(|(n, _, _)| *n).collect();
    let learned = loss_fell && beats_baseline;
    println!(
        "  learned: {}",
        if learned {
            format!("yes (loss fell; {} better than constant velocity)", names.join(", "))
        } else {
            "NO".into()
        }
    );
    anyhow::ensure!(loss_fell, "the smoke run did not show learning: the training loss did not fall");
    anyhow::ensure!(beats_baseline, "the smoke run did not show learning: constant velocity is as good on a metric");
    Ok(())
}

/// The model's lead on each metric (higher is better for mAP, lower for the rest).
type Margins = Vec<(&'static str, f64, &'static str)>;

fn womd_margins(checkpoint: &Path, held_out: &crate::shared::evaluation::GroundTruth) -> anyhow::Result<Margins> {
    let model = crate::shared::evaluation::waymo_metrics(Some(checkpoint), held_out)?["ALL"];
    let cv = crate::shared::evaluation::waymo_metrics(None, held_out)?["ALL"];
    println!(
        "  Waymo metrics (all types and horizons): mAP {:.3}, minADE {:.2} m, minFDE {:.2} m, miss rate {:.3}, overlap rate {:.3}",
        model.mean_average_precision, model.min_ade, model.min_fde, model.miss_rate, model.overlap_rate
    );
    println!(
        "    constant velocity:                    mAP {:.3}, minADE {:.2} m, minFDE {:.2} m, miss rate {:.3}, overlap rate {:.3}",
        cv.mean_average_precision, cv.min_ade, cv.min_fde, cv.miss_rate, cv.overlap_rate
    );
    Ok(vec![
        ("mAP", model.mean_average_precision - cv.mean_average_precision, ""),
        ("minADE", cv.min_ade - model.min_ade, " m"),
        ("minFDE", cv.min_fde - model.min_fde, " m"),
        ("miss rate", cv.miss_rate - model.miss_rate, ""),
    ])
}

fn av2_margins(checkpoint: &Path, held_out: &crate::shared::evaluation::GroundTruth) -> anyhow::Result<Margins> {
    let model = crate::shared::evaluation::av2_metrics(Some(checkpoint), held_out)?;
    let cv = crate::shared::evaluation::av2_metrics(None, held_out)?;
    for (name, r) in [("AV2 metrics (K = 6, focal tracks):", &model), ("  constant velocity:", &cv)] {
        println!(
            "  {name:<36} minADE {:.2} m, minFDE {:.2} m, miss rate {:.3}, brier-minFDE {:.2} m",
            r.k6.min_ade, r.k6.min_fde, r.k6.miss_rate, r.k6.brier_min_fde
        );
    }
    Ok(vec![
        ("minADE", cv.k6.min_ade - model.k6.min_ade, " m"),
        ("minFDE", cv.k6.min_fde - model.k6.min_fde, " m"),
        ("miss rate", cv.k6.miss_rate - model.k6.miss_rate, ""),
        ("brier-minFDE", cv.k6.brier_min_fde - model.k6.brier_min_fde, " m"),
    ])
}
