//! The dataset index: one row per scenario with where it lies, written as an Arrow IPC file
//! (zstd-compressed buffers) so that readers can seek straight to any scenario, and pyarrow can
//! read it too.
//!
//! Schema: `file` utf8 (a WOMD shard, or an Argoverse 2 scenario folder), `record` uint64
//! (number within the file), `offset` uint64 (byte offset of the record's length header),
//! `length` uint64 (data bytes), `scenario_id` utf8, `num_tracks` uint32,
//! `num_tracks_to_predict` uint32, `num_map_features` uint32, `split` utf8 (nullable),
//! `dataset` utf8 (`womd` or `av2`; an index without the column is WOMD's). An AV2 row's
//! record, offset and length are 0: the folder is the scenario.

use std::fs::File;
use std::io::{Read, Seek};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{UInt32Type, UInt64Type};
use arrow_array::{ArrayRef, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow_ipc::CompressionType;
use arrow_ipc::reader::FileReader;
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_schema::{DataType, Field, Schema};

use crate::error::{FormatError, RecordErrorKind};
use crate::scenario::{Dataset, Scenario};
use crate::tfrecord::{RecordReader, RecordSpan, read_record_at};
use crate::womd::{decode_scenario, decode_summary};

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IndexRow {
    pub file: String,
    pub record: u64,
    pub offset: u64,
    pub length: u64,
    pub scenario_id: String,
    pub num_tracks: u32,
    pub num_tracks_to_predict: u32,
    pub num_map_features: u32,
    pub split: Option<String>,
    pub dataset: Dataset,
}

impl IndexRow {
    pub fn span(&self) -> RecordSpan {
        RecordSpan { offset: self.offset, length: self.length }
    }
}

const SPLITS: [&str; 6] =
    ["training", "training_20s", "validation", "validation_interactive", "testing", "testing_interactive"];

/// The WOMD split a shard belongs to, from its name (`validation.tfrecord-00000-of-00150`)
/// or its folder (`.../validation/...`).
pub fn split_of(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    if let Some((stem, _)) = name.split_once(".tfrecord")
        && SPLITS.contains(&stem)
    {
        return Some(stem.to_owned());
    }
    let parent = path.parent()?.file_name()?.to_str()?;
    SPLITS.contains(&parent).then(|| parent.to_owned())
}

/// What indexing one file found.
#[derive(Debug, Default)]
pub struct FileIndex {
    pub rows: Vec<IndexRow>,
    /// Corrupt records skipped (only with `skip_corrupt`), with their errors.
    pub skipped: Vec<FormatError>,
}

/// Indexes one TFRecord shard. Without `skip_corrupt` the first bad record is an error; with it,
/// bad records are counted in `skipped` and reading goes on.
pub fn index_file(path: &Path, skip_corrupt: bool) -> Result<FileIndex, FormatError> {
    let mut reader = RecordReader::open(path)?;
    let file = path.to_string_lossy().into_owned();
    let split = split_of(path);
    let mut out = FileIndex::default();
    while let Some(record) = reader.next() {
        let result = record.and_then(|record| {
            let summary = decode_summary(record.data).map_err(|e| FormatError::Record {
                path: path.to_owned(),
                record: record.index,
                offset: record.offset,
                kind: RecordErrorKind::Decode(e),
            })?;
            Ok(IndexRow {
                file: file.clone(),
                record: record.index,
                offset: record.offset,
                length: record.data.len() as u64,
                scenario_id: summary.scenario_id,
                num_tracks: summary.num_tracks,
                num_tracks_to_predict: summary.num_tracks_to_predict,
                num_map_features: summary.num_map_features,
                split: split.clone(),
                dataset: Dataset::Womd,
            })
        });
        match result {
            Ok(row) => out.rows.push(row),
            Err(e) if skip_corrupt && e.is_record_error() => out.skipped.push(e),
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// The index row of one Argoverse 2 scenario folder (read whole, so that an incomplete or
/// corrupt folder is an error naming it here). The split is the parent folder's name when it
/// is AV2's (`train`, `val`, `test`).
pub fn index_av2_scenario(dir: &Path) -> Result<IndexRow, FormatError> {
    let a = crate::av2::read_scenario_dir(dir)?;
    let split = dir
        .parent()
        .and_then(|p| p.file_name())
        .and_then(|n| n.to_str())
        .filter(|n| ["train", "val", "test"].contains(n));
    Ok(IndexRow {
        file: dir.to_string_lossy().into_owned(),
        record: 0,
        offset: 0,
        length: 0,
        scenario_id: a.scenario.scenario_id.clone(),
        num_tracks: a.scenario.tracks.len() as u32,
        num_tracks_to_predict: a.scenario.tracks_to_predict.len() as u32,
        num_map_features: a.scenario.map_features.len() as u32,
        split: split.map(str::to_owned),
        dataset: Dataset::Av2,
    })
}

fn dataset_name(d: Dataset) -> &'static str {
    match d {
        Dataset::Womd => "womd",
        Dataset::Av2 => "av2",
    }
}

fn schema() -> Schema {
    Schema::new(vec![
        Field::new("file", DataType::Utf8, false),
        Field::new("record", DataType::UInt64, false),
        Field::new("offset", DataType::UInt64, false),
        Field::new("length", DataType::UInt64, false),
        Field::new("scenario_id", DataType::Utf8, false),
        Field::new("num_tracks", DataType::UInt32, false),
        Field::new("num_tracks_to_predict", DataType::UInt32, false),
        Field::new("num_map_features", DataType::UInt32, false),
        Field::new("split", DataType::Utf8, true),
        Field::new("dataset", DataType::Utf8, false),
    ])
}

fn index_error(path: &Path, e: impl std::fmt::Display) -> FormatError {
    FormatError::Index { path: path.to_owned(), message: e.to_string() }
}

/// Writes the index as an Arrow IPC file with zstd-compressed buffers.
pub fn write_index(path: &Path, rows: &[IndexRow]) -> Result<(), FormatError> {
    let schema = Arc::new(schema());
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.file.as_str()))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.record))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.offset))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.length))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.scenario_id.as_str()))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.num_tracks))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.num_tracks_to_predict))),
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.num_map_features))),
        Arc::new(StringArray::from_iter(rows.iter().map(|r| r.split.as_deref()))),
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| dataset_name(r.dataset)))),
    ];
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| index_error(path, e))?;
    let options = IpcWriteOptions::default()
        .try_with_compression(Some(CompressionType::ZSTD))
        .map_err(|e| index_error(path, e))?;
    let file = File::create(path).map_err(|e| FormatError::io(path, e))?;
    let mut writer = FileWriter::try_new_with_options(file, &schema, options).map_err(|e| index_error(path, e))?;
    writer.write(&batch).map_err(|e| index_error(path, e))?;
    writer.finish().map_err(|e| index_error(path, e))?;
    Ok(())
}

