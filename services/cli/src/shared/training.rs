//! A trainer rank's whole run, shared by `train` and `smoke`: the config resolved and checked,
//! the data opened (in process, from a sample cache, or from workers, whose plan `worker` takes
//! from here too), the job joined, resumed from its checkpoint and trained to the end.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use scenemotion_checkpoint::{self as checkpoint, Checkpoint};
use scenemotion_collective::{Collective, Options, Rendezvous};
use scenemotion_evaluation::official::ValidationScoring;
use scenemotion_samples::cache::SampleCache;
use scenemotion_samples::order::{Sampling, Share};
use scenemotion_samples::{Augmentation, Ranking, SceneSource};
use scenemotion_telemetry::trainer::TrainerMetrics;
use scenemotion_training::config::{DataSource, DatasetName};
use scenemotion_training::distributed::DataParallel;
use scenemotion_training::trainer::RunEnd;
use scenemotion_training::{StepReport, TrainConfig, Trainer, ValidationSet};
use scenemotion_transport::shm::ShmSource;
use scenemotion_transport::{BatchSource, InProcess, IndexedSource, Plan, Position};

use super::evaluation::GroundTruth;
use super::inputs::open_scenarios;
use super::progress;

/// What a finished `train` call did.
pub struct Outcome {
    pub trainer: Trainer,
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

pub fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Where a run's TensorBoard history is and the command that opens it.
pub fn history_line(run_out: &str) -> String {
    let dir = scenemotion_training::history::events_dir(run_out);
    format!(
        "history (TensorBoard event files): {}; open it with `tensorboard --logdir {}`",
        dir.display(),
        dir.display()
    )
}

fn find_checkpoint(config: &TrainConfig, resume: &str) -> anyhow::Result<Option<Checkpoint>> {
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

pub fn open_train(config: &TrainConfig) -> anyhow::Result<Box<dyn SceneSource + Send>> {
    if let Some(dir) = &config.data.train_cache {
        let cache = SampleCache::open(Path::new(dir))?;
        if cache.ranking != Ranking::Training {
            bail!("{dir} was built with the {:?} ranking; training needs the training ranking", cache.ranking);
        }
        if cache.dims != config.data.dataset.dims() {
            bail!(
                "{dir} holds views of another horizon than data.dataset = \"{}\" ({:?})",
                config.data.dataset.name(),
                cache.dims
            );
        }
        return Ok(Box::new(cache));
    }
    let scenarios = open_scenarios(&config.data.train, config.data.skip_corrupt)?;
    check_dataset(&scenarios, config, "data.train")?;
    Ok(Box::new(IndexedSource::new(scenarios, config.data.dataset.dims(), Ranking::Training, config.data.skip_corrupt)))
}

/// Refuses scenarios of another dataset than the run config's (the horizon differs).
pub fn check_dataset(
    scenarios: &scenemotion_formats::index::IndexedScenarios,
    config: &TrainConfig,
    what: &str,
) -> anyhow::Result<()> {
    let found = match scenarios.dataset().map_err(anyhow::Error::msg)? {
        scenemotion_formats::Dataset::Womd => DatasetName::Womd,
        scenemotion_formats::Dataset::Av2 => DatasetName::Av2,
    };
    anyhow::ensure!(
        found == config.data.dataset,
        "{what} holds {} scenarios but data.dataset = \"{}\": one run trains on one dataset (for AV2 set data.dataset = \"av2\" and model.future = 60)",
        found.name(),
        config.data.dataset.name()
    );
    Ok(())
}

fn list(changes: &[scenemotion_training::config::Change]) -> String {
    changes.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
}

/// `host:port` with the port moved up by the local rank, so that trainers sharing a machine
/// do not collide (port 0 stays 0: any free port).
fn per_local_rank(addr: &str, local_rank: usize) -> anyhow::Result<String> {
    let (host, port) = addr.rsplit_once(':').with_context(|| format!("metrics.addr {addr:?} is not host:port"))?;
    let port: u16 = port.parse().with_context(|| format!("metrics.addr {addr:?}: bad port"))?;
    let port = if port == 0 { 0 } else { port + local_rank as u16 };
    Ok(format!("{host}:{port}"))
}

/// Joins the data-parallel job of the rendezvous; the job's token comes from
/// `SCENEMOTION_JOB_TOKEN`.
fn join_job(trainer: Trainer, rv: &Rendezvous, config: &TrainConfig) -> anyhow::Result<Trainer> {
    let token = std::env::var("SCENEMOTION_JOB_TOKEN").context(
        "SCENEMOTION_JOB_TOKEN is not set: every rank of a job needs the same secret token (the launcher sets it)",
    )?;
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
    Ok(trainer.with_data_parallel(dp)?)
}

/// This rank's batch plan; a split or a configuration that gives no step is an error that
/// says why and what to change.
pub fn plan(config: &TrainConfig, scenes: usize, rank: usize, world_size: usize) -> anyhow::Result<Plan> {
    if scenes == 0 {
        bail!(
            "data.train holds no scenes{}: there is nothing to train on",
            if config.data.skip_corrupt { " that could be read (the rest were skipped as corrupt)" } else { "" }
        );
    }
    anyhow::ensure!(scenes >= world_size, "{scenes} training scenes cannot feed {world_size} trainers");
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
        bail!(
            "an epoch gives no batch: data.sampling = \"{sampling}\" makes an epoch of {} of data.train's {scenes} scenes, fewer than the {world_size} trainer(s) that share it; add scenes, or sample more of them per epoch (data.sampling = \"shuffle\" takes every scene)",
            plan.epoch_len()
        );
    }
    Ok(plan)
}

/// How a run starts from a checkpoint of a scenemotion run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FromCheckpoint {
    /// Resume it exactly: overrides may move paths, metrics, cadence and the step limit only.
    Resume,
    /// A new run from its weights with the overrides applied to its config: step 0, a fresh
    /// optimizer, a run folder of its own.
    Fork,
}

