use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Context;
use rayon::prelude::*;
use scenemotion_formats::index::{index_file, write_index};

use super::progress;
use crate::inputs::expand;

#[derive(clap::Args)]
pub struct Args {
    /// TFRecord shards: files, folders of shards, or glob patterns (quote them).
    #[arg(required = true)]
    inputs: Vec<String>,
    /// The Arrow IPC file to write.
    #[arg(long)]
    out: PathBuf,
    /// Count and skip corrupt records instead of stopping at the first one.
    #[arg(long)]
    skip_corrupt: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let files = expand(&args.inputs)?;
    let bar = progress(files.len() as u64, "index shards");
    let skipped = AtomicU64::new(0);
    let per_file = files
        .par_iter()
        .map(|file| {
            let found = index_file(file, args.skip_corrupt)?;
            for err in &found.skipped {
                tracing::warn!("skipped: {err}");
            }
            skipped.fetch_add(found.skipped.len() as u64, Ordering::Relaxed);
            bar.inc(1);
            Ok(found.rows)
        })
        .collect::<Result<Vec<_>, scenemotion_formats::FormatError>>()?;
    bar.finish_and_clear();
    let rows: Vec<_> = per_file.into_iter().flatten().collect();
    write_index(&args.out, &rows).with_context(|| format!("writing {}", args.out.display()))?;
    let skipped = skipped.into_inner();
    if skipped > 0 {
        tracing::warn!("skipped {skipped} corrupt records");
    }
    tracing::info!(files = files.len(), scenarios = rows.len(), skipped, "wrote {}", args.out.display());
    Ok(())
}
