//! The evaluation commands' common ground (`metrics`, `submit`, `eval`, `interactions`,
//! `render`, and `smoke`'s scores): the ground-truth and model flags, the streaming pipeline with
//! a progress bar, scoring and the reports, over `scenemotion_evaluation` (memory does not grow
//! with the split).

use std::path::{Path, PathBuf};

use scenemotion_evaluation::av2_submission::{Av2Entry, Av2SubmissionWriter};
use scenemotion_evaluation::forecast::submission_entry;
use scenemotion_evaluation::official::{Scoring, av2, womd};
use scenemotion_evaluation::submission::{DEFAULT_SHARD_BYTES, check_entry};
use scenemotion_evaluation::{EvalError, Forecaster, Options, ScenarioFiles, Scored, Timing};
use scenemotion_formats::Dataset;
use scenemotion_formats::submission::Submission;
use scenemotion_metrics::Report;
use scenemotion_metrics::av2::{Av2Accumulator, Av2Report};
use scenemotion_metrics::interactions::AgentForecast;
use scenemotion_model::Compute;
use scenemotion_model::network::predict::ScenePrediction;
use scenemotion_model::ops::attention::GpuTiles;
use scenemotion_model::precision::Precision;

use super::device::load_checkpoint;
use super::memory::peak_rss;
use super::numbers;
use super::progress;

#[derive(clap::Args, Clone)]
pub struct GroundTruth {
    /// The ground-truth scenarios: a dataset index (`.arrow`), WOMD TFRecord shards, or AV2
    /// scenario folders (a split folder such as `val/`); files, folders or globs.
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<String>,
    /// `womd` or `av2`: which challenge; checked against the data (default: what the data is).
    #[arg(long)]
    pub dataset: Option<String>,
}

impl GroundTruth {
    /// Where the scenarios are; a shard's records are located by their headers only.
    pub fn files(&self) -> anyhow::Result<ScenarioFiles> {
        let files = ScenarioFiles::from_inputs(&self.data)?;
        let found = match files.dataset() {
            Dataset::Womd => "womd",
            Dataset::Av2 => "av2",
        };
        if let Some(asked) = &self.dataset {
            anyhow::ensure!(asked == found, "--dataset {asked}, but {:?} holds {found} scenarios", self.data);
        }
        Ok(files)
    }
}

/// What a submission says of its method (the challenge's metadata fields).
#[derive(clap::Args, Clone)]
pub struct Metadata {
    /// The account on the challenge site (`account_name`).
    #[arg(long, default_value = "")]
    account_name: String,
    /// `unique_method_name`; default: `SceneMotion`, or `constant-velocity` for the baseline.
    #[arg(long)]
    method_name: Option<String>,
    /// An author (repeat for several).
    #[arg(long = "authors", value_name = "NAME")]
    authors: Vec<String>,
    /// The authors' affiliation (`affiliation`).
    #[arg(long, default_value = "")]
    affiliation: String,
    /// A sentence on the method (`description`).
    #[arg(long, default_value = "written by scenemotion submit")]
    description: String,
    /// A link to the method's paper or code (`method_link`).
    #[arg(long, default_value = "")]
    method_link: String,
    /// The method reads the lidar data (`uses_lidar_data`).
    #[arg(long)]
    uses_lidar_data: bool,
    /// The method reads the camera data (`uses_camera_data`).
    #[arg(long)]
    uses_camera_data: bool,
    /// The method starts from a public pretrained model (`uses_public_model_pretraining`).
    #[arg(long)]
    uses_public_model_pretraining: bool,
    /// A public model the method builds on (repeat for several).
    #[arg(long = "public-model-names", value_name = "NAME")]
    public_model_names: Vec<String>,
    /// Largest shard of a `.tar.gz` submission, in MB (entries are never split).
    #[arg(long, default_value_t = DEFAULT_SHARD_BYTES >> 20, value_parser = numbers::count::<u64>)]
    pub shard_megabytes: u64,
}

