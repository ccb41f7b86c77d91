//! The sample cache: unaugmented scenes stored as Arrow IPC shards (zstd), one record batch of
//! one row per scene, so a reader can seek to any scene. Columns: `scene_index` uint64 (the
//! scene's index in the split), `scenario_id` utf8, `status` uint8 (0 built, 1 skipped), then
//! one fixed-size-list column per batch array, named and typed as `layout::Array`, holding the
//! scene's rows of that array (for per-view arrays, all views of the scene, view-major).
//! `manifest.json` lists the shards with their scene counts and the view dimensions. Shards
//! and the manifest appear whole or not at all (`scenemotion_formats::whole_file`), and the
//! manifest is written last.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::UInt64Type;
use arrow_array::{Array as _, ArrayRef, FixedSizeListArray, RecordBatch, StringArray, UInt8Array, UInt64Array};
use arrow_ipc::CompressionType;
use arrow_ipc::reader::FileReader;
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_schema::{DataType, Field, Schema};
use scenemotion_formats::whole_file::PartialFile;

use crate::layout::{Array, BatchRef, DType, Dims, Layout, SceneMut};
use crate::views::Ranking;
use crate::{Result, SampleError};

fn cache_error(path: &Path, e: impl std::fmt::Display) -> SampleError {
    SampleError::Cache { path: path.display().to_string(), message: e.to_string() }
}

fn arrow_type(dtype: DType) -> DataType {
    match dtype {
        DType::U8 => DataType::UInt8,
        DType::F32 => DataType::Float32,
        DType::F64 => DataType::Float64,
        DType::I64 => DataType::Int64,
        DType::U64 => DataType::UInt64,
    }
}

/// Elements of `array` that one scene holds.
fn scene_len(array: Array, dims: &Dims) -> usize {
    array.row_len(dims) * if array.per_scene() { 1 } else { dims.views }
}

/// The arrays a cache stores: all but the per-epoch ones (position and status have columns of
/// their own).
fn stored_arrays() -> impl Iterator<Item = Array> {
    Array::ALL.iter().copied().filter(|a| !matches!(a, Array::ScenePosition | Array::SceneStatus | Array::ScenarioId))
}

pub fn schema(dims: &Dims) -> Schema {
    let mut fields = vec![
        Field::new("scene_index", DataType::UInt64, false),
        Field::new("scenario_id", DataType::Utf8, false),
        Field::new("status", DataType::UInt8, false),
    ];
    for array in stored_arrays() {
        let item = Arc::new(Field::new("item", arrow_type(array.dtype()), false));
        fields.push(Field::new(array.name(), DataType::FixedSizeList(item, scene_len(array, dims) as i32), false));
    }
    Schema::new(fields)
}

#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ShardInfo {
    pub file: String,
    pub scenes: usize,
}

/// The cache's version: 2 since views follow the reference's conventions for views that are
/// not valid now (a cache of version 1 holds other views and is refused).
const VERSION: u32 = 2;

#[derive(serde::Serialize, serde::Deserialize)]
struct Manifest {
    version: u32,
    /// `training` or `evaluation`: the focal ranking the views were built with.
    ranking: String,
    /// views, history, others, lights, polylines, nodes, future.
    dims: [usize; 7],
    shards: Vec<ShardInfo>,
}

/// Writes the built scenes of `batch` (positions are the scenes' indices in the split) as one
/// cache shard.
pub fn write_shard(path: &Path, batch: &BatchRef<'_>) -> Result<()> {
    let dims = batch.dims;
    let schema = Arc::new(schema(&dims));
    let options = IpcWriteOptions::default()
        .try_with_compression(Some(CompressionType::ZSTD))
        .map_err(|e| cache_error(path, e))?;
    let file = BufWriter::with_capacity(1 << 20, PartialFile::create(path)?);
    let mut writer = FileWriter::try_new_with_options(file, &schema, options).map_err(|e| cache_error(path, e))?;
    let layout = Layout::new(dims, batch.scenes);
    let bytes = batch.as_bytes();
    let positions = batch.u64s(Array::ScenePosition)?;
    let status = batch.u8s(Array::SceneStatus);
    for scene in 0..batch.scenes {
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from(vec![positions[scene]])),
            Arc::new(StringArray::from(vec![batch.scenario_id(scene)])),
            Arc::new(UInt8Array::from(vec![status[scene]])),
        ];
        for array in stored_arrays() {
            let (offset, _) = layout.span(array);
            let size = scene_len(array, &dims) * array.dtype().size();
            let raw = &bytes[offset + scene * size..offset + (scene + 1) * size];
            let values = arrow_array::make_array(
                arrow_data::ArrayData::builder(arrow_type(array.dtype()))
                    .len(scene_len(array, &dims))
                    .add_buffer(arrow_buffer::Buffer::from_slice_ref(raw))
                    .build()
                    .map_err(|e| cache_error(path, e))?,
            );
            let item = Arc::new(Field::new("item", arrow_type(array.dtype()), false));
            let list = FixedSizeListArray::try_new(item, scene_len(array, &dims) as i32, values, None)
                .map_err(|e| cache_error(path, e))?;
            columns.push(Arc::new(list));
        }
        let record = RecordBatch::try_new(schema.clone(), columns).map_err(|e| cache_error(path, e))?;
        writer.write(&record).map_err(|e| cache_error(path, e))?;
    }
    let file = writer.into_inner().map_err(|e| cache_error(path, e))?;
    file.into_inner().map_err(|e| cache_error(path, e.into_error()))?.commit()?;
    Ok(())
}

