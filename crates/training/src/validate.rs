//! Validation on a held-out split: the loss of the current stage and displacement errors
//! (minADE, minFDE over the modes) of the agents with a role, with a constant-velocity
//! baseline on the same agents for comparison; where asked, the benchmark's official metrics
//! of the same scenes, scored by the evaluation crate (`ValidationScoring`) from the same
//! forward passes. Each rank validates its share of the scenes.

use burn::prelude::*;
use scenemotion_evaluation::official::{OfficialSums, ValidationScoring};
use scenemotion_evaluation::source::Truth;
use scenemotion_model::network::loss::{LossCounts, Winner, loss_normalised};
use scenemotion_model::network::predict::postprocess;
use scenemotion_model::{Inputs, ModelConfig, SceneMotion};
use scenemotion_samples::{AlignedBytes, Array, BatchRef, Dims, Layout, SceneSource, collate};
use scenemotion_transport::source::IndexedSource;

use crate::TrainError;

/// Sums of displacement errors over agents; `mean()` turns them into averages.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Displacement {
    pub ade_sum: f64,
    pub agents: u64,
    pub fde_sum: f64,
    /// Agents whose final step has ground truth (FDE needs it).
    pub final_agents: u64,
}

impl Displacement {
    pub fn add(&mut self, other: Displacement) {
        self.ade_sum += other.ade_sum;
        self.agents += other.agents;
        self.fde_sum += other.fde_sum;
        self.final_agents += other.final_agents;
    }

    pub fn ade(&self) -> f64 {
        self.ade_sum / self.agents.max(1) as f64
    }

    pub fn fde(&self) -> f64 {
        self.fde_sum / self.final_agents.max(1) as f64
    }
}

/// Seconds between steps.
const DT: f32 = 0.1;
/// Features of an agent step: x, y, cos, sin, vx, vy, ...
const AGENT_FEATURES: usize = 12;

/// minADE / minFDE of `trajectories` ([views, modes, future, channels] in each view's frame,
/// the first two channels the mean), and of a constant-velocity prediction from the focal
/// agent's current velocity, over the views with a role and ground truth.
pub fn displacement(
    batch: &BatchRef<'_>,
    trajectories: &[f32],
    modes: usize,
    channels: usize,
) -> Result<(Displacement, Displacement), TrainError> {
    let d = batch.dims;
    let views = batch.scenes * d.views;
    let (f, h) = (d.future, d.history);
    let target = batch.f32s(Array::Target)?;
    let valid = batch.u8s(Array::TargetMask);
    let roles = batch.u8s(Array::Roles);
    let view_valid = batch.u8s(Array::ViewValid);
    let focal = batch.f32s(Array::FocalCont)?;
    let (mut model, mut baseline) = (Displacement::default(), Displacement::default());
    for v in 0..views {
        let steps: Vec<usize> = (0..f).filter(|&t| valid[v * f + t] == 1).collect();
        if view_valid[v] != 1 || !roles[3 * v..3 * v + 3].contains(&1) || steps.is_empty() {
            continue;
        }
        let final_valid = valid[v * f + f - 1] == 1;
        let gt = |t: usize| (target[(v * f + t) * 2], target[(v * f + t) * 2 + 1]);
        let errors = |point: &dyn Fn(usize) -> (f32, f32)| {
            let distance = |t: usize| {
                let ((x, y), (gx, gy)) = (point(t), gt(t));
                f64::from(((x - gx).powi(2) + (y - gy).powi(2)).sqrt())
            };
            let ade = steps.iter().map(|&t| distance(t)).sum::<f64>() / steps.len() as f64;
            (ade, distance(f - 1))
        };
        let (mut best_ade, mut best_fde) = (f64::INFINITY, f64::INFINITY);
        for k in 0..modes {
            let base = (v * modes + k) * f * channels;
            let (ade, fde) = errors(&|t| (trajectories[base + t * channels], trajectories[base + t * channels + 1]));
            best_ade = best_ade.min(ade);
            best_fde = best_fde.min(fde);
        }
        let current = (v * h + h - 1) * AGENT_FEATURES;
        let (vx, vy) = (focal[current + 4], focal[current + 5]);
        let (cv_ade, cv_fde) = errors(&|t| (vx * DT * (t + 1) as f32, vy * DT * (t + 1) as f32));
        model.add(Displacement { ade_sum: best_ade, agents: 1, fde_sum: 0.0, final_agents: 0 });
        baseline.add(Displacement { ade_sum: cv_ade, agents: 1, fde_sum: 0.0, final_agents: 0 });
        if final_valid {
            model.add(Displacement { fde_sum: best_fde, final_agents: 1, ..Default::default() });
            baseline.add(Displacement { fde_sum: cv_fde, final_agents: 1, ..Default::default() });
        }
    }
    Ok((model, baseline))
}

