use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use scenemotion_formats::report::{Av2Report, WomdReport};
use scenemotion_formats::{ScenarioReader, av2};

#[derive(clap::Args)]
pub struct Args {
    /// A WOMD TFRecord file, or an AV2 scenario folder (or a folder of them).
    input: PathBuf,
    /// One JSON object per record (JSON Lines) instead of text.
    #[arg(long)]
    json: bool,
    /// Count and skip corrupt records instead of stopping at the first one.
    #[arg(long)]
    skip_corrupt: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    if args.input.is_dir() {
        let dirs = av2::find_scenario_dirs(&args.input)?;
        anyhow::ensure!(!dirs.is_empty(), "{}: no AV2 scenario folders", args.input.display());
        for dir in dirs {
            let report = Av2Report::new(&av2::read_scenario_dir(&dir)?);
            if args.json {
                writeln!(out, "{}", serde_json::to_string(&report)?)?;
            } else {
                writeln!(out, "{report}")?;
            }
        }
        return Ok(());
    }
    let mut reports = Vec::new();
    let mut records = 0usize;
    let mut skipped = 0usize;
    for item in ScenarioReader::open(&args.input)? {
        records += 1;
        match item {
            Ok((location, scenario)) => {
                reports.push(WomdReport::new(&scenario, location.record, location.offset, location.bytes, 0))
            }
            Err(e) if args.skip_corrupt && e.is_record_error() => {
                tracing::warn!("skipped: {e}");
                skipped += 1;
            }
            Err(e) => return Err(e).context("use --skip-corrupt to skip bad records"),
        }
    }
    for mut report in reports {
        report.num_records = records;
        if args.json {
            writeln!(out, "{}", serde_json::to_string(&report)?)?;
        } else {
            writeln!(out, "{report}")?;
        }
    }
    if skipped > 0 {
        tracing::warn!("skipped {skipped} corrupt records of {records}");
    }
    Ok(())
}
