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
//!
//! Beside them, the authors' PyTorch model's names ([`crate::reference`]): their state dicts
//! (`.pt`), Lightning checkpoints (`.ckpt`) and safetensors are read through burn-store's
//! PyTorch reader, and safetensors under their names are written.

use std::collections::HashMap;
use std::path::Path;

use burn::store::pytorch_reader::{DType, PytorchReader};
use burn::store::{BurnToPyTorchAdapter, BurnpackStore, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore};

use crate::SceneMotion;
use crate::reference::{HostTensor, Mismatch, Tensors};

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("{path}: {message}")]
    File { path: String, message: String },
    /// `fits` names the configuration the tensors would fit, where one does.
    #[error("{path}: {mismatch}{fits}")]
    Mismatch { path: String, mismatch: Box<Mismatch>, fits: String },
}

fn error(path: &Path, e: impl std::fmt::Display) -> WeightsError {
    WeightsError::File { path: path.display().to_string(), message: e.to_string() }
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

/// The model's tensors under the names and in the layout `export_safetensors` writes.
pub fn named_tensors(model: &SceneMotion) -> Result<Tensors, WeightsError> {
    let memory = Path::new("(memory)");
    let mut store = SafetensorsStore::from_bytes(None).with_to_adapter(BurnToPyTorchAdapter);
    model.save_into(&mut store).map_err(|e| error(memory, format!("{e:?}")))?;
    let bytes = store.get_bytes().map_err(|e| error(memory, format!("{e:?}")))?;
    let (tensors, _) = parse_safetensors(&bytes, memory)?;
    Ok(tensors)
}

/// Loads tensors under `named_tensors`' names into `model`: every parameter must be given,
/// and every tensor must be one. `source` names where they came from, for errors.
pub fn load_named(model: &mut SceneMotion, tensors: &Tensors, source: &Path) -> Result<(), WeightsError> {
    let expected = named_tensors(model)?;
    let mut mismatch = Mismatch::default();
    for (name, t) in &expected {
        match tensors.get(name) {
            None => mismatch.missing.push((name.clone(), t.shape.clone())),
            Some(found) if found.shape != t.shape => {
                mismatch.wrong_shape.push((name.clone(), found.shape.clone(), t.shape.clone()))
            }
            Some(_) => {}
        }
    }
    mismatch.extra = tensors
        .iter()
        .filter(|(name, _)| !expected.contains_key(*name))
        .map(|(name, t)| (name.clone(), t.shape.clone()))
        .collect();
    if mismatch != Mismatch::default() {
        return Err(WeightsError::Mismatch {
            path: source.display().to_string(),
            mismatch: Box::new(mismatch),
            fits: String::new(),
        });
    }
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), F32View(t))), None)
        .map_err(|e| error(source, e))?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).with_from_adapter(PyTorchToBurnAdapter);
    let result = model.load_from(&mut store).map_err(|e| error(source, format!("{e:?}")))?;
    if !result.missing.is_empty() || !result.unused.is_empty() || !result.errors.is_empty() {
        return Err(error(
            source,
            format!("loading: missing {:?}, unused {:?}, errors {:?}", result.missing, result.unused, result.errors),
        ));
    }
    Ok(())
}

/// A tensor as safetensors writes it: f32, little-endian.
struct F32View<'a>(&'a HostTensor);

impl safetensors::View for F32View<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        safetensors::Dtype::F32
    }

    fn shape(&self) -> &[usize] {
        &self.0.shape
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        self.0.data.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>().into()
    }

    fn data_len(&self) -> usize {
        self.0.data.len() * 4
    }
}

/// Writes tensors as safetensors (f32), through a temporary file and a rename. The header
/// lists them in name order with one metadata entry, so the same tensors give the same bytes.
pub fn write_safetensors(path: &Path, tensors: &Tensors, format: &str) -> Result<(), WeightsError> {
    let metadata = HashMap::from([("format".to_owned(), format.to_owned())]);
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), F32View(t))), Some(metadata))
        .map_err(|e| error(path, e))?;
    let partial = path.with_extension("safetensors.partial");
    std::fs::write(&partial, bytes).map_err(|e| error(&partial, e))?;
    std::fs::rename(&partial, path).map_err(|e| error(path, e))
}

/// Floating-point values of any width as f32 (f16 and bf16 exactly; f64 rounded).
fn to_f32(bytes: &[u8], width: usize, decode: impl Fn(&[u8]) -> f32) -> Vec<f32> {
    bytes.chunks_exact(width).map(decode).collect()
}

