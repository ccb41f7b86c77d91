//! The run configuration: one TOML file (see `configs/`), with `key=value` overrides on the
//! command line applied to the parsed table before it is checked, so an override is validated
//! exactly like the file.

use scenemotion_model::ModelConfig;
use serde::{Deserialize, Serialize};

use crate::TrainError;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub run: RunConfig,
    pub model: ModelConfig,
    pub data: DataConfig,
    pub optim: OptimConfig,
    pub schedule: ScheduleConfig,
    pub checkpoint: CheckpointConfig,
    pub validation: ValidationConfig,
    pub guard: GuardConfig,
    pub metrics: MetricsConfig,
    pub backend: BackendConfig,
    pub distributed: DistributedConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// The job name: labels metrics, names shared-memory services.
    pub job: String,
    /// Run folder: checkpoints go to `<out>/checkpoints`.
    pub out: String,
    /// Seeds the initial weights, the sample order, augmentation and dropout.
    pub seed: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// `womd` or `av2`: which dataset the scenarios are, which fixes the horizon (80 or 60
    /// future steps: `model.future` must match). Scenarios of another dataset are refused.
    pub dataset: DatasetName,
    /// Training scenarios: a dataset index (`.arrow`), WOMD TFRecord shards or AV2 scenario
    /// folders (files, folders, globs).
    pub train: Vec<String>,
    /// Or a sample cache folder written by `scenemotion preprocess` (training ranking).
    pub train_cache: Option<String>,
    /// Held-out scenarios for validation (same forms as `train`); none turns validation off.
    pub val: Vec<String>,
    /// Scenes per training batch (the paper: 28 per GPU).
    pub batch_scenes: usize,
    /// Micro-batches per optimizer step: K batches of `batch_scenes` make the update of one
    /// batch of K x `batch_scenes` (for cards without the memory for it). A step never spans
    /// two epochs, so an epoch's last step may hold fewer.
    pub accumulate: usize,
    /// `shuffle` (a shuffled pass per epoch) or `draws=F` (F of the split drawn with replacement).
    pub sampling: String,
    /// History dropout and the scene-frame shift.
    pub augment: bool,
    /// Count and skip corrupt records instead of stopping.
    pub skip_corrupt: bool,
    /// `in-process` (batches built in the trainer) or `workers` (`scenemotion worker`
    /// processes publishing over shared memory).
    pub source: DataSource,
    /// Worker processes feeding this trainer when `source = "workers"`.
    pub workers: usize,
    /// Give up when no batch arrives for this long.
    pub stall_timeout_s: u64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetName {
    #[default]
    Womd,
    Av2,
}

impl DatasetName {
    /// The view dimensions of the dataset (the paper's, with its horizon).
    pub fn dims(self) -> scenemotion_samples::Dims {
        match self {
            DatasetName::Womd => scenemotion_samples::Dims::WOMD,
            DatasetName::Av2 => scenemotion_samples::Dims::AV2,
        }
    }

