//! `scenemotion metrics`, `submit`, `eval`, `interactions` and `render`: thin over
//! `scenemotion_evaluation`, which streams the split (memory does not grow with it).

use std::path::{Path, PathBuf};

use anyhow::Context;
use scenemotion_evaluation::av2_submission::{Av2Entry, Av2SubmissionWriter, read_av2_submission};
use scenemotion_evaluation::forecast::submission_entry;
use scenemotion_evaluation::per_scenario::PerScenarioWriter;
use scenemotion_evaluation::source::Truth;
use scenemotion_evaluation::submission::{DEFAULT_SHARD_BYTES, SubmissionFiles, SubmissionWriter, check_entry};
use scenemotion_evaluation::{EvalError, Forecaster, Model, Options, ScenarioFiles, Scored, Timing};
use scenemotion_formats::Dataset;
use scenemotion_formats::submission::Submission;
use scenemotion_metrics::av2::{Av2Accumulator, Av2Report, Av2Truth};
use scenemotion_metrics::interactions::{AgentForecast, SceneInteractions, analyse_scene, table};
use scenemotion_metrics::submission::{missing_scenario, scenario_groups};
use scenemotion_metrics::{Accumulator, Report};
use scenemotion_model::predict::ScenePrediction;

use super::model_bench::peak_rss;
use super::progress;
use crate::inputs::{Source, sources};

#[derive(clap::Args)]
pub struct MetricsArgs {
    /// Submission files: serialized MotionChallengeSubmission (`.bin`; shards are merged) or
    /// the `.tar.gz` of shards that `submit` writes for the challenge site.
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
        let files = if let [single] = self.data.as_slice()
            && single.ends_with(".arrow")
        {
            ScenarioFiles::from_index(&scenemotion_formats::index::read_index(Path::new(single))?)?
        } else {
            let (mut shards, mut folders) = (Vec::new(), Vec::new());
            for source in sources(&self.data)? {
                match source {
                    Source::Shard(p) => shards.push(p),
                    Source::Av2Scenario(p) => folders.push(p),
                }
            }
            match (shards.is_empty(), folders.is_empty()) {
                (false, false) => anyhow::bail!("{:?} mixes WOMD shards and AV2 scenario folders", self.data),
                (true, false) => ScenarioFiles::from_av2_folders(&folders),
                _ => ScenarioFiles::from_shards(&shards)?,
            }
        };
        anyhow::ensure!(!files.is_empty(), "no scenarios in {:?}", self.data);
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
    #[arg(long, default_value = "")]
    affiliation: String,
    #[arg(long, default_value = "written by scenemotion submit")]
    description: String,
    #[arg(long, default_value = "")]
    method_link: String,
    #[arg(long)]
    uses_lidar_data: bool,
    #[arg(long)]
    uses_camera_data: bool,
    #[arg(long)]
    uses_public_model_pretraining: bool,
    /// A public model the method builds on (repeat for several).
    #[arg(long = "public-model-names", value_name = "NAME")]
    public_model_names: Vec<String>,
    /// Largest shard of a `.tar.gz` submission, in MB (entries are never split).
    #[arg(long, default_value_t = DEFAULT_SHARD_BYTES >> 20)]
    shard_megabytes: u64,
}

