use std::path::PathBuf;
use std::time::Instant;

use crate::shared::generated::{write_av2_set, write_set};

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
