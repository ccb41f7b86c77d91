use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use rayon::prelude::*;

use super::progress;

#[derive(clap::Args)]
pub struct Args {
    /// Folder to write the shards into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Number of scenarios in all.
    #[arg(long)]
    scenarios: u64,
    /// Number of shards; scenarios are spread evenly over them.
    #[arg(long, default_value_t = 1)]
    shards: usize,
    /// Seed of the set: the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Split name used in the shard names (`<split>.tfrecord-00000-of-00001`), or the split
    /// folder of AV2 scenarios (`train`, `val`, `test`).
    #[arg(long, default_value = "training")]
    split: String,
    /// `womd` (TFRecord shards) or `av2`: the generated scenes in Argoverse 2's layout, one
    /// folder each under `<out>/<split>/` (see `scenemotion_formats::av2_writer`).
    #[arg(long, default_value = "womd")]
    dataset: String,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.shards > 0, "--shards must be at least 1");
    anyhow::ensure!(args.scenarios >= args.shards as u64, "--scenarios must be at least --shards");
    let started = Instant::now();
    if args.dataset == "av2" {
        let (dir, skipped) = write_av2_set(&args.out, &args.split, args.scenarios, args.seed)?;
        tracing::info!(
            scenarios = args.scenarios,
            skipped,
            seconds = format!("{:.2}", started.elapsed().as_secs_f64()),
            "wrote {}",
            dir.display()
        );
        return Ok(());
    }
    anyhow::ensure!(args.dataset == "womd", "unknown dataset `{}`: expected womd or av2", args.dataset);
    let bytes = write_set(&args.out, &args.split, args.scenarios, args.shards, args.seed)?;
    let seconds = started.elapsed().as_secs_f64();
    tracing::info!(
        scenarios = args.scenarios,
        shards = args.shards,
        megabytes = format!("{:.1}", bytes as f64 / 1e6),
        seconds = format!("{seconds:.2}"),
        "wrote {}",
        args.out.display()
    );
    Ok(())
}

/// Writes `scenarios` generated scenarios of `split` into `shards` shards under `out`, in
/// parallel; returns the bytes written.
pub fn write_set(out: &Path, split: &str, scenarios: u64, shards: usize, seed: u64) -> anyhow::Result<u64> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let bar = progress(shards as u64, "synth shards");
    let bytes: u64 = (0..shards)
        .into_par_iter()
        .map(|shard| {
            let path = scenemotion_synth::shard_path(out, split, shard, shards);
            let range = scenemotion_synth::shard_range(scenarios, shard, shards);
            let bytes = scenemotion_synth::write_shard(&path, seed, range)?;
            bar.inc(1);
            Ok(bytes)
        })
        .collect::<anyhow::Result<Vec<u64>>>()?
        .into_iter()
        .sum();
    bar.finish_and_clear();
    Ok(bytes)
}

/// Writes `scenarios` generated scenes in the AV2 layout under `out/<split>/`: the first
/// scenes of the seeded set that have a track seen now and at all 60 future steps (the others
/// are skipped and counted). Returns the split folder and the count of skipped scenes.
pub fn write_av2_set(out: &Path, split: &str, scenarios: u64, seed: u64) -> anyhow::Result<(PathBuf, u64)> {
    let dir = out.join(split);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let bar = progress(scenarios, "synth AV2 scenes");
    let (mut written, mut next, mut skipped) = (0u64, 0u64, 0u64);
    while written < scenarios {
        let chunk: Vec<u64> = (next..next + 64).collect();
        next += 64;
        let converted: Vec<Option<scenemotion_formats::av2::Av2Scenario>> = chunk
            .par_iter()
            .map(|&i| scenemotion_formats::av2_writer::from_generated_womd(&scenemotion_synth::generate(seed, i)))
            .collect();
        for a in converted {
            match a {
                Some(a) if written < scenarios => {
                    scenemotion_formats::av2_writer::write_scenario_dir(&dir, &a)?;
                    written += 1;
                    bar.inc(1);
                }
                Some(_) => {}
                None => skipped += 1,
            }
        }
    }
    bar.finish_and_clear();
    Ok((dir, skipped))
}
