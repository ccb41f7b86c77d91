//! A split's scenarios for random access, from what a user names as its data: a dataset index
//! (`.arrow`), or WOMD shards and AV2 scenario folders (`scenemotion_formats::inputs`) indexed
//! on the spot, in parallel.

use std::path::Path;

use rayon::prelude::*;
use scenemotion_formats::FormatError;
use scenemotion_formats::index::{IndexRow, IndexedScenarios, index_av2_scenario, index_file, read_index};
use scenemotion_formats::inputs::{Source, sources};

/// Told how many of the sources are indexed so far, and of how many: `(done, total)`.
pub type Progress<'a> = &'a (dyn Fn(u64, u64) + Sync);

/// The index rows of `inputs`, read in parallel. Without `skip_corrupt` the first bad record or
/// scenario folder is an error naming it; with it, bad ones are logged, left out and counted
/// (the second value).
pub fn index_rows(
    inputs: &[String],
    skip_corrupt: bool,
    progress: Progress<'_>,
) -> Result<(Vec<IndexRow>, u64), FormatError> {
    let sources = sources(inputs)?;
    let total = sources.len() as u64;
    let done = std::sync::atomic::AtomicU64::new(0);
    progress(0, total);
    let found = sources
        .par_iter()
        .map(|source| {
            let result = match source {
                Source::Shard(file) => index_file(file, skip_corrupt).map(|f| (f.rows, f.skipped)),
                Source::Av2Scenario(dir) => match index_av2_scenario(dir) {
                    Ok(row) => Ok((vec![row], Vec::new())),
                    Err(e) if skip_corrupt => Ok((Vec::new(), vec![e])),
                    Err(e) => Err(e),
                },
            };
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1, total);
            result
        })
        .collect::<Result<Vec<_>, FormatError>>()?;
    let mut rows = Vec::new();
    let mut skipped = 0;
    for (found, bad) in found {
        for e in &bad {
            tracing::warn!("skipped: {e}");
        }
        skipped += bad.len() as u64;
        rows.extend(found);
    }
    Ok((rows, skipped))
}

/// The scenarios of a split: from a dataset index (`.arrow`), or from WOMD shards or AV2
/// scenario folders indexed on the spot; one dataset only, and at least one scenario.
pub fn open_scenarios(
    inputs: &[String],
    skip_corrupt: bool,
    progress: Progress<'_>,
) -> Result<IndexedScenarios, FormatError> {
    let (rows, skipped) = if let [single] = inputs
        && single.ends_with(".arrow")
    {
        (read_index(Path::new(single))?, 0)
    } else {
        index_rows(inputs, skip_corrupt, progress)?
    };
    if rows.is_empty() {
        let skipped = if skipped > 0 { format!(" ({skipped} corrupt records skipped)") } else { String::new() };
        return Err(FormatError::NoScenarios { inputs: format!("{inputs:?}{skipped}") });
    }
    let scenarios = IndexedScenarios::new(rows);
    scenarios.dataset().map_err(|message| FormatError::Input { input: format!("{inputs:?}"), message })?;
    Ok(scenarios)
}