    /// The dataset as the readers and metrics name it.
    pub fn dataset(self) -> scenemotion_formats::Dataset {
        match self {
            DatasetName::Womd => scenemotion_formats::Dataset::Womd,
            DatasetName::Av2 => scenemotion_formats::Dataset::Av2,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DatasetName::Womd => "womd",
            DatasetName::Av2 => "av2",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DataSource {
    InProcess,
    Workers,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub weight_decay: f32,
    /// The learning rate halves every this many epochs of a stage (0: it never halves).
    pub halve_every_epochs: u64,
    /// Global gradient-norm clipping (0 turns it off).
    pub clip_norm: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Epochs of joint training (one winning mode per scene), then of marginal fine-tuning.
    pub joint_epochs: u64,
    pub marginal_epochs: u64,
    /// Stop after this many optimizer steps in all (0: run every epoch).
    pub max_steps: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CheckpointConfig {
    /// Write a checkpoint every this many steps (0: only at stage ends and the end of the run).
    pub every_steps: u64,
    /// Checkpoints to keep, at least 1; the newest valid one is never deleted.
    pub keep_last: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ValidationConfig {
    /// Validate every this many epochs (0: only at the end of the run).
    pub every_epochs: u64,
    /// Validate on at most this many held-out scenes (0: all of them).
    pub max_scenes: usize,
    pub batch_scenes: usize,
    /// Also score the scenes with the benchmark's official metrics (Waymo's or AV2's), beside
    /// constant velocity's, in the log and the history.
    pub official_metrics: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuardConfig {
    /// Stop when this many steps in a row had a non-finite loss or gradient.
    pub max_nonfinite_in_row: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// Where `/metrics` and `/healthz` listen (loopback port 19100 by default, clear of
    /// node_exporter's 9100 and the other usual exporters; port 0 picks one; empty turns the
    /// endpoint off).
    pub addr: String,
    /// `[FIRST, LAST]`: steps FIRST to LAST (counted from 1) write their timelines as
    /// Chrome-trace JSON to `<run.out>/trace/rank-<RANK>.json`; empty, none.
    pub trace_steps: Vec<u64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BackendConfig {
    /// `cpu` (burn's flex backend) or `wgpu`.
    pub name: String,
    /// GPU index for `wgpu`; by default the local rank (one GPU per trainer of a machine).
    pub device_index: Option<usize>,
    /// The GPU attention kernels' blocks, `ROWSxCOLS`: threads (queries or keys) per workgroup
    /// and rows of each tile staged in shared memory. Not read by the CPU backend.
    pub attention_tiles: scenemotion_model::ops::attention::GpuTiles,
    /// `f32`, or `f16-mixed`: matrix products and attention in f16, the rest (the weights, the
    /// optimizer's moments, normalisation, softmax statistics, the loss, clipping) in f32,
    /// with dynamic loss scaling. wgpu only.
    pub precision: scenemotion_model::precision::Precision,
    /// The loss scale of f16-mixed's first step (torch.amp's GradScaler starts at 2^16).
    pub loss_scale_start: f32,
    /// The scale doubles after this many steps in a row without an overflow; an overflow halves
    /// it and skips the step.
    pub loss_scale_growth_steps: u64,
    /// Where a step's gradients are unscaled, measured and clipped: `auto` (`device` on wgpu,
    /// `host` otherwise), `device` or `host`.
    pub gradients: GradientPath,
}

/// Where the step works on its gradients.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GradientPath {
    /// `device` on wgpu, `host` otherwise.
    #[default]
    Auto,
    /// Kept on the device. One rank: tensor operations sum, unscale, measure (an f32 norm) and
    /// clip them, and the step reads back only its loss and norm, together. Several ranks: they
    /// are packed on the device into the all-reduce's buckets, each read back once (all reads
    /// queued before the first is waited on), summed with the peers', measured in f64 and
    /// clipped on the host, and uploaded once per bucket.
    Device,
    /// Copied to the host once per parameter: a flat buffer summed with the peers', measured in
    /// f64 and clipped there, then uploaded once per bucket. The CPU backend's path, exact to
    /// the bit from run to run.
    Host,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistributedConfig {
    /// How long any send or receive between ranks may wait before the job stops.
    pub timeout_s: u64,
    /// How long all ranks may take to join.
    pub join_timeout_s: u64,
    /// Gradient all-reduce bucket size.
    pub bucket_mb: f64,
    /// Message size on the ring.
    pub chunk_kb: usize,
    /// Compare parameter hashes across ranks every this many steps (0: never).
    pub hash_every_steps: u64,
    /// Interface the store and the ring listen on.
    pub bind_host: String,
    /// `auto` (shared memory within a host, TCP between hosts), `tcp` or `shm`.
    pub transport: scenemotion_collective::Transport,
}

impl Default for DistributedConfig {
    fn default() -> Self {
        DistributedConfig {
            timeout_s: 120,
            join_timeout_s: 600,
            bucket_mb: 25.0,
            chunk_kb: 1024,
            hash_every_steps: 100,
            bind_host: "0.0.0.0".into(),
            transport: scenemotion_collective::Transport::Auto,
        }
    }
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig { job: "default".into(), out: "runs/default".into(), seed: 0 }
    }
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            dataset: DatasetName::Womd,
            train: Vec::new(),
            train_cache: None,
            val: Vec::new(),
            batch_scenes: 28,
            accumulate: 1,
            sampling: "draws=0.25".into(),
            augment: true,
            skip_corrupt: false,
            source: DataSource::InProcess,
            workers: 1,
            stall_timeout_s: 600,
        }
    }
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig { lr: 2e-4, weight_decay: 0.01, halve_every_epochs: 20, clip_norm: 0.5 }
    }
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig { joint_epochs: 50, marginal_epochs: 40, max_steps: 0 }
    }
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig { every_steps: 1000, keep_last: 3 }
    }
}

impl Default for ValidationConfig {
    fn default() -> Self {
        ValidationConfig { every_epochs: 1, max_scenes: 0, batch_scenes: 8, official_metrics: true }
    }
}

impl Default for GuardConfig {
    fn default() -> Self {
        GuardConfig { max_nonfinite_in_row: 10 }
    }
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig { addr: "127.0.0.1:19100".into(), trace_steps: Vec::new() }
    }
}

