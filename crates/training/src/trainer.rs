//! The training loop of one trainer rank: stages (joint, then marginal fine-tuning), the
//! step learning-rate schedule, global gradient-norm clipping, the non-finite guard, periodic
//! validation and checkpoints.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use burn::optim::GradientsParams;
use burn::prelude::*;
use scenemotion_model::Compute;
use scenemotion_model::network::loss::{LossCounts, LossParts, Winner, loss_normalised};
use scenemotion_model::ops::adamw::{FusedAdamW, MultiTensorAdamW};
use scenemotion_model::precision::Precision;
use scenemotion_model::weights::{load_record, save_record};
use scenemotion_model::{Inputs, SceneMotion};
use scenemotion_telemetry::trainer::{TrainerMetrics, resident_memory_bytes};
use scenemotion_transport::{BatchSource, Position};

use crate::config::GradientPath;
use crate::device_grads::DeviceGradients;
use crate::distributed::{DataParallel, flatten_params, load_params, params_hash};
use crate::grads::FlatGradients;
use crate::history::{self, History};
use crate::report::StepReport;
use crate::timeline::{Lane, Span, Timeline, Traced, chrome_trace};
use crate::transfers::Transfers;
use crate::validate::{ValidationReport, ValidationSet, ValidationSums};
use crate::{TrainConfig, TrainError};
use scenemotion_checkpoint::loss_scale::LossScaler;
use scenemotion_checkpoint::{self as checkpoint, Checkpoint, CheckpointError, FORMAT_VERSION, TrainState};
use scenemotion_evaluation::official::{OfficialSums, ValidationScoring};

/// The gradients of this rank's micro-batches, before any peer's are added.
enum LocalGradients {
    /// One micro-batch: burn's gradients, copied out (and summed with the peers') in one pass.
    Single(GradientsParams),
    /// Several: copied out and summed already.
    Summed(FlatGradients),
}

/// A step's loss and its parts.
#[derive(Clone, Copy)]
struct Losses {
    total: f64,
    nll: f64,
    cross_entropy: f64,
}

impl Losses {
    /// A step with a loss that was not finite somewhere (on this rank or a peer).
    const NOT_FINITE: Losses = Losses { total: f64::NAN, nll: f64::NAN, cross_entropy: f64::NAN };
}

/// Where a step works on its gradients.
enum GradientRoute {
    /// Each parameter's gradient read back into a flat buffer on the host.
    Host,
    /// One rank: all of it on the device.
    Device,
    /// With peers: packed on the device into the all-reduce's buckets.
    Packed,
}

/// What the update did with the step's gradients.
struct Update {
    /// Before clipping.
    gradient_norm: f64,
    skipped: bool,
    /// The loss scale at which f16-mixed's scaled gradients overflowed.
    overflow: Option<f32>,
}

impl Update {
    /// No update: the loss was not finite.
    const NOT_FINITE: Update = Update { gradient_norm: f64::NAN, skipped: true, overflow: None };
}

/// A step's time in collectives, and of that, the time blocked on them.
#[derive(Default)]
struct CollectiveTime {
    communication: Duration,
    wait: Duration,
}

impl CollectiveTime {
    /// A collective that nothing overlaps: all of it is waiting.
    fn blocked(&mut self, took: Duration) {
        self.communication += took;
        self.wait += took;
    }
}

/// Why `run` returned.
#[derive(Clone, Debug, PartialEq)]
pub enum RunEnd {
    /// Every epoch of both stages is done.
    Finished,
    /// `schedule.max_steps` was reached.
    StepLimit,
    /// A stop was requested (on any rank): every rank finished the step it was on, and the
    /// checkpoint of that step is written.
    Stopped,
}

/// One trainer rank: the model on an autodiff device, its optimizer and the run's state.
pub struct Trainer {
    pub config: TrainConfig,
    device: Device,
    model: SceneMotion,
    optimizer: MultiTensorAdamW,
    pub state: TrainState,
    metrics: Option<TrainerMetrics>,
    checkpoints: PathBuf,
    /// Recent data-wait share and throughput, smoothed.
    wait_share: f64,
    /// Share of step time blocked on collectives, over the recent steps.
    pub collective_wait_share: f64,
    scenes_per_second: f64,
    /// The last validation, if any.
    pub last_validation: Option<ValidationReport>,
    /// Peers, when this is one rank of a data-parallel job.
    dp: Option<DataParallel>,
    /// Rank 0's event files, opened when `run` starts.
    history: Option<History>,
    /// Each step's spans, while tracing.
    timeline: Timeline,
    /// The timelines of `metrics.trace_steps` so far, written when the window ends.
    traced: Vec<(u64, Vec<Span>)>,
}

fn optimizer(config: &TrainConfig) -> MultiTensorAdamW {
    // PyTorch's AdamW defaults (betas 0.9, 0.999; eps 1e-8) with the paper's weight decay.
    FusedAdamW::new(config.optim.weight_decay).init()
}

/// The state of a run before its first step.
fn fresh_state(config: &TrainConfig, weights_from: Option<String>) -> TrainState {
    TrainState {
        format: FORMAT_VERSION,
        step: 0,
        next: Some(Position::default()),
        stage: stage_name(stage_of(config, 0)).into(),
        epoch: 0,
        seed: config.run.seed,
        nonfinite_in_row: 0,
        skipped_steps: 0,
        scenes_trained: 0,
        samples_trained: 0,
        validated_epochs: 0,
        weights_from,
        loss_scaler: (config.backend.precision == Precision::F16Mixed)
            .then(|| LossScaler::new(config.backend.loss_scale_start)),
    }
}

/// The seed of step `step`'s dropout masks.
fn step_seed(seed: u64, step: u64) -> u64 {
    scenemotion_rng::Rng::for_item(seed ^ 0x7a11_0000_0000_0000, step).next_u64()
}

