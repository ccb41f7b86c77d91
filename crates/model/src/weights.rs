//! Saving and loading weights: burn's own burnpack records (with parameter ids, for exact
//! resume), and safetensors in PyTorch's layout (linear weights as [out, in]) under stable,
//! documented names so that weights move to and from PyTorch.
//!
//! Tensor names are the module paths of `SceneMotion`, for example
//! `encoder.focal.input.weight` [256, 12], `encoder.map.class.weight` [11, 256],
//! `encoder.map_position` [20, 256], `red_tokens` [128, 256],
//! `reduction.0.self_attention.query.weight` [256, 256], `reduction.0.cross.norm_kv.weight`,
//! `context.5.feed_forward.fc2.bias`, `anchors` [6, 256], `motion.7.cross.attention.output.weight`,
//! `pred.fc3.weight` [400, 512], `conf.fc3.bias` [1]. Layer norms use PyTorch's `weight`/`bias`.

use std::path::Path;

use burn::store::{BurnToPyTorchAdapter, BurnpackStore, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};

use crate::SceneMotion;

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct WeightsError {
    pub path: String,
    pub message: String,
}

fn error(path: &Path, e: impl std::fmt::Display) -> WeightsError {
    WeightsError { path: path.display().to_string(), message: e.to_string() }
}

/// Writes the model as a burnpack record.
pub fn save_record(model: &SceneMotion, path: &Path) -> Result<(), WeightsError> {
    let mut store = BurnpackStore::from_file(path).overwrite(true);
    model.save_into(&mut store).map_err(|e| error(path, format!("{e:?}")))
}

/// Loads a burnpack record into `model` (which fixes the device and the configuration).
pub fn load_record(model: &mut SceneMotion, path: &Path) -> Result<(), WeightsError> {
    let mut store = BurnpackStore::from_file(path);
    let result = model.load_from(&mut store).map_err(|e| error(path, format!("{e:?}")))?;
    if !result.missing.is_empty() {
        return Err(error(path, format!("missing tensors: {:?}", result.missing)));
    }
    Ok(())
}

/// Exports the weights as safetensors in PyTorch's layout.
pub fn export_safetensors(model: &SceneMotion, path: &Path) -> Result<(), WeightsError> {
    let mut store = SafetensorsStore::from_file(path)
        .with_to_adapter(BurnToPyTorchAdapter)
        .metadata("model", "SceneMotion")
        .overwrite(true);
    model.save_into(&mut store).map_err(|e| error(path, format!("{e:?}")))?;
    canonical_header(path)
}

/// JSON with every object's keys in sorted order.
fn sorted(value: serde_json::Value) -> serde_json::Value {
    match value {
        serde_json::Value::Object(map) => {
            let mut entries: Vec<(String, serde_json::Value)> = map.into_iter().collect();
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            serde_json::Value::Object(entries.into_iter().map(|(k, v)| (k, sorted(v))).collect())
        }
        serde_json::Value::Array(items) => serde_json::Value::Array(items.into_iter().map(sorted).collect()),
        other => other,
    }
}

/// Rewrites a safetensors file's JSON header with sorted keys: the writer takes its metadata
/// from a hash map, whose order changes from process to process, so the same weights gave
/// different bytes at every export. Tensor offsets count from the end of the header, so the
/// data stays as it is.
fn canonical_header(path: &Path) -> Result<(), WeightsError> {
    let bytes = std::fs::read(path).map_err(|e| error(path, e))?;
    let bad = || error(path, "not a safetensors file (header)");
    let length = u64::from_le_bytes(bytes.get(..8).ok_or_else(bad)?.try_into().expect("8 bytes")) as usize;
    let header = bytes.get(8..8 + length).ok_or_else(bad)?;
    let header: serde_json::Value = serde_json::from_slice(header).map_err(|e| error(path, e))?;
    let mut text = serde_json::to_string(&sorted(header)).map_err(|e| error(path, e))?;
    // The format pads the header with spaces to keep the data 8-byte aligned.
    while text.len() % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(bytes.len());
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(text.as_bytes());
    out.extend(&bytes[8 + length..]);
    let partial = path.with_extension("safetensors.partial");
    std::fs::write(&partial, out).map_err(|e| error(&partial, e))?;
    std::fs::rename(&partial, path).map_err(|e| error(path, e))
}

/// Imports safetensors written by `export_safetensors` (or by PyTorch under the same names).
pub fn import_safetensors(model: &mut SceneMotion, path: &Path) -> Result<(), WeightsError> {
    let mut store = SafetensorsStore::from_file(path).with_from_adapter(PyTorchToBurnAdapter);
    let result = model.load_from(&mut store).map_err(|e| error(path, format!("{e:?}")))?;
    if !result.missing.is_empty() {
        return Err(error(path, format!("missing tensors: {:?}", result.missing)));
    }
    Ok(())
}