impl Default for BackendConfig {
    fn default() -> Self {
        BackendConfig {
            name: "cpu".into(),
            device_index: None,
            attention_tiles: Default::default(),
            precision: Default::default(),
            loss_scale_start: 65_536.0,
            loss_scale_growth_steps: 2_000,
            gradients: GradientPath::Auto,
        }
    }
}

impl TrainConfig {
    /// Parses `text` (a TOML run config), applies `overrides` (`section.key=value`, the value
    /// in TOML syntax or a bare string) and checks the result.
    pub fn parse(text: &str, overrides: &[String]) -> Result<Self, TrainError> {
        let mut table: toml::Table = text.parse().map_err(|e| TrainError::Config(format!("{e}")))?;
        for item in overrides {
            apply_override(&mut table, item)?;
        }
        let config: TrainConfig =
            toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| TrainError::Config(e.to_string()))?;
        config.check()?;
        Ok(config)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a config always serialises")
    }

    /// The steps whose timelines are written (`metrics.trace_steps`).
    pub fn trace_window(&self) -> Option<std::ops::RangeInclusive<u64>> {
        match self.metrics.trace_steps[..] {
            [first, last] => Some(first..=last),
            _ => None,
        }
    }

    pub fn check(&self) -> Result<(), TrainError> {
        let bad = |m: &str| Err(TrainError::Config(m.to_string()));
        self.model.check().map_err(|e| TrainError::Config(e.to_string()))?;
        let window_ok = match self.metrics.trace_steps[..] {
            [] => true,
            [first, last] => first >= 1 && first <= last,
            _ => false,
        };
        if !window_ok {
            return Err(TrainError::Config(format!(
                "metrics.trace_steps = {:?}: give [FIRST, LAST], steps counted from 1 with FIRST <= LAST, or [] for none",
                self.metrics.trace_steps
            )));
        }
        if self.backend.precision == scenemotion_model::precision::Precision::F16Mixed {
            if self.backend.name != "wgpu" {
                return Err(TrainError::Config(format!(
                    "backend.precision = \"f16-mixed\" needs backend.name = \"wgpu\": the `{}` backend computes in f32 only",
                    self.backend.name
                )));
            }
            let start = self.backend.loss_scale_start;
            if !(start.is_finite() && start >= 1.0) || self.backend.loss_scale_growth_steps == 0 {
                return bad(
                    "backend.loss_scale_start must be finite and at least 1, and backend.loss_scale_growth_steps at least 1",
                );
            }
        }
        if self.data.batch_scenes == 0 || self.validation.batch_scenes == 0 {
            return bad("batch_scenes must be at least 1");
        }
        if self.data.accumulate == 0 {
            return bad("data.accumulate must be at least 1");
        }
        let dims = self.data.dataset.dims();
        let dataset = self.data.dataset.name();
        if self.model.future != dims.future {
            return Err(TrainError::Config(format!(
                "data.dataset = \"{dataset}\" has {} future steps but model.future = {}: set model.future = {}",
                dims.future, self.model.future, dims.future
            )));
        }
        if self.model.views_per_scene != dims.views {
            return Err(TrainError::Config(format!(
                "data.dataset = \"{dataset}\" has {} views a scene but model.views_per_scene = {}: set model.views_per_scene = {}",
                dims.views, self.model.views_per_scene, dims.views
            )));
        }
        self.model.reads(&dims).map_err(|e| TrainError::Config(format!("data.dataset = \"{dataset}\": {e}")))?;
        if self.data.train.is_empty() && self.data.train_cache.is_none() {
            return bad("give the training scenes: data.train or data.train_cache");
        }
        if self.data.source == DataSource::Workers && self.data.workers == 0 {
            return bad("data.workers must be at least 1 with source = \"workers\"");
        }
        if self.schedule.joint_epochs + self.schedule.marginal_epochs == 0 {
            return bad("the run has no epochs: schedule.joint_epochs + schedule.marginal_epochs is 0");
        }
        let o = &self.optim;
        if !(o.lr > 0.0 && o.lr.is_finite()) {
            return bad("optim.lr must be positive and finite");
        }
        // NaN fails every comparison: `usable` reads "finite and at least 0".
        let usable = |v: f64| v >= 0.0 && v.is_finite();
        for (key, value) in [("optim.weight_decay", f64::from(o.weight_decay)), ("optim.clip_norm", o.clip_norm)] {
            if !usable(value) {
                return Err(TrainError::Config(format!("{key} = {value}: it must be finite and not negative")));
            }
        }
        if self.checkpoint.keep_last == 0 {
            return bad(
                "checkpoint.keep_last = 0: at least 1 (the newest checkpoint is what a resume takes, and is never deleted)",
            );
        }
        let d = &self.distributed;
        // A bucket or a ring message of a few floats would make a step millions of exchanges.
        if !(d.bucket_mb > 0.0 && d.bucket_mb.is_finite()) || d.chunk_kb == 0 {
            return bad("distributed.bucket_mb must be positive and finite, and distributed.chunk_kb at least 1");
        }
        if d.timeout_s == 0 || d.join_timeout_s == 0 || self.data.stall_timeout_s == 0 {
            return bad(
                "distributed.timeout_s, distributed.join_timeout_s and data.stall_timeout_s must be at least 1",
            );
        }
        if self.guard.max_nonfinite_in_row == 0 {
            return bad("guard.max_nonfinite_in_row must be at least 1");
        }
        self.sampling()?;
        Ok(())
    }

    pub fn sampling(&self) -> Result<scenemotion_samples::order::Sampling, TrainError> {
        use scenemotion_samples::order::Sampling;
        let s = self.data.sampling.as_str();
        if s == "shuffle" {
            return Ok(Sampling::Shuffle);
        }
        match s.strip_prefix("draws=").and_then(|f| f.parse::<f64>().ok()) {
            Some(fraction) if fraction > 0.0 && fraction.is_finite() => Ok(Sampling::Draws { fraction }),
            _ => Err(TrainError::Config(format!("data.sampling `{s}`: expected `shuffle` or `draws=F` with F > 0"))),
        }
    }

    pub fn epochs(&self) -> u64 {
        self.schedule.joint_epochs + self.schedule.marginal_epochs
    }
}

