//! A trainer rank's whole run, as `train` and `smoke` start it: the config resolved against the
//! checkpoint it resumes (or forks), the device, the metrics endpoint, the data (in process,
//! from a sample cache, or from workers, whose plan `worker` takes from here too), the job
//! joined, and the run trained to its end.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use burn::prelude::Device;
use scenemotion_checkpoint::{self as checkpoint, Checkpoint};
use scenemotion_collective::{Collective, Options, Rendezvous};
use scenemotion_evaluation::official::ValidationScoring;
use scenemotion_formats::index::IndexedScenarios;
use scenemotion_samples::cache::SampleCache;
use scenemotion_samples::order::{Sampling, Share};
use scenemotion_samples::{Augmentation, Ranking, SceneSource};
use scenemotion_telemetry::trainer::TrainerMetrics;
use scenemotion_transport::shm::ShmSource;
use scenemotion_transport::{BatchSource, InProcess, IndexedSource, Plan, Position};

use crate::config::{Change, DataSource, DatasetName};
use crate::distributed::DataParallel;
use crate::trainer::RunEnd;
use crate::{StepReport, TrainConfig, TrainError, Trainer, ValidationSet};

/// How a run starts from a checkpoint of a scenemotion run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FromCheckpoint {
    /// Resume it exactly: overrides may move paths, metrics, cadence and the step limit only.
    Resume,
    /// A new run from its weights with the overrides applied to its config: step 0, a fresh
    /// optimizer, a run folder of its own.
    Fork,
}

/// What a run is asked to be: its config text with `key=value` overrides, and where it starts.
pub struct RunRequest<'a> {
    pub config_text: &'a str,
    pub overrides: &'a [String],
    /// `auto` (the newest complete checkpoint of the run, or a fresh start), `none`, or a
    /// checkpoint folder.
    pub resume: &'a str,
    pub from_checkpoint: FromCheckpoint,
}

/// What the caller of a run provides: the devices its build has, and what to show of the run.
/// Every method but `device` may do nothing.
pub trait RunHooks: Sync {
    /// The device of the backend `name` (`cpu`, `wgpu`) with index `index`, or why there is
    /// none in this build or on this machine.
    fn device(&self, name: &str, index: usize) -> Result<Device, String>;
    /// What a device's kernels run on, for the log.
    fn runtime(&self, _device: &Device) -> String {
        "flex".into()
    }
    /// How far indexing the run's data has come: sources done, of total.
    fn indexing(&self, _done: u64, _total: u64) {}
    /// Before the first step: the steps done already and the run's step limit.
    fn started(&mut self, _done: u64, _limit: u64) {}
    /// After each step.
    fn stepped(&mut self, _report: &StepReport) {}
}

/// What a finished run did.
pub struct Outcome {
    pub trainer: Trainer,
    /// The first and the last (up to 20) losses of the steps not skipped.
    pub first_loss: Option<f64>,
    pub last_losses: Vec<f64>,
    pub steps: u64,
    pub scenes: u64,
    pub seconds: f64,
    pub metrics_addr: Option<std::net::SocketAddr>,
    pub end: RunEnd,
    /// The checkpoint resumed from had completed the schedule already (a requeued job that
    /// had finished): nothing was trained.
    pub already_complete: bool,
}

fn refused(message: impl Into<String>) -> TrainError {
    TrainError::Refused(message.into())
}

fn find_checkpoint(config: &TrainConfig, resume: &str) -> Result<Option<Checkpoint>, TrainError> {
    match resume {
        "none" => Ok(None),
        "auto" => Ok(checkpoint::newest_good(&Path::new(&config.run.out).join("checkpoints"))?),
        path => {
            let c = Checkpoint::open(Path::new(path))?;
            if !c.verify()? {
                tracing::warn!("{path}: written without digests (format 1), used unverified");
            }
            Ok(Some(c))
        }
    }
}

/// The scenarios of a split named in the config (`what`: its key), checked to be the run's
/// dataset.
pub fn open_split(
    inputs: &[String],
    config: &TrainConfig,
    what: &str,
    progress: scenemotion_transport::inputs::Progress<'_>,
) -> Result<IndexedScenarios, TrainError> {
    let scenarios = scenemotion_transport::inputs::open_scenarios(inputs, config.data.skip_corrupt, progress)?;
    check_dataset(&scenarios, config, what)?;
    Ok(scenarios)
}