/// A safetensors file's tensors as f32, and the dtype they were stored in when not f32.
fn parse_safetensors(bytes: &[u8], path: &Path) -> Result<(Tensors, Option<String>), WeightsError> {
    check_header(bytes, path)?;
    let file = safetensors::SafeTensors::deserialize(bytes).map_err(|e| error(path, e))?;
    let mut converted = None;
    let mut tensors = Tensors::new();
    for (name, view) in file.iter() {
        let data = view.data();
        let values = match view.dtype() {
            safetensors::Dtype::F32 => to_f32(data, 4, |b| f32::from_le_bytes(b.try_into().expect("4 bytes"))),
            safetensors::Dtype::F16 => to_f32(data, 2, |b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
            safetensors::Dtype::BF16 => to_f32(data, 2, |b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32()),
            safetensors::Dtype::F64 => to_f32(data, 8, |b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32),
            other => return Err(error(path, format!("tensor `{name}` is {other:?}, not a floating-point type"))),
        };
        if view.dtype() != safetensors::Dtype::F32 {
            converted = Some(format!("{:?}", view.dtype()));
        }
        tensors.insert(name.to_owned(), HostTensor { shape: view.shape().to_vec(), data: values });
    }
    Ok((tensors, converted))
}

/// Checks what a safetensors header says of each tensor against the data, naming the tensor
/// (the crate's own errors name none where a size does not fit its shape, and blame a tensor
/// missing from the header on the one after it).
fn check_header(bytes: &[u8], path: &Path) -> Result<(), WeightsError> {
    let bad = |message: String| error(path, message);
    let length = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        .ok_or_else(|| bad(format!("{} bytes: too short for a safetensors header", bytes.len())))?;
    let data = (bytes.len() as u64 - 8).checked_sub(length).ok_or_else(|| {
        bad(format!("the header's length, {length} bytes, runs past the end of the file ({} bytes)", bytes.len()))
    })?;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&bytes[8..8 + length as usize])
        .map_err(|e| bad(format!("the header is not a JSON object: {e}")))?;
    let mut spans = Vec::new();
    for (name, info) in header.iter().filter(|(name, _)| *name != "__metadata__") {
        let field = |key: &str| info.get(key).ok_or_else(|| bad(format!("tensor `{name}` has no `{key}`")));
        let numbers = |key: &str| -> Result<Vec<u64>, WeightsError> {
            field(key)?
                .as_array()
                .and_then(|items| items.iter().map(serde_json::Value::as_u64).collect())
                .ok_or_else(|| bad(format!("tensor `{name}`: `{key}` is not a list of whole numbers")))
        };
        let dtype = field("dtype")?.as_str().unwrap_or_default();
        let width = match dtype {
            "F64" | "I64" | "U64" => 8,
            "F32" | "I32" | "U32" => 4,
            "F16" | "BF16" | "I16" | "U16" => 2,
            "I8" | "U8" | "BOOL" | "F8_E4M3" | "F8_E5M2" => 1,
            other => return Err(bad(format!("tensor `{name}` has an unknown dtype `{other}`"))),
        };
        let shape = numbers("shape")?;
        let &[begin, end] = numbers("data_offsets")?.as_slice() else {
            return Err(bad(format!("tensor `{name}`: `data_offsets` is not [begin, end]")));
        };
        if begin > end || end > data {
            return Err(bad(format!(
                "tensor `{name}`: its bytes {begin}..{end} are not within the data ({data} bytes)"
            )));
        }
        let needed = shape.iter().try_fold(width, |n: u64, &d| n.checked_mul(d));
        if needed != Some(end - begin) {
            return Err(bad(format!(
                "tensor `{name}`: shape {shape:?} of {dtype} takes {} bytes, and the header gives it {}",
                needed.map_or_else(|| "more than 2^64".to_string(), |n| n.to_string()),
                end - begin
            )));
        }
        spans.push((begin, end, name));
    }
    spans.sort();
    let mut covered = 0;
    for (begin, end, name) in spans {
        if begin > covered {
            return Err(bad(format!(
                "bytes {covered}..{begin} of the data belong to no tensor the header lists (the next is `{name}`): a tensor is missing from the header"
            )));
        }
        if begin < covered {
            return Err(bad(format!(
                "tensor `{name}` overlaps the tensor before it (its bytes start at {begin}, before {covered})"
            )));
        }
        covered = end;
    }
    if covered != data {
        return Err(bad(format!(
            "bytes {covered}..{data} of the data belong to no tensor the header lists: a tensor is missing from the header"
        )));
    }
    Ok(())
}

/// What holds a reference model's weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Container {
    /// `torch.save(model.state_dict())`.
    StateDict,
    /// A PyTorch Lightning checkpoint: the weights are its `state_dict` entry.
    Lightning,
    Safetensors,
}

