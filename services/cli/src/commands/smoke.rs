//! `scenemotion smoke`: the whole pipeline in one process on a fresh machine: a generated
//! scenario set, samples built in process, a small model trained on the CPU with checkpoints
//! and metrics, validation at the end against a constant-velocity baseline, and a report.

use std::path::{Path, PathBuf};

use anyhow::Context;
use scenemotion_training::checkpoint;

use super::synth::write_set;
use super::train::{mean, train};

/// The smoke run's config, built into the binary so that the command needs no files.
const SMOKE_CONFIG: &str = include_str!("../../../../configs/smoke.toml");
const SHARDS: usize = 4;

#[derive(clap::Args)]
pub struct Args {
    /// Run folder: the generated set goes to `<out>/data`, checkpoints to `<out>/checkpoints`
    /// (checkpoints of an earlier smoke run there are removed first).
    #[arg(long, default_value = "runs/smoke")]
    out: PathBuf,
    /// Generated training scenarios.
    #[arg(long, default_value_t = 256)]
    train_scenarios: u64,
    /// Generated held-out scenarios (another seed, so other worlds).
    #[arg(long, default_value_t = 64)]
    val_scenarios: u64,
    /// Overrides of the built-in smoke config (configs/smoke.toml), e.g. `schedule.joint_epochs=2`.
    overrides: Vec<String>,
}

/// Writes a generated split unless all its shards are there.
fn ensure_set(dir: &Path, split: &str, scenarios: u64, seed: u64) -> anyhow::Result<String> {
    let shards = (scenarios as usize).clamp(1, SHARDS);
    let present = (0..shards).all(|s| scenemotion_synth::shard_path(dir, split, s, shards).is_file());
    if !present {
        tracing::info!(scenarios, "generating the {split} set in {}", dir.display());
        write_set(dir, split, scenarios, shards, seed)?;
    }
    Ok(dir.join(format!("{split}.tfrecord-*-of-{shards:05}")).display().to_string())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.train_scenarios > 0 && args.val_scenarios > 0, "the smoke run needs scenarios");
    let data = args.out.join("data");
    let train_glob = ensure_set(&data, "training", args.train_scenarios, 0)?;
    let val_glob = ensure_set(&data, "validation", args.val_scenarios, 1)?;
    let checkpoints = args.out.join("checkpoints");
    if checkpoints.exists() {
        std::fs::remove_dir_all(&checkpoints).with_context(|| format!("removing {}", checkpoints.display()))?;
    }
    let mut overrides = vec![
        format!("run.out={:?}", args.out.display().to_string()),
        format!("data.train=[{train_glob:?}]"),
        format!("data.val=[{val_glob:?}]"),
    ];
    overrides.extend(args.overrides.iter().cloned());
    let outcome = train(SMOKE_CONFIG, &overrides, "none")?;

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
    let held_out = super::evaluate::GroundTruth { data: vec![val_glob] };
    let model = super::evaluate::waymo_metrics(Some(&checkpoint.dir), &held_out)?["ALL"];
    let cv = super::evaluate::waymo_metrics(None, &held_out)?["ALL"];
    println!(
        "  Waymo metrics (all types and horizons): mAP {:.3}, minADE {:.2} m, minFDE {:.2} m, miss rate {:.3}, overlap rate {:.3}",
        model.mean_average_precision, model.min_ade, model.min_fde, model.miss_rate, model.overlap_rate
    );
    println!(
        "    constant velocity:                    mAP {:.3}, minADE {:.2} m, minFDE {:.2} m, miss rate {:.3}, overlap rate {:.3}",
        cv.mean_average_precision, cv.min_ade, cv.min_fde, cv.miss_rate, cv.overlap_rate
    );
    // The model's lead on each metric: higher is better for mAP, lower for the rest.
    let margins = [
        ("mAP", model.mean_average_precision - cv.mean_average_precision, ""),
        ("minADE", cv.min_ade - model.min_ade, " m"),
        ("minFDE", cv.min_fde - model.min_fde, " m"),
        ("miss rate", cv.miss_rate - model.miss_rate, ""),
    ];
    let lead: Vec<String> = margins.iter().map(|(name, by, unit)| format!("{name} {by:+.3}{unit}")).collect();
    println!("    the model's lead over constant velocity: {}", lead.join(", "));
    println!("  checkpoint: {}", checkpoint.dir.display());
    if let Some(addr) = outcome.metrics_addr {
        println!("  metrics were served at http://{addr}/metrics (the endpoint closes with the run)");
    }
    let loss_fell = last < first - 0.25 * first.abs().max(1.0);
    let beats_baseline = margins.iter().all(|(_, by, _)| *by > 0.0);
    let learned = loss_fell && beats_baseline;
    println!(
        "  learned: {}",
        if learned { "yes (loss fell; mAP, minADE, minFDE and miss rate better than constant velocity)" } else { "NO" }
    );
    anyhow::ensure!(loss_fell, "the smoke run did not show learning: the training loss did not fall");
    anyhow::ensure!(
        beats_baseline,
        "the smoke run did not show learning: constant velocity is as good on a Waymo metric"
    );
    Ok(())
}
