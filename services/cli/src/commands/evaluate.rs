//! `scenemotion metrics`, `submit` and `eval`: Waymo's motion metrics on a submission, a
//! submission written from a checkpoint (or the constant-velocity baseline), and both at once.

use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::prelude::Device;
use scenemotion_formats::Scenario;
use scenemotion_formats::submission::{
    JointTrajectory, ObjectPrediction, ScenarioPredictions, ScoredTrajectory, Submission, Trajectory,
    decode_submission, encode_submission,
};
use scenemotion_metrics::interactions::{AgentForecast, SceneInteractions, analyse_scene, table};
use scenemotion_metrics::{PREDICTION_STEPS, Report, evaluate, track_step};
use scenemotion_model::SceneMotion;
use scenemotion_model::predict::ScenePrediction;
use scenemotion_samples::{AlignedBytes, BatchRef, Dims, Layout, MemoryScenes, Ranking, collate};
use scenemotion_training::{Checkpoint, TrainConfig};

use super::progress;
use crate::inputs::open_scenarios;

#[derive(clap::Args)]
pub struct MetricsArgs {
    /// Submission files (serialized MotionChallengeSubmission; shards are merged).
    #[arg(long, num_args = 1.., required = true)]
    submission: Vec<PathBuf>,
    #[command(flatten)]
    data: GroundTruth,
    /// One JSON object with an entry per breakdown instead of the table.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args, Clone)]
pub struct GroundTruth {
    /// The ground-truth scenarios: a dataset index (`.arrow`) or TFRecord shards.
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<String>,
}

#[derive(clap::Args)]
pub struct SubmitArgs {
    #[command(flatten)]
    model: ModelChoice,
    #[command(flatten)]
    data: GroundTruth,
    /// The submission file to write.
    #[arg(long)]
    out: PathBuf,
    /// Joint predictions of the tracks to predict (the interaction challenge).
    #[arg(long)]
    joint: bool,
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
    /// Also keep the submission here.
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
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

pub fn read_scenarios(data: &GroundTruth) -> anyhow::Result<Vec<Scenario>> {
    let mut indexed = open_scenarios(&data.data, false)?;
    (0..indexed.len()).map(|i| Ok(indexed.read(i)?)).collect()
}

fn read_submission(files: &[PathBuf]) -> anyhow::Result<Submission> {
    let mut merged = Submission::default();
    for file in files {
        let bytes = std::fs::read(file).with_context(|| format!("reading {}", file.display()))?;
        let s = decode_submission(&bytes).with_context(|| format!("{} is not a valid submission", file.display()))?;
        merged.submission_type = s.submission_type;
        merged.scenarios.extend(s.scenarios);
    }
    Ok(merged)
}

fn metrics_of(submission: &Submission, scenarios: &[Scenario]) -> anyhow::Result<Report> {
    let (groups, ignored) = scenemotion_metrics::submission::groups(submission, scenarios)?;
    if ignored > 0 {
        tracing::info!(ignored, "predictions of tracks that are not to be predicted were left out");
    }
    Ok(evaluate(scenarios, &groups))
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

pub fn metrics(args: MetricsArgs) -> anyhow::Result<()> {
    let scenarios = read_scenarios(&args.data)?;
    let submission = read_submission(&args.submission)?;
    print(&metrics_of(&submission, &scenarios)?, args.json)
}

fn trajectory(points: impl Iterator<Item = [f64; 2]>) -> Trajectory {
    let (center_x, center_y) = points.map(|p| (p[0] as f32, p[1] as f32)).unzip();
    Trajectory { center_x, center_y }
}

/// One trajectory per track to predict: its current position moved on at its current velocity.
fn constant_velocity(s: &Scenario, track: usize) -> Trajectory {
    let now = &s.tracks[track].states[s.current_time_index];
    trajectory((0..PREDICTION_STEPS).map(|p| {
        let dt = (track_step(p) - s.current_time_index) as f64 * 0.1;
        [now.center_x + f64::from(now.velocity_x) * dt, now.center_y + f64::from(now.velocity_y) * dt]
    }))
}

/// Predictions per scenario and track to predict: (track id, modes of (scene mode, score, 16 points)).
type Predicted = Vec<Vec<(i64, Vec<(usize, f32, Trajectory)>)>>;

/// The model of a checkpoint on a device.
pub fn load_model(checkpoint: &Path, backend: &str) -> anyhow::Result<(SceneMotion, TrainConfig, Device)> {
    let checkpoint = Checkpoint::open(checkpoint)?;
    let config = TrainConfig::parse(&checkpoint.config_text()?, &[])?;
    let device: Device = crate::backend::device_for(backend, 0)?;
    let mut model = SceneMotion::new(&config.model, &device);
    scenemotion_model::weights::load_record(&mut model, &checkpoint.model_path())?;
    Ok((model, config, device))
}

/// Scene-wide forecasts of every focal agent (tracks to predict first), in the world frame.
pub fn forecast(
    checkpoint: &Path,
    backend: &str,
    batch_scenes: usize,
    scenarios: &[Scenario],
) -> anyhow::Result<Vec<ScenePrediction>> {
    let (model, config, device) = load_model(checkpoint, backend)?;
    let dims = Dims::WOMD;
    let batch_scenes = batch_scenes.max(1);
    let mut buffer = AlignedBytes::zeroed(Layout::new(dims, batch_scenes).total_bytes);
    let mut source = MemoryScenes { scenarios, dims, ranking: Ranking::Evaluation };
    let bar = progress(scenarios.len() as u64, "predicting");
    let mut out = Vec::with_capacity(scenarios.len());
    let indices: Vec<usize> = (0..scenarios.len()).collect();
    for chunk in indices.chunks(batch_scenes) {
        let picks: Vec<(u64, usize)> = chunk.iter().map(|&i| (i as u64, i)).collect();
        let bytes = Layout::new(dims, picks.len()).total_bytes;
        collate(&mut buffer.as_mut_slice()[..bytes], dims, &mut source, &picks, None, 0, 0)?;
        let batch = BatchRef::parse(&buffer.as_slice()[..bytes])?;
        let x = scenemotion_model::Inputs::from_batch(&batch, &device)?;
        out.extend(scenemotion_model::predict::postprocess(&model.forward(&x, &config.model), &batch)?);
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(out)
}

fn predict_model(choice: &ModelChoice, checkpoint: &Path, scenarios: &[Scenario]) -> anyhow::Result<Predicted> {
    let predictions = forecast(checkpoint, &choice.backend, choice.batch_scenes, scenarios)?;
    let mut out = Vec::with_capacity(scenarios.len());
    for (scene, s) in predictions.iter().zip(scenarios) {
        let mut tracks = Vec::new();
        for required in &s.tracks_to_predict {
            let id = s.tracks[required.track_index].id;
            let agent = scene
                .agents
                .iter()
                .find(|a| a.track_id == id && !a.modes.is_empty())
                .with_context(|| format!("scenario {}: track {id} to predict has no view", s.scenario_id))?;
            // The model's 80 steps are 0.1 s apart; the submission takes every fifth.
            let modes = agent
                .modes
                .iter()
                .map(|m| (m.scene_mode, m.score, trajectory((0..PREDICTION_STEPS).map(|p| m.positions[p * 5 + 4]))))
                .collect();
            tracks.push((id, modes));
        }
        out.push(tracks);
    }
    Ok(out)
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
    let scenarios = read_scenarios(&args.data)?;
    let predictions = forecast(&args.checkpoint, &args.backend, args.batch_scenes, &scenarios)?;
    let scenes: Vec<SceneInteractions> = predictions
        .iter()
        .enumerate()
        .map(|(i, scene)| {
            let mut rng = scenemotion_rng::Rng::for_item(args.seed, i as u64);
            analyse_scene(&scene.scenario_id, &agent_forecasts(scene), &mut |n| rng.int(0, n - 1))
        })
        .collect();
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

fn submission(choice: &ModelChoice, scenarios: &[Scenario], joint: bool) -> anyhow::Result<Submission> {
    let predicted: Predicted = match (&choice.checkpoint, choice.model.as_deref()) {
        (Some(checkpoint), _) => predict_model(choice, checkpoint, scenarios)?,
        (None, Some("constant-velocity")) => scenarios
            .iter()
            .map(|s| {
                s.tracks_to_predict
                    .iter()
                    .map(|r| (s.tracks[r.track_index].id, vec![(0, 1.0, constant_velocity(s, r.track_index))]))
                    .collect()
            })
            .collect(),
        (None, other) => anyhow::bail!("unknown model {other:?}: give --checkpoint or --model constant-velocity"),
    };
    let scenarios = scenarios
        .iter()
        .zip(predicted)
        .map(|(s, tracks)| {
            let mut p = ScenarioPredictions { scenario_id: s.scenario_id.clone(), ..Default::default() };
            if joint {
                // Modes are scene-wide: joint mode k is every agent's mode k, scored by the sum.
                let modes: std::collections::BTreeSet<usize> =
                    tracks.iter().flat_map(|(_, m)| m.iter().map(|(k, _, _)| *k)).collect();
                for k in modes {
                    let mut joint = JointTrajectory::default();
                    for (id, m) in &tracks {
                        if let Some((_, score, t)) = m.iter().find(|(mk, _, _)| *mk == k) {
                            joint.objects.push((*id, t.clone()));
                            joint.confidence += score;
                        }
                    }
                    p.joint.push(joint);
                }
            } else {
                p.single = tracks
                    .into_iter()
                    .map(|(object_id, modes)| ObjectPrediction {
                        object_id,
                        trajectories: modes
                            .into_iter()
                            .map(|(_, confidence, trajectory)| ScoredTrajectory { trajectory, confidence })
                            .collect(),
                    })
                    .collect();
            }
            p
        })
        .collect();
    Ok(Submission {
        submission_type: if joint { 2 } else { 1 },
        unique_method_name: choice.model.clone().unwrap_or_else(|| "SceneMotion".into()),
        description: "written by scenemotion submit".into(),
        scenarios,
        ..Default::default()
    })
}

pub fn submit(args: SubmitArgs) -> anyhow::Result<()> {
    let scenarios = read_scenarios(&args.data)?;
    let s = submission(&args.model, &scenarios, args.joint)?;
    std::fs::write(&args.out, encode_submission(&s)).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {} ({} scenarios)", args.out.display(), s.scenarios.len());
    Ok(())
}

pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let scenarios = read_scenarios(&args.data)?;
    let s = submission(&args.model, &scenarios, args.joint)?;
    if let Some(out) = &args.out {
        std::fs::write(out, encode_submission(&s)).with_context(|| format!("writing {}", out.display()))?;
    }
    print(&metrics_of(&s, &scenarios)?, args.json)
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
    let mut scenarios = read_scenarios(&args.data)?;
    if args.scenes > 0 {
        scenarios.truncate(args.scenes);
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let predictions = forecast(&args.checkpoint, &args.backend, 8, &scenarios)?;
    for (scene, scenario) in predictions.iter().zip(&scenarios) {
        let agents = agent_forecasts(scene);
        let forecasts: Vec<scenemotion_render::Forecast> = agents
            .iter()
            .map(|a| scenemotion_render::Forecast {
                track_id: a.track_id,
                modes: a.modes.iter().map(|(_, score, p)| (*score, p.clone())).collect(),
            })
            .collect();
        let clustered = scenemotion_metrics::interactions::clustered_waypoints(&agents);
        let path = args.out.join(format!("{}.png", scenario.scenario_id));
        let picture =
            scenemotion_render::Picture { scenario, forecasts: &forecasts, clustered: &clustered, size: args.size };
        scenemotion_render::write_png(&picture, &path)?;
    }
    println!("wrote {} pictures to {}", predictions.len(), args.out.display());
    Ok(())
}

/// Waymo's metrics (marginal) of a checkpoint, or of constant velocity without one, on
/// `scenarios`.
pub fn waymo_metrics(checkpoint: Option<&Path>, scenarios: &[Scenario]) -> anyhow::Result<Report> {
    let choice = ModelChoice {
        checkpoint: checkpoint.map(Path::to_path_buf),
        model: checkpoint.is_none().then(|| "constant-velocity".to_string()),
        batch_scenes: 8,
        backend: "cpu".into(),
    };
    metrics_of(&submission(&choice, scenarios, false)?, scenarios)
}