/// The training scenes: the sample cache, or the scenarios of `data.train`.
pub fn open_train(
    config: &TrainConfig,
    progress: scenemotion_transport::inputs::Progress<'_>,
) -> Result<Box<dyn SceneSource + Send>, TrainError> {
    if let Some(dir) = &config.data.train_cache {
        let cache = SampleCache::open(Path::new(dir))?;
        if cache.ranking != Ranking::Training {
            return Err(refused(format!(
                "{dir} was built with the {:?} ranking; training needs the training ranking",
                cache.ranking
            )));
        }
        if cache.dims != config.data.dataset.dims() {
            return Err(refused(format!(
                "{dir} holds views of another horizon than data.dataset = \"{}\" ({:?})",
                config.data.dataset.name(),
                cache.dims
            )));
        }
        return Ok(Box::new(cache));
    }
    let scenarios = open_split(&config.data.train, config, "data.train", progress)?;
    Ok(Box::new(IndexedSource::new(scenarios, config.data.dataset.dims(), Ranking::Training, config.data.skip_corrupt)))
}

/// Refuses scenarios of another dataset than the run config's (the horizon differs).
pub fn check_dataset(scenarios: &IndexedScenarios, config: &TrainConfig, what: &str) -> Result<(), TrainError> {
    let found = match scenarios.dataset().map_err(refused)? {
        scenemotion_formats::Dataset::Womd => DatasetName::Womd,
        scenemotion_formats::Dataset::Av2 => DatasetName::Av2,
    };
    if found != config.data.dataset {
        return Err(refused(format!(
            "{what} holds {} scenarios but data.dataset = \"{}\": one run trains on one dataset (for AV2 set data.dataset = \"av2\" and model.future = 60)",
            found.name(),
            config.data.dataset.name()
        )));
    }
    Ok(())
}

fn list(changes: &[Change]) -> String {
    changes.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
}

/// `host:port` with the port moved up by the local rank, so that trainers sharing a machine
/// do not collide (port 0 stays 0: any free port).
fn per_local_rank(addr: &str, local_rank: usize) -> Result<String, TrainError> {
    let (host, port) =
        addr.rsplit_once(':').ok_or_else(|| refused(format!("metrics.addr {addr:?} is not host:port")))?;
    let port: u16 = port.parse().map_err(|_| refused(format!("metrics.addr {addr:?}: bad port")))?;
    let port = if port == 0 { 0 } else { port.saturating_add(local_rank as u16) };
    Ok(format!("{host}:{port}"))
}

/// Joins the data-parallel job of the rendezvous; the job's token comes from
/// `SCENEMOTION_JOB_TOKEN`.
fn join_job(trainer: Trainer, rv: &Rendezvous, config: &TrainConfig) -> Result<Trainer, TrainError> {
    let token = std::env::var("SCENEMOTION_JOB_TOKEN").map_err(|_| {
        refused(
            "SCENEMOTION_JOB_TOKEN is not set: every rank of a job needs the same secret token (the launcher sets it)",
        )
    })?;
    let d = &config.distributed;
    let options = Options {
        token,
        timeout: Duration::from_secs(d.timeout_s),
        join_timeout: Duration::from_secs(d.join_timeout_s),
        chunk_bytes: d.chunk_kb * 1024,
        bind_host: d.bind_host.clone(),
        transport: d.transport,
        ..Options::new("")
    };
    tracing::info!(rank = rv.rank, world_size = rv.world_size, store = %format!("{}:{}", rv.master_addr, rv.master_port), origin = rv.origin, "joining the job");
    let collective = Collective::connect(rv, options)?;
    let dp = DataParallel {
        collective,
        bucket_elements: (d.bucket_mb * 1e6 / 4.0) as usize,
        hash_every_steps: d.hash_every_steps,
    };
    trainer.with_data_parallel(dp)
}

/// This rank's batch plan; a split or a configuration that gives no step is an error that
/// says why and what to change.
pub fn plan(config: &TrainConfig, scenes: usize, rank: usize, world_size: usize) -> Result<Plan, TrainError> {
    if scenes == 0 {
        return Err(refused(format!(
            "data.train holds no scenes{}: there is nothing to train on",
            if config.data.skip_corrupt { " that could be read (the rest were skipped as corrupt)" } else { "" }
        )));
    }
    if scenes < world_size {
        return Err(refused(format!("{scenes} training scenes cannot feed {world_size} trainers")));
    }
    let plan = Plan {
        seed: config.run.seed,
        epochs: config.epochs(),
        sampling: config.sampling()?,
        share: Share { rank, world_size, batch_scenes: config.data.batch_scenes },
        dims: config.data.dataset.dims(),
        augmentation: config.data.augment.then_some(Augmentation::PAPER),
        scenes,
    };
    if plan.batches_per_epoch() == 0 {
        let sampling = match plan.sampling {
            Sampling::Shuffle => "shuffle".to_string(),
            Sampling::Draws { fraction } => format!("draws={fraction}"),
        };
        return Err(refused(format!(
            "an epoch gives no batch: data.sampling = \"{sampling}\" makes an epoch of {} of data.train's {scenes} scenes, fewer than the {world_size} trainer(s) that share it; add scenes, or sample more of them per epoch (data.sampling = \"shuffle\" takes every scene)",
            plan.epoch_len()
        )));
    }
    Ok(plan)
}