/// Reads an index written by `write_index` (or any Arrow IPC file with its schema).
pub fn read_index(path: &Path) -> Result<Vec<IndexRow>, FormatError> {
    let mut file = File::open(path).map_err(|e| FormatError::io(path, e))?;
    // Arrow's reader seeks to a footer first: an empty or text file failed with "Invalid
    // argument", which named neither the file nor what is wrong with it.
    let mut magic = [0u8; 6];
    let starts = file.read_exact(&mut magic).is_ok() && &magic == b"ARROW1";
    if !starts {
        return Err(index_error(
            path,
            "not a scenario index: an index is an Arrow IPC file (`scenemotion index` writes one), and this one does not start as one",
        ));
    }
    file.rewind().map_err(|e| FormatError::io(path, e))?;
    let damaged =
        |e: arrow_schema::ArrowError| index_error(path, format!("not a readable scenario index (damaged?): {e}"));
    let reader = FileReader::try_new(file, None).map_err(damaged)?;
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.map_err(damaged)?;
        let col = |name: &str| {
            batch.column_by_name(name).ok_or_else(|| index_error(path, format!("missing column `{name}`")))
        };
        let strings = |name: &str| -> Result<StringArray, FormatError> {
            col(name)?
                .as_string_opt::<i32>()
                .cloned()
                .ok_or_else(|| index_error(path, format!("column `{name}` is not utf8")))
        };
        let u64s = |name: &str| -> Result<UInt64Array, FormatError> {
            col(name)?
                .as_primitive_opt::<UInt64Type>()
                .cloned()
                .ok_or_else(|| index_error(path, format!("column `{name}` is not uint64")))
        };
        let u32s = |name: &str| -> Result<UInt32Array, FormatError> {
            col(name)?
                .as_primitive_opt::<UInt32Type>()
                .cloned()
                .ok_or_else(|| index_error(path, format!("column `{name}` is not uint32")))
        };
        let (file, record, offset, length) = (strings("file")?, u64s("record")?, u64s("offset")?, u64s("length")?);
        let (id, tracks, predict, features, split) = (
            strings("scenario_id")?,
            u32s("num_tracks")?,
            u32s("num_tracks_to_predict")?,
            u32s("num_map_features")?,
            strings("split")?,
        );
        let dataset = match batch.column_by_name("dataset") {
            Some(_) => Some(strings("dataset")?),
            None => None,
        };
        for i in 0..batch.num_rows() {
            let dataset = match dataset.as_ref().map(|d| d.value(i)) {
                None | Some("womd") => Dataset::Womd,
                Some("av2") => Dataset::Av2,
                Some(other) => return Err(index_error(path, format!("row {i}: unknown dataset `{other}`"))),
            };
            rows.push(IndexRow {
                file: file.value(i).to_owned(),
                record: record.value(i),
                offset: offset.value(i),
                length: length.value(i),
                scenario_id: id.value(i).to_owned(),
                num_tracks: tracks.value(i),
                num_tracks_to_predict: predict.value(i),
                num_map_features: features.value(i),
                split: arrow_array::Array::is_valid(&split, i).then(|| split.value(i).to_owned()),
                dataset,
            });
        }
    }
    Ok(rows)
}