/// The reference model's tensors of a file, found under their prefix.
#[derive(Debug)]
pub struct ReferenceWeights {
    pub container: Container,
    /// The prefix taken off the names (`model.` in the authors' Lightning module).
    pub prefix: String,
    pub tensors: Tensors,
    /// Tensors of the state dict outside the prefix (the Lightning module's other buffers).
    pub ignored: Vec<String>,
    /// Tensors of the file outside its state dict (optimizer state), not read.
    pub other_state: usize,
    /// The dtype the weights were stored in, when not f32.
    pub converted_from: Option<String>,
}

/// Where a reference model's tensors are read from.
enum Source {
    /// Decoded at once, with the dtype they were stored in when not f32.
    Safetensors(Tensors, Option<String>),
    /// Read tensor by tensor.
    Pytorch(PytorchReader),
}

impl Source {
    fn open(path: &Path) -> Result<Self, WeightsError> {
        let mut head = [0u8; 9];
        let read = std::fs::File::open(path)
            .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
            .map_err(|e| error(path, e))?;
        // safetensors: an 8-byte header length, then the JSON header.
        if read == 9 && head[8] == b'{' {
            let bytes = std::fs::read(path).map_err(|e| error(path, e))?;
            let (tensors, converted) = parse_safetensors(&bytes, path)?;
            return Ok(Source::Safetensors(tensors, converted));
        }
        let reader =
            PytorchReader::new(path).map_err(|e| error(path, format!("not a PyTorch file or safetensors: {e}")))?;
        Ok(Source::Pytorch(reader))
    }

    fn names(&self) -> Vec<String> {
        match self {
            Source::Safetensors(tensors, _) => tensors.keys().cloned().collect(),
            Source::Pytorch(reader) => reader.keys(),
        }
    }

    /// A listed tensor as f32, and its stored dtype when not f32.
    fn take(&mut self, name: &str, path: &Path) -> Result<(HostTensor, Option<String>), WeightsError> {
        match self {
            Source::Safetensors(tensors, converted) => {
                Ok((tensors.remove(name).expect("a listed tensor"), converted.clone()))
            }
            Source::Pytorch(reader) => {
                let tensor = reader.get(name).expect("a listed tensor");
                let bytes = tensor.read().map_err(|e| error(path, e))?;
                let values = match tensor.dtype() {
                    DType::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(&bytes),
                    DType::F16 => to_f32(&bytes, 2, |b| half::f16::from_ne_bytes([b[0], b[1]]).to_f32()),
                    DType::BF16 => to_f32(&bytes, 2, |b| half::bf16::from_ne_bytes([b[0], b[1]]).to_f32()),
                    DType::F64 => to_f32(&bytes, 8, |b| f64::from_ne_bytes(b.try_into().expect("8 bytes")) as f32),
                    other => {
                        return Err(error(path, format!("tensor `{name}` is {other:?}, not a floating-point type")));
                    }
                };
                let converted = (tensor.dtype() != DType::F32).then(|| format!("{:?}", tensor.dtype()));
                Ok((HostTensor { shape: tensor.shape().to_vec(), data: values }, converted))
            }
        }
    }
}

/// A tensor name every reference model has, and no other module of the authors' Lightning
/// module: it fixes the prefix.
const MARKER: &str = "reduction_decoder.learned_embs.anchors";

