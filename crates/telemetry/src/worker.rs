//! Metrics of a preprocessing worker.

use prometheus::{Histogram, HistogramOpts, IntCounter, Registry};

use crate::{TelemetryError, duration_buckets};

pub struct WorkerMetrics {
    pub scenes_built: IntCounter,
    pub batches_published: IntCounter,
    pub batch_build_seconds: Histogram,
    pub publish_wait_seconds: Histogram,
    pub skipped_scenes: IntCounter,
}

impl WorkerMetrics {
    pub fn register(registry: &Registry) -> Result<Self, TelemetryError> {
        let m = WorkerMetrics {
            scenes_built: IntCounter::new("worker_scenes_built_total", "Scenes built into batches")?,
            batches_published: IntCounter::new("worker_batches_published_total", "Batches sent to the trainer")?,
            batch_build_seconds: Histogram::with_opts(
                HistogramOpts::new("worker_batch_build_seconds", "Time to build one batch in shared memory")
                    .buckets(duration_buckets()),
            )?,
            publish_wait_seconds: Histogram::with_opts(
                HistogramOpts::new(
                    "worker_publish_wait_seconds",
                    "Time a send waited for the trainer to make room (back-pressure)",
                )
                .buckets(duration_buckets()),
            )?,
            skipped_scenes: IntCounter::new(
                "worker_skipped_scenes_total",
                "Scenes left out of their batch: corrupt records, or no agent seen at the current step",
            )?,
        };
        registry.register(Box::new(m.scenes_built.clone()))?;
        registry.register(Box::new(m.batches_published.clone()))?;
        registry.register(Box::new(m.batch_build_seconds.clone()))?;
        registry.register(Box::new(m.publish_wait_seconds.clone()))?;
        registry.register(Box::new(m.skipped_scenes.clone()))?;
        Ok(m)
    }
}
