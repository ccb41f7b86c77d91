//! The checkpoint format, shared by training (which writes and resumes checkpoints) and
//! evaluation and the model tools (which read a checkpoint's model), so that reading one needs
//! nothing of the trainer.
//!
//! One folder per checkpoint, `step-<step>` under the run's `checkpoints/`, holding the model
//! weights (`model.bpk`), the optimizer state (`optimizer.bpk`), the training state
//! (`state.json`: stage, epoch, step, data position, seeds, counters, f16-mixed's loss scale)
//! and the resolved run config (`config.toml`).
//!
//! Crash safety: a checkpoint is written under a temporary name (`.partial-step-<step>`), every
//! file and the folder are synced, and only then is it renamed to its final name and the parent
//! synced. A folder with a final name is therefore complete; a partial one is never loaded and
//! is removed by the next save (or at once, when the save fails).
//!
//! Integrity: `SHA256SUMS` holds the SHA-256 of every other file, read back from disk once
//! written (the format of `sha256sum`, so `sha256sum -c SHA256SUMS` checks a copy by hand).
//! `verify` recomputes them; resuming takes the newest checkpoint that verifies and says why it
//! passed over any newer one.

pub mod loss_scale;

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use scenemotion_samples::order::Position;
use serde::{Deserialize, Serialize};

use crate::loss_scale::LossScaler;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("checkpoint {path}: {message}")]
    Invalid { path: String, message: String },
    #[error("writing the weights: {0}")]
    Weights(String),
    #[error("no checkpoint could be written to {folder} ({cause}); the earlier checkpoints there are untouched")]
    NotWritten { folder: String, cause: String },
}

impl CheckpointError {
    fn io(path: &Path, source: std::io::Error) -> Self {
        CheckpointError::Io { path: path.display().to_string(), source }
    }
}

/// Format 2 added `SHA256SUMS`; format 1 checkpoints still load, unverified (said in the log).
pub const FORMAT_VERSION: u32 = 2;
const UNVERIFIED_FORMAT: u32 = 1;
const PARTIAL_PREFIX: &str = ".partial-";
pub const MODEL_FILE: &str = "model.bpk";
pub const OPTIMIZER_FILE: &str = "optimizer.bpk";
pub const STATE_FILE: &str = "state.json";
pub const CONFIG_FILE: &str = "config.toml";
pub const DIGEST_FILE: &str = "SHA256SUMS";
/// The files a digest covers, in the order `SHA256SUMS` lists them.
const DIGESTED: [&str; 4] = [CONFIG_FILE, MODEL_FILE, OPTIMIZER_FILE, STATE_FILE];

/// Everything besides weights and optimizer state that a resumed run needs to continue exactly.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub format: u32,
    /// Optimizer steps taken (including skipped ones: the step number drives seeds).
    pub step: u64,
    /// The next batch to train on, written `EPOCH:BATCH`; absent when the run is over. A value
    /// that does not parse refuses the checkpoint (it must not read as a finished run).
    #[serde(with = "position_text")]
    pub next: Option<Position>,
    /// `joint` or `marginal`: the stage of the next step.
    pub stage: String,
    pub epoch: u64,
    /// The run seed. Dropout is seeded per step from (seed, step), so the seed and the step are
    /// the whole random state.
    pub seed: u64,
    pub nonfinite_in_row: u64,
    pub skipped_steps: u64,
    pub scenes_trained: u64,
    pub samples_trained: u64,
    /// The last epoch validated, so a resumed run does not validate it again.
    pub validated_epochs: u64,
    /// Set on a checkpoint of weights made elsewhere (`scenemotion model import`): where they
    /// came from. Its optimizer state is a fresh optimizer's, and a run that starts from it
    /// starts at step 0 with its own config (fine-tuning).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_from: Option<String>,
    /// f16-mixed runs' dynamic loss scale; absent in f32 runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_scaler: Option<LossScaler>,
}

impl TrainState {
    /// The next batch to train on; `None` when the run is over.
    pub fn next_position(&self) -> Option<Position> {
        self.next
    }
}

/// `next` as the text `EPOCH:BATCH` (or null), the state file's format since its first version.
mod position_text {
    use super::Position;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(next: &Option<Position>, serializer: S) -> Result<S::Ok, S::Error> {
        match next {
            Some(p) => serializer.serialize_some(&p.to_string()),
            None => serializer.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Option<Position>, D::Error> {
        let text: Option<String> = Option::deserialize(deserializer)?;
        text.map(|t| t.parse().map_err(|e: String| serde::de::Error::custom(format!("next: {e}")))).transpose()
    }
}

/// A complete checkpoint on disk.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub state: TrainState,
}

impl Checkpoint {
    pub fn model_path(&self) -> PathBuf {
        self.dir.join(MODEL_FILE)
    }

