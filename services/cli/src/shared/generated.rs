//! Generated scenario sets written to disk, for `synth` and `smoke`.

use std::path::{Path, PathBuf};

use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use rayon::prelude::*;

use super::progress;
use super::stop::StoppedOnRequest;

/// The error of a set stopped on request, saying what was written whole.
fn stopped_on_request(written: String) -> anyhow::Error {
    let by = super::stop::requested_by().unwrap_or("a stop request");
    StoppedOnRequest(format!("stopped on request ({by}): {written}")).into()
}

/// Writes `scenarios` generated scenarios of `split` into `shards` shards under `out`, in
/// parallel; returns the bytes written. Once `stop` is set, the shards in progress are given up
/// and removed, and it fails with `StoppedOnRequest` saying how many were written whole.
pub fn write_set(
    out: &Path,
    split: &str,
    scenarios: u64,
    shards: usize,
    seed: u64,
    stop: Option<&AtomicBool>,
) -> anyhow::Result<u64> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let bar = progress(shards as u64, "synth shards");
    let written: Vec<Option<u64>> = (0..shards)
        .into_par_iter()
        .map(|shard| {
            let path = scenemotion_synth::shard_path(out, split, shard, shards);
            let range = scenemotion_synth::shard_range(scenarios, shard, shards);
            let bytes = scenemotion_synth::write_shard(&path, seed, range, stop)?;
            bar.inc(1);
            Ok(bytes)
        })
        .collect::<anyhow::Result<_>>()?;
    bar.finish_and_clear();
    let whole = written.iter().flatten().count();
    if whole < shards {
        return Err(stopped_on_request(format!(
            "{whole} of {shards} shards written whole under {}; the shards in progress were removed",
            out.display()
        )));
    }
    Ok(written.iter().flatten().sum())
}

/// Writes `scenarios` generated scenes in the AV2 layout under `out/<split>/`: the first
/// scenes of the seeded set that have a track seen now and at all 60 future steps (the others
/// are skipped and counted). Returns the split folder and the count of skipped scenes. Each
/// scene's folder appears whole or not at all; once `stop` is set, no further scene is
/// written and it fails with `StoppedOnRequest` saying how many were.
pub fn write_av2_set(
    out: &Path,
    split: &str,
    scenarios: u64,
    seed: u64,
    stop: Option<&AtomicBool>,
) -> anyhow::Result<(PathBuf, u64)> {
    let dir = out.join(split);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let stopped = || stop.is_some_and(|s| s.load(Ordering::Relaxed));
    let bar = progress(scenarios, "synth AV2 scenes");
    let (mut written, mut next, mut skipped) = (0u64, 0u64, 0u64);
    while written < scenarios && !stopped() {
        let chunk: Vec<u64> = (next..next + 64).collect();
        next += 64;
        let converted: Vec<Option<scenemotion_formats::av2::Av2Scenario>> = chunk
            .par_iter()
            .map(|&i| scenemotion_formats::av2_writer::from_generated_womd(&scenemotion_synth::generate(seed, i)))
            .collect();
        for a in converted {
            match a {
                Some(_) if stopped() => break,
                Some(a) if written < scenarios => {
                    scenemotion_formats::av2_writer::write_scenario_dir(&dir, &a)?;
                    written += 1;
                    bar.inc(1);
                }
                Some(_) => {}
                None => skipped += 1,
            }
        }
    }
    bar.finish_and_clear();
    if written < scenarios {
        return Err(stopped_on_request(format!(
            "{written} of {scenarios} scenes written whole under {}",
            dir.display()
        )));
    }
    Ok((dir, skipped))
}
