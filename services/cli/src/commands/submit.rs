//! `scenemotion submit`: a challenge submission from a checkpoint or the constant-velocity
//! baseline.

use std::path::PathBuf;

use scenemotion_evaluation::av2_submission::{Av2Entry, Av2SubmissionWriter};
use scenemotion_evaluation::forecast::submission_entry;
use scenemotion_evaluation::official::{av2, womd};
use scenemotion_evaluation::submission::SubmissionWriter;
use scenemotion_formats::Dataset;

use crate::shared::evaluation::{GroundTruth, Metadata, ModelChoice, report_timing, run_with_progress};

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
    check_flags(files.dataset(), &args.out, args.joint, args.multi_agent, &args.metadata)?;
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

/// Refuses what one dataset's submission takes and the other's would ignore, and an output
/// file the challenge does not take, before any work.
pub fn check_flags(
    dataset: Dataset,
    out: &std::path::Path,
    joint: bool,
    multi_agent: bool,
    metadata: &Metadata,
) -> anyhow::Result<()> {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    match dataset {
        Dataset::Av2 => {
            anyhow::ensure!(
                !joint,
                "--joint is WOMD's interaction challenge: for AV2's multi-agent challenge give --multi-agent"
            );
            metadata.refuse_on_av2()?;
            anyhow::ensure!(
                name.ends_with(".parquet"),
                "--out {}: an AV2 submission is a parquet file (F.parquet)",
                out.display()
            );
        }
        Dataset::Womd => {
            anyhow::ensure!(
                !multi_agent,
                "--multi-agent is AV2's challenge: for WOMD's interaction challenge give --joint"
            );
            anyhow::ensure!(
                name.ends_with(".tar.gz") || name.ends_with(".bin"),
                "--out {}: a WOMD submission is F.tar.gz (the shards the challenge site takes) or F.bin (one serialized MotionChallengeSubmission)",
                out.display()
            );
        }
    }
    Ok(())
}