/// The run's config: the request's (`config`), or, when it resumes a checkpoint, the
/// checkpoint's with the overrides applied (and for an exact resume, refused where they change
/// what it computes).
fn resolve(
    request: &RunRequest<'_>,
    mut config: TrainConfig,
    found: &Option<Checkpoint>,
) -> Result<TrainConfig, TrainError> {
    let fork = request.from_checkpoint == FromCheckpoint::Fork;
    if fork && !matches!(found, Some(c) if c.state.weights_from.is_none() && request.resume != "auto") {
        return Err(refused(
            "--fork starts a new run from the weights of a run's checkpoint: name it with --resume DIR",
        ));
    }
    match found {
        // Weights made elsewhere: a new run of the request's config, whose model is the one the
        // weights fit.
        Some(c) if c.state.weights_from.is_some() => {
            let model = c.model_config()?;
            if model != config.model {
                tracing::info!("model configuration taken from {}, whose weights fix it", c.dir.display());
                config.model = model;
                config.check()?;
            }
        }
        Some(c) => {
            let saved = TrainConfig::parse(&c.config_text()?, &[])?;
            let resumed = TrainConfig::parse(&c.config_text()?, request.overrides)?;
            let changes = resumed.computation_changes(&saved);
            if fork {
                let own = Path::new(&resumed.run.out).join("checkpoints");
                if Path::new(&saved.run.out) == Path::new(&resumed.run.out) || checkpoint::latest(&own)?.is_some() {
                    return Err(refused(format!(
                        "--fork starts a new run: give it a run.out of its own (the checkpoint's run writes to {:?}, and {} must hold no checkpoint yet)",
                        saved.run.out,
                        own.display()
                    )));
                }
                tracing::info!(
                    "a new run from the weights of {}, changing {}",
                    c.dir.display(),
                    if changes.is_empty() { "nothing it computes".to_string() } else { list(&changes) }
                );
            } else if !changes.is_empty() {
                return Err(refused(format!(
                    "resuming {} would change what the run computes: {}. A resumed run continues exactly as it was (only paths, metrics, checkpoint cadence, validation, time limits and schedule.max_steps may change): drop those overrides, or pass --fork for a new run from these weights",
                    c.dir.display(),
                    list(&changes)
                )));
            }
            config = resumed;
        }
        None => {}
    }
    // 0 is the CPU's one device (the Slurm task script sets it whatever the backend).
    if let (Some(index @ 1..), "cpu") = (config.backend.device_index, config.backend.name.as_str()) {
        return Err(refused(format!(
            "backend.device_index = {index} (--device-index) picks a GPU, and the cpu backend has none: drop it, or run with --backend wgpu"
        )));
    }
    Ok(config)
}

pub fn validation_set(
    config: &TrainConfig,
    progress: scenemotion_transport::inputs::Progress<'_>,
) -> Result<Option<ValidationSet>, TrainError> {
    if config.data.val.is_empty() {
        return Ok(None);
    }
    let scenarios = open_split(&config.data.val, config, "data.val", progress)?;
    let dims = config.data.dataset.dims();
    let source = IndexedSource::new(scenarios, dims, Ranking::Evaluation, config.data.skip_corrupt);
    let set = ValidationSet::new(source, dims, config.validation.max_scenes, config.validation.batch_scenes);
    Ok(Some(match config.validation.official_metrics {
        true => set.with_official_metrics(ValidationScoring::new(config.data.dataset.dataset())),
        false => set,
    }))
}