impl Trainer {
    /// A fresh run: weights initialised from the run seed. `device` is the plain device
    /// (autodiff is added here).
    pub fn new(config: TrainConfig, device: &Device, metrics: Option<TrainerMetrics>) -> Self {
        let device = device.clone().autodiff();
        device.seed(config.run.seed);
        let model = SceneMotion::new(&config.model, &device);
        let state = fresh_state(&config, None);
        let optimizer = optimizer(&config);
        Self::assemble(config, device, model, optimizer, state, metrics)
    }

    /// Continues the run saved in `checkpoint`. `config` must be the checkpoint's config (the
    /// caller may have changed only what does not alter the run's course: paths, metrics,
    /// checkpoint cadence, the step limit).
    pub fn resume(
        config: TrainConfig,
        device: &Device,
        checkpoint: &Checkpoint,
        metrics: Option<TrainerMetrics>,
    ) -> Result<Self, TrainError> {
        let device = device.clone().autodiff();
        let mut model = SceneMotion::new(&config.model, &device);
        load_record(&mut model, &checkpoint.model_path())?;
        let path = checkpoint.optimizer_path();
        let optimizer = optimizer(&config)
            .load(&path, &device)
            .map_err(|e| CheckpointError::Invalid { path: path.display().to_string(), message: e.to_string() })?;
        tracing::info!(step = checkpoint.state.step, next = ?checkpoint.state.next.map(|p| p.to_string()), "resuming from {}", checkpoint.dir.display());
        Ok(Self::assemble(config, device, model, optimizer, checkpoint.state.clone(), metrics))
    }

    /// A fresh run (step 0, a fresh optimizer, `config`'s schedule and seed) that starts from
    /// the weights of `checkpoint`, which `config.model` must describe: fine-tuning.
    pub fn fine_tune(
        config: TrainConfig,
        device: &Device,
        checkpoint: &Checkpoint,
        metrics: Option<TrainerMetrics>,
    ) -> Result<Self, TrainError> {
        let mut trainer = Self::new(config, device, metrics);
        load_record(&mut trainer.model, &checkpoint.model_path())?;
        tracing::info!(
            "fine-tuning from {} (weights only: {}), with a fresh optimizer, from step 0",
            checkpoint.dir.display(),
            checkpoint.state.weights_from.as_deref().unwrap_or("a scenemotion run")
        );
        Ok(trainer)
    }

    fn assemble(
        config: TrainConfig,
        device: Device,
        model: SceneMotion,
        optimizer: MultiTensorAdamW,
        state: TrainState,
        metrics: Option<TrainerMetrics>,
    ) -> Self {
        let checkpoints = Path::new(&config.run.out).join("checkpoints");
        let model = model.with_compute(Compute::new(config.backend.precision, config.backend.attention_tiles));
        Trainer {
            config,
            device,
            model,
            optimizer,
            state,
            metrics,
            checkpoints,
            wait_share: 0.0,
            collective_wait_share: 0.0,
            scenes_per_second: 0.0,
            last_validation: None,
            dp: None,
            history: None,
            timeline: Timeline::off(),
            traced: Vec::new(),
        }
    }

    /// Makes this trainer one rank of a data-parallel job: checks that every rank starts from
    /// the same step, then takes rank 0's parameters.
    pub fn with_data_parallel(mut self, dp: DataParallel) -> Result<Self, TrainError> {
        let steps = dp.collective.all_gather_u64(self.state.step).wait()?;
        if steps.iter().any(|&s| s != self.state.step) {
            return Err(TrainError::Diverged(format!(
                "ranks start from different steps {steps:?} (checkpoints differ)"
            )));
        }
        let params = dp.collective.broadcast(flatten_params(&self.model)).wait()?;
        self.model = load_params(self.model, &params);
        tracing::info!(
            rank = dp.rank(),
            world_size = dp.world_size(),
            step = self.state.step,
            "joined the data-parallel job"
        );
        self.dp = Some(dp);
        Ok(self)
    }

    /// How the model computes from now on (a bench counts a step's products this way).
    pub fn set_compute(&mut self, compute: Compute) {
        self.model = self.model.clone().with_compute(compute);
    }

    /// Starts (or stops) recording each step's timeline into its report (`StepReport::timeline`),
    /// times counted from now.
    pub fn trace(&mut self, on: bool) {
        self.timeline = if on { Timeline::on() } else { Timeline::off() };
    }

    pub fn rank(&self) -> usize {
        self.dp.as_ref().map_or(0, DataParallel::rank)
    }

    pub fn model(&self) -> &SceneMotion {
        &self.model
    }

    pub fn checkpoint_root(&self) -> &Path {
        &self.checkpoints
    }

    /// Where rank 0 writes the run's TensorBoard event files.
    pub fn events_dir(&self) -> PathBuf {
        history::events_dir(&self.config.run.out)
    }

    /// The next batch the run needs (where a data source must start), `None` when it is over.
    pub fn next_position(&self) -> Option<Position> {
        self.state.next_position()
    }

    /// Learning rate of an epoch: the base rate halved every `halve_every_epochs` epochs of
    /// the epoch's stage (the schedule restarts with the fine-tuning stage).
    pub fn learning_rate(&self, epoch: u64) -> f64 {
        let into_stage = match stage_of(&self.config, epoch) {
            Winner::Joint => epoch,
            Winner::Marginal => epoch - self.config.schedule.joint_epochs,
        };
        let halvings = into_stage.checked_div(self.config.optim.halve_every_epochs).unwrap_or(0);
        self.config.optim.lr * 0.5f64.powi(halvings.min(1000) as i32)
    }

