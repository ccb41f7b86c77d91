//! Turning command-line inputs (files, folders, globs) into WOMD shards or Argoverse 2
//! scenario folders, and those into index rows.

use std::path::PathBuf;

use anyhow::{Context, bail};
use scenemotion_formats::Scenario;
use scenemotion_formats::index::IndexRow;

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

/// The scenarios of a split, for random access: from a dataset index (`.arrow`), or from WOMD
/// shards or AV2 scenario folders indexed on the spot; one dataset only.
pub fn open_scenarios(
    inputs: &[String],
    skip_corrupt: bool,
) -> anyhow::Result<scenemotion_formats::index::IndexedScenarios> {
    use scenemotion_formats::index::{IndexedScenarios, read_index};
    let (rows, skipped) = if let [single] = inputs
        && single.ends_with(".arrow")
    {
        (read_index(std::path::Path::new(single))?, 0)
    } else {
        index_rows(inputs, skip_corrupt)?
    };
    anyhow::ensure!(
        !rows.is_empty(),
        "no scenarios in {inputs:?}{}: there is nothing to read",
        if skipped > 0 { format!(" ({skipped} corrupt records skipped)") } else { String::new() }
    );
    let scenarios = IndexedScenarios::new(rows);
    scenarios.dataset().map_err(anyhow::Error::msg)?;
    Ok(scenarios)
}

/// Where a split's scenarios are: WOMD shards, or Argoverse 2 scenario folders.
pub enum Source {
    Shard(PathBuf),
    Av2Scenario(PathBuf),
}

/// Expands each input into sources: a glob to its matches; a folder of TFRecord shards to its
/// shards; an AV2 scenario folder to itself; a folder of AV2 scenario folders (a split folder
/// such as `train/`) to every folder in it; a file to itself. Sorted and without duplicates.
pub fn sources(inputs: &[String]) -> anyhow::Result<Vec<Source>> {
    use scenemotion_formats::av2::{is_scenario_dir, scenario_dirs};
    let mut paths = Vec::new();
    for input in inputs {
        if input.contains(['*', '?', '[']) {
            let matches: Vec<PathBuf> = glob::glob(input)
                .with_context(|| format!("bad glob pattern {input}"))?
                .filter_map(Result::ok)
                .collect();
            if matches.is_empty() {
                bail!("{input}: no file matches");
            }
            paths.extend(matches);
        } else {
            paths.push(PathBuf::from(input));
        }
    }
    let mut out = Vec::new();
    for path in paths {
        if path.is_file() {
            out.push((path.clone(), Source::Shard(path)));
        } else if path.is_dir() && is_scenario_dir(&path) {
            out.push((path.clone(), Source::Av2Scenario(path)));
        } else if path.is_dir() {
            let has_shards = std::fs::read_dir(&path)
                .with_context(|| format!("reading folder {}", path.display()))?
                .filter_map(|e| e.ok())
                .any(|e| e.path().is_file() && e.file_name().to_string_lossy().contains(".tfrecord"));
            if has_shards {
                out.extend(expand(&[path.display().to_string()])?.into_iter().map(|p| (p.clone(), Source::Shard(p))));
            } else {
                let dirs = scenario_dirs(&path)?;
                if dirs.is_empty() {
                    bail!("{}: neither TFRecord shards (*.tfrecord*) nor Argoverse 2 scenario folders", path.display());
                }
                out.extend(dirs.into_iter().map(|d| (d.clone(), Source::Av2Scenario(d))));
            }
        } else {
            bail!("{}: no such file or folder", path.display());
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out.dedup_by(|a, b| a.0 == b.0);
    Ok(out.into_iter().map(|(_, s)| s).collect())
}

/// The index rows of `inputs`, read in parallel (with a progress bar). Without `skip_corrupt`
/// the first bad record or scenario folder is an error naming it; with it, bad ones are logged,
/// left out and counted (the second value).
pub fn index_rows(inputs: &[String], skip_corrupt: bool) -> anyhow::Result<(Vec<IndexRow>, u64)> {
    use rayon::prelude::*;
    use scenemotion_formats::index::{index_av2_scenario, index_file};
    let sources = sources(inputs)?;
    let bar = crate::shared::progress(sources.len() as u64, "indexing");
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
            bar.inc(1);
            result
        })
        .collect::<Result<Vec<_>, scenemotion_formats::FormatError>>()?;
    bar.finish_and_clear();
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

/// The first scenario of the inputs, or a generated one where there are none.
pub fn first_scenario(inputs: &[String]) -> anyhow::Result<Scenario> {
    if inputs.is_empty() {
        return Ok(scenemotion_synth::generate(0, 0));
    }
    let file = expand(inputs)?.into_iter().next().ok_or_else(|| anyhow::anyhow!("no input file"))?;
    let mut reader = scenemotion_formats::ScenarioReader::open(&file)?;
    Ok(reader.next().ok_or_else(|| anyhow::anyhow!("{} holds no scenario", file.display()))??.1)
}
