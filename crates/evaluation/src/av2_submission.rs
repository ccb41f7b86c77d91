//! Argoverse 2 challenge submissions: the parquet layout of the `av2` package's
//! `ChallengeSubmission` (`scenario_id`, `track_id`, `probability`, `predicted_trajectory_x`,
//! `predicted_trajectory_y`, one row per track and prediction, 60 points each), written in
//! record batches and read back grouped by scenario; and their scoring with the native metrics.
//!
//! A single-agent entry predicts the focal track (up to 6 trajectories, probabilities summing to
//! 1). A multi-agent entry predicts every scored track in the same number of worlds: the k-th
//! row of each track is world k, and every track carries the world's probability.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, ListBuilder, StringBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use scenemotion_formats::parquet_digest::{Hashing, close_with_digest};
use scenemotion_formats::whole_file::PartialFile;
use scenemotion_metrics::av2::{Av2Accumulator, Av2Error, Av2Truth, FUTURE_STEPS, Prediction};

use crate::EvalError;
use crate::forecast::TrackModes;

/// At most this many predictions per track (or worlds per scenario).
pub const MAX_MODES: usize = 6;
const ROWS_PER_BATCH: usize = 8192;

/// One track's predictions: (probability, 60 points) each, in order.
pub type TrackRows = Vec<(f64, Vec<[f64; 2]>)>;

/// One scenario's predictions: per track (AV2 id), its rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Av2Entry {
    pub scenario_id: String,
    pub tracks: Vec<(String, TrackRows)>,
}

fn invalid(truth: &Av2Truth, track: &str, message: String) -> EvalError {
    EvalError::Av2(Av2Error { scenario_id: truth.scenario_id.clone(), track: track.to_owned(), message })
}

fn name_of(truth: &Av2Truth, id: i64) -> String {
    truth.tracks.iter().find(|t| t.id == id).map_or_else(|| id.to_string(), |t| t.name.clone())
}

impl Av2Entry {
    /// The focal track's modes, with their own probabilities.
    pub fn single(truth: &Av2Truth, tracks: &[(i64, TrackModes)]) -> Result<Self, EvalError> {
        let focal = truth.focal().ok_or_else(|| invalid(truth, "-", "the scenario has no focal track".into()))?;
        let (_, modes) = tracks
            .iter()
            .find(|(id, _)| *id == focal.id)
            .ok_or_else(|| invalid(truth, &focal.name, "the focal track has no prediction".into()))?;
        let rows = modes.iter().take(MAX_MODES).map(|(_, p, t)| (f64::from(*p), t.clone())).collect();
        Ok(Av2Entry { scenario_id: truth.scenario_id.clone(), tracks: vec![(focal.name.clone(), rows)] })
    }

    /// Every scored track in one world per scene-wide mode k (every track's mode k), the
    /// world's probability the mean of the tracks' scores for k (so the worlds' sum to 1).
    pub fn worlds(truth: &Av2Truth, tracks: &[(i64, TrackModes)]) -> Result<Self, EvalError> {
        let modes: std::collections::BTreeSet<usize> =
            tracks.iter().flat_map(|(_, m)| m.iter().map(|(k, _, _)| *k)).collect();
        let mut probabilities = Vec::new();
        for &k in &modes {
            let mut sum = 0.0;
            for (id, m) in tracks {
                let (_, p, _) = m
                    .iter()
                    .find(|(mk, _, _)| *mk == k)
                    .ok_or_else(|| invalid(truth, &name_of(truth, *id), format!("no mode {k} for its world")))?;
                sum += f64::from(*p);
            }
            probabilities.push(sum / tracks.len().max(1) as f64);
        }
        let tracks = tracks
            .iter()
            .map(|(id, m)| {
                let rows = modes
                    .iter()
                    .zip(&probabilities)
                    .take(MAX_MODES)
                    .map(|(&k, &p)| (p, m.iter().find(|(mk, _, _)| *mk == k).expect("checked above").2.clone()))
                    .collect();
                (name_of(truth, *id), rows)
            })
            .collect();
        Ok(Av2Entry { scenario_id: truth.scenario_id.clone(), tracks })
    }

