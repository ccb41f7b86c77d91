//! Turning command-line inputs (files, folders, globs) into a sorted list of files.

use std::path::PathBuf;

use anyhow::{Context, bail};

/// Expands each input: a glob pattern to its matches, a folder to the TFRecord shards in it,
/// a file to itself. The result is sorted and without duplicates.
pub fn expand(inputs: &[String]) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for input in inputs {
        let path = PathBuf::from(input);
        if input.contains(['*', '?', '[']) {
            let matches: Vec<PathBuf> = glob::glob(input)
                .with_context(|| format!("bad glob pattern {input}"))?
                .filter_map(Result::ok)
                .filter(|p| p.is_file())
                .collect();
            if matches.is_empty() {
                bail!("{input}: no file matches");
            }
            files.extend(matches);
        } else if path.is_dir() {
            let mut shards: Vec<PathBuf> = std::fs::read_dir(&path)
                .with_context(|| format!("reading folder {input}"))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.is_file() && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains(".tfrecord"))
                })
                .collect();
            if shards.is_empty() {
                bail!("{input}: no TFRecord shards (*.tfrecord*) in this folder");
            }
            shards.sort();
            files.extend(shards);
        } else if path.is_file() {
            files.push(path);
        } else {
            bail!("{input}: no such file or folder");
        }
    }
    files.sort();
    files.dedup();
    Ok(files)
}

/// The scenarios of a split, for random access: from a dataset index (`.arrow`), or from
/// TFRecord shards (files, folders, globs) indexed on the spot.
pub fn open_scenarios(
    inputs: &[String],
    skip_corrupt: bool,
) -> anyhow::Result<scenemotion_formats::index::IndexedScenarios> {
    use scenemotion_formats::index::{IndexedScenarios, index_file, read_index};
    if let [single] = inputs
        && single.ends_with(".arrow")
    {
        return Ok(IndexedScenarios::new(read_index(std::path::Path::new(single))?));
    }
    let mut rows = Vec::new();
    for file in expand(inputs)? {
        let found = index_file(&file, skip_corrupt)?;
        for e in &found.skipped {
            tracing::warn!("skipped: {e}");
        }
        rows.extend(found.rows);
    }
    anyhow::ensure!(!rows.is_empty(), "no scenarios in {inputs:?}");
    Ok(IndexedScenarios::new(rows))
}
