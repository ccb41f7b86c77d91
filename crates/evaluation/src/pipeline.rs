//! The evaluation loop: a reader thread prepares chunk after chunk (see `source`) while this
//! thread forecasts the one before and hands each scenario to the consumer, in order.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use scenemotion_formats::Scenario;
use scenemotion_model::network::predict::ScenePrediction;
use scenemotion_samples::BatchRef;

use crate::EvalError;
use crate::forecast::{Forecaster, TrackModes, constant_velocity, tracks_to_predict};
use crate::source::{Chunk, ChunkReader, ScenarioFiles, Truth};

/// One scenario's forecasts, as the consumer gets it.
pub struct Scored {
    /// Position in the split.
    pub index: usize,
    pub truth: Truth,
    /// Every track to predict with its modes at the challenge's points.
    pub tracks: Vec<(i64, TrackModes)>,
    /// Every focal agent's forecast at 10 Hz (a model only).
    pub scene: Option<ScenePrediction>,
    /// The whole scenario, where the reader was asked to keep it.
    pub scenario: Option<Scenario>,
}

/// Where the time of a run went.
#[derive(Clone, Copy, Debug, Default)]
pub struct Timing {
    pub scenes: usize,
    pub elapsed: Duration,
    /// Forward passes and post-processing.
    pub model: Duration,
    /// Waiting for the reader (reading, decoding and building views that did not overlap).
    pub waiting: Duration,
}

impl Timing {
    pub fn scenes_per_second(&self) -> f64 {
        self.scenes as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }

    /// The share of the run spent outside the model.
    pub fn outside_model(&self) -> f64 {
        1.0 - self.model.as_secs_f64() / self.elapsed.as_secs_f64().max(1e-9)
    }
}

/// How a run reads its split.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Scenes per forward pass (the constant-velocity baseline reads 64 at a time).
    pub batch_scenes: usize,
    /// Hand each whole scenario to the consumer too (to draw it).
    pub keep_scenarios: bool,
}

/// Scenarios a chunk holds where no model batches them.
const BASELINE_CHUNK: usize = 64;

/// Runs `forecaster` over every scenario of `files`, giving `consume` each scenario in the
/// split's order. The first error (reading, forecasting or consuming) stops the run.
pub fn run(
    files: ScenarioFiles,
    forecaster: &Forecaster,
    options: Options,
    consume: &mut dyn FnMut(Scored) -> Result<(), EvalError>,
) -> Result<Timing, EvalError> {
    if let Forecaster::Model(model) = forecaster {
        model.check_data(files.dataset())?;
    }
    let mut reader = match forecaster {
        Forecaster::Model(_) => ChunkReader::new(files, options.batch_scenes, true, options.keep_scenarios),
        Forecaster::ConstantVelocity => ChunkReader::new(files, BASELINE_CHUNK, false, options.keep_scenarios),
    };
    let started = Instant::now();
    let mut timing = Timing::default();
    std::thread::scope(|scope| {
        // One chunk waits while this thread works on another: two in memory, plus the one
        // being read.
        let (send, receive) = mpsc::sync_channel::<Result<Chunk, EvalError>>(1);
        scope.spawn(move || {
            loop {
                match reader.next_chunk() {
                    Ok(Some(chunk)) => {
                        if send.send(Ok(chunk)).is_err() {
                            return;
                        }
                    }
                    Ok(None) => return,
                    Err(e) => {
                        let _ = send.send(Err(e));
                        return;
                    }
                }
            }
        });
        loop {
            let waited = Instant::now();
            let Ok(chunk) = receive.recv() else { break };
            timing.waiting += waited.elapsed();
            let chunk = chunk?;
            let scenes = match (forecaster, &chunk.batch) {
                (Forecaster::Model(model), Some(bytes)) => {
                    let began = Instant::now();
                    let scenes = model.forecast(&BatchRef::parse(bytes.as_slice())?)?;
                    timing.model += began.elapsed();
                    scenes.into_iter().map(Some).collect()
                }
                _ => vec![None; chunk.scenes.len()],
            };
            for (k, (prepared, scene)) in chunk.scenes.into_iter().zip(scenes).enumerate() {
                let tracks = match &scene {
                    Some(scene) => tracks_to_predict(scene, &prepared.truth)?,
                    None => constant_velocity(&prepared.truth),
                };
                timing.scenes += 1;
                consume(Scored {
                    index: chunk.first + k,
                    truth: prepared.truth,
                    tracks,
                    scene,
                    scenario: prepared.scenario,
                })?;
            }
        }
        Ok::<(), EvalError>(())
    })?;
    timing.elapsed = started.elapsed();
    Ok(timing)
}

/// Gives `consume` the ground truth of every scenario of `files`, in order (to score a
/// submission read from files).
pub fn read_truths(
    files: ScenarioFiles,
    consume: &mut dyn FnMut(Truth) -> Result<(), EvalError>,
) -> Result<(), EvalError> {
    let mut reader = ChunkReader::new(files, BASELINE_CHUNK, false, false);
    while let Some(chunk) = reader.next_chunk()? {
        for prepared in chunk.scenes {
            consume(prepared.truth)?;
        }
    }
    Ok(())
}