/// Sets `a.b.c=value` in `table`; `value` is read as TOML (`1e-4`, `true`, `["x"]`, `"s"`),
/// and as a plain string when it is not valid TOML (`runs/x`).
fn apply_override(table: &mut toml::Table, item: &str) -> Result<(), TrainError> {
    let (key, raw) =
        item.split_once('=').ok_or_else(|| TrainError::Config(format!("override `{item}`: expected key=value")))?;
    let value = format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let path: Vec<&str> = key.trim().split('.').collect();
    let (last, sections) = path.split_last().expect("split gives at least one part");
    let mut at = table;
    for section in sections {
        at = at
            .entry(section.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| TrainError::Config(format!("override `{item}`: `{section}` is not a section")))?;
    }
    at.insert(last.to_string(), value);
    Ok(())
}

/// The keys a resumed run may change without changing what it computes: where things are
/// read and written, how batches reach the trainer, metrics, checkpoint cadence, validation,
/// the step limit, time limits and the guard's patience. Everything else (the model, the
/// data's use, the optimizer, the schedule, the backend and its precision, the all-reduce's
/// buckets, which set the order of summation) is part of the computation.
const FREE_ON_RESUME: &[&str] = &[
    "run.job",
    "run.out",
    "data.train",
    "data.train_cache",
    "data.val",
    "data.source",
    "data.workers",
    "data.stall_timeout_s",
    "schedule.max_steps",
    "checkpoint.",
    "validation.",
    "guard.",
    "metrics.",
    "backend.device_index",
    "distributed.timeout_s",
    "distributed.join_timeout_s",
    "distributed.chunk_kb",
    "distributed.hash_every_steps",
    "distributed.bind_host",
    "distributed.transport",
];

/// A key whose value differs between a checkpoint's config and the one a resume would run.
#[derive(Clone, Debug, PartialEq)]
pub struct Change {
    pub key: String,
    pub saved: String,
    pub given: String,
}

impl std::fmt::Display for Change {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({} in the checkpoint, {} given)", self.key, self.saved, self.given)
    }
}