    /// Checks the entry as the challenge does: known tracks, at most 6 predictions of 60 finite
    /// points, probabilities in [0, 1] summing to 1 (per track, and per world), and for several
    /// tracks the same world probabilities on each.
    pub fn check(&self, truth: &Av2Truth) -> Result<(), EvalError> {
        for (name, rows) in &self.tracks {
            if !truth.tracks.iter().any(|t| &t.name == name) {
                return Err(invalid(truth, name, "not a scored or focal track of the scenario".into()));
            }
            if rows.is_empty() || rows.len() > MAX_MODES {
                return Err(invalid(truth, name, format!("{} predictions, 1 to {MAX_MODES} expected", rows.len())));
            }
            for (k, (p, t)) in rows.iter().enumerate() {
                if t.len() != FUTURE_STEPS {
                    return Err(invalid(
                        truth,
                        name,
                        format!("prediction {k} has {} points, {FUTURE_STEPS} expected", t.len()),
                    ));
                }
                if !(0.0..=1.0).contains(p) || t.iter().any(|x| !(x[0].is_finite() && x[1].is_finite())) {
                    return Err(invalid(
                        truth,
                        name,
                        format!("prediction {k}: probability {p} or a point is not valid"),
                    ));
                }
            }
            let sum: f64 = rows.iter().map(|(p, _)| p).sum();
            if (sum - 1.0).abs() > 1e-5 {
                return Err(invalid(truth, name, format!("probabilities sum to {sum}, not 1")));
            }
        }
        if let Some((first, rows)) = self.tracks.first() {
            for (name, other) in &self.tracks[1..] {
                let same = other.len() == rows.len() && other.iter().zip(rows).all(|(a, b)| (a.0 - b.0).abs() <= 1e-6);
                if !same {
                    return Err(invalid(
                        truth,
                        name,
                        format!("its worlds differ from track {first}'s (count or probabilities)"),
                    ));
                }
            }
        }
        Ok(())
    }

    fn rows_of(&self, name: &str) -> Option<&TrackRows> {
        self.tracks.iter().find(|(n, _)| n == name).map(|(_, r)| r)
    }

    /// Scores the entry: single-agent on the focal track's rows, and with `worlds` also as a
    /// multi-agent entry, which must predict every scored track.
    pub fn score(&self, truth: &Av2Truth, acc: &mut Av2Accumulator, worlds: bool) -> Result<(), EvalError> {
        self.check(truth)?;
        let focal = truth.focal().ok_or_else(|| invalid(truth, "-", "the scenario has no focal track".into()))?;
        let rows = self
            .rows_of(&focal.name)
            .ok_or_else(|| invalid(truth, &focal.name, "the focal track has no prediction".into()))?;
        let predictions: Vec<Prediction<'_>> = rows.iter().map(|(p, t)| (*p, t.as_slice())).collect();
        acc.add_single(truth, &predictions)?;
        if !worlds {
            return Ok(());
        }
        let mut per_track = Vec::with_capacity(truth.tracks.len());
        for t in &truth.tracks {
            let rows = self
                .rows_of(&t.name)
                .ok_or_else(|| invalid(truth, &t.name, "a scored track has no prediction".into()))?;
            per_track.push(rows.iter().map(|(_, traj)| traj.as_slice()).collect::<Vec<_>>());
        }
        let probabilities: Vec<f64> = rows.iter().map(|(p, _)| *p).collect();
        acc.add_worlds(truth, &probabilities, &per_track)?;
        Ok(())
    }
}

fn arrow(path: &Path) -> impl Fn(arrow_schema::ArrowError) -> EvalError + '_ {
    move |e| EvalError::Arrow { path: path.to_owned(), message: e.to_string() }
}

fn parquet_error(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> EvalError + '_ {
    move |e| EvalError::Arrow { path: path.to_owned(), message: e.to_string() }
}

fn schema() -> Arc<Schema> {
    let list = || DataType::List(Arc::new(Field::new("item", DataType::Float64, true)));
    Arc::new(Schema::new(vec![
        Field::new("scenario_id", DataType::Utf8, false),
        Field::new("track_id", DataType::Utf8, false),
        Field::new("probability", DataType::Float64, false),
        Field::new("predicted_trajectory_x", list(), false),
        Field::new("predicted_trajectory_y", list(), false),
    ]))
}

#[derive(Default)]
struct Columns {
    scenario: StringBuilder,
    track: StringBuilder,
    probability: Float64Builder,
    x: ListBuilder<Float64Builder>,
    y: ListBuilder<Float64Builder>,
    rows: usize,
}

/// Writes a submission entry by entry, with the pages' digest in its footer
/// (`scenemotion_formats::parquet_digest`); nothing is at `out` until `finish`.
pub struct Av2SubmissionWriter {
    staged: PathBuf,
    writer: parquet::arrow::ArrowWriter<Hashing<PartialFile>>,
    columns: Columns,
    schema: Arc<Schema>,
    pub entries: usize,
}

impl Av2SubmissionWriter {
    pub fn create(out: &Path) -> Result<Self, EvalError> {
        let staged = scenemotion_formats::whole_file::partial_path(out);
        let file = PartialFile::create(out)?;
        let schema = schema();
        let props = parquet::file::properties::WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .build();
        let writer = parquet::arrow::ArrowWriter::try_new(Hashing::new(file), schema.clone(), Some(props))
            .map_err(parquet_error(&staged))?;
        Ok(Av2SubmissionWriter { staged, writer, columns: Columns::default(), schema, entries: 0 })
    }

