//! What makes the predictions: a checkpoint's model on a device, or the constant-velocity
//! baseline; and their forms for the challenge (16 points at 2 Hz per mode).

use std::path::Path;

use burn::prelude::Device;
use scenemotion_checkpoint::Checkpoint;
use scenemotion_formats::Dataset;
use scenemotion_formats::submission::{
    JointTrajectory, ObjectPrediction, ScenarioPredictions, ScoredTrajectory, Trajectory,
};
use scenemotion_metrics::PREDICTION_STEPS;
use scenemotion_model::network::predict::ScenePrediction;
use scenemotion_model::{Inputs, ModelConfig, SceneMotion};
use scenemotion_samples::{BatchRef, dims_for};

use crate::EvalError;
use crate::source::Truth;

/// A model with the configuration it was trained with, on a device.
pub struct Model {
    pub model: SceneMotion,
    pub config: ModelConfig,
    pub device: Device,
}

impl Model {
    /// The model of a checkpoint folder written by `scenemotion train`.
    pub fn load(checkpoint: &Path, device: Device) -> Result<Self, EvalError> {
        let checkpoint = Checkpoint::open(checkpoint)?;
        checkpoint.verify()?;
        let config = checkpoint.model_config()?;
        let mut model = SceneMotion::new(&config, &device);
        scenemotion_model::weights::load_record(&mut model, &checkpoint.model_path())?;
        Ok(Model { model, config, device })
    }

    /// Refuses scenarios of `dataset` that this model cannot forecast: views of other token
    /// counts than it was built for, or a challenge that scores steps past its last. A model of
    /// a longer horizon (WOMD's 80 steps on Argoverse 2's 60: both at 10 Hz) is scored on the
    /// steps the challenge takes.
    pub fn check_data(&self, dataset: Dataset) -> Result<(), EvalError> {
        self.config.reads(&dims_for(dataset))?;
        let horizon = challenge_steps(dataset).last().map_or(0, |&last| last + 1);
        let name = match dataset {
            Dataset::Womd => "WOMD",
            Dataset::Av2 => "Argoverse 2",
        };
        if self.config.future < horizon {
            return Err(EvalError::Input(format!(
                "the model predicts {} future steps (model.future) but {name}'s challenge scores {horizon}: \
                 forecast the dataset it was trained for",
                self.config.future
            )));
        }
        if self.config.future > horizon {
            tracing::warn!(
                "the model predicts {} future steps (model.future) and {name}'s challenge scores {horizon}: the first {horizon} are scored",
                self.config.future
            );
        }
        Ok(())
    }

    /// Scene-wide forecasts of every focal agent of a batch, in the world frame.
    pub fn forecast(&self, batch: &BatchRef<'_>) -> Result<Vec<ScenePrediction>, EvalError> {
        let x = Inputs::from_batch(batch, &self.device)?;
        Ok(scenemotion_model::network::predict::postprocess(&self.model.forward(&x, &self.config), batch)?)
    }
}

pub enum Forecaster {
    Model(Box<Model>),
    /// One trajectory per track to predict: its current position moved on at its current velocity.
    ConstantVelocity,
}

/// A track's modes at its challenge's points (WOMD: 16 at 2 Hz; AV2: 60 at 10 Hz):
/// (scene-wide mode, score, positions).
pub type TrackModes = Vec<(usize, f32, Vec<[f64; 2]>)>;

/// The challenge's points of a dataset: which of the model's steps, and the time of each.
fn challenge_steps(dataset: Dataset) -> Vec<usize> {
    match dataset {
        // Every fifth of the 80 steps: 0.5 s, 1 s, ... 8 s.
        Dataset::Womd => (0..PREDICTION_STEPS).map(|p| p * 5 + 4).collect(),
        Dataset::Av2 => (0..scenemotion_metrics::av2::FUTURE_STEPS).collect(),
    }
}

fn dataset_of(truth: &Truth) -> Dataset {
    match truth {
        Truth::Womd(_) => Dataset::Womd,
        Truth::Av2(_) => Dataset::Av2,
    }
}

/// The constant-velocity baseline's prediction of every track to predict.
pub fn constant_velocity(truth: &Truth) -> Vec<(i64, TrackModes)> {
    let steps = challenge_steps(dataset_of(truth));
    truth
        .to_predict()
        .into_iter()
        .map(|(id, now)| {
            let points = steps
                .iter()
                .map(|&k| {
                    let dt = (k + 1) as f64 * 0.1;
                    [now.center_x + f64::from(now.velocity_x) * dt, now.center_y + f64::from(now.velocity_y) * dt]
                })
                .collect();
            (id, vec![(0, 1.0, points)])
        })
        .collect()
}

/// The model's modes of every track to predict, at the challenge's points.
pub fn tracks_to_predict(scene: &ScenePrediction, truth: &Truth) -> Result<Vec<(i64, TrackModes)>, EvalError> {
    let steps = challenge_steps(dataset_of(truth));
    truth
        .to_predict()
        .into_iter()
        .map(|(id, _)| {
            let agent =
                scene.agents.iter().find(|a| a.track_id == id && !a.modes.is_empty()).ok_or_else(|| {
                    EvalError::Unpredicted { scenario_id: truth.scenario_id().to_owned(), track_id: id }
                })?;
            let modes = agent
                .modes
                .iter()
                .map(|m| (m.scene_mode, m.score, steps.iter().map(|&k| m.positions[k]).collect()))
                .collect();
            Ok((id, modes))
        })
        .collect()
}

fn trajectory(points: &[[f64; 2]]) -> Trajectory {
    let (center_x, center_y) = points.iter().map(|p| (p[0] as f32, p[1] as f32)).unzip();
    Trajectory { center_x, center_y }
}

/// A scenario's submission entry: per object its scored trajectories (motion), or (`joint`)
/// one joint prediction per scene-wide mode k, of every track's mode k, whose confidence is
/// the mean of their scores (in [0, 1] as the interaction challenge expects; with two tracks
/// to predict a scenario, as in WOMD's interactive split, it ranks the modes as the sum does).
pub fn submission_entry(scenario_id: &str, tracks: Vec<(i64, TrackModes)>, joint: bool) -> ScenarioPredictions {
    let mut p = ScenarioPredictions { scenario_id: scenario_id.to_owned(), ..Default::default() };
    if joint {
        let modes: std::collections::BTreeSet<usize> =
            tracks.iter().flat_map(|(_, m)| m.iter().map(|(k, _, _)| *k)).collect();
        for k in modes {
            let mut joint = JointTrajectory::default();
            for (id, m) in &tracks {
                if let Some((_, score, t)) = m.iter().find(|(mk, _, _)| *mk == k) {
                    joint.objects.push((*id, trajectory(t)));
                    joint.confidence += score;
                }
            }
            joint.confidence /= joint.objects.len().max(1) as f32;
            p.joint.push(joint);
        }
    } else {
        p.single = tracks
            .into_iter()
            .map(|(object_id, modes)| ObjectPrediction {
                object_id,
                trajectories: modes
                    .into_iter()
                    .map(|(_, confidence, points)| ScoredTrajectory { trajectory: trajectory(&points), confidence })
                    .collect(),
            })
            .collect();
    }
    p
}
