//! `scenemotion plot`: runs' curves side by side from their TensorBoard event files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use scenemotion_render::plot::{Panel, Series, write_plot_png};
use scenemotion_telemetry::events::{read_scalars, torn_files};

#[derive(clap::Args)]
pub struct Args {
    /// Run folders (their `events/` is read) or event folders; each is one curve per panel, named
    /// by its folder in the legend.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// The picture to write (PNG).
    #[arg(long)]
    out: PathBuf,
    /// The metrics, one panel each, by their tags (comma-separated). By default the losses and
    /// the validation's minADE and minFDE that the runs hold.
    #[arg(long, value_delimiter = ',')]
    metrics: Vec<String>,
}

const DEFAULT_METRICS: [&str; 4] = ["train/loss", "val/loss", "val/min_ade", "val/min_fde"];

/// The unit of a tag's values, for its panel's title.
fn unit(tag: &str) -> Option<&'static str> {
    let name = tag.rsplit('/').next().unwrap_or(tag);
    match name {
        _ if name.ends_with("ade") || name.ends_with("fde") => Some("m"),
        _ if name.ends_with("_share") => Some("share of the step"),
        _ => None,
    }
}

/// Losses go on a log scale (where every value is positive).
fn is_loss(tag: &str) -> bool {
    let name = tag.rsplit('/').next().unwrap_or(tag);
    name == "loss" || name.starts_with("nll") || name == "cross_entropy"
}

fn events_of(run: &Path) -> PathBuf {
    let inner = scenemotion_training::history::events_dir(&run.to_string_lossy());
    if inner.is_dir() { inner } else { run.to_owned() }
}

/// Legend names: each run's folder name (the run's, for an `events` folder), or its whole path
/// where two names would be the same.
fn names(runs: &[PathBuf]) -> Vec<String> {
    let short: Vec<String> = runs
        .iter()
        .map(|r| {
            let run = if r.file_name().is_some_and(|n| n == "events") { r.parent().unwrap_or(r) } else { r };
            run.file_name().map_or_else(|| r.display().to_string(), |n| n.to_string_lossy().into_owned())
        })
        .collect();
    let unique = short.iter().collect::<std::collections::BTreeSet<_>>().len() == short.len();
    if unique { short } else { runs.iter().map(|r| r.display().to_string()).collect() }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut histories: Vec<BTreeMap<String, Vec<(i64, f64)>>> = Vec::new();
    for run in &args.runs {
        let events = events_of(run);
        let history = read_scalars(&events)?;
        for torn in torn_files(&events)? {
            let after =
                torn.last_step.map_or_else(|| "before its first step".to_string(), |s| format!("after step {s}"));
            tracing::warn!(
                "{}: the history stops early, {after}: the {} bytes from byte {} on are damaged or cut short and are not drawn",
                torn.path.display(),
                torn.torn_bytes,
                torn.whole_bytes
            );
        }
        if history.is_empty() {
            bail!("{}: no TensorBoard event files with scalars", events.display());
        }
        histories.push(history);
    }
    let metrics: Vec<String> = if args.metrics.is_empty() {
        DEFAULT_METRICS
            .iter()
            .filter(|m| histories.iter().any(|h| h.contains_key(**m)))
            .map(|m| m.to_string())
            .collect()
    } else {
        args.metrics.clone()
    };
    for metric in &metrics {
        if !histories.iter().any(|h| h.contains_key(metric)) {
            let known: std::collections::BTreeSet<&String> = histories.iter().flat_map(|h| h.keys()).collect();
            let known: Vec<&str> = known.into_iter().map(String::as_str).collect();
            bail!("no run has `{metric}`; the runs hold: {}", known.join(", "));
        }
    }
    anyhow::ensure!(
        !metrics.is_empty(),
        "none of {} in these runs: name some with --metrics",
        DEFAULT_METRICS.join(", ")
    );
    let panels: Vec<Panel> = metrics
        .iter()
        .map(|metric| Panel {
            title: match unit(metric) {
                Some(unit) => format!("{metric} ({unit})"),
                None => metric.clone(),
            },
            log_y: is_loss(metric),
            series: histories
                .iter()
                .enumerate()
                .filter_map(|(run, h)| {
                    let points = h.get(metric)?.iter().map(|&(step, v)| (step as f64, v)).collect();
                    Some(Series { run, points })
                })
                .collect(),
        })
        .collect();
    let names = names(&args.runs);
    let chart = write_plot_png(&names, &panels, "optimizer step", &args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{}: {} x {} pixels, {} of {} runs ({})",
        args.out.display(),
        chart.width,
        chart.height,
        metrics.join(", "),
        names.len(),
        names.join(", ")
    );
    Ok(())
}