/// Writes `manifest.json` for a cache folder.
pub fn write_manifest(dir: &Path, dims: &Dims, ranking: Ranking, shards: &[ShardInfo]) -> Result<()> {
    let path = dir.join("manifest.json");
    let manifest = Manifest {
        version: VERSION,
        ranking: match ranking {
            Ranking::Training => "training",
            Ranking::Evaluation => "evaluation",
        }
        .into(),
        dims: [dims.views, dims.history, dims.others, dims.lights, dims.polylines, dims.nodes, dims.future],
        shards: shards.to_vec(),
    };
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| cache_error(&path, e))?;
    let mut file = PartialFile::create(&path)?;
    file.write_all(text.as_bytes()).map_err(|e| cache_error(&path, e))?;
    Ok(file.commit()?)
}

/// A cache folder opened for random access by scene index.
pub struct SampleCache {
    dir: PathBuf,
    pub dims: Dims,
    pub ranking: Ranking,
    shards: Vec<ShardInfo>,
    open: Option<(usize, FileReader<File>)>,
}

impl SampleCache {
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join("manifest.json");
        let text = std::fs::read(&path).map_err(|e| cache_error(&path, e))?;
        let manifest: Manifest = serde_json::from_slice(&text).map_err(|e| cache_error(&path, e))?;
        if manifest.version != VERSION {
            let message = format!(
                "cache version {}, this build reads {VERSION}: rebuild it with `scenemotion preprocess`",
                manifest.version
            );
            return Err(cache_error(&path, message));
        }
        let ranking = match manifest.ranking.as_str() {
            "training" => Ranking::Training,
            "evaluation" => Ranking::Evaluation,
            other => return Err(cache_error(&path, format!("unknown ranking `{other}`"))),
        };
        let [views, history, others, lights, polylines, nodes, future] = manifest.dims;
        let dims = Dims { views, history, others, lights, polylines, nodes, future };
        let shards = manifest.shards;
        // A shard cut short (a copy stopped midway) loses its footer: found here, before a run
        // starts, and not at its first read of that shard.
        for shard in &shards {
            let path = dir.join(&shard.file);
            let file = File::open(&path).map_err(|e| cache_error(&path, e))?;
            let reader = FileReader::try_new(file, None)
                .map_err(|e| cache_error(&path, format!("not a whole shard (cut short or damaged?): {e}")))?;
            if reader.num_batches() != shard.scenes {
                let message = format!("{} scenes, the manifest says {}", reader.num_batches(), shard.scenes);
                return Err(cache_error(&path, message));
            }
        }
        Ok(SampleCache { dir: dir.to_owned(), dims, ranking, shards, open: None })
    }

    pub fn len(&self) -> usize {
        self.shards.iter().map(|s| s.scenes).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Copies scene `index` into `scene`; returns whether it was built (not skipped).
    pub fn read_into(&mut self, index: usize, scene: &mut SceneMut<'_>) -> Result<bool> {
        let mut rest = index;
        let shard = self
            .shards
            .iter()
            .position(|s| {
                if rest < s.scenes {
                    true
                } else {
                    rest -= s.scenes;
                    false
                }
            })
            .ok_or_else(|| cache_error(&self.dir, format!("scene {index} is past the end ({} scenes)", self.len())))?;
        if self.open.as_ref().map(|(s, _)| *s) != Some(shard) {
            let path = self.dir.join(&self.shards[shard].file);
            let file = File::open(&path).map_err(|e| cache_error(&path, e))?;
            self.open = Some((shard, FileReader::try_new(file, None).map_err(|e| cache_error(&path, e))?));
        }
        let path = self.dir.join(&self.shards[shard].file);
        let (_, reader) = self.open.as_mut().expect("opened above");
        reader.set_index(rest).map_err(|e| cache_error(&path, e))?;
        let record = reader
            .next()
            .ok_or_else(|| cache_error(&path, format!("row {rest} missing")))?
            .map_err(|e| cache_error(&path, e))?;
        let id = record.column(1).as_string::<i32>().value(0).to_owned();
        scene.set_scenario_id(&id);
        let status = record.column(2).as_primitive::<arrow_array::types::UInt8Type>().value(0);
        let expected_index = record.column(0).as_primitive::<UInt64Type>().value(0);
        if expected_index != index as u64 {
            return Err(cache_error(&path, format!("row {rest} holds scene {expected_index}, not {index}")));
        }
        for (column, array) in record.columns()[3..].iter().zip(stored_arrays()) {
            let list = column.as_fixed_size_list();
            let values = list.values().to_data();
            let raw = &values.buffers()[0].as_slice()[values.offset() * array.dtype().size()..];
            scene.copy_array(array, raw);
        }
        Ok(status == 0)
    }
}