/// Runs (or resumes) a training run as this process's rank of the job its environment names
/// (torchrun's, Slurm's or Kubernetes' variables; one rank without them). Relative data paths
/// are read from the working folder. `stop` asks the run to end after the step in flight, with a
/// checkpoint of it.
pub fn train(request: &RunRequest<'_>, hooks: &mut dyn RunHooks, stop: &AtomicBool) -> Result<Outcome, TrainError> {
    let requested = TrainConfig::parse(request.config_text, request.overrides)?;
    let found = find_checkpoint(&requested, request.resume)?;
    let config = resolve(request, requested, &found)?;
    let fork = request.from_checkpoint == FromCheckpoint::Fork;
    let rv = Rendezvous::from_env()?.unwrap_or_else(Rendezvous::single);
    let device = hooks
        .device(&config.backend.name, config.backend.device_index.unwrap_or(rv.local_rank))
        .map_err(TrainError::Device)?;
    tracing::info!(rank = rv.rank, "device {device:?} on runtime {}", hooks.runtime(&device));
    let registry = scenemotion_telemetry::registry(&[("job", config.run.job.clone()), ("rank", rv.rank.to_string())])?;
    let metrics = TrainerMetrics::register(&registry, &config.backend.name, env!("CARGO_PKG_VERSION"))?;
    let metrics_addr = match config.metrics.addr.as_str() {
        "" => None,
        addr => {
            let addr = per_local_rank(addr, rv.local_rank)?;
            let (bound, _) = scenemotion_telemetry::serve(registry.clone(), &addr)?;
            tracing::info!(rank = rv.rank, "metrics on http://{bound}/metrics");
            Some(bound)
        }
    };
    if rv.rank == 0 {
        tracing::info!("{}", crate::history::history_line(&config.run.out));
    }
    // What would make the run fail later is found before the model is built.
    let shared: &dyn RunHooks = &*hooks;
    let indexing = |done, total| shared.indexing(done, total);
    let scenes = open_train(&config, &indexing)?;
    let plan = plan(&config, scenes.len(), rv.rank, rv.world_size)?;
    if config.data.source == DataSource::Workers {
        scenemotion_transport::shm::check_shm_space(plan.max_batch_bytes(), config.data.workers)?;
    }
    let mut validation = validation_set(&config, &indexing)?;
    let mut trainer = match &found {
        Some(c) if c.state.weights_from.is_some() || fork => {
            Trainer::fine_tune(config.clone(), &device, c, Some(metrics))?
        }
        Some(c) => Trainer::resume(config.clone(), &device, c, Some(metrics))?,
        None => Trainer::new(config.clone(), &device, Some(metrics)),
    };
    if rv.world_size > 1 {
        trainer = join_job(trainer, &rv, &config)?;
    }
    let from = trainer.next_position().unwrap_or(Position { epoch: plan.epochs, batch: 0 });
    let mut source: Box<dyn BatchSource> = match config.data.source {
        DataSource::InProcess => Box::new(InProcess::new(plan.clone(), scenes, from)),
        DataSource::Workers => {
            drop(scenes);
            Box::new(ShmSource::new(
                &config.run.job,
                rv.rank,
                config.data.workers,
                plan.clone(),
                from,
                Duration::from_secs(config.data.stall_timeout_s),
            )?)
        }
    };

    let total = plan.epochs * plan.batches_per_epoch();
    let limit = if config.schedule.max_steps > 0 { total.min(config.schedule.max_steps) } else { total };
    hooks.started(trainer.state.step.min(limit), limit);
    tracing::info!(
        steps = limit,
        done = trainer.state.step,
        from = %from,
        batches_per_epoch = plan.batches_per_epoch(),
        epochs = plan.epochs,
        "training on {} scenes, {} parameters",
        plan.scenes,
        burn::module::Module::num_params(trainer.model())
    );
    let started = Instant::now();
    let (mut first_loss, mut last_losses, mut steps, mut trained) = (None, Vec::new(), 0u64, 0u64);
    let already_complete = trainer.next_position().is_none();
    let end = if already_complete {
        tracing::info!(
            step = trainer.state.step,
            "the checkpoint resumed from completed the schedule already: nothing to train"
        );
        RunEnd::Finished
    } else {
        trainer.run(source.as_mut(), validation.as_mut(), stop, &mut |r: &StepReport| {
            steps += 1;
            if !r.skipped {
                trained += r.scenes as u64;
                first_loss.get_or_insert(r.loss);
                last_losses.push(r.loss);
                if last_losses.len() > 20 {
                    last_losses.remove(0);
                }
            }
            if r.step.is_multiple_of(50) {
                let waiting = r.collective_wait.as_secs_f64() / r.duration.as_secs_f64().max(1e-9);
                tracing::info!(step = r.step, batch = %r.position, loss = r.loss, lr = r.learning_rate, grad_norm = r.gradient_norm, collective_wait_share = waiting, "step");
            }
            hooks.stepped(r);
        })?
    };
    Ok(Outcome {
        trainer,
        first_loss,
        last_losses,
        steps,
        scenes: trained,
        seconds: started.elapsed().as_secs_f64(),
        metrics_addr,
        end,
        already_complete,
    })
}
