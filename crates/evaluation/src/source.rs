//! The scenarios of a split, read in order and decoded in parallel, a chunk at a time: each
//! is turned into what evaluation keeps of it (its compact ground truth and, for a model, its
//! views written into a batch) and then dropped.

use std::fs::File;
use std::path::PathBuf;

use rayon::prelude::*;
use scenemotion_formats::index::IndexRow;
use scenemotion_formats::tfrecord::{RecordSpan, read_record_at, scan_records};
use scenemotion_formats::{FormatError, RecordErrorKind, Scenario, decode_scenario};
use scenemotion_metrics::ScenarioTruth;
use scenemotion_samples::{AlignedBytes, BatchMut, Dims, Layout, Ranking, build_scene};

use crate::EvalError;

/// Where each scenario of a split is: its shard and its record's span.
pub struct ScenarioFiles {
    files: Vec<PathBuf>,
    records: Vec<(usize, u64, RecordSpan)>,
}

impl ScenarioFiles {
    /// The scenarios a dataset index lists, in its order.
    pub fn from_index(rows: &[IndexRow]) -> Self {
        let mut files: Vec<PathBuf> = Vec::new();
        let records = rows
            .iter()
            .map(|row| {
                let path = PathBuf::from(&row.file);
                let file = match files.iter().rposition(|f| *f == path) {
                    Some(i) => i,
                    None => {
                        files.push(path);
                        files.len() - 1
                    }
                };
                (file, row.record, row.span())
            })
            .collect();
        ScenarioFiles { files, records }
    }

    /// Every record of the shards, in order; only the record headers are read here.
    pub fn from_shards(shards: &[PathBuf]) -> Result<Self, EvalError> {
        let mut records = Vec::new();
        for (i, shard) in shards.iter().enumerate() {
            let spans = scan_records(shard)?;
            records.extend(spans.into_iter().enumerate().map(|(r, span)| (i, r as u64, span)));
        }
        Ok(ScenarioFiles { files: shards.to_vec(), records })
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Keeps the first `n` scenarios.
    pub fn truncate(&mut self, n: usize) {
        self.records.truncate(n);
    }
}

/// One scenario as evaluation keeps it.
pub struct Prepared {
    pub truth: ScenarioTruth,
    /// The whole scenario, only where the consumer asked for it (pictures).
    pub scenario: Option<Scenario>,
}

/// A chunk of consecutive scenarios: their truths and, for a model, their batch.
pub struct Chunk {
    /// Position of the chunk's first scenario in the split.
    pub first: usize,
    pub scenes: Vec<Prepared>,
    /// The chunk's views (`Ranking::Evaluation`), one scene per scenario, in order.
    pub batch: Option<AlignedBytes>,
}

/// Reads chunks of `chunk` scenarios in order; decoding and view building run on every thread.
pub struct ChunkReader {
    files: ScenarioFiles,
    open: Option<(usize, File)>,
    next: usize,
    chunk: usize,
    /// The batch layout's dimensions when views are built.
    views: Option<Dims>,
    keep_scenarios: bool,
}

impl ChunkReader {
    pub fn new(files: ScenarioFiles, chunk: usize, views: Option<Dims>, keep_scenarios: bool) -> Self {
        ChunkReader { files, open: None, next: 0, chunk: chunk.max(1), views, keep_scenarios }
    }

    pub fn len(&self) -> usize {
        self.files.len()
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    fn read_record(&mut self, i: usize) -> Result<(Vec<u8>, PathBuf, u64, u64), FormatError> {
        let (file, record, span) = self.files.records[i];
        let path = &self.files.files[file];
        if self.open.as_ref().is_none_or(|(f, _)| *f != file) {
            self.open = Some((file, File::open(path).map_err(|e| FormatError::io(path, e))?));
        }
        let (_, handle) = self.open.as_mut().expect("opened above");
        Ok((read_record_at(handle, path, record, span)?, path.clone(), record, span.offset))
    }

    /// The next chunk, or None at the end of the split.
    pub fn next_chunk(&mut self) -> Result<Option<Chunk>, EvalError> {
        if self.next >= self.files.len() {
            return Ok(None);
        }
        let first = self.next;
        let end = (first + self.chunk).min(self.files.len());
        // Reading is sequential (one file handle, records in order); decoding is not.
        let raw: Vec<_> = (first..end).map(|i| self.read_record(i)).collect::<Result<_, _>>()?;
        self.next = end;
        let decoded: Vec<Scenario> = raw
            .into_par_iter()
            .map(|(bytes, path, record, offset)| {
                decode_scenario(&bytes).map_err(|e| FormatError::Record {
                    path,
                    record,
                    offset,
                    kind: RecordErrorKind::Decode(e),
                })
            })
            .collect::<Result<_, _>>()?;
        let keep = self.keep_scenarios;
        let batch = self.views.map(|dims| {
            let layout = Layout::new(dims, decoded.len());
            let mut bytes = AlignedBytes::zeroed(layout.total_bytes);
            let mut batch =
                BatchMut::new(bytes.as_mut_slice(), layout, 0, first as u64).expect("a buffer of its own layout");
            let mut scenes = batch.scenes();
            scenes.par_iter_mut().zip(&decoded).enumerate().for_each(|(k, (scene, scenario))| {
                let built = build_scene(scenario, dims, Ranking::Evaluation, scene);
                *scene.position = (first + k) as u64;
                *scene.status = u8::from(!built);
            });
            drop(scenes);
            bytes
        });
        let scenes = decoded
            .into_par_iter()
            .map(|s| Prepared { truth: ScenarioTruth::of(&s), scenario: keep.then_some(s) })
            .collect();
        Ok(Some(Chunk { first, scenes, batch }))
    }
}
