use std::path::PathBuf;

use anyhow::Context;
use scenemotion_formats::index::write_index;

use crate::shared::inputs::index_rows;

#[derive(clap::Args)]
pub struct Args {
    /// WOMD TFRecord shards (files, folders of shards) or Argoverse 2 scenario folders (a
    /// scenario's folder, or a split folder such as `train/` holding them), or glob patterns
    /// (quote them); one dataset per index.
    #[arg(required = true)]
    inputs: Vec<String>,
    /// The Arrow IPC file to write.
    #[arg(long)]
    out: PathBuf,
    /// Count and skip corrupt records (and incomplete or corrupt AV2 folders) instead of
    /// stopping at the first one.
    #[arg(long)]
    skip_corrupt: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (rows, skipped) = index_rows(&args.inputs, args.skip_corrupt)?;
    anyhow::ensure!(!rows.is_empty(), "no scenarios in {:?}", args.inputs);
    scenemotion_formats::index::IndexedScenarios::new(rows.clone()).dataset().map_err(anyhow::Error::msg)?;
    write_index(&args.out, &rows).context("writing the index")?;
    if skipped > 0 {
        tracing::warn!("skipped {skipped} corrupt records or scenario folders");
    }
    tracing::info!(scenarios = rows.len(), skipped, "wrote {}", args.out.display());
    Ok(())
}
