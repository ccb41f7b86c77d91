//! Metrics of a trainer rank. Every name here is exported with the `scenemotion_` prefix and
//! the registry's `job` and `rank` labels.

use prometheus::{Gauge, Histogram, HistogramOpts, IntCounter, IntGauge, Opts, Registry};

use crate::{TelemetryError, duration_buckets};

pub struct TrainerMetrics {
    pub loss: Gauge,
    pub nll: Gauge,
    pub cross_entropy: Gauge,
    pub learning_rate: Gauge,
    pub gradient_norm: Gauge,
    pub step_seconds: Histogram,
    pub data_wait_seconds: Histogram,
    pub data_wait_ratio: Gauge,
    pub steps: IntCounter,
    pub skipped_steps: IntCounter,
    pub overflow_steps: IntCounter,
    pub loss_scale: Gauge,
    pub scenes: IntCounter,
    pub samples: IntCounter,
    pub scenes_per_second: Gauge,
    pub epoch: IntGauge,
    pub stage: IntGauge,
    /// The next batch the trainer needs, as epoch and batch index: where a restarted worker
    /// resumes.
    pub next_epoch: IntGauge,
    pub next_batch: IntGauge,
    pub checkpoint_seconds: Histogram,
    pub checkpoint_bytes: IntGauge,
    pub validation_loss: Gauge,
    pub validation_min_ade: Gauge,
    pub validation_min_fde: Gauge,
    pub resident_memory: IntGauge,
    pub allreduce_seconds: Histogram,
    pub allreduce_wait_ratio: Gauge,
    pub allreduce_bytes: IntCounter,
    pub readbacks: IntCounter,
    pub bytes_to_host: IntCounter,
    pub uploads: IntCounter,
    pub bytes_to_device: IntCounter,
    pub build_info: IntGauge,
}

fn gauge(registry: &Registry, name: &str, help: &str) -> Result<Gauge, TelemetryError> {
    let g = Gauge::new(name, help)?;
    registry.register(Box::new(g.clone()))?;
    Ok(g)
}

fn int_gauge(registry: &Registry, name: &str, help: &str) -> Result<IntGauge, TelemetryError> {
    let g = IntGauge::new(name, help)?;
    registry.register(Box::new(g.clone()))?;
    Ok(g)
}

fn counter(registry: &Registry, name: &str, help: &str) -> Result<IntCounter, TelemetryError> {
    let c = IntCounter::new(name, help)?;
    registry.register(Box::new(c.clone()))?;
    Ok(c)
}

fn histogram(registry: &Registry, name: &str, help: &str) -> Result<Histogram, TelemetryError> {
    let h = Histogram::with_opts(HistogramOpts::new(name, help).buckets(duration_buckets()))?;
    registry.register(Box::new(h.clone()))?;
    Ok(h)
}

impl TrainerMetrics {
    /// Registers the trainer's metrics; `backend` and `version` go into `build_info`'s labels.
    pub fn register(registry: &Registry, backend: &str, version: &str) -> Result<Self, TelemetryError> {
        let build_info = IntGauge::with_opts(
            Opts::new("build_info", "Always 1; labels name the version and the backend")
                .const_label("version", version)
                .const_label("backend", backend),
        )?;
        registry.register(Box::new(build_info.clone()))?;
        build_info.set(1);
        Ok(TrainerMetrics {
            loss: gauge(registry, "train_loss", "Training loss of the last step (NLL + cross-entropy)")?,
            nll: gauge(registry, "train_nll", "Gaussian negative log-likelihood part of the last step's loss")?,
            cross_entropy: gauge(registry, "train_cross_entropy", "Mode cross-entropy part of the last step's loss")?,
            learning_rate: gauge(registry, "train_learning_rate", "Learning rate of the last step")?,
            gradient_norm: gauge(registry, "train_gradient_norm", "Global gradient L2 norm before clipping")?,
            step_seconds: histogram(registry, "train_step_seconds", "Time of one training step, data wait included")?,
            data_wait_seconds: histogram(registry, "train_data_wait_seconds", "Time a step waited for its batch")?,
            data_wait_ratio: gauge(
                registry,
                "train_data_wait_ratio",
                "Share of step time spent waiting for data, over the recent steps",
            )?,
            steps: counter(registry, "train_steps_total", "Training steps taken, skipped ones included")?,
            skipped_steps: counter(
                registry,
                "train_skipped_steps_total",
                "Steps skipped for a non-finite loss or gradient",
            )?,
            overflow_steps: counter(
                registry,
                "train_overflow_skipped_steps_total",
                "Of the skipped steps, those whose f16-mixed scaled gradients overflowed (each halves the loss scale)",
            )?,
            loss_scale: gauge(
                registry,
                "train_loss_scale",
                "f16-mixed's dynamic loss scale after the last step; 1 in f32",
            )?,
            scenes: counter(registry, "train_scenes_total", "Scenes trained on")?,
            samples: counter(registry, "train_samples_total", "Agent-centric views (samples) trained on")?,
            scenes_per_second: gauge(registry, "train_scenes_per_second", "Scenes trained per second, recent steps")?,
            epoch: int_gauge(registry, "train_epoch", "Epoch of the last step")?,
            stage: int_gauge(registry, "train_stage", "Stage of the last step: 0 joint, 1 marginal")?,
            next_epoch: int_gauge(registry, "train_next_epoch", "Epoch of the next batch the trainer needs")?,
            next_batch: int_gauge(
                registry,
                "train_next_batch",
                "Index in its epoch of the next batch the trainer needs",
            )?,
            checkpoint_seconds: histogram(registry, "checkpoint_write_seconds", "Time to write and sync a checkpoint")?,
            checkpoint_bytes: int_gauge(registry, "checkpoint_size_bytes", "Size of the last checkpoint")?,
            validation_loss: gauge(registry, "validation_loss", "Loss on the held-out split")?,
            validation_min_ade: gauge(
                registry,
                "validation_min_ade_meters",
                "minADE over 6 modes on the held-out split",
            )?,
            validation_min_fde: gauge(
                registry,
                "validation_min_fde_meters",
                "minFDE over 6 modes on the held-out split",
            )?,
            resident_memory: int_gauge(registry, "process_resident_memory_bytes", "Resident memory of the process")?,
            allreduce_seconds: histogram(
                registry,
                "allreduce_seconds",
                "Time a step spent in collectives with the other ranks (gradient all-reduce included)",
            )?,
            allreduce_wait_ratio: gauge(
                registry,
                "allreduce_wait_ratio",
                "Share of step time spent blocked on collectives (what copying gradients out did not hide), over the recent steps",
            )?,
            allreduce_bytes: counter(
                registry,
                "allreduce_sent_bytes_total",
                "Bytes this rank sent to its ring neighbour",
            )?,
            readbacks: counter(
                registry,
                "train_device_readbacks_total",
                "Tensors the training steps read back from the device (the input batches aside)",
            )?,
            bytes_to_host: counter(
                registry,
                "train_device_to_host_bytes_total",
                "Bytes of the tensors the training steps read back",
            )?,
            uploads: counter(
                registry,
                "train_device_uploads_total",
                "Tensors the training steps uploaded to the device (the input batches aside)",
            )?,
            bytes_to_device: counter(
                registry,
                "train_host_to_device_bytes_total",
                "Bytes of the tensors the training steps uploaded",
            )?,
            build_info,
        })
    }
}

/// The resident set size of this process, from `/proc/self/statm` (None where there is no
/// procfs).
pub fn resident_memory_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}