    /// One optimizer step on `batches`, the micro-batches of the step (one, or `data.accumulate`
    /// of them), the first of which must be the batch at `self.next_position()`. With several,
    /// the loss of each is normalised by the counts of all of them and their gradients are
    /// summed, so the update is that of one batch holding them all.
    pub fn step(&mut self, batches: &[scenemotion_samples::BatchRef<'_>]) -> Result<StepReport, TrainError> {
        let started = Instant::now();
        let first = batches.first().ok_or_else(|| TrainError::Config("a step needs a batch".into()))?;
        let position = Position { epoch: first.epoch, batch: first.batch_index };
        let stage = stage_of(&self.config, position.epoch);
        let learning_rate = self.learning_rate(position.epoch);
        let inputs: Vec<Inputs> =
            batches.iter().map(|b| Inputs::from_batch(b, &self.device)).collect::<Result<_, _>>()?;
        self.timeline.span("upload inputs", Lane::Step, started);
        let mut time = CollectiveTime::default();
        let mut transfers = Transfers::default();
        let bytes_before = self.bytes_sent();

        let counts = self.loss_counts(&inputs, &mut time)?;
        let (losses, update) = match self.gradient_route() {
            GradientRoute::Device => self.step_on_device(&inputs, stage, counts, learning_rate, &mut transfers),
            GradientRoute::Packed => {
                self.step_packed(&inputs, stage, counts, learning_rate, &mut time, &mut transfers)?
            }
            GradientRoute::Host => {
                let (local, gradients) = self.backward(&inputs, stage, counts, &mut transfers);
                let losses = self.job_losses(local, &mut time)?;
                let update = match gradients.filter(|_| losses.total.is_finite()) {
                    Some(gradients) => {
                        let summed = self.sum_over_ranks(gradients, &mut time, &mut transfers)?;
                        self.apply(summed, learning_rate, &mut transfers)
                    }
                    None => Update::NOT_FINITE,
                };
                (losses, update)
            }
        };
        let scenes = self.count_step(batches, position, losses.total, &update);

        Ok(StepReport {
            step: self.state.step,
            position,
            stage,
            loss: losses.total,
            nll: losses.nll,
            cross_entropy: losses.cross_entropy,
            learning_rate,
            gradient_norm: update.gradient_norm,
            skipped: update.skipped,
            overflow: update.overflow.is_some(),
            loss_scale: self.state.loss_scaler.map(|s| s.scale),
            scenes,
            data_wait: Duration::ZERO,
            communication: time.communication,
            collective_wait: time.wait,
            bytes_sent: self.bytes_sent() - bytes_before,
            transfers,
            duration: started.elapsed(),
            timeline: self.timeline.take(),
        })
    }

    /// Where this step works on its gradients (`backend.gradients`, and whether it has peers).
    fn gradient_route(&self) -> GradientRoute {
        let on_device = match self.config.backend.gradients {
            GradientPath::Host => false,
            GradientPath::Device => true,
            GradientPath::Auto => self.config.backend.name == "wgpu",
        };
        match (on_device, self.dp.is_some()) {
            (false, _) => GradientRoute::Host,
            (true, false) => GradientRoute::Device,
            (true, true) => GradientRoute::Packed,
        }
    }

    /// Micro-batch `k`'s forward pass and loss, with its own dropout seed (k = 0 is the step's).
    fn forward(&self, k: usize, x: &Inputs, stage: Winner, counts: Option<LossCounts>) -> LossParts {
        let seed = self.state.seed ^ ((self.rank() as u64) << 48) ^ ((k as u64) << 40);
        self.device.seed(step_seed(seed, self.state.step));
        let started = Instant::now();
        let parts = loss_normalised(&self.model.forward(x, &self.config.model), &x.targets, stage, counts);
        self.timeline.span("forward", Lane::Step, started);
        parts
    }

    /// The gradients of `total`; in f16-mixed those of the scaled loss, so that small ones
    /// survive f16.
    fn gradients(&self, total: Tensor<1>) -> GradientsParams {
        let objective = match &self.state.loss_scaler {
            Some(scaler) => total.mul_scalar(scaler.scale),
            None => total,
        };
        let started = Instant::now();
        let grads = GradientsParams::from_grads(objective.backward(), &self.model);
        self.timeline.span("backward", Lane::Step, started);
        grads
    }

    /// Every micro-batch's forward and backward passes, nothing read back: the loss and its
    /// parts `[total, nll, ce]` summed over the micro-batches, and the summed gradients. A
    /// micro-batch after one whose loss is not finite still runs (nothing is read before).
    fn passes_on_device(
        &self,
        inputs: &[Inputs],
        stage: Winner,
        counts: Option<LossCounts>,
    ) -> Option<(Tensor<1>, DeviceGradients)> {
        let mut losses: Option<Tensor<1>> = None;
        let mut gradients: Option<DeviceGradients> = None;
        for (k, x) in inputs.iter().enumerate() {
            let parts = self.forward(k, x, stage, counts);
            let values = Tensor::cat(vec![parts.total.clone().inner(), parts.nll.inner(), parts.ce.inner()], 0);
            losses = Some(match losses {
                Some(sum) => sum + values,
                None => values,
            });
            let grads = self.gradients(parts.total);
            match &mut gradients {
                Some(sum) => sum.add(&self.model, grads),
                None => gradients = Some(DeviceGradients::new(grads)),
            }
        }
        losses.zip(gradients)
    }

    /// The whole step of one rank with its gradients on the device: the passes, then
    /// unscaling, the norm, clipping and the optimizer step queued as device work, then one
    /// read back of the loss, its parts and the norm together; the step is undone when one of
    /// them is not finite.
    fn step_on_device(
        &mut self,
        inputs: &[Inputs],
        stage: Winner,
        counts: Option<LossCounts>,
        learning_rate: f64,
        transfers: &mut Transfers,
    ) -> (Losses, Update) {
        let Some((losses, gradients)) = self.passes_on_device(inputs, stage, counts) else {
            return (Losses::NOT_FINITE, Update::NOT_FINITE);
        };
        let clipping = Instant::now();
        let scale = self.state.loss_scaler.map(|s| s.scale);
        let clipped = gradients.clipped(&self.model, scale, self.config.optim.clip_norm);
        let norm = clipped.as_ref().map_or_else(|| Tensor::zeros([1], &losses.device()), |c| c.norm.clone());
        self.timeline.span("unscale, norm and clip", Lane::Step, clipping);
        // The update is queued before the read back, so that the device has it to do while the
        // host waits. The device itself skips it when the loss or the norm is not finite (the
        // kernels leave the parameters and moments as they were), and the host then takes back
        // the optimizer's count of it.
        let stepped = clipped.map(|clipped| {
            let stepping = Instant::now();
            let checked = Tensor::cat(vec![losses.clone().slice(0..1), clipped.norm.clone()], 0);
            let not_finite = checked.clone().is_nan().bool_or(checked.is_inf()).any().float();
            self.optimizer.step(learning_rate, &mut self.model, clipped.grads, Some(not_finite));
            self.timeline.span("optimizer", Lane::Step, stepping);
        });
        let reading = Instant::now();
        let read = transfers.read(Tensor::cat(vec![losses, norm], 0)).try_to_vec::<f32>().unwrap_or_default();
        self.timeline.span("read back loss and norm (waits for the device)", Lane::Step, reading);
        let [total, nll, cross_entropy, gradient_norm] =
            [0, 1, 2, 3].map(|i| read.get(i).map_or(f64::NAN, |&v| f64::from(v)));
        let losses = Losses { total, nll, cross_entropy };
        let update = if total.is_finite() { self.finish_update(gradient_norm) } else { Update::NOT_FINITE };
        if update.skipped && stepped.is_some() {
            self.optimizer.rewind();
        }
        (losses, update)
    }

    /// The step of a rank with peers and its gradients on the device: the passes, one read back
    /// of the loss and its parts, then the gradients packed on the device into the all-reduce's
    /// buckets, each read back once, summed and uploaded once; unscaled and clipped on the host
    /// in between, where the sums are.
    fn step_packed(
        &mut self,
        inputs: &[Inputs],
        stage: Winner,
        counts: Option<LossCounts>,
        learning_rate: f64,
        time: &mut CollectiveTime,
        transfers: &mut Transfers,
    ) -> Result<(Losses, Update), TrainError> {
        let (local, gradients) = match self.passes_on_device(inputs, stage, counts) {
            Some((losses, gradients)) => {
                let reading = Instant::now();
                let read = transfers.read(losses).try_to_vec::<f32>().unwrap_or_default();
                self.timeline.span("read back loss (waits for the device)", Lane::Step, reading);
                let [total, nll, cross_entropy] = [0, 1, 2].map(|i| read.get(i).map_or(f64::NAN, |&v| f64::from(v)));
                (Losses { total, nll, cross_entropy }, Some(gradients))
            }
            None => (Losses::NOT_FINITE, None),
        };
        let losses = self.job_losses(local, time)?;
        let (Some(gradients), Some(dp)) = (gradients.filter(|_| losses.total.is_finite()), &self.dp) else {
            return Ok((losses, Update::NOT_FINITE));
        };
        let started = Instant::now();
        let (summed, waited) = FlatGradients::pack_summed(
            &self.model,
            &gradients.into_params(),
            &dp.collective,
            dp.bucket_elements,
            transfers,
            &self.timeline,
        )?;
        time.communication += started.elapsed();
        time.wait += waited;
        Ok((losses, self.apply(summed, learning_rate, transfers)))
    }

    fn bytes_sent(&self) -> u64 {
        self.dp.as_ref().map_or(0, |dp| dp.collective.bytes_sent())
    }

    /// With peers or micro-batches, the loss is normalised by the counts of every rank's
    /// micro-batches, so that the summed gradients are those of the union of the batches.
    fn loss_counts(&self, inputs: &[Inputs], time: &mut CollectiveTime) -> Result<Option<LossCounts>, TrainError> {
        if self.dp.is_none() && inputs.len() == 1 {
            return Ok(None);
        }
        let local =
            inputs.iter().map(|x| LossCounts::of(&x.targets)).fold(LossCounts { steps: 0.0, agents: 0.0 }, |a, b| {
                LossCounts { steps: a.steps + b.steps, agents: a.agents + b.agents }
            });
        let Some(dp) = &self.dp else { return Ok(Some(local)) };
        let started = Instant::now();
        let global = dp.collective.all_reduce_sum(vec![local.steps, local.agents]).wait()?;
        time.blocked(started.elapsed());
        self.timeline.span("all-reduce loss counts", Lane::Step, started);
        Ok(Some(LossCounts { steps: global[0], agents: global[1] }))
    }

    /// Forward and backward passes of this rank's micro-batches: their summed losses, and their
    /// gradients unless a loss was not finite (the micro-batches after it are not run).
    fn backward(
        &mut self,
        inputs: &[Inputs],
        stage: Winner,
        counts: Option<LossCounts>,
        transfers: &mut Transfers,
    ) -> (Losses, Option<LocalGradients>) {
        let mut losses = Losses { total: 0.0, nll: 0.0, cross_entropy: 0.0 };
        let mut gradients = None;
        for (k, x) in inputs.iter().enumerate() {
            let parts = self.forward(k, x, stage, counts);
            let reading = Instant::now();
            let total = transfers.read_scalar(parts.total.clone());
            losses = Losses {
                total: losses.total + total,
                nll: losses.nll + transfers.read_scalar(parts.nll),
                cross_entropy: losses.cross_entropy + transfers.read_scalar(parts.ce),
            };
            self.timeline.span("read back loss (waits for the device)", Lane::Step, reading);
            if !total.is_finite() {
                return (losses, None);
            }
            let grads = self.gradients(parts.total);
            if inputs.len() == 1 {
                gradients = Some(LocalGradients::Single(grads));
                continue;
            }
            let reading = Instant::now();
            let flat = FlatGradients::collect(&self.model, &grads, transfers);
            self.timeline.span("read back gradients", Lane::Step, reading);
            gradients = Some(match gradients {
                Some(LocalGradients::Summed(mut sum)) => {
                    sum.add(&flat);
                    LocalGradients::Summed(sum)
                }
                _ => LocalGradients::Summed(flat),
            });
        }
        (losses, gradients)
    }

    /// The job's loss: every rank learns it, and whether any rank's was not finite (then it is
    /// NaN everywhere, and every rank skips the step).
    fn job_losses(&self, local: Losses, time: &mut CollectiveTime) -> Result<Losses, TrainError> {
        let Some(dp) = &self.dp else { return Ok(local) };
        let sent = if local.total.is_finite() {
            vec![local.total as f32, local.nll as f32, local.cross_entropy as f32, 0.0]
        } else {
            vec![0.0, 0.0, 0.0, 1.0]
        };
        let started = Instant::now();
        let job = dp.collective.all_reduce_sum(sent).wait()?;
        time.blocked(started.elapsed());
        self.timeline.span("all-reduce loss", Lane::Step, started);
        Ok(if job[3] > 0.0 {
            Losses::NOT_FINITE
        } else {
            Losses { total: f64::from(job[0]), nll: f64::from(job[1]), cross_entropy: f64::from(job[2]) }
        })
    }

    /// The step's gradients as one flat buffer, summed over the ranks of a job.
    fn sum_over_ranks(
        &self,
        gradients: LocalGradients,
        time: &mut CollectiveTime,
        transfers: &mut Transfers,
    ) -> Result<FlatGradients, TrainError> {
        let Some(dp) = &self.dp else {
            return Ok(match gradients {
                LocalGradients::Single(grads) => {
                    let reading = Instant::now();
                    let flat = FlatGradients::collect(&self.model, &grads, transfers);
                    self.timeline.span("read back gradients", Lane::Step, reading);
                    flat
                }
                LocalGradients::Summed(sum) => sum,
            });
        };
        let started = Instant::now();
        let (summed, waited) = match gradients {
            LocalGradients::Single(grads) => FlatGradients::collect_summed(
                &self.model,
                &grads,
                &dp.collective,
                dp.bucket_elements,
                transfers,
                &self.timeline,
            )?,
            LocalGradients::Summed(sum) => sum.summed_over(&dp.collective, dp.bucket_elements, &self.timeline)?,
        };
        time.communication += started.elapsed();
        time.wait += waited;
        Ok(summed)
    }

    /// Unscales (f16-mixed) and clips the gradients, updates the loss scale, and takes the
    /// optimizer step unless the gradients are not finite.
    fn apply(&mut self, mut gradients: FlatGradients, learning_rate: f64, transfers: &mut Transfers) -> Update {
        let clipping = Instant::now();
        if let Some(scaler) = &self.state.loss_scaler {
            gradients.unscale(scaler.scale);
        }
        let update = self.finish_update(gradients.clip(self.config.optim.clip_norm));
        self.timeline.span("unscale, norm and clip", Lane::Step, clipping);
        if !update.skipped {
            let uploading = Instant::now();
            let bucket_elements = self.dp.as_ref().map_or(usize::MAX, |dp| dp.bucket_elements);
            let grads = gradients.into_params(bucket_elements, transfers);
            self.timeline.span("upload gradients", Lane::Step, uploading);
            let stepping = Instant::now();
            self.optimizer.step(learning_rate, &mut self.model, grads, None);
            self.timeline.span("optimizer", Lane::Step, stepping);
        }
        update
    }

    /// The update of a step whose gradients have norm `gradient_norm` (before clipping):
    /// skipped when it is not finite, and the loss scale updated. Every rank holds the same
    /// summed gradients, so every rank decides alike.
    fn finish_update(&mut self, gradient_norm: f64) -> Update {
        let skipped = !gradient_norm.is_finite();
        let mut overflow = None;
        if let Some(scaler) = &mut self.state.loss_scaler {
            overflow = skipped.then_some(scaler.scale);
            scaler.update(!skipped, self.config.backend.loss_scale_growth_steps);
        }
        Update { gradient_norm, skipped, overflow }
    }

    /// Counts the step in the run's state (steps, skips, the guard's count, what was trained)
    /// and warns of a skip; returns the step's scenes.
    fn count_step(
        &mut self,
        batches: &[scenemotion_samples::BatchRef<'_>],
        position: Position,
        loss: f64,
        update: &Update,
    ) -> usize {
        let scenes: usize = batches.iter().map(|b| b.scenes).sum();
        self.state.step += 1;
        if let Some(scale) = update.overflow {
            // Expected now and then in f16-mixed: not the guard's business, unless the
            // gradients overflow even unscaled (a scale below 1), which is divergence.
            self.state.skipped_steps += 1;
            let halved = self.state.loss_scaler.map_or(f32::NAN, |s| s.scale);
            if self.state.loss_scaler.is_some_and(|s| s.diverging()) {
                self.state.nonfinite_in_row += 1;
            }
            tracing::warn!(step = self.state.step, batch = %position, loss, "gradients overflowed at loss scale {scale}: step skipped, scale now {halved}");
        } else if update.skipped {
            self.state.skipped_steps += 1;
            self.state.nonfinite_in_row += 1;
            tracing::warn!(step = self.state.step, batch = %position, loss, gradient_norm = update.gradient_norm, "non-finite loss or gradient: step skipped");
        } else {
            self.state.nonfinite_in_row = 0;
            self.state.scenes_trained += scenes as u64;
            self.state.samples_trained += batches.iter().map(|b| (b.scenes * b.dims.views) as u64).sum::<u64>();
        }
        scenes
    }

    /// Trains on `source` (which must start at `self.next_position()`) until the run ends, the
    /// step limit is reached or `stop` is set; validates on `validation` when due and writes
    /// checkpoints. `on_step` sees every step (progress display). `stop` is read between steps;
    /// data-parallel ranks agree on it first, so they all stop after the same step.
    pub fn run(
        &mut self,
        source: &mut dyn BatchSource,
        mut validation: Option<&mut ValidationSet>,
        stop: &AtomicBool,
        on_step: &mut dyn FnMut(&StepReport),
    ) -> Result<RunEnd, TrainError> {
        let every = self.config.checkpoint.every_steps;
        let max_steps = self.config.schedule.max_steps;
        let mut saved_at = self.state.step;
        let mut validated_at_step = None;
        self.open_history()?;
        let end = loop {
            if self.stop_agreed(stop)? {
                break RunEnd::Stopped;
            }
            let Some(expected) = self.next_position() else { break RunEnd::Finished };
            if max_steps > 0 && self.state.step >= max_steps {
                break RunEnd::StepLimit;
            }
            let window = self.config.trace_window();
            if window.as_ref().is_some_and(|w| w.contains(&(self.state.step + 1))) && !self.timeline.is_on() {
                self.trace(true);
            }
            let Some(mut report) = self.next_step(source, expected)? else { break RunEnd::Finished };
            if let Some(window) = window
                && window.contains(&report.step)
            {
                self.traced.push((report.step, std::mem::take(&mut report.timeline)));
                if report.step == *window.end() {
                    self.write_trace()?;
                }
            }
            let next = source.position();
            self.record_step(&report, next)?;
            on_step(&report);
            self.check_health(expected)?;
            let epoch_done = next.is_none_or(|p| p.epoch != expected.epoch);
            if epoch_done && self.validate_if_due(validation.as_deref_mut(), expected.epoch + 1)? {
                validated_at_step = Some(self.state.step);
            }
            let stage_done = epoch_done && next.is_none_or(|p| stage_of(&self.config, p.epoch) != report.stage);
            if stage_done || (every > 0 && self.state.step.is_multiple_of(every)) {
                self.save_checkpoint()?;
                saved_at = self.state.step;
            }
        };
        if !self.traced.is_empty() {
            self.write_trace()?;
        }
        if saved_at != self.state.step {
            self.save_checkpoint()?;
        }
        // No rank leaves before rank 0's checkpoint is on disk: a scheduler that ends a job
        // when its first task exits would otherwise cut the save short.
        if let Some(dp) = &self.dp {
            dp.collective.barrier()?;
        }
        if let Some(set) = validation {
            self.validate_at_end(&end, set, validated_at_step)?;
        }
        Ok(end)
    }

    /// Writes the traced steps' timelines to `<run.out>/trace/rank-<RANK>.json` and stops
    /// tracing.
    fn write_trace(&mut self) -> Result<(), TrainError> {
        self.trace(false);
        let steps = std::mem::take(&mut self.traced);
        let (first, last) = (steps.first().map_or(0, |s| s.0), steps.last().map_or(0, |s| s.0));
        let dir = Path::new(&self.config.run.out).join("trace");
        let path = dir.join(format!("rank-{}.json", self.rank()));
        let trace = chrome_trace(&[Traced { name: format!("rank {}", self.rank()), steps }]);
        let written = std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&path, trace.to_string()));
        written.map_err(|e| TrainError::Trace(format!("writing {}: {e}", path.display())))?;
        tracing::info!("timelines of steps {first} to {last} written to {}", path.display());
        Ok(())
    }

