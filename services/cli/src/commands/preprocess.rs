use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use rayon::prelude::*;
use scenemotion_samples::cache::{ShardInfo, write_manifest, write_shard};
use scenemotion_samples::{AlignedBytes, BatchRef, Layout, Ranking, collate};
use scenemotion_transport::IndexedSource;

use crate::shared::data::parse_ranking;
use crate::shared::inputs::open_scenarios;
use crate::shared::progress;

#[derive(clap::Args)]
pub struct Args {
    /// Raw scenarios: a dataset index (`.arrow`) or TFRecord shards (files, folders, globs).
    #[arg(long, required = true, num_args = 1..)]
    data: Vec<String>,
    /// Folder to write the cache into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Focal ranking: `training` or `evaluation` (tracks to predict first).
    #[arg(long, default_value = "training", value_parser = parse_ranking)]
    ranking: Ranking,
    /// Scenes per cache shard.
    #[arg(long, default_value_t = 64)]
    scenes_per_shard: usize,
    /// Count and skip corrupt records (kept as rows marked skipped) instead of stopping.
    #[arg(long)]
    skip_corrupt: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.scenes_per_shard > 0, "--scenes-per-shard must be at least 1");
    let scenarios = open_scenarios(&args.data, args.skip_corrupt)?;
    let rows = scenarios.rows().to_vec();
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let dims = scenemotion_samples::dims_for(scenarios.dataset().map_err(anyhow::Error::msg)?);
    let shards: Vec<Vec<usize>> =
        (0..rows.len()).collect::<Vec<_>>().chunks(args.scenes_per_shard).map(<[usize]>::to_vec).collect();
    let bar = progress(rows.len() as u64, "preprocess scenes");
    let started = Instant::now();
    let results = shards
        .par_iter()
        .enumerate()
        .map(|(k, indices)| {
            let scenarios = scenemotion_formats::index::IndexedScenarios::new(rows.clone());
            let mut source = IndexedSource::new(scenarios, dims, args.ranking, args.skip_corrupt);
            let layout = Layout::new(dims, indices.len());
            let mut buffer = AlignedBytes::zeroed(layout.total_bytes);
            let picks: Vec<(u64, usize)> = indices.iter().map(|&i| (i as u64, i)).collect();
            let report = collate(buffer.as_mut_slice(), dims, &mut source, &picks, None, 0, k as u64)?;
            let file = format!("samples-{k:05}.arrow");
            write_shard(&args.out.join(&file), &BatchRef::parse(buffer.as_slice())?)?;
            bar.inc(indices.len() as u64);
            Ok((ShardInfo { file, scenes: indices.len() }, report.skipped, source.corrupt))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    bar.finish_and_clear();
    let infos: Vec<ShardInfo> = results.iter().map(|(info, _, _)| info.clone()).collect();
    write_manifest(&args.out, &dims, args.ranking, &infos)?;
    let skipped: usize = results.iter().map(|(_, s, _)| s).sum();
    let corrupt: u64 = results.iter().map(|(_, _, c)| c).sum();
    let seconds = started.elapsed().as_secs_f64();
    if skipped > 0 {
        tracing::warn!("{skipped} scenes marked skipped ({corrupt} corrupt records, the rest with no agent seen now)");
    }
    tracing::info!(
        scenes = rows.len(),
        shards = infos.len(),
        seconds = format!("{seconds:.1}"),
        scenes_per_second = format!("{:.1}", rows.len() as f64 / seconds),
        "wrote {}",
        args.out.display()
    );
    Ok(())
}
