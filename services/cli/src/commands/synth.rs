use std::path::PathBuf;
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
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let started = Instant::now();
    let bar = progress(args.shards as u64, "synth shards");
    let bytes: u64 = (0..args.shards)
        .into_par_iter()
        .map(|shard| {
            let path = scenemotion_synth::shard_path(&args.out, &args.split, shard, args.shards);
            let range = scenemotion_synth::shard_range(args.scenarios, shard, args.shards);
            let bytes = scenemotion_synth::write_shard(&path, args.seed, range)?;
            bar.inc(1);
            Ok(bytes)
        })
        .collect::<anyhow::Result<Vec<u64>>>()?
        .into_iter()
        .sum();
    bar.finish_and_clear();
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