impl Metadata {
    /// The flags given a value of their own: WOMD's submission metadata, which an AV2
    /// submission has no place for.
    pub fn given(&self) -> Vec<&'static str> {
        let defaults = [
            ("--account-name", self.account_name.is_empty()),
            ("--method-name", self.method_name.is_none()),
            ("--authors", self.authors.is_empty()),
            ("--affiliation", self.affiliation.is_empty()),
            ("--description", self.description == "written by scenemotion submit"),
            ("--method-link", self.method_link.is_empty()),
            ("--uses-lidar-data", !self.uses_lidar_data),
            ("--uses-camera-data", !self.uses_camera_data),
            ("--uses-public-model-pretraining", !self.uses_public_model_pretraining),
            ("--public-model-names", self.public_model_names.is_empty()),
            ("--shard-megabytes", self.shard_megabytes == DEFAULT_SHARD_BYTES >> 20),
        ];
        defaults.into_iter().filter(|(_, default)| !default).map(|(flag, _)| flag).collect()
    }

    /// Refuses, naming them, WOMD's metadata flags on an AV2 submission: they would be ignored.
    pub fn refuse_on_av2(&self) -> anyhow::Result<()> {
        let given = self.given();
        anyhow::ensure!(
            given.is_empty(),
            "{} {} WOMD submission metadata: an AV2 submission (parquet) has no place for {}",
            given.join(", "),
            if given.len() == 1 { "is" } else { "are" },
            if given.len() == 1 { "it" } else { "them" }
        );
        Ok(())
    }

    pub fn submission(&self, choice: &Forecaster, joint: bool) -> Submission {
        let (name, parameters) = match choice {
            Forecaster::Model(m) => ("SceneMotion", burn::module::Module::num_params(&m.model)),
            Forecaster::ConstantVelocity => ("constant-velocity", 0),
        };
        Submission {
            submission_type: if joint { 2 } else { 1 },
            account_name: self.account_name.clone(),
            unique_method_name: self.method_name.clone().unwrap_or_else(|| name.into()),
            authors: self.authors.clone(),
            affiliation: self.affiliation.clone(),
            description: self.description.clone(),
            method_link: self.method_link.clone(),
            uses_lidar_data: self.uses_lidar_data,
            uses_camera_data: self.uses_camera_data,
            uses_public_model_pretraining: self.uses_public_model_pretraining,
            num_model_parameters: parameters.to_string(),
            public_model_names: self.public_model_names.clone(),
            scenarios: Vec::new(),
        }
    }
}

#[derive(clap::Args, Clone)]
pub struct ModelChoice {
    /// A checkpoint folder written by `scenemotion train`.
    #[arg(long, required_unless_present = "model", conflicts_with = "model")]
    checkpoint: Option<PathBuf>,
    /// A built-in baseline instead of a checkpoint: `constant-velocity`.
    #[arg(long)]
    model: Option<String>,
    /// Scenes per forward pass.
    #[arg(long, default_value_t = 8, value_parser = numbers::count::<usize>)]
    batch_scenes: usize,
    /// `cpu` or `wgpu`.
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// `f32`, or `f16-mixed` (matrix products and attention in f16, the rest in f32; wgpu only).
    #[arg(long, default_value_t = Precision::F32)]
    precision: Precision,
}

impl ModelChoice {
    pub fn forecaster(&self) -> anyhow::Result<Forecaster> {
        let compute = crate::shared::device::compute_for(&self.backend, self.precision, GpuTiles::DEFAULT)?;
        match (&self.checkpoint, self.model.as_deref()) {
            (Some(checkpoint), _) => {
                Ok(Forecaster::Model(Box::new(load_checkpoint(checkpoint, &self.backend, compute)?)))
            }
            (None, Some("constant-velocity")) => Ok(Forecaster::ConstantVelocity),
            (None, Some(other)) => {
                anyhow::bail!("unknown model `{other}`: give --checkpoint DIR or --model constant-velocity")
            }
            (None, None) => anyhow::bail!("give --checkpoint DIR or --model constant-velocity"),
        }
    }

    pub fn options(&self) -> Options {
        Options { batch_scenes: self.batch_scenes, keep_scenarios: false }
    }
}