    /// Rank 0's event files, opened once.
    fn open_history(&mut self) -> Result<(), TrainError> {
        if self.rank() == 0 && self.history.is_none() {
            let world_size = self.dp.as_ref().map_or(1, DataParallel::world_size);
            let history = History::open(&self.events_dir(), self.state.step, world_size)?;
            tracing::info!("history in {}", history.file().display());
            self.history = Some(history);
        }
        Ok(())
    }

    /// The step on the next batch (`expected`), or on the next `data.accumulate` of them;
    /// `None` when the source has no more.
    fn next_step(
        &mut self,
        source: &mut dyn BatchSource,
        expected: Position,
    ) -> Result<Option<StepReport>, TrainError> {
        let wait_started = Instant::now();
        let accumulate = self.config.data.accumulate.max(1);
        let mut report = if accumulate == 1 {
            let Some(received) = source.next_batch()? else { return Ok(None) };
            let batch = received.batch()?;
            check_position(&batch, expected)?;
            let data_wait = wait_started.elapsed();
            self.timeline.span("wait for data", Lane::Step, wait_started);
            let mut report = self.step(std::slice::from_ref(&batch))?;
            report.data_wait = data_wait;
            report
        } else {
            // The step's micro-batches, copied out of the source (its buffers are few and
            // reused), never across the end of an epoch.
            let mut micro = Vec::with_capacity(accumulate);
            let mut next = Some(expected);
            while let Some(at) = next.filter(|p| p.epoch == expected.epoch && micro.len() < accumulate) {
                let Some(received) = source.next_batch()? else { break };
                check_position(&received.batch()?, at)?;
                let mut copy = scenemotion_samples::AlignedBytes::zeroed(received.bytes().len());
                copy.as_mut_slice().copy_from_slice(received.bytes());
                micro.push(copy);
                next = source.position();
            }
            if micro.is_empty() {
                return Ok(None);
            }
            let data_wait = wait_started.elapsed();
            self.timeline.span("wait for data", Lane::Step, wait_started);
            let batches: Vec<_> =
                micro.iter().map(|b| scenemotion_samples::BatchRef::parse(b.as_slice())).collect::<Result<_, _>>()?;
            let mut report = self.step(&batches)?;
            report.data_wait = data_wait;
            report
        };
        report.duration += report.data_wait;
        Ok(Some(report))
    }

