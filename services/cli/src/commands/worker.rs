use std::time::{Duration, Instant};

use std::path::{Path, PathBuf};

use anyhow::Context;
use scenemotion_checkpoint as checkpoint;
use scenemotion_collective::Rendezvous;
use scenemotion_telemetry::worker::WorkerMetrics;
use scenemotion_training::TrainConfig;
use scenemotion_transport::Position;
use scenemotion_transport::TransportError;
use scenemotion_transport::shm::BatchPublisher;

use crate::shared::data::{DataArgs, PlanArgs};
use crate::shared::numbers;
use crate::shared::stop::{self, Signals};

#[derive(clap::Args)]
pub struct Args {
    /// Take the data, the plan and the job name from the trainer's run config (TOML) and its
    /// overrides, so worker and trainer cannot disagree; the rank comes from the rendezvous
    /// variables (RANK, SLURM_PROCID, JOB_COMPLETION_INDEX) or --rank.
    #[arg(long, conflicts_with_all = ["data", "cache"])]
    config: Option<PathBuf>,
    /// Overrides of the run config (`section.key=value`), with --config.
    #[arg(requires = "config")]
    overrides: Vec<String>,
    #[command(flatten)]
    data: DataArgs,
    #[command(flatten)]
    plan: PlanArgs,
    /// Name of the job: trainers and workers of one job share it (with --config: run.job).
    #[arg(long, default_value = "default")]
    job: String,
    /// This worker's number among its trainer's workers.
    #[arg(long, default_value_t = 0)]
    worker: usize,
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Resume at this position (EPOCH:BATCH): the next batch the trainer needs; with
    /// --config, `auto` is the next batch of the run's newest checkpoint (0:0 without one).
    #[arg(long, default_value = "0:0")]
    from: String,
    /// Serve Prometheus metrics on this address (for example 127.0.0.1:9101).
    #[arg(long)]
    metrics_addr: Option<String>,
    /// Give up when the trainer takes no batch (or never subscribes) for this many seconds.
    #[arg(long, default_value_t = 600, value_parser = numbers::count::<u64>)]
    stall_timeout_s: u64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    stop::install(Signals::Stop);
    anyhow::ensure!(args.worker < args.workers, "--worker must be below --workers");
    let (mut source, plan, job, from) = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            let config = TrainConfig::parse(&text, &args.overrides)?;
            let rv = Rendezvous::from_env()?;
            let (rank, world_size) = rv.map_or((args.plan.rank, args.plan.world_size), |r| (r.rank, r.world_size));
            let (bar, progress) = crate::shared::inputs::indexing_bar();
            let source = scenemotion_training::run::open_train(&config, &progress)?;
            bar.finish_and_clear();
            let plan = scenemotion_training::run::plan(&config, source.len(), rank, world_size)?;
            let from = match args.from.as_str() {
                "auto" => checkpoint::resume_position(&Path::new(&config.run.out).join("checkpoints"))?,
                p => p.parse().map_err(anyhow::Error::msg)?,
            };
            (source, plan, config.run.job, from)
        }
        None => {
            let source = args.data.open()?;
            let plan = args.plan.plan(source.len(), source.dims())?;
            let from: Position = args.from.parse().map_err(anyhow::Error::msg)?;
            (source, plan, args.job.clone(), from)
        }
    };
    let rank = plan.share.rank;
    let registry = scenemotion_telemetry::registry(&[
        ("job", job.clone()),
        ("rank", rank.to_string()),
        ("worker", args.worker.to_string()),
    ])?;
    let metrics = WorkerMetrics::register(&registry)?;
    if let Some(addr) = &args.metrics_addr {
        let (bound, _) = scenemotion_telemetry::serve(registry.clone(), addr)?;
        tracing::info!("metrics on http://{bound}/metrics");
    }
    let mut publisher = BatchPublisher::new(
        &job,
        rank,
        args.worker,
        plan.max_batch_bytes(),
        Duration::from_secs(args.stall_timeout_s),
        stop::flag(),
    )
    .context("opening the trainer's batch service")?;
    let positions = plan.worker_positions(args.worker, args.workers, from);
    tracing::info!(
        job = job,
        rank = rank,
        worker = args.worker,
        batches = positions.len(),
        from = %from,
        "worker starts"
    );
    let mut order: Option<(u64, Vec<usize>)> = None;
    for p in positions {
        if let Some(signal) = stop::requested_by() {
            tracing::info!(worker = args.worker, next = %p, "stopped on request ({signal})");
            return Ok(());
        }
        if order.as_ref().map(|(e, _)| *e) != Some(p.epoch) {
            order = Some((p.epoch, plan.order(p.epoch)));
        }
        let epoch_order = &order.as_ref().expect("set above").1;
        let bytes = plan.share.batch_positions(epoch_order.len(), p.batch as usize).len();
        let bytes = scenemotion_samples::Layout::new(plan.dims, bytes).total_bytes;
        let started = Instant::now();
        let mut report = None;
        let published = publisher.publish(bytes, |buf| {
            let (_, r) = plan.build(source.as_mut(), epoch_order, p, buf)?;
            report = Some(r);
            Ok::<_, scenemotion_transport::TransportError>(())
        });
        let waited = match published {
            Err(TransportError::Stopped) => {
                tracing::info!(worker = args.worker, batch = %p, "stopped on request while its trainer's queue was full");
                return Ok(());
            }
            other => other??,
        };
        let report = report.expect("built before sending");
        metrics.batch_build_seconds.observe((started.elapsed() - waited).as_secs_f64());
        metrics.publish_wait_seconds.observe(waited.as_secs_f64());
        metrics.batches_published.inc();
        metrics.scenes_built.inc_by(report.built as u64);
        if report.skipped > 0 {
            metrics.skipped_scenes.inc_by(report.skipped as u64);
            tracing::warn!(batch = %p, skipped = report.skipped, "scenes left out of their batch");
        }
    }
    tracing::info!(worker = args.worker, "worker done");
    Ok(())
}