/// Runs the pipeline with a progress bar.
pub fn run_with_progress(
    files: ScenarioFiles,
    forecaster: &Forecaster,
    options: Options,
    what: &str,
    consume: &mut dyn FnMut(Scored) -> Result<(), EvalError>,
) -> anyhow::Result<Timing> {
    let bar = progress(files.len() as u64, what);
    let timing = scenemotion_evaluation::run(files, forecaster, options, &mut |scored| {
        consume(scored)?;
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    Ok(timing)
}

pub fn report_timing(timing: &Timing, forecaster: &Forecaster) {
    let memory = peak_rss().map(|b| format!(", peak resident memory {:.0} MB", b as f64 / 1e6)).unwrap_or_default();
    let model = match forecaster {
        Forecaster::Model(_) => format!(", {:.0} % of the time outside the model", 100.0 * timing.outside_model()),
        Forecaster::ConstantVelocity => String::new(),
    };
    eprintln!(
        "{} scenes in {:.2} s ({:.1} scenes/s{model}{memory})",
        timing.scenes,
        timing.elapsed.as_secs_f64(),
        timing.scenes_per_second()
    );
}

pub fn print(report: &Report, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
        return Ok(());
    }
    println!(
        "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "breakdown", "soft mAP", "mAP", "minADE", "minFDE", "MR", "OR"
    );
    let mut names: Vec<&String> = report.keys().filter(|k| *k != "ALL").collect();
    names.push(report.keys().find(|k| *k == "ALL").expect("always there"));
    for name in names {
        let m = &report[name];
        println!(
            "{name:<22} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4}",
            m.soft_mean_average_precision, m.mean_average_precision, m.min_ade, m.min_fde, m.miss_rate, m.overlap_rate
        );
    }
    Ok(())
}

pub fn print_av2(report: &Av2Report, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
        return Ok(());
    }
    println!("{} scenarios", report.scenarios);
    println!("{:<14} {:>9} {:>9} {:>9} {:>13}", "", "minADE", "minFDE", "MR", "brier-minFDE");
    for (name, m) in [("K = 1", report.k1), ("K = 6", report.k6)] {
        println!("{name:<14} {:>9.4} {:>9.4} {:>9.4} {:>13.4}", m.min_ade, m.min_fde, m.miss_rate, m.brier_min_fde);
    }
    if let Some(m) = report.multi_agent {
        println!(
            "{:<14} {:>9.4} {:>9.4} {:>9.4} {:>13.4}  (worlds: average minADE, minFDE, actor MR, brier-minFDE)",
            "multi-agent", m.avg_min_ade, m.avg_min_fde, m.actor_miss_rate, m.avg_brier_min_fde
        );
    }
    Ok(())
}

/// AV2: single-agent metrics of the focal track's own modes and multi-agent metrics of the
/// worlds, in one pass; the submission kept (if asked) is the one or the other.
pub fn eval_av2(
    files: ScenarioFiles,
    forecaster: &Forecaster,
    options: Options,
    out: Option<&Path>,
    multi_agent: bool,
) -> anyhow::Result<(Av2Report, Timing)> {
    let mut writer = out.map(Av2SubmissionWriter::create).transpose()?;
    let (mut single, mut worlds) = (Av2Accumulator::new(), Av2Accumulator::new());
    let timing = run_with_progress(files, forecaster, options, "evaluating", &mut |s| {
        let truth = av2(&s.truth);
        let focal = Av2Entry::single(truth, &s.tracks)?;
        let world = Av2Entry::worlds(truth, &s.tracks)?;
        focal.score(truth, &mut single, false)?;
        world.score(truth, &mut worlds, true)?;
        if let Some(w) = &mut writer {
            w.add(if multi_agent { &world } else { &focal }, truth)?;
        }
        Ok(())
    })?;
    if let Some(w) = writer {
        w.finish()?;
    }
    Ok((Av2Report { multi_agent: worlds.report().multi_agent, ..single.report() }, timing))
}

/// Waymo's metrics (marginal) of a checkpoint, or of constant velocity without one, on a split.
pub fn waymo_metrics(checkpoint: Option<&Path>, data: &GroundTruth) -> anyhow::Result<Report> {
    let forecaster = forecaster_of(checkpoint)?;
    let mut scoring = Scoring::new(None)?;
    let options = Options { batch_scenes: 8, keep_scenarios: false };
    run_with_progress(data.files()?, &forecaster, options, "evaluating", &mut |s| {
        let truth = womd(&s.truth);
        let entry = submission_entry(&truth.scenario_id, s.tracks, false);
        let groups = check_entry(&entry, s.index, truth)?;
        scoring.add(truth, &groups)
    })?;
    Ok(scoring.finish()?)
}

/// The AV2 metrics of a checkpoint, or of constant velocity without one, on a split.
pub fn av2_metrics(checkpoint: Option<&Path>, data: &GroundTruth) -> anyhow::Result<Av2Report> {
    let forecaster = forecaster_of(checkpoint)?;
    Ok(eval_av2(data.files()?, &forecaster, Options { batch_scenes: 8, keep_scenarios: false }, None, false)?.0)
}

fn forecaster_of(checkpoint: Option<&Path>) -> anyhow::Result<Forecaster> {
    Ok(match checkpoint {
        Some(c) => Forecaster::Model(Box::new(load_checkpoint(c, "cpu", Compute::default())?)),
        None => Forecaster::ConstantVelocity,
    })
}

/// The forecasts of a scene as the interaction analysis takes them.
pub fn agent_forecasts(scene: &ScenePrediction) -> Vec<AgentForecast> {
    scene
        .agents
        .iter()
        .filter(|a| !a.modes.is_empty())
        .map(|a| AgentForecast {
            track_id: a.track_id,
            modes: a.modes.iter().map(|m| (m.scene_mode, m.score, m.positions.clone())).collect(),
        })
        .collect()
}
