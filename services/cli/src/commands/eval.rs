//! `scenemotion eval`: predictions scored as they are made (the submission kept if asked).

use std::path::PathBuf;

use scenemotion_evaluation::forecast::submission_entry;
use scenemotion_evaluation::official::{Scoring, womd};
use scenemotion_evaluation::submission::{SubmissionWriter, check_entry};
use scenemotion_formats::Dataset;

use crate::shared::evaluation::{
    GroundTruth, Metadata, ModelChoice, eval_av2, print, print_av2, report_timing, run_with_progress,
};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelChoice,
    #[command(flatten)]
    data: GroundTruth,
    /// Joint predictions and metrics (the interaction challenge).
    #[arg(long)]
    joint: bool,
    /// Also keep the submission here (as `submit` writes it).
    #[arg(long)]
    out: Option<PathBuf>,
    /// AV2: the kept submission has every scored track in shared worlds.
    #[arg(long)]
    multi_agent: bool,
    /// The metrics as one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Also write per-object results (see `metrics --per-scenario`).
    #[arg(long, value_name = "F.arrow")]
    per_scenario: Option<PathBuf>,
    #[command(flatten)]
    metadata: Metadata,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let files = args.data.files()?;
    match &args.out {
        Some(out) => super::submit::check_flags(files.dataset(), out, args.joint, args.multi_agent, &args.metadata)?,
        None => {
            anyhow::ensure!(!args.multi_agent, "--multi-agent is for the kept submission: give --out F.parquet too");
            if files.dataset() == Dataset::Av2 {
                anyhow::ensure!(!args.joint, "--joint is WOMD's interaction challenge: AV2's metrics take none");
            }
            let given = args.metadata.given();
            anyhow::ensure!(given.is_empty(), "{} describe the kept submission: give --out too", given.join(", "));
        }
    }
    let forecaster = args.model.forecaster()?;
    if files.dataset() == Dataset::Av2 {
        let (report, timing) =
            eval_av2(files, &forecaster, args.model.options(), args.out.as_deref(), args.multi_agent)?;
        report_timing(&timing, &forecaster);
        return print_av2(&report, args.json);
    }
    let mut writer = match &args.out {
        Some(out) => Some(SubmissionWriter::create(
            out,
            &args.metadata.submission(&forecaster, args.joint),
            args.metadata.shard_megabytes << 20,
        )?),
        None => None,
    };
    let mut scoring = Scoring::new(args.per_scenario.as_deref())?;
    let joint = args.joint;
    let timing = run_with_progress(files, &forecaster, args.model.options(), "evaluating", &mut |s| {
        let truth = womd(&s.truth);
        let entry = submission_entry(&truth.scenario_id, s.tracks, joint);
        let groups = match &mut writer {
            Some(w) => w.add(&entry, truth)?,
            None => check_entry(&entry, s.index, truth)?,
        };
        scoring.add(truth, &groups)
    })?;
    if let Some(w) = writer {
        w.finish()?;
    }
    report_timing(&timing, &forecaster);
    print(&scoring.finish()?, args.json)
}