impl Metadata {
    fn submission(&self, choice: &Forecaster, joint: bool) -> Submission {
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

#[derive(clap::Args)]
pub struct SubmitArgs {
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

#[derive(clap::Args)]
pub struct EvalArgs {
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
    #[arg(long)]
    json: bool,
    /// Also write per-object results (see `metrics --per-scenario`).
    #[arg(long, value_name = "F.arrow")]
    per_scenario: Option<PathBuf>,
    #[command(flatten)]
    metadata: Metadata,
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
    #[arg(long, default_value_t = 8)]
    batch_scenes: usize,
    /// `cpu` or `wgpu`.
    #[arg(long, default_value = "cpu")]
    backend: String,
}

impl ModelChoice {
    fn forecaster(&self) -> anyhow::Result<Forecaster> {
        match (&self.checkpoint, self.model.as_deref()) {
            (Some(checkpoint), _) => Ok(Forecaster::Model(Box::new(load(checkpoint, &self.backend)?))),
            (None, Some("constant-velocity")) => Ok(Forecaster::ConstantVelocity),
            (None, other) => anyhow::bail!("unknown model {other:?}: give --checkpoint or --model constant-velocity"),
        }
    }

    fn options(&self) -> Options {
        Options { batch_scenes: self.batch_scenes.max(1), keep_scenarios: false }
    }
}

/// The model of a checkpoint on a backend's device.
pub fn load(checkpoint: &Path, backend: &str) -> anyhow::Result<Model> {
    let device = crate::backend::device_for(backend, 0)?;
    Model::load(checkpoint, device).with_context(|| format!("loading checkpoint {}", checkpoint.display()))
}

/// Runs the pipeline with a progress bar.
fn run(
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

fn report_timing(timing: &Timing, forecaster: &Forecaster) {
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

fn print(report: &Report, json: bool) -> anyhow::Result<()> {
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

/// Metrics and per-object results, fed scenario by scenario.
struct Scoring {
    metrics: Accumulator,
    per_scenario: Option<PerScenarioWriter>,
    ignored: usize,
}

impl Scoring {
    fn new(per_scenario: Option<&Path>) -> anyhow::Result<Self> {
        let per_scenario = per_scenario.map(PerScenarioWriter::create).transpose()?;
        Ok(Scoring { metrics: Accumulator::new(), per_scenario, ignored: 0 })
    }

    fn add(
        &mut self,
        truth: &scenemotion_metrics::ScenarioTruth,
        groups: &[scenemotion_metrics::GroupPrediction],
    ) -> Result<(), EvalError> {
        let results = self.metrics.add(truth, groups);
        if let Some(w) = &mut self.per_scenario {
            w.add(truth, &results)?;
        }
        Ok(())
    }

    fn finish(self) -> anyhow::Result<Report> {
        if self.ignored > 0 {
            tracing::info!(ignored = self.ignored, "predictions of tracks that are not to be predicted were left out");
        }
        if let Some(w) = self.per_scenario {
            w.finish()?;
        }
        Ok(self.metrics.report())
    }
}

fn womd(truth: &Truth) -> &scenemotion_metrics::ScenarioTruth {
    match truth {
        Truth::Womd(t) => t,
        Truth::Av2(_) => unreachable!("the split's dataset decides the path"),
    }
}

fn av2(truth: &Truth) -> &Av2Truth {
    match truth {
        Truth::Av2(t) => t,
        Truth::Womd(_) => unreachable!("the split's dataset decides the path"),
    }
}

fn print_av2(report: &Av2Report, json: bool) -> anyhow::Result<()> {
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

pub fn metrics(args: MetricsArgs) -> anyhow::Result<()> {
    let files = args.data.files()?;
    if files.dataset() == Dataset::Av2 {
        return metrics_av2(args, files);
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
fn metrics_av2(args: MetricsArgs, files: ScenarioFiles) -> anyhow::Result<()> {
    let [file] = args.submission.as_slice() else { anyhow::bail!("an AV2 submission is one parquet file") };
    anyhow::ensure!(args.per_scenario.is_none(), "--per-scenario is for WOMD submissions");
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

pub fn submit(args: SubmitArgs) -> anyhow::Result<()> {
    let files = args.data.files()?;
    let forecaster = args.model.forecaster()?;
    if files.dataset() == Dataset::Av2 {
        let mut writer = Av2SubmissionWriter::create(&args.out)?;
        let multi = args.multi_agent;
        let timing = run(files, &forecaster, args.model.options(), "predicting", &mut |s| {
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
    let timing = run(files, &forecaster, args.model.options(), "predicting", &mut |s| {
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

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let files = args.data.files()?;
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
    let timing = run(files, &forecaster, args.model.options(), "evaluating", &mut |s| {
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

/// AV2: single-agent metrics of the focal track's own modes and multi-agent metrics of the
/// worlds, in one pass; the submission kept (if asked) is the one or the other.
fn eval_av2(
    files: ScenarioFiles,
    forecaster: &Forecaster,
    options: Options,
    out: Option<&Path>,
    multi_agent: bool,
) -> anyhow::Result<(Av2Report, Timing)> {
    let mut writer = out.map(Av2SubmissionWriter::create).transpose()?;
    let (mut single, mut worlds) = (Av2Accumulator::new(), Av2Accumulator::new());
    let timing = run(files, forecaster, options, "evaluating", &mut |s| {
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
    run(data.files()?, &forecaster, options, "evaluating", &mut |s| {
        let truth = womd(&s.truth);
        let entry = submission_entry(&truth.scenario_id, s.tracks, false);
        let groups = check_entry(&entry, s.index, truth)?;
        scoring.add(truth, &groups)
    })?;
    scoring.finish()
}

/// The AV2 metrics of a checkpoint, or of constant velocity without one, on a split.
pub fn av2_metrics(checkpoint: Option<&Path>, data: &GroundTruth) -> anyhow::Result<Av2Report> {
    let forecaster = forecaster_of(checkpoint)?;
    Ok(eval_av2(data.files()?, &forecaster, Options { batch_scenes: 8, keep_scenarios: false }, None, false)?.0)
}

fn forecaster_of(checkpoint: Option<&Path>) -> anyhow::Result<Forecaster> {
    Ok(match checkpoint {
        Some(c) => Forecaster::Model(Box::new(load(c, "cpu")?)),
        None => Forecaster::ConstantVelocity,
    })
}

#[derive(clap::Args)]
pub struct InteractionsArgs {
    /// A checkpoint folder written by `scenemotion train`.
    #[arg(long)]
    checkpoint: PathBuf,
    #[command(flatten)]
    data: GroundTruth,
    /// Seed of the random mode reassignment.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 8)]
    batch_scenes: usize,
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// The table and, per scene, the agent pairs that cluster, as JSON.
    #[arg(long)]
    json: bool,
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

pub fn interactions(args: InteractionsArgs) -> anyhow::Result<()> {
    let forecaster = Forecaster::Model(Box::new(load(&args.checkpoint, &args.backend)?));
    let options = Options { batch_scenes: args.batch_scenes.max(1), keep_scenarios: false };
    let mut scenes: Vec<SceneInteractions> = Vec::new();
    let timing = run(args.data.files()?, &forecaster, options, "clustering", &mut |s| {
        let scene = s.scene.expect("a model forecasts every focal agent");
        let mut rng = scenemotion_rng::Rng::for_item(args.seed, s.index as u64);
        scenes.push(analyse_scene(&scene.scenario_id, &agent_forecasts(&scene), &mut |n| rng.int(0, n - 1)));
        Ok(())
    })?;
    report_timing(&timing, &forecaster);
    let t = table(&scenes);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "table": t, "scenes": scenes }))?);
        return Ok(());
    }
    println!(
        "agents with clustered waypoints ({} agents in {} scenes; DBSCAN eps 2.5 m, min 2):",
        t.agents,
        scenes.len()
    );
    for (name, value) in [
        ("all modes merged", t.all_modes_merged),
        ("top-1 mode", t.top_1),
        ("top-3 modes", t.top_3),
        ("top-6 modes", t.top_6),
        ("avg within modes", t.avg_within_modes),
        ("avg random mode per trajectory", t.avg_random_mode_per_trajectory),
    ] {
        println!("  {name:<32} {value:>6.2} %");
    }
    for s in scenes.iter().filter(|s| !s.pairs.is_empty()) {
        println!("  scenario {}: {:?}", s.scenario_id, s.pairs);
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct RenderArgs {
    /// A checkpoint folder written by `scenemotion train`.
    #[arg(long)]
    checkpoint: PathBuf,
    #[command(flatten)]
    data: GroundTruth,
    /// Folder for the pictures (`<scenario id>.png`).
    #[arg(long)]
    out: PathBuf,
    /// Draw at most this many scenes (0: all).
    #[arg(long, default_value_t = 0)]
    scenes: usize,
    /// Pixels per side.
    #[arg(long, default_value_t = 1024)]
    size: u32,
    #[arg(long, default_value = "cpu")]
    backend: String,
}

pub fn render(args: RenderArgs) -> anyhow::Result<()> {
    let mut files = args.data.files()?;
    if args.scenes > 0 {
        files.truncate(args.scenes);
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let forecaster = Forecaster::Model(Box::new(load(&args.checkpoint, &args.backend)?));
    let options = Options { batch_scenes: 8, keep_scenarios: true };
    let mut drawn = 0;
    run(files, &forecaster, options, "drawing", &mut |s| {
        let (scene, scenario) = (s.scene.expect("a model forecast"), s.scenario.expect("scenarios are kept"));
        let agents = agent_forecasts(&scene);
        let forecasts: Vec<scenemotion_render::Forecast> = agents
            .iter()
            .map(|a| scenemotion_render::Forecast {
                track_id: a.track_id,
                modes: a.modes.iter().map(|(_, score, p)| (*score, p.clone())).collect(),
            })
            .collect();
        let clustered = scenemotion_metrics::interactions::clustered_waypoints(&agents);
        let path = args.out.join(format!("{}.png", scenario.scenario_id));
        let picture = scenemotion_render::Picture {
            scenario: &scenario,
            forecasts: &forecasts,
            clustered: &clustered,
            size: args.size,
        };
        scenemotion_render::write_png(&picture, &path)
            .map_err(|e| EvalError::Input(format!("{}: {e}", path.display())))?;
        drawn += 1;
        Ok(())
    })?;
    println!("wrote {drawn} pictures to {}", args.out.display());
    Ok(())
}
