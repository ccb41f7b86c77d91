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
    /// Split name used in the shard names (`<split>.tfrecord-00000-of-00001`).
    #[arg(long, default_value = "training")]
    split: String,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.shards > 0, "--shards must be at least 1");
    anyhow::ensure!(args.scenarios >= args.shards as u64, "--scenarios must be at least --shards");
    let started = Instant::now();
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