    pub fn optimizer_path(&self) -> PathBuf {
        self.dir.join(OPTIMIZER_FILE)
    }

    pub fn config_text(&self) -> Result<String, CheckpointError> {
        let path = self.dir.join(CONFIG_FILE);
        fs::read_to_string(&path).map_err(|e| CheckpointError::io(&path, e))
    }

    /// The model configuration the weights were made with (the `[model]` section of the
    /// config; an imported checkpoint's config has no training data to check).
    pub fn model_config(&self) -> Result<scenemotion_model::ModelConfig, CheckpointError> {
        let path = self.dir.join(CONFIG_FILE);
        let invalid = |m: String| CheckpointError::Invalid { path: path.display().to_string(), message: m };
        let table: toml::Table = self.config_text()?.parse().map_err(|e| invalid(format!("{e}")))?;
        let model = table.get("model").cloned().unwrap_or_else(|| toml::Value::Table(Default::default()));
        let config: scenemotion_model::ModelConfig =
            model.try_into().map_err(|e: toml::de::Error| invalid(format!("[model]: {e}")))?;
        config.check().map_err(|e| invalid(e.to_string()))?;
        Ok(config)
    }

    /// Reads a checkpoint folder; an error names what is missing or malformed.
    pub fn open(dir: &Path) -> Result<Self, CheckpointError> {
        let invalid = |m: String| CheckpointError::Invalid { path: dir.display().to_string(), message: m };
        if !dir.is_dir() {
            let what = if dir.exists() { "not a folder" } else { "no such folder" };
            return Err(invalid(format!("{what} (a checkpoint is a folder step-<step> of <run.out>/checkpoints)")));
        }
        for file in [MODEL_FILE, OPTIMIZER_FILE, STATE_FILE, CONFIG_FILE] {
            if !dir.join(file).is_file() {
                return Err(invalid(format!("{file} is missing")));
            }
        }
        let path = dir.join(STATE_FILE);
        let text = fs::read_to_string(&path).map_err(|e| CheckpointError::io(&path, e))?;
        let state: TrainState = serde_json::from_str(&text).map_err(|e| invalid(format!("{STATE_FILE}: {e}")))?;
        if state.format != FORMAT_VERSION && state.format != UNVERIFIED_FORMAT {
            return Err(invalid(format!("format {} (this build reads {FORMAT_VERSION})", state.format)));
        }
        if state.format == FORMAT_VERSION && !dir.join(DIGEST_FILE).is_file() {
            return Err(invalid(format!("{DIGEST_FILE} is missing")));
        }
        Ok(Checkpoint { dir: dir.to_path_buf(), state })
    }

    /// Recomputes every file's digest against `SHA256SUMS`; an error names the first file that
    /// differs, is missing or is not listed. A format 1 checkpoint has no digests: Ok(false).
    pub fn verify(&self) -> Result<bool, CheckpointError> {
        if self.state.format == UNVERIFIED_FORMAT {
            return Ok(false);
        }
        let invalid = |m: String| CheckpointError::Invalid { path: self.dir.display().to_string(), message: m };
        let path = self.dir.join(DIGEST_FILE);
        let text = fs::read_to_string(&path).map_err(|e| CheckpointError::io(&path, e))?;
        let mut listed = Vec::new();
        for line in text.lines() {
            let Some((digest, file)) = line.split_once("  ") else {
                return Err(invalid(format!("{DIGEST_FILE}: malformed line {line:?}")));
            };
            listed.push((file, digest));
        }
        let names: Vec<&str> = listed.iter().map(|(f, _)| *f).collect();
        if names != DIGESTED {
            return Err(invalid(format!("{DIGEST_FILE} lists {names:?}, not {DIGESTED:?}")));
        }
        for (file, digest) in listed {
            let actual = sha256_of(&self.dir.join(file))?;
            if actual != digest {
                return Err(invalid(format!(
                    "{file} is damaged: its SHA-256 is {actual}, {DIGEST_FILE} says {digest}"
                )));
            }
        }
        Ok(true)
    }
}

/// The SHA-256 of a file, in hex, read in blocks.
fn sha256_of(path: &Path) -> Result<String, CheckpointError> {
    use sha2::Digest;
    use std::io::Read;
    let mut file = fs::File::open(path).map_err(|e| CheckpointError::io(path, e))?;
    let mut hasher = sha2::Sha256::new();
    let mut block = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut block).map_err(|e| CheckpointError::io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&block[..n]);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

fn step_of(name: &str) -> Option<u64> {
    name.strip_prefix("step-").and_then(|s| s.parse().ok())
}

/// The complete checkpoints under `root`, oldest first; folders that fail to open are logged
/// and left out.
pub fn list(root: &Path) -> Result<Vec<Checkpoint>, CheckpointError> {
    let entries = match fs::read_dir(root) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(CheckpointError::io(root, e)),
    };
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| CheckpointError::io(root, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(step) = step_of(&name) else { continue };
        match Checkpoint::open(&entry.path()) {
            Ok(c) => found.push((step, c)),
            Err(e) => tracing::warn!("ignoring checkpoint: {e}"),
        }
    }
    found.sort_by_key(|(step, _)| *step);
    Ok(found.into_iter().map(|(_, c)| c).collect())
}