/// Random access to the scenarios an index lists, keeping the last shard open.
pub struct IndexedScenarios {
    rows: Vec<IndexRow>,
    open: Option<(PathBuf, File)>,
}

impl IndexedScenarios {
    pub fn open(index_path: &Path) -> Result<Self, FormatError> {
        Ok(Self::new(read_index(index_path)?))
    }

    pub fn new(rows: Vec<IndexRow>) -> Self {
        IndexedScenarios { rows, open: None }
    }

    pub fn rows(&self) -> &[IndexRow] {
        &self.rows
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The one dataset of every row, or an error naming both when the rows mix datasets.
    pub fn dataset(&self) -> Result<Dataset, String> {
        let first = self.rows.first().map_or(Dataset::Womd, |r| r.dataset);
        match self.rows.iter().find(|r| r.dataset != first) {
            Some(other) => Err(format!(
                "the scenarios mix datasets: {} is {} but {} is {}",
                self.rows[0].file,
                dataset_name(first),
                other.file,
                dataset_name(other.dataset)
            )),
            None => Ok(first),
        }
    }

    /// The raw record bytes of row `i`, CRCs verified.
    pub fn read_bytes(&mut self, i: usize) -> Result<Vec<u8>, FormatError> {
        let row = &self.rows[i];
        let path = PathBuf::from(&row.file);
        if self.open.as_ref().map(|(p, _)| p != &path).unwrap_or(true) {
            let file = File::open(&path).map_err(|e| FormatError::io(&path, e))?;
            self.open = Some((path.clone(), file));
        }
        let (_, file) = self.open.as_mut().expect("opened above");
        read_record_at(file, &path, row.record, row.span())
    }

    /// The decoded scenario of row `i` (an AV2 row's folder is read whole).
    pub fn read(&mut self, i: usize) -> Result<Scenario, FormatError> {
        if self.rows[i].dataset == Dataset::Av2 {
            return crate::av2::read_scenario_dir(Path::new(&self.rows[i].file)).map(|a| a.scenario);
        }
        let bytes = self.read_bytes(i)?;
        let row = &self.rows[i];
        decode_scenario(&bytes).map_err(|e| FormatError::Record {
            path: PathBuf::from(&row.file),
            record: row.record,
            offset: row.offset,
            kind: RecordErrorKind::Decode(e),
        })
    }
}
