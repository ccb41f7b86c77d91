//! Per-scenario results (`metrics --per-scenario F.arrow`): one row per predicted object with
//! its minADE, minFDE and miss at each measurement step, written in record batches as the
//! scenarios are scored, for users who look for where a model fails.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{BooleanBuilder, Float64Builder, Int64Builder, StringBuilder};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_ipc::writer::FileWriter;
use arrow_schema::{DataType, Field, Schema};
use scenemotion_formats::ObjectType;
use scenemotion_metrics::{GroupResult, MEASUREMENT_STEPS, ScenarioTruth};

use crate::EvalError;

const ROWS_PER_BATCH: usize = 8192;

fn type_name(t: ObjectType) -> &'static str {
    match t {
        ObjectType::Vehicle => "VEHICLE",
        ObjectType::Pedestrian => "PEDESTRIAN",
        ObjectType::Cyclist => "CYCLIST",
        ObjectType::Other => "OTHER",
        ObjectType::Unset => "UNSET",
    }
}

/// The schema: `scenario_id`, `object_id`, `object_type`, then per horizon (3, 5, 8 s)
/// `min_ade_<h>s`, `min_fde_<h>s` (float64) and `miss_<h>s` (bool), null where the ground
/// truth does not allow a value. A joint group's values are the group's, on each of its
/// objects' rows.
fn schema() -> Arc<Schema> {
    let mut fields = vec![
        Field::new("scenario_id", DataType::Utf8, false),
        Field::new("object_id", DataType::Int64, false),
        Field::new("object_type", DataType::Utf8, false),
    ];
    for (_, seconds) in MEASUREMENT_STEPS {
        fields.push(Field::new(format!("min_ade_{seconds}s"), DataType::Float64, true));
        fields.push(Field::new(format!("min_fde_{seconds}s"), DataType::Float64, true));
        fields.push(Field::new(format!("miss_{seconds}s"), DataType::Boolean, true));
    }
    Arc::new(Schema::new(fields))
}

#[derive(Default)]
struct Columns {
    scenario: StringBuilder,
    object: Int64Builder,
    object_type: StringBuilder,
    /// Per horizon: ADE, FDE, miss.
    steps: [(Float64Builder, Float64Builder, BooleanBuilder); 3],
    rows: usize,
}

pub struct PerScenarioWriter {
    path: PathBuf,
    writer: FileWriter<BufWriter<File>>,
    columns: Columns,
    schema: Arc<Schema>,
}

impl PerScenarioWriter {
    pub fn create(path: &Path) -> Result<Self, EvalError> {
        let file = File::create(path).map_err(|e| EvalError::Format(scenemotion_formats::FormatError::io(path, e)))?;
        let schema = schema();
        let writer = FileWriter::try_new(BufWriter::new(file), &schema).map_err(|e| arrow_error(path, e))?;
        Ok(PerScenarioWriter { path: path.to_owned(), writer, columns: Columns::default(), schema })
    }

    pub fn add(&mut self, truth: &ScenarioTruth, results: &[GroupResult]) -> Result<(), EvalError> {
        let c = &mut self.columns;
        for r in results {
            for &track in &r.tracks {
                c.scenario.append_value(&truth.scenario_id);
                c.object.append_value(truth.tracks[track].id);
                c.object_type.append_value(type_name(r.object_type));
                for ((ade, fde, miss), step) in c.steps.iter_mut().zip(&r.steps) {
                    ade.append_option(step.min_ade);
                    fde.append_option(step.min_fde);
                    miss.append_option(step.miss);
                }
                c.rows += 1;
            }
        }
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
        let mut arrays: Vec<ArrayRef> =
            vec![Arc::new(c.scenario.finish()), Arc::new(c.object.finish()), Arc::new(c.object_type.finish())];
        for (ade, fde, miss) in &mut c.steps {
            arrays.push(Arc::new(ade.finish()));
            arrays.push(Arc::new(fde.finish()));
            arrays.push(Arc::new(miss.finish()));
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays).map_err(|e| arrow_error(&self.path, e))?;
        self.writer.write(&batch).map_err(|e| arrow_error(&self.path, e))
    }

    pub fn finish(mut self) -> Result<(), EvalError> {
        self.flush()?;
        self.writer.finish().map_err(|e| arrow_error(&self.path, e))
    }
}

fn arrow_error(path: &Path, e: arrow_schema::ArrowError) -> EvalError {
    EvalError::Arrow { path: path.to_owned(), message: e.to_string() }
}