#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct ValidationReport {
    pub scenes: usize,
    pub agents: u64,
    pub loss: f64,
    pub nll: f64,
    pub cross_entropy: f64,
    pub min_ade: f64,
    pub min_fde: f64,
    pub constant_velocity_ade: f64,
    pub constant_velocity_fde: f64,
    /// The benchmark's own metrics of the same scenes (`scenemotion_evaluation::official`), by
    /// name.
    pub official: Vec<(String, f64)>,
}

/// Sums over validated scenes, in f64; ranks validate disjoint shares and add their sums.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ValidationSums {
    pub scenes: u64,
    /// The loss parts summed over every counted step and agent, and those counts: the loss of
    /// the set as one batch, whatever the batches were.
    pub nll_sum: f64,
    pub cross_entropy_sum: f64,
    pub steps: f64,
    pub agents: f64,
    pub model: Displacement,
    pub baseline: Displacement,
}

impl ValidationSums {
    /// The length of `to_bytes`: 13 words.
    pub const BYTES: usize = 13 * 8;

    /// Little-endian words, for another rank's `add_bytes`.
    pub fn to_bytes(&self) -> Vec<u8> {
        let d = |x: &Displacement| [x.ade_sum.to_bits(), x.agents, x.fde_sum.to_bits(), x.final_agents];
        let mut words = vec![self.scenes];
        words.extend([self.nll_sum, self.cross_entropy_sum, self.steps, self.agents].map(f64::to_bits));
        words.extend(d(&self.model));
        words.extend(d(&self.baseline));
        words.iter().flat_map(|w| w.to_le_bytes()).collect()
    }

    /// Adds another rank's sums, as its `to_bytes` wrote them.
    pub fn add_bytes(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        let words: Vec<u64> =
            bytes.chunks_exact(8).map(|w| u64::from_le_bytes(w.try_into().expect("8 bytes"))).collect();
        let [scenes, nll, ce, steps, agents, m_ade, m_agents, m_fde, m_final, b_ade, b_agents, b_fde, b_final] =
            words[..]
        else {
            return Err(TrainError::Diverged(format!("a rank sent {} bytes of validation sums", bytes.len())));
        };
        if bytes.len() != Self::BYTES {
            return Err(TrainError::Diverged(format!("a rank sent {} bytes of validation sums", bytes.len())));
        }
        let f = f64::from_bits;
        self.scenes += scenes;
        self.nll_sum += f(nll);
        self.cross_entropy_sum += f(ce);
        self.steps += f(steps);
        self.agents += f(agents);
        self.model.add(Displacement { ade_sum: f(m_ade), agents: m_agents, fde_sum: f(m_fde), final_agents: m_final });
        self.baseline.add(Displacement {
            ade_sum: f(b_ade),
            agents: b_agents,
            fde_sum: f(b_fde),
            final_agents: b_final,
        });
        Ok(())
    }

    pub fn report(&self) -> ValidationReport {
        let nll = self.nll_sum / self.steps.max(1.0);
        let cross_entropy = self.cross_entropy_sum / self.agents.max(1.0);
        ValidationReport {
            scenes: self.scenes as usize,
            agents: self.model.agents,
            loss: nll + cross_entropy,
            nll,
            cross_entropy,
            min_ade: self.model.ade(),
            min_fde: self.model.fde(),
            constant_velocity_ade: self.baseline.ade(),
            constant_velocity_fde: self.baseline.fde(),
            official: Vec::new(),
        }
    }
}