    /// Moves the run's state to the batch after the step (`next`) and records the step in the
    /// metrics and the history.
    fn record_step(&mut self, report: &StepReport, next: Option<Position>) -> Result<(), TrainError> {
        self.state.next = next;
        self.state.epoch = next.map_or(report.position.epoch, |p| p.epoch);
        self.state.stage = stage_name(stage_of(&self.config, self.state.epoch)).into();
        self.observe(report);
        if let Some(history) = &mut self.history {
            history.step(report, self.state.skipped_steps)?;
        }
        Ok(())
    }

    /// The non-finite guard, then (every `hash_every_steps`) the ranks' agreement.
    fn check_health(&self, batch: Position) -> Result<(), TrainError> {
        if self.state.nonfinite_in_row >= self.config.guard.max_nonfinite_in_row {
            return Err(TrainError::NonFinite {
                count: self.state.nonfinite_in_row,
                step: self.state.step,
                batch: batch.to_string(),
            });
        }
        self.check_parameters_agree()
    }

    /// Validates after epoch `finished` (counted from 1) where `validation.every_epochs` asks;
    /// returns whether it did.
    fn validate_if_due(&mut self, validation: Option<&mut ValidationSet>, finished: u64) -> Result<bool, TrainError> {
        let every = self.config.validation.every_epochs;
        let Some(set) = validation.filter(|_| every > 0 && finished.is_multiple_of(every)) else { return Ok(false) };
        self.validate(set)?;
        self.state.validated_epochs = finished;
        Ok(true)
    }