/// Reads a reference model's weights: a PyTorch state dict, a Lightning checkpoint or
/// safetensors. `prefix` is taken off the state dict's names (found where absent: the part
/// before the one tensor named `...reduction_decoder.learned_embs.anchors`).
pub fn read_reference(path: &Path, prefix: Option<&str>) -> Result<ReferenceWeights, WeightsError> {
    let source = Source::open(path)?;
    let mut all = source.names();
    all.sort();
    // A Lightning checkpoint is a dictionary whose `state_dict` holds the module's tensors.
    let lightning = matches!(source, Source::Pytorch(_)) && all.iter().any(|n| n.starts_with("state_dict."));
    let container = match source {
        Source::Safetensors(..) => Container::Safetensors,
        Source::Pytorch(_) if lightning => Container::Lightning,
        Source::Pytorch(_) => Container::StateDict,
    };
    let in_state_dict: Vec<&str> = if lightning {
        all.iter().filter_map(|n| n.strip_prefix("state_dict.")).collect()
    } else {
        all.iter().map(String::as_str).collect()
    };
    let other_state = all.len() - in_state_dict.len();
    let prefix = match prefix {
        Some(p) => {
            let p = p.strip_prefix("state_dict.").unwrap_or(p);
            if p.is_empty() || p.ends_with('.') { p.to_owned() } else { format!("{p}.") }
        }
        None => {
            let found: Vec<&str> = in_state_dict.iter().filter_map(|n| n.strip_suffix(MARKER)).collect();
            match found.as_slice() {
                [one] => (*one).to_owned(),
                [] => {
                    let sample: Vec<&str> = in_state_dict.iter().take(5).copied().collect();
                    return Err(error(
                        path,
                        format!(
                            "no SceneMotion weights: no tensor is named `{MARKER}` (the reference's RED tokens); the {} tensors begin {sample:?}",
                            in_state_dict.len()
                        ),
                    ));
                }
                several => {
                    return Err(error(
                        path,
                        format!("several models' weights, under the prefixes {several:?}: choose one with --prefix"),
                    ));
                }
            }
        }
    };
    let (kept, ignored): (Vec<&str>, Vec<&str>) = in_state_dict.iter().partition(|n| n.starts_with(prefix.as_str()));
    if kept.is_empty() {
        return Err(error(path, format!("no tensor of the state dict begins with the prefix `{prefix}`")));
    }
    let mut source = source;
    let mut tensors = Tensors::new();
    let mut converted_from = None;
    for name in &kept {
        let full = if lightning { format!("state_dict.{name}") } else { (*name).to_owned() };
        let (tensor, dtype) = source.take(&full, path)?;
        converted_from = converted_from.or(dtype);
        tensors.insert(name[prefix.len()..].to_owned(), tensor);
    }
    Ok(ReferenceWeights {
        container,
        prefix,
        tensors,
        ignored: ignored.into_iter().map(str::to_owned).collect(),
        other_state,
        converted_from,
    })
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
    check_header(&std::fs::read(path).map_err(|e| error(path, e))?, path)?;
    let mut store = SafetensorsStore::from_file(path).with_from_adapter(PyTorchToBurnAdapter);
    let result = model.load_from(&mut store).map_err(|e| error(path, format!("{e:?}")))?;
    if !result.missing.is_empty() {
        return Err(error(path, format!("missing tensors: {:?}", result.missing)));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A safetensors file of the header given and `data` bytes of data.
    fn file(header: serde_json::Value, data: usize) -> Vec<u8> {
        let text = header.to_string();
        let mut bytes = (text.len() as u64).to_le_bytes().to_vec();
        bytes.extend(text.as_bytes());
        bytes.extend(vec![0u8; data]);
        bytes
    }

    fn refused(header: serde_json::Value, data: usize) -> String {
        check_header(&file(header, data), Path::new("w.safetensors")).unwrap_err().to_string()
    }

    #[test]
    fn a_lying_header_is_refused_naming_the_tensor() {
        let tensor = |shape: &[u64], begin: u64, end: u64| serde_json::json!({ "dtype": "F32", "shape": shape, "data_offsets": [begin, end] });
        let whole = serde_json::json!({ "a": tensor(&[2], 0, 8), "b": tensor(&[3], 8, 20) });
        check_header(&file(whole, 20), Path::new("w.safetensors")).unwrap();
        let wrong_size = refused(serde_json::json!({ "a": tensor(&[2], 0, 8), "b": tensor(&[4], 8, 20) }), 20);
        assert!(
            wrong_size.contains("tensor `b`: shape [4] of F32 takes 16 bytes, and the header gives it 12"),
            "{wrong_size}"
        );
        // `a` left out of the header: its bytes are named as nobody's, not blamed on `b`.
        let missing = refused(serde_json::json!({ "b": tensor(&[3], 8, 20) }), 20);
        assert!(
            missing.contains("bytes 0..8 of the data belong to no tensor the header lists (the next is `b`)"),
            "{missing}"
        );
        let past = refused(serde_json::json!({ "a": tensor(&[2], 0, 8), "b": tensor(&[3], 8, 20) }), 16);
        assert!(past.contains("tensor `b`: its bytes 8..20 are not within the data (16 bytes)"), "{past}");
        let overlap = refused(serde_json::json!({ "a": tensor(&[2], 0, 8), "b": tensor(&[2], 4, 12) }), 12);
        assert!(overlap.contains("tensor `b` overlaps"), "{overlap}");
        let dtype = refused(serde_json::json!({ "a": { "dtype": "F33", "shape": [2], "data_offsets": [0, 8] } }), 8);
        assert!(dtype.contains("tensor `a` has an unknown dtype `F33`"), "{dtype}");
        let length = check_header(&[255; 12], Path::new("w.safetensors")).unwrap_err().to_string();
        assert!(length.contains("runs past the end of the file (12 bytes)"), "{length}");
    }
}