impl TrainConfig {
    /// What `self` changes of `saved` (a checkpoint's config) that a resumed run would compute
    /// differently: the keys outside `FREE_ON_RESUME` whose values differ, in key order.
    pub fn computation_changes(&self, saved: &TrainConfig) -> Vec<Change> {
        fn flatten(prefix: &str, value: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
            match value {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        flatten(&format!("{prefix}{k}."), v, out);
                    }
                }
                v => {
                    out.insert(prefix.trim_end_matches('.').to_string(), v.to_string());
                }
            }
        }
        let flat = |c: &TrainConfig| {
            let mut out = std::collections::BTreeMap::new();
            flatten("", &toml::Value::try_from(c).expect("a config always serialises"), &mut out);
            out
        };
        let (given, saved) = (flat(self), flat(saved));
        let keys: std::collections::BTreeSet<&String> = given.keys().chain(saved.keys()).collect();
        let absent = || "nothing".to_string();
        keys.into_iter()
            .filter(|key| {
                !FREE_ON_RESUME
                    .iter()
                    .any(|free| key.as_str() == *free || (free.ends_with('.') && key.starts_with(free)))
            })
            .filter(|key| given.get(*key) != saved.get(*key))
            .map(|key| Change {
                key: key.clone(),
                saved: saved.get(key).cloned().unwrap_or_else(absent),
                given: given.get(key).cloned().unwrap_or_else(absent),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[data]\ntrain = [\"a.tfrecord\"]\n";

    #[test]
    fn a_resume_may_move_paths_metrics_and_cadence_but_not_the_computation() {
        let saved = TrainConfig::parse(BASE, &[]).unwrap();
        let free = [
            "run.out=\"elsewhere\"",
            "data.train=[\"moved/a.tfrecord\"]",
            "metrics.addr=\"\"",
            "checkpoint.every_steps=7",
            "schedule.max_steps=3",
            "distributed.timeout_s=30",
            "backend.device_index=1",
        ];
        let moved = TrainConfig::parse(BASE, &free.map(String::from)).unwrap();
        assert_eq!(moved.computation_changes(&saved), vec![]);
        let forked = TrainConfig::parse(BASE, &["optim.lr=0.01".into(), "model.dropout=0.0".into()]).unwrap();
        let changes: Vec<String> = forked.computation_changes(&saved).iter().map(|c| c.to_string()).collect();
        assert_eq!(
            changes,
            ["model.dropout (0.1 in the checkpoint, 0.0 given)", "optim.lr (0.0002 in the checkpoint, 0.01 given)"]
        );
    }

    #[test]
    fn overrides_are_typed_like_the_file_and_checked() {
        let c = TrainConfig::parse(
            BASE,
            &[
                "optim.lr=1e-4".into(),
                "run.out=runs/x".into(),
                "data.source=\"workers\"".into(),
                "model.hidden=64".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.optim.lr, 1e-4);
        assert_eq!(c.run.out, "runs/x");
        assert_eq!(c.data.source, DataSource::Workers);
        assert_eq!(c.model.hidden, 64);
        assert_eq!(c.optim.weight_decay, 0.01, "the paper's value by default");
        let unknown = TrainConfig::parse(BASE, &["optim.learning_rate=1".into()]).unwrap_err();
        assert!(unknown.to_string().contains("learning_rate"), "{unknown}");
        let bad = TrainConfig::parse(BASE, &["data.sampling=\"draws=0\"".into()]).unwrap_err();
        assert!(bad.to_string().contains("draws=0"), "{bad}");
        assert!(TrainConfig::parse("", &[]).is_err(), "no training data");
    }

    #[test]
    fn a_setting_out_of_range_is_refused_by_its_own_name() {
        let refused = |item: &str| TrainConfig::parse(BASE, &[item.to_string()]).unwrap_err().to_string();
        assert!(refused("optim.clip_norm=nan").contains("optim.clip_norm = NaN"), "{}", refused("optim.clip_norm=nan"));
        let decay = refused("optim.weight_decay=-1.0");
        assert!(decay.contains("optim.weight_decay = -1") && !decay.contains("clip_norm"), "{decay}");
        assert!(refused("checkpoint.keep_last=0").contains("checkpoint.keep_last = 0: at least 1"));
        for meaningful in ["checkpoint.every_steps=0", "optim.halve_every_epochs=0", "optim.clip_norm=0.0"] {
            TrainConfig::parse(BASE, &[meaningful.to_string()]).unwrap_or_else(|e| panic!("{meaningful}: {e}"));
        }
    }

    #[test]
    fn a_resolved_config_reads_back_the_same() {
        let c = TrainConfig::parse(BASE, &["schedule.max_steps=7".into()]).unwrap();
        assert_eq!(TrainConfig::parse(&c.to_toml(), &[]).unwrap(), c);
    }
}