    /// A finished run validates the model it ends with unless its last epoch did; so does a run
    /// cut short by the step limit, unless the epoch that just ended validated it. A stopped
    /// run does not: it goes on later.
    fn validate_at_end(
        &mut self,
        end: &RunEnd,
        set: &mut ValidationSet,
        validated_at_step: Option<u64>,
    ) -> Result<(), TrainError> {
        match end {
            RunEnd::Stopped => {}
            RunEnd::Finished => {
                if self.state.validated_epochs < self.config.epochs() {
                    self.validate(set)?;
                    self.state.validated_epochs = self.config.epochs();
                }
            }
            RunEnd::StepLimit => {
                if validated_at_step != Some(self.state.step) {
                    self.validate(set)?;
                }
            }
        }
        Ok(())
    }

    /// Whether to stop before the next step: this rank's request, or any rank's in a job.
    fn stop_agreed(&self, stop: &AtomicBool) -> Result<bool, TrainError> {
        let requested = stop.load(Ordering::SeqCst);
        let Some(dp) = &self.dp else { return Ok(requested) };
        Ok(dp.collective.all_gather_u64(u64::from(requested)).wait()?.contains(&1))
    }

    /// Every `hash_every_steps` steps, compares a hash of the parameters across ranks.
    fn check_parameters_agree(&self) -> Result<(), TrainError> {
        let Some(dp) = &self.dp else { return Ok(()) };
        if dp.hash_every_steps == 0 || !self.state.step.is_multiple_of(dp.hash_every_steps) {
            return Ok(());
        }
        let hashes = dp.collective.all_gather_u64(params_hash(&self.model)).wait()?;
        if hashes.iter().any(|&h| h != hashes[0]) {
            return Err(TrainError::Diverged(format!(
                "parameters differ across ranks at step {}: hashes {hashes:x?}",
                self.state.step
            )));
        }
        Ok(())
    }

