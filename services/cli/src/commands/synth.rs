use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use crate::shared::generated::{write_av2_set, write_set};
use crate::shared::stop::{self, Signals};

#[derive(clap::Args)]
pub struct Args {
    /// Folder to write the shards into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Number of scenarios in all, up to 2,000,000 (four times WOMD's training split). A
    /// generated scenario takes about 0.3 MB, which the file system of --out must have free
    /// (checked before writing).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=2_000_000))]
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
    anyhow::ensure!(
        args.dataset == "womd" || args.dataset == "av2",
        "unknown dataset `{}`: expected womd or av2",
        args.dataset
    );
    anyhow::ensure!(args.shards > 0, "--shards must be at least 1");
    anyhow::ensure!(args.scenarios >= args.shards as u64, "--scenarios must be at least --shards");
    anyhow::ensure!(
        crate::shared::is_plain_name(&args.split),
        "--split {:?} must be a plain name (letters, digits, `-`, `_`, `.`): it becomes part of the file names under --out",
        args.split
    );
    check_free_space(&args.out, args.scenarios)?;
    let started = Instant::now();
    // Ctrl-C or SIGTERM: the shards (or scenes) in progress are given up and removed, the whole
    // ones kept.
    stop::install(Signals::Stop);
    if args.dataset == "av2" {
        let (dir, skipped) = write_av2_set(&args.out, &args.split, args.scenarios, args.seed, Some(stop::flag()))?;
        tracing::info!(
            scenarios = args.scenarios,
            skipped,
            seconds = format!("{:.2}", started.elapsed().as_secs_f64()),
            "wrote {}",
            dir.display()
        );
        return Ok(());
    }
    let bytes = write_set(&args.out, &args.split, args.scenarios, args.shards, args.seed, Some(stop::flag()))?;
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

/// An upper bound of a generated scenario's size on disk (WOMD's average is 0.31 MB, AV2's
/// 0.22 MB).
const BYTES_PER_SCENARIO: u64 = 320 << 10;

/// Refuses a set that would fill the file system of `out` (or of its nearest existing folder),
/// before any of it is written.
fn check_free_space(out: &Path, scenarios: u64) -> anyhow::Result<()> {
    let existing = out.ancestors().find(|p| p.is_dir()).unwrap_or(Path::new("."));
    let stat =
        rustix::fs::statvfs(existing).with_context(|| format!("measuring the free space of {}", existing.display()))?;
    let free = stat.f_bavail.saturating_mul(stat.f_frsize);
    let needed = scenarios.saturating_mul(BYTES_PER_SCENARIO);
    anyhow::ensure!(
        needed <= free,
        "--scenarios {scenarios} needs about {:.1} GB ({} KB a scenario), and {} has {:.1} GB free",
        needed as f64 / 1e9,
        BYTES_PER_SCENARIO >> 10,
        existing.display(),
        free as f64 / 1e9
    );
    Ok(())
}
