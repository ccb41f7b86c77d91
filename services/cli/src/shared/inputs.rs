//! The commands' data inputs (files, folders, globs), resolved by `scenemotion_formats::inputs`
//! and indexed by `scenemotion_transport::inputs`, with a progress bar while indexing.

use indicatif::ProgressBar;
use scenemotion_formats::Scenario;
use scenemotion_formats::index::{IndexRow, IndexedScenarios};
pub use scenemotion_formats::inputs::{Source, expand, sources};

/// A progress callback drawing an indexing bar.
pub fn indexing_bar() -> (ProgressBar, impl Fn(u64, u64) + Sync) {
    let bar = super::progress(0, "indexing");
    let drawn = bar.clone();
    (bar, move |done, total| {
        drawn.set_length(total);
        drawn.set_position(done);
    })
}

/// See `scenemotion_transport::inputs::index_rows`.
pub fn index_rows(inputs: &[String], skip_corrupt: bool) -> anyhow::Result<(Vec<IndexRow>, u64)> {
    let (bar, progress) = indexing_bar();
    let rows = scenemotion_transport::inputs::index_rows(inputs, skip_corrupt, &progress)?;
    bar.finish_and_clear();
    Ok(rows)
}

/// See `scenemotion_transport::inputs::open_scenarios`.
pub fn open_scenarios(inputs: &[String], skip_corrupt: bool) -> anyhow::Result<IndexedScenarios> {
    let (bar, progress) = indexing_bar();
    let scenarios = scenemotion_transport::inputs::open_scenarios(inputs, skip_corrupt, &progress)?;
    bar.finish_and_clear();
    Ok(scenarios)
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