    fn observe(&mut self, r: &StepReport) {
        let seconds = r.duration.as_secs_f64().max(1e-9);
        let alpha = if self.state.step <= 1 { 1.0 } else { 0.1 };
        self.wait_share += alpha * (r.data_wait.as_secs_f64() / seconds - self.wait_share);
        self.collective_wait_share += alpha * (r.collective_wait.as_secs_f64() / seconds - self.collective_wait_share);
        self.scenes_per_second += alpha * (r.scenes as f64 / seconds - self.scenes_per_second);
        let Some(m) = &self.metrics else { return };
        m.steps.inc();
        m.step_seconds.observe(seconds);
        m.data_wait_seconds.observe(r.data_wait.as_secs_f64());
        m.data_wait_ratio.set(self.wait_share);
        if self.dp.is_some() {
            m.allreduce_seconds.observe(r.communication.as_secs_f64());
            m.allreduce_wait_ratio.set(self.collective_wait_share);
            m.allreduce_bytes.inc_by(r.bytes_sent);
        }
        m.readbacks.inc_by(r.transfers.readbacks);
        m.bytes_to_host.inc_by(r.transfers.bytes_to_host);
        m.uploads.inc_by(r.transfers.uploads);
        m.bytes_to_device.inc_by(r.transfers.bytes_to_device);
        m.scenes_per_second.set(self.scenes_per_second);
        m.learning_rate.set(r.learning_rate);
        m.epoch.set(r.position.epoch as i64);
        m.stage.set(i64::from(r.stage == Winner::Marginal));
        if let Some(next) = self.next_position() {
            m.next_epoch.set(next.epoch as i64);
            m.next_batch.set(next.batch as i64);
        }
        m.loss_scale.set(r.loss_scale.map_or(1.0, f64::from));
        if r.overflow {
            m.overflow_steps.inc();
        }
        if r.skipped {
            m.skipped_steps.inc();
        } else {
            m.loss.set(r.loss);
            m.nll.set(r.nll);
            m.cross_entropy.set(r.cross_entropy);
            m.gradient_norm.set(r.gradient_norm);
            m.scenes.inc_by(r.scenes as u64);
            m.samples.inc_by((r.scenes * self.config.model.views_per_scene) as u64);
        }
        if let Some(rss) = resident_memory_bytes() {
            m.resident_memory.set(rss as i64);
        }
    }