/// A held-out split: scenes built with the evaluation ranking and no augmentation.
pub struct ValidationSet {
    pub source: IndexedSource,
    pub dims: Dims,
    /// Scenes to validate on (the first ones of the split).
    pub scenes: usize,
    pub batch_scenes: usize,
    /// Scores the same scenes with the benchmark's metrics, where set.
    pub official: Option<ValidationScoring>,
}

impl ValidationSet {
    pub fn new(source: IndexedSource, dims: Dims, max_scenes: usize, batch_scenes: usize) -> Self {
        let len = source.len();
        let scenes = if max_scenes == 0 { len } else { max_scenes.min(len) };
        ValidationSet { source, dims, scenes, batch_scenes, official: None }
    }

    /// Scores the scenes with the benchmark's metrics too, from the same forward passes.
    pub fn with_official_metrics(mut self, scoring: ValidationScoring) -> Self {
        self.official = Some(scoring);
        self.source.keep_scenarios = true;
        self
    }

    /// Runs `model` (without autodiff) on `device` over share `rank` of `world_size` of the
    /// set (scenes rank, rank + world_size, ...): the sums of the loss and displacement errors
    /// and, where the set scores them, the official metrics' accumulators, of the same passes.
    pub fn evaluate(
        &mut self,
        model: &SceneMotion,
        config: &ModelConfig,
        winner: Winner,
        device: &Device,
        (rank, world_size): (usize, usize),
    ) -> Result<(ValidationSums, Option<OfficialSums>), TrainError> {
        let mut buffer = AlignedBytes::zeroed(Layout::new(self.dims, self.batch_scenes).total_bytes);
        let mut sums = ValidationSums::default();
        let mut official = self.official.as_ref().map(ValidationScoring::start);
        let indices: Vec<usize> = (rank..self.scenes).step_by(world_size.max(1)).collect();
        for (b, chunk) in indices.chunks(self.batch_scenes).enumerate() {
            let picks: Vec<(u64, usize)> = chunk.iter().map(|&i| (i as u64, i)).collect();
            let bytes = Layout::new(self.dims, picks.len()).total_bytes;
            collate(&mut buffer.as_mut_slice()[..bytes], self.dims, &mut self.source, &picks, None, 0, b as u64)?;
            let batch = BatchRef::parse(&buffer.as_slice()[..bytes])?;
            let x = Inputs::from_batch(&batch, device)?;
            let out = model.forward(&x, config);
            // Denominators of 1: the parts' sums, divided by the whole set's counts at the end.
            let parts = loss_normalised(&out, &x.targets, winner, Some(LossCounts { steps: 1.0, agents: 1.0 }));
            let counts = LossCounts::of(&x.targets);
            sums.scenes += picks.len() as u64;
            sums.nll_sum += scalar(parts.nll);
            sums.cross_entropy_sum += scalar(parts.ce);
            sums.steps += f64::from(counts.steps);
            sums.agents += f64::from(counts.agents);
            let kept = self.source.take_kept();
            if let Some(official) = &mut official {
                let forecasts = postprocess(&out, &batch)?;
                // A corrupt record skipped has no scenario to score against.
                for (index, scenario) in kept {
                    if let Some(k) = chunk.iter().position(|&i| i == index) {
                        official.add(index, &Truth::of(&scenario), &forecasts[k]).map_err(TrainError::Official)?;
                    }
                }
            }
            let [_, modes, _, channels] = out.trajectories.dims();
            let trajectories = out.trajectories.into_data();
            let trajectories = trajectories.as_slice::<f32>().map_err(|e| TrainError::Tensor(format!("{e:?}")))?;
            let (m, cv) = displacement(&batch, trajectories, modes, channels)?;
            sums.model.add(m);
            sums.baseline.add(cv);
        }
        Ok((sums, official))
    }
}

fn scalar(t: Tensor<1>) -> f64 {
    f64::from(t.into_data().iter::<f32>().next().unwrap_or(f32::NAN))
}