    /// Checks the entry against its scenario and appends it.
    pub fn add(&mut self, entry: &Av2Entry, truth: &Av2Truth) -> Result<(), EvalError> {
        entry.check(truth)?;
        let c = &mut self.columns;
        for (track, rows) in &entry.tracks {
            for (p, t) in rows {
                c.scenario.append_value(&entry.scenario_id);
                c.track.append_value(track);
                c.probability.append_value(*p);
                c.x.append_value(t.iter().map(|q| Some(q[0])));
                c.y.append_value(t.iter().map(|q| Some(q[1])));
                c.rows += 1;
            }
        }
        self.entries += 1;
        if self.columns.rows >= ROWS_PER_BATCH {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), EvalError> {
        if self.columns.rows == 0 {
            return Ok(());
        }
        let mut c = std::mem::take(&mut self.columns);
        let arrays: Vec<ArrayRef> = vec![
            Arc::new(c.scenario.finish()),
            Arc::new(c.track.finish()),
            Arc::new(c.probability.finish()),
            Arc::new(c.x.finish()),
            Arc::new(c.y.finish()),
        ];
        let batch = RecordBatch::try_new(self.schema.clone(), arrays).map_err(arrow(&self.staged))?;
        self.writer.write(&batch).map_err(parquet_error(&self.staged))
    }

    pub fn finish(mut self) -> Result<(), EvalError> {
        self.flush()?;
        let file = close_with_digest(self.writer).map_err(parquet_error(&self.staged))?;
        Ok(file.commit()?)
    }
}

fn floats(array: &dyn Array, path: &Path, row: usize) -> Result<Vec<f64>, EvalError> {
    let bad = || EvalError::Arrow {
        path: path.to_owned(),
        message: format!("row {row}: a trajectory is not a list of numbers"),
    };
    let values = match array.data_type() {
        DataType::List(_) => array.as_list::<i32>().value(row),
        DataType::LargeList(_) => array.as_list::<i64>().value(row),
        DataType::FixedSizeList(_, _) => array.as_fixed_size_list().value(row),
        _ => return Err(bad()),
    };
    match values.data_type() {
        DataType::Float64 => Ok(values.as_primitive::<Float64Type>().values().to_vec()),
        DataType::Float32 => Ok(values.as_primitive::<Float32Type>().values().iter().map(|&v| f64::from(v)).collect()),
        _ => Err(bad()),
    }
}

/// Reads a submission into its entries by scenario id, tracks and rows in file order.
pub fn read_av2_submission(path: &Path) -> Result<HashMap<String, Av2Entry>, EvalError> {
    let file = File::open(path).map_err(|e| EvalError::Format(scenemotion_formats::FormatError::io(path, e)))?;
    let builder =
        parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_error(path))?;
    scenemotion_formats::parquet_digest::verify(path, builder.metadata())?;
    let reader = builder.build().map_err(parquet_error(path))?;
    let mut entries: HashMap<String, Av2Entry> = HashMap::new();
    let mut row = 0usize;
    for batch in reader {
        let batch = batch.map_err(arrow(path))?;
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .cloned()
                .ok_or_else(|| EvalError::Arrow { path: path.to_owned(), message: format!("no column `{name}`") })
        };
        let (scenario, track, probability, xs, ys) = (
            col("scenario_id")?,
            col("track_id")?,
            col("probability")?,
            col("predicted_trajectory_x")?,
            col("predicted_trajectory_y")?,
        );
        let text = |a: &ArrayRef, i: usize| -> Result<String, EvalError> {
            match a.data_type() {
                DataType::Utf8 => Ok(a.as_string::<i32>().value(i).to_owned()),
                DataType::LargeUtf8 => Ok(a.as_string::<i64>().value(i).to_owned()),
                DataType::Utf8View => Ok(a.as_string_view().value(i).to_owned()),
                other => Err(EvalError::Arrow {
                    path: path.to_owned(),
                    message: format!("an id column of type {other}, not a string"),
                }),
            }
        };
        let probability_of = |i: usize| -> Result<f64, EvalError> {
            match probability.data_type() {
                DataType::Float64 => Ok(probability.as_primitive::<Float64Type>().value(i)),
                DataType::Float32 => Ok(f64::from(probability.as_primitive::<Float32Type>().value(i))),
                other => {
                    Err(EvalError::Arrow { path: path.to_owned(), message: format!("`probability` of type {other}") })
                }
            }
        };
        for i in 0..batch.num_rows() {
            let (x, y) = (floats(xs.as_ref(), path, i)?, floats(ys.as_ref(), path, i)?);
            if x.len() != y.len() {
                return Err(EvalError::Arrow {
                    path: path.to_owned(),
                    message: format!("row {}: {} x and {} y points", row + i, x.len(), y.len()),
                });
            }
            let id = text(&scenario, i)?;
            let entry = entries.entry(id.clone()).or_insert_with(|| Av2Entry { scenario_id: id, tracks: Vec::new() });
            let name = text(&track, i)?;
            let points = x.into_iter().zip(y).map(|(a, b)| [a, b]).collect();
            let p = probability_of(i)?;
            match entry.tracks.iter_mut().find(|(n, _)| *n == name) {
                Some((_, rows)) => rows.push((p, points)),
                None => entry.tracks.push((name, vec![(p, points)])),
            }
        }
        row += batch.num_rows();
    }
    Ok(entries)
}