    /// Validates the current weights with the loss of the current stage.
    pub fn validate(&mut self, set: &mut ValidationSet) -> Result<ValidationReport, TrainError> {
        let started = Instant::now();
        let model = self.model.valid();
        let device = self.device.clone().inner();
        let stage = stage_of(&self.config, self.state.epoch.min(self.config.epochs() - 1));
        let shard = self.dp.as_ref().map_or((0, 1), |dp| (dp.rank(), dp.world_size()));
        let (mut sums, mut official) = set.evaluate(&model, &self.config.model, stage, &device, shard)?;
        if let Some(dp) = &self.dp {
            // Every rank's share (its sums, then its metrics' accumulators), added in rank
            // order: each rank reports the same figures.
            let mut ours = sums.to_bytes();
            ours.extend(official.as_ref().map(OfficialSums::to_bytes).unwrap_or_default());
            let shares = dp.collective.all_gather_bytes(&ours)?;
            sums = ValidationSums::default();
            let mut merged = set.official.as_ref().map(ValidationScoring::start);
            for share in &shares {
                let (theirs, their_official) = share.split_at(ValidationSums::BYTES.min(share.len()));
                sums.add_bytes(theirs)?;
                if let Some(merged) = &mut merged {
                    merged.merge_bytes(their_official).map_err(TrainError::Official)?;
                }
            }
            official = merged;
        }
        let mut report = sums.report();
        if let (Some(sums), Some(scoring)) = (official, &mut set.official) {
            report.official = scoring.finish(sums);
        }
        tracing::info!(
            step = self.state.step,
            loss = report.loss,
            min_ade = report.min_ade,
            min_fde = report.min_fde,
            cv_ade = report.constant_velocity_ade,
            seconds = started.elapsed().as_secs_f64(),
            "validation on {} scenes",
            report.scenes
        );
        if let Some(m) = &self.metrics {
            m.validation_loss.set(report.loss);
            m.validation_min_ade.set(report.min_ade);
            m.validation_min_fde.set(report.min_fde);
        }
        if let Some(history) = &mut self.history {
            history.validation(self.state.step, stage, &report)?;
        }
        self.last_validation = Some(report.clone());
        Ok(report)
    }

    /// Writes a checkpoint of the current state and keeps the newest `keep_last`; only rank 0
    /// writes (every rank's state is the same).
    pub fn save_checkpoint(&mut self) -> Result<Option<Checkpoint>, TrainError> {
        if self.rank() != 0 {
            return Ok(None);
        }
        if let Some(history) = &mut self.history {
            history.sync()?;
        }
        let started = Instant::now();
        let config_toml = self.config.to_toml();
        let (model, optimizer) = (&self.model, &self.optimizer);
        let (saved, bytes) =
            checkpoint::save(&self.checkpoints, &self.state, &config_toml, self.config.checkpoint.keep_last, |dir| {
                save_record(model, &dir.join(checkpoint::MODEL_FILE))?;
                save_optimizer(optimizer, &dir.join(checkpoint::OPTIMIZER_FILE))
            })
            .map_err(TrainError::NotSaved)?;
        let seconds = started.elapsed().as_secs_f64();
        tracing::info!(step = self.state.step, bytes, seconds, "checkpoint {}", saved.dir.display());
        if let Some(m) = &self.metrics {
            m.checkpoint_seconds.observe(seconds);
            m.checkpoint_bytes.set(bytes as i64);
        }
        Ok(Some(saved))
    }
}

/// Writes weights made elsewhere as a checkpoint folder `dir`: `model`, a fresh optimizer's
/// state, step 0, and `config` (whose `[model]` is the weights'). `origin` says where the
/// weights came from; `train --resume <dir>` fine-tunes from it.
pub fn save_weights_checkpoint(
    dir: &std::path::Path,
    config: &TrainConfig,
    model: &SceneMotion,
    origin: &str,
) -> Result<Checkpoint, TrainError> {
    let state = fresh_state(config, Some(origin.to_owned()));
    Ok(checkpoint::save_as(dir, &state, &config.to_toml(), |partial| {
        save_record(model, &partial.join(checkpoint::MODEL_FILE))?;
        save_optimizer(&optimizer(config), &partial.join(checkpoint::OPTIMIZER_FILE))
    })?)
}

/// Writes the optimizer state (the same state always gives the same bytes).
fn save_optimizer(optimizer: &MultiTensorAdamW, path: &std::path::Path) -> Result<(), TrainError> {
    optimizer.save(path).map_err(|e| {
        TrainError::from(CheckpointError::Invalid { path: path.display().to_string(), message: e.to_string() })
    })
}

/// The batch must be the one the plan says comes now.
fn check_position(batch: &scenemotion_samples::BatchRef<'_>, expected: Position) -> Result<(), TrainError> {
    let got = Position { epoch: batch.epoch, batch: batch.batch_index };
    if got != expected {
        return Err(TrainError::OutOfOrder { expected: expected.to_string(), got: got.to_string() });
    }
    Ok(())
}

/// The stage an epoch belongs to.
pub fn stage_of(config: &TrainConfig, epoch: u64) -> Winner {
    if epoch < config.schedule.joint_epochs { Winner::Joint } else { Winner::Marginal }
}

fn stage_name(stage: Winner) -> &'static str {
    match stage {
        Winner::Joint => "joint",
        Winner::Marginal => "marginal",
    }
}