/// Runs (or resumes) a training run; relative data paths are read from the working folder.
/// `stop` asks the run to end after the step in flight, with a checkpoint of it.
pub fn train(
    text: &str,
    overrides: &[String],
    resume: &str,
    from_checkpoint: FromCheckpoint,
    stop: &AtomicBool,
) -> anyhow::Result<Outcome> {
    let mut config = TrainConfig::parse(text, overrides)?;
    let found = find_checkpoint(&config, resume)?;
    let fork = from_checkpoint == FromCheckpoint::Fork;
    if fork && !matches!(&found, Some(c) if c.state.weights_from.is_none() && resume != "auto") {
        bail!("--fork starts a new run from the weights of a run's checkpoint: name it with --resume DIR");
    }
    match &found {
        // Weights made elsewhere: a new run of the command line's config, whose model is the
        // one the weights fit.
        Some(c) if c.state.weights_from.is_some() => {
            let model = c.model_config()?;
            if model != config.model {
                tracing::info!("model configuration taken from {}, whose weights fix it", c.dir.display());
                config.model = model;
                config.check()?;
            }
        }
        // The checkpoint's config is the run's; the command line's overrides apply to it, and
        // for an exact resume they may not change what the run computes.
        Some(c) => {
            let saved = TrainConfig::parse(&c.config_text()?, &[])?;
            let resumed = TrainConfig::parse(&c.config_text()?, overrides)?;
            let changes = resumed.computation_changes(&saved);
            if fork {
                let own = Path::new(&resumed.run.out).join("checkpoints");
                anyhow::ensure!(
                    Path::new(&saved.run.out) != Path::new(&resumed.run.out) && checkpoint::latest(&own)?.is_none(),
                    "--fork starts a new run: give it a run.out of its own (the checkpoint's run writes to {:?}, and {} must hold no checkpoint yet)",
                    saved.run.out,
                    own.display()
                );
                tracing::info!(
                    "a new run from the weights of {}, changing {}",
                    c.dir.display(),
                    if changes.is_empty() { "nothing it computes".to_string() } else { list(&changes) }
                );
            } else if !changes.is_empty() {
                bail!(
                    "resuming {} would change what the run computes: {}. A resumed run continues exactly as it was (only paths, metrics, checkpoint cadence, validation, time limits and schedule.max_steps may change): drop those overrides, or pass --fork for a new run from these weights",
                    c.dir.display(),
                    list(&changes)
                );
            }
            config = resumed;
        }
        None => {}
    }
    // 0 is the CPU's one device (the Slurm task script sets it whatever the backend).
    if let (Some(index @ 1..), "cpu") = (config.backend.device_index, config.backend.name.as_str()) {
        bail!(
            "backend.device_index = {index} (--device-index) picks a GPU, and the cpu backend has none: drop it, or run with --backend wgpu"
        );
    }
    let rv = Rendezvous::from_env()?.unwrap_or_else(Rendezvous::single);
    let device =
        crate::shared::device::device_for(&config.backend.name, config.backend.device_index.unwrap_or(rv.local_rank))?;
    tracing::info!(rank = rv.rank, "device {device:?} on runtime {}", crate::shared::device::runtime_name(&device));
    scenemotion_model::ops::attention::set_gpu_tiles(config.backend.attention_tiles);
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
    // What would make the run fail later is found before the model is built.
    let scenes = open_train(&config)?;
    let plan = plan(&config, scenes.len(), rv.rank, rv.world_size)?;
    if config.data.source == DataSource::Workers {
        scenemotion_transport::shm::check_shm_space(plan.max_batch_bytes(), config.data.workers)?;
    }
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
    let mut validation = if config.data.val.is_empty() {
        None
    } else {
        let scenarios = open_scenarios(&config.data.val, config.data.skip_corrupt)?;
        check_dataset(&scenarios, &config, "data.val")?;
        let dims = config.data.dataset.dims();
        let source = IndexedSource::new(scenarios, dims, Ranking::Evaluation, config.data.skip_corrupt);
        let mut set =
            ValidationSet::new(Box::new(source), dims, config.validation.max_scenes, config.validation.batch_scenes);
        if config.validation.official_metrics {
            let files = GroundTruth { data: config.data.val.clone(), dataset: None }.files()?;
            set.official = Some(ValidationScoring::new(files, set.scenes)?);
        }
        Some(set)
    };

    let total = plan.epochs * plan.batches_per_epoch();
    let limit = if config.schedule.max_steps > 0 { total.min(config.schedule.max_steps) } else { total };
    if rv.rank == 0 {
        tracing::info!("{}", history_line(&config.run.out));
    }
    let bar = progress(limit, "training");
    bar.set_position(trainer.state.step.min(limit));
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
    if already_complete {
        tracing::info!(
            step = trainer.state.step,
            "the checkpoint resumed from completed the schedule already: nothing to train"
        );
    }
    let end = if already_complete {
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
        bar.set_position(r.step);
        bar.set_message(format!("training, loss {:.3}", r.loss));
        if r.step.is_multiple_of(50) {
            let waiting = r.collective_wait.as_secs_f64() / r.duration.as_secs_f64().max(1e-9);
            tracing::info!(step = r.step, batch = %r.position, loss = r.loss, lr = r.learning_rate, grad_norm = r.gradient_norm, collective_wait_share = waiting, "step");
        }
    })?
    };
    bar.finish_and_clear();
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