/// The newest complete checkpoint under `root`, unverified (for reports; resume takes
/// `newest_good`).
pub fn latest(root: &Path) -> Result<Option<Checkpoint>, CheckpointError> {
    Ok(list(root)?.pop())
}

/// The newest checkpoint under `root` whose files match their digests; each newer one that
/// does not is logged with the reason and passed over.
pub fn newest_good(root: &Path) -> Result<Option<Checkpoint>, CheckpointError> {
    for c in list(root)?.into_iter().rev() {
        match c.verify() {
            Ok(true) => return Ok(Some(c)),
            Ok(false) => {
                tracing::warn!("{}: written without digests (format 1), used unverified", c.dir.display());
                return Ok(Some(c));
            }
            Err(e) => tracing::error!("passing over a damaged checkpoint: {e}"),
        }
    }
    Ok(None)
}

/// Where a run whose checkpoints are under `root` resumes: the next batch of its newest good
/// checkpoint, the start without one.
pub fn resume_position(root: &Path) -> Result<Position, CheckpointError> {
    Ok(newest_good(root)?.and_then(|c| c.state.next_position()).unwrap_or_default())
}

fn sync_file(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| CheckpointError::io(path, e))
}

fn sync_dir(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| CheckpointError::io(path, e))
}

/// Writes a checkpoint: `write_weights` fills the model and optimizer files into the partial
/// folder it is given. Returns the checkpoint and its size in bytes. Then keeps the newest
/// `keep_last` checkpoints (at least the new one). A failed save (a full disk, a read-only
/// folder) removes its partial folder, leaves every earlier checkpoint as it was, and returns
/// an error naming the folder.
pub fn save<E: std::fmt::Display>(
    root: &Path,
    state: &TrainState,
    config_toml: &str,
    keep_last: usize,
    write_weights: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(Checkpoint, u64), CheckpointError> {
    let failed =
        |e: CheckpointError| CheckpointError::NotWritten { folder: root.display().to_string(), cause: e.to_string() };
    fs::create_dir_all(root).map_err(|e| failed(CheckpointError::io(root, e)))?;
    remove_partials(root).map_err(failed)?;
    let name = format!("step-{:08}", state.step);
    let dir = root.join(&name);
    let bytes = write_and_rename(root, &name, &dir, state, config_toml, write_weights).map_err(failed)?;
    prune(root, keep_last.max(1))?;
    Ok((Checkpoint { dir, state: TrainState { format: FORMAT_VERSION, ..state.clone() } }, bytes))
}

/// Writes a checkpoint's files into a fresh partial folder in `parent` named after `name`,
/// then renames it to `dir` (replacing a checkpoint of the same step from an earlier attempt)
/// and syncs `parent`. A failed write removes the partial folder, freeing what the attempt took
/// (a full disk) before the error stops the run. Returns the files' size in bytes.
fn write_and_rename<E: std::fmt::Display>(
    parent: &Path,
    name: &str,
    dir: &Path,
    state: &TrainState,
    config_toml: &str,
    write_weights: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<u64, CheckpointError> {
    let partial = parent.join(format!("{PARTIAL_PREFIX}{name}"));
    fs::create_dir(&partial).map_err(|e| CheckpointError::io(&partial, e))?;
    let bytes = match write_partial(&partial, state, config_toml, write_weights) {
        Ok(bytes) => bytes,
        Err(e) => {
            let _ = fs::remove_dir_all(&partial);
            return Err(e);
        }
    };
    if dir.exists() {
        fs::remove_dir_all(dir).map_err(|e| CheckpointError::io(dir, e))?;
    }
    fs::rename(&partial, dir).map_err(|e| CheckpointError::io(dir, e))?;
    sync_dir(parent)?;
    Ok(bytes)
}

/// Writes a checkpoint as the folder `dir` itself (which must not exist), through a temporary
/// sibling folder and a rename, as `save` does under a run's `checkpoints/`.
pub fn save_as<E: std::fmt::Display>(
    dir: &Path,
    state: &TrainState,
    config_toml: &str,
    write_weights: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<Checkpoint, CheckpointError> {
    let failed =
        |e: CheckpointError| CheckpointError::NotWritten { folder: dir.display().to_string(), cause: e.to_string() };
    if dir.exists() {
        return Err(CheckpointError::Invalid {
            path: dir.display().to_string(),
            message: "exists already: choose a new folder".into(),
        });
    }
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&parent).map_err(|e| failed(CheckpointError::io(&parent, e)))?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    // One left by an interrupted import.
    let partial = parent.join(format!("{PARTIAL_PREFIX}{name}"));
    if partial.exists() {
        fs::remove_dir_all(&partial).map_err(|e| failed(CheckpointError::io(&partial, e)))?;
    }
    write_and_rename(&parent, &name, dir, state, config_toml, write_weights).map_err(failed)?;
    Ok(Checkpoint { dir: dir.to_path_buf(), state: TrainState { format: FORMAT_VERSION, ..state.clone() } })
}

/// The checkpoint's files in `partial`, synced, with their digests read back from disk;
/// returns their size in bytes.
fn write_partial<E: std::fmt::Display>(
    partial: &Path,
    state: &TrainState,
    config_toml: &str,
    write_weights: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<u64, CheckpointError> {
    write_weights(partial).map_err(|e| CheckpointError::Weights(e.to_string()))?;
    let state = TrainState { format: FORMAT_VERSION, ..state.clone() };
    let state_json = serde_json::to_string_pretty(&state).expect("state serialises");
    write_file(&partial.join(STATE_FILE), state_json.as_bytes())?;
    write_file(&partial.join(CONFIG_FILE), config_toml.as_bytes())?;
    let mut bytes = 0;
    let mut digests = String::new();
    for file in DIGESTED {
        let path = partial.join(file);
        sync_file(&path)?;
        bytes += fs::metadata(&path).map_err(|e| CheckpointError::io(&path, e))?.len();
        digests.push_str(&format!("{}  {file}\n", sha256_of(&path)?));
    }
    let path = partial.join(DIGEST_FILE);
    write_file(&path, digests.as_bytes())?;
    sync_file(&path)?;
    sync_dir(partial)?;
    Ok(bytes)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let mut f = fs::File::create(path).map_err(|e| CheckpointError::io(path, e))?;
    f.write_all(bytes).map_err(|e| CheckpointError::io(path, e))
}

fn remove_partials(root: &Path) -> Result<(), CheckpointError> {
    for entry in fs::read_dir(root).map_err(|e| CheckpointError::io(root, e))?.flatten() {
        if entry.file_name().to_string_lossy().starts_with(PARTIAL_PREFIX) {
            tracing::info!("removing a partial checkpoint left by an interrupted save: {}", entry.path().display());
            fs::remove_dir_all(entry.path()).map_err(|e| CheckpointError::io(&entry.path(), e))?;
        }
    }
    Ok(())
}

/// Deletes all but the newest `keep` complete checkpoints. The newest is the one just written,
/// whose digests were computed from what is on disk, so a good checkpoint always remains.
fn prune(root: &Path, keep: usize) -> Result<(), CheckpointError> {
    let all = list(root)?;
    let excess = all.len().saturating_sub(keep);
    for old in &all[..excess] {
        fs::remove_dir_all(&old.dir).map_err(|e| CheckpointError::io(&old.dir, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder_with_state(next: &str) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for file in [MODEL_FILE, OPTIMIZER_FILE, CONFIG_FILE, DIGEST_FILE] {
            fs::write(dir.path().join(file), b"").unwrap();
        }
        let state = format!(
            r#"{{"format": {FORMAT_VERSION}, "step": 4, "next": {next}, "stage": "joint", "epoch": 1, "seed": 0,
                "nonfinite_in_row": 0, "skipped_steps": 0, "scenes_trained": 8, "samples_trained": 64,
                "validated_epochs": 0}}"#
        );
        fs::write(dir.path().join(STATE_FILE), state).unwrap();
        dir
    }

    #[test]
    fn a_next_position_that_does_not_parse_refuses_the_checkpoint_by_name() {
        let dir = folder_with_state(r#""1;2""#);
        let error = Checkpoint::open(dir.path()).unwrap_err().to_string();
        assert!(error.contains(&dir.path().display().to_string()) && error.contains("state.json"), "{error}");
        assert!(error.contains("next: `1;2` is not EPOCH:BATCH"), "{error}");
    }

    #[test]
    fn the_next_position_reads_back_and_null_is_a_finished_run() {
        let open = |next: &str| Checkpoint::open(folder_with_state(next).path()).unwrap().state.next_position();
        assert_eq!(open(r#""1:2""#), Some(Position { epoch: 1, batch: 2 }));
        assert_eq!(open("null"), None);
    }
}
