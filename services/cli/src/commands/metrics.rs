//! `scenemotion metrics`: Waymo's (or AV2's) metrics of a submission, the ground truth streamed
//! past it.

use std::io::Read;
use std::path::{Path, PathBuf};

use scenemotion_evaluation::av2_submission::read_av2_submission;
use scenemotion_evaluation::official::{Scoring, av2, womd};
use scenemotion_evaluation::submission::SubmissionFiles;
use scenemotion_evaluation::{EvalError, ScenarioFiles};
use scenemotion_formats::Dataset;
use scenemotion_metrics::av2::Av2Accumulator;
use scenemotion_metrics::submission::{missing_scenario, scenario_groups};

use crate::shared::evaluation::{GroundTruth, print, print_av2};
use crate::shared::progress;

#[derive(clap::Args)]
pub struct Args {
    /// Submission files: for WOMD serialized MotionChallengeSubmission (`.bin`; shards are
    /// merged) or the `.tar.gz` of shards that `submit` writes for the challenge site; for AV2
    /// the `.parquet` that `submit` writes.
    #[arg(long, num_args = 1.., required = true)]
    submission: Vec<PathBuf>,
    #[command(flatten)]
    data: GroundTruth,
    /// One JSON object with an entry per breakdown instead of the table.
    #[arg(long)]
    json: bool,
    /// Also write per-object results (Arrow IPC): scenario id, object id, type, and minADE,
    /// minFDE and miss at 3, 5 and 8 s.
    #[arg(long, value_name = "F.arrow")]
    per_scenario: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let files = args.data.files()?;
    if files.dataset() == Dataset::Av2 {
        return metrics_av2(args, files);
    }
    for file in &args.submission {
        anyhow::ensure!(
            !is_parquet(file)?,
            "{} is a parquet file, an AV2 submission, but --data holds WOMD scenarios: score it against AV2 scenario folders",
            file.display()
        );
    }
    let mut submission = SubmissionFiles::open(&args.submission)?;
    let mut scoring = Scoring::new(args.per_scenario.as_deref())?;
    let bar = progress(files.len() as u64, "scoring");
    // A scenario the submission lacks is reported after the scan: an entry whose scenario is
    // not in the ground truth (a wrong id, most likely the cause) is the better message.
    let mut missing: Option<String> = None;
    scenemotion_evaluation::pipeline::read_truths(files, &mut |truth| {
        bar.inc(1);
        let truth = womd(&truth);
        let Some((p, entry)) = submission.take(&truth.scenario_id)? else {
            missing.get_or_insert(truth.scenario_id.clone());
            return Ok(());
        };
        let (groups, ignored) = scenario_groups(&p, entry, truth, 0)?;
        scoring.ignored += ignored;
        scoring.add(truth, &groups)
    })?;
    bar.finish_and_clear();
    submission.check_all_used()?;
    if let Some(id) = missing {
        return Err(missing_scenario(&id).into());
    }
    print(&scoring.finish()?, args.json)
}

/// AV2: the submission (one parquet file) held by scenario, the scenarios streamed past it.
fn metrics_av2(args: Args, files: ScenarioFiles) -> anyhow::Result<()> {
    let [file] = args.submission.as_slice() else { anyhow::bail!("an AV2 submission is one parquet file") };
    anyhow::ensure!(args.per_scenario.is_none(), "--per-scenario is for WOMD submissions");
    anyhow::ensure!(
        is_parquet(file)?,
        "{} is not a parquet file, which an AV2 submission is (a WOMD submission is scored against WOMD shards)",
        file.display()
    );
    let mut entries = read_av2_submission(file)?;
    // A submission that predicts more than the focal track anywhere is a multi-agent one: then
    // every scenario must predict every scored track.
    let worlds = entries.values().any(|e| e.tracks.len() > 1);
    let mut acc = Av2Accumulator::new();
    let bar = progress(files.len() as u64, "scoring");
    scenemotion_evaluation::pipeline::read_truths(files, &mut |truth| {
        bar.inc(1);
        let truth = av2(&truth);
        let entry = entries.remove(&truth.scenario_id).ok_or_else(|| {
            EvalError::Input(format!(
                "scenario {}: in the ground truth but not in {}",
                truth.scenario_id,
                file.display()
            ))
        })?;
        entry.score(truth, &mut acc, worlds)
    })?;
    bar.finish_and_clear();
    if let Some(id) = entries.keys().min() {
        anyhow::bail!("scenario {id}: in {} but not in the ground truth", file.display());
    }
    print_av2(&acc.report(), args.json)
}

/// Whether a file starts with parquet's magic bytes, `PAR1`.
fn is_parquet(path: &Path) -> anyhow::Result<bool> {
    let mut magic = [0u8; 4];
    let mut file = std::fs::File::open(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let read = file.read(&mut magic).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(read == 4 && &magic == b"PAR1")
}
