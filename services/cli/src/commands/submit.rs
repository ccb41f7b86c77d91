//! `scenemotion submit`: a challenge submission from a checkpoint or the constant-velocity
//! baseline.

use std::path::PathBuf;

use scenemotion_evaluation::av2_submission::{Av2Entry, Av2SubmissionWriter};
use scenemotion_evaluation::forecast::submission_entry;
use scenemotion_evaluation::submission::SubmissionWriter;
use scenemotion_formats::Dataset;

use crate::shared::evaluation::{GroundTruth, Metadata, ModelChoice, av2, report_timing, run_with_progress, womd};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelChoice,
    #[command(flatten)]
    data: GroundTruth,
    /// The submission to write: for WOMD `F.tar.gz` (shards in a gzipped tar, what the
    /// challenge site takes) or `F.bin` (one serialized MotionChallengeSubmission); for AV2
    /// `F.parquet`.
    #[arg(long)]
    out: PathBuf,
    /// Joint predictions of the tracks to predict (the interaction challenge).
    #[arg(long)]
    joint: bool,
    /// AV2: every scored track in shared worlds (the multi-agent challenge), not the focal
    /// track alone.
    #[arg(long)]
    multi_agent: bool,
    #[command(flatten)]
    metadata: Metadata,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let files = args.data.files()?;
    let forecaster = args.model.forecaster()?;
    if files.dataset() == Dataset::Av2 {
        let mut writer = Av2SubmissionWriter::create(&args.out)?;
        let multi = args.multi_agent;
        let timing = run_with_progress(files, &forecaster, args.model.options(), "predicting", &mut |s| {
            let truth = av2(&s.truth);
            let entry = if multi { Av2Entry::worlds(truth, &s.tracks)? } else { Av2Entry::single(truth, &s.tracks)? };
            writer.add(&entry, truth)
        })?;
        let scenarios = writer.entries;
        writer.finish()?;
        report_timing(&timing, &forecaster);
        println!("wrote {} ({scenarios} scenarios)", args.out.display());
        return Ok(());
    }
    let mut writer = SubmissionWriter::create(
        &args.out,
        &args.metadata.submission(&forecaster, args.joint),
        args.metadata.shard_megabytes << 20,
    )?;
    let joint = args.joint;
    let timing = run_with_progress(files, &forecaster, args.model.options(), "predicting", &mut |s| {
        writer.add(&submission_entry(s.truth.scenario_id(), s.tracks, joint), womd(&s.truth)).map(drop)
    })?;
    let scenarios = writer.entries();
    let shards = writer.finish()?;
    report_timing(&timing, &forecaster);
    println!(
        "wrote {} ({scenarios} scenarios, {shards} shard{})",
        args.out.display(),
        if shards == 1 { "" } else { "s" }
    );
    Ok(())
}
