//! The scenarios of a split, read in order and decoded in parallel, a chunk at a time: each
//! is turned into what evaluation keeps of it (its compact ground truth and, for a model, its
//! views written into a batch) and then dropped.

use std::fs::File;
use std::path::PathBuf;

use rayon::prelude::*;
use scenemotion_formats::index::IndexRow;
use scenemotion_formats::inputs::Source;
use scenemotion_formats::tfrecord::{RecordSpan, read_record_at, scan_records};
use scenemotion_formats::{Dataset, FormatError, ObjectState, RecordErrorKind, Scenario, decode_scenario};
use scenemotion_metrics::ScenarioTruth;
use scenemotion_metrics::av2::Av2Truth;
use scenemotion_samples::{AlignedBytes, BatchMut, Layout, Ranking, build_scene, dims_for};

use crate::EvalError;

/// Where one scenario is: a record of a WOMD shard, or an Argoverse 2 scenario folder.
#[derive(Clone)]
enum Entry {
    Record { file: usize, record: u64, span: RecordSpan },
    Folder(PathBuf),
}

/// Where each scenario of a split is; one dataset.
#[derive(Clone)]
pub struct ScenarioFiles {
    files: Vec<PathBuf>,
    entries: Vec<Entry>,
    dataset: Dataset,
}

impl ScenarioFiles {
    /// The scenarios a dataset index lists, in its order.
    pub fn from_index(rows: &[IndexRow]) -> Result<Self, EvalError> {
        let dataset = rows.first().map_or(Dataset::Womd, |r| r.dataset);
        if let Some(other) = rows.iter().find(|r| r.dataset != dataset) {
            return Err(EvalError::Input(format!("the index mixes datasets ({} and {})", rows[0].file, other.file)));
        }
        let mut files: Vec<PathBuf> = Vec::new();
        let entries = rows
            .iter()
            .map(|row| {
                let path = PathBuf::from(&row.file);
                if row.dataset == Dataset::Av2 {
                    return Entry::Folder(path);
                }
                let file = match files.iter().rposition(|f| *f == path) {
                    Some(i) => i,
                    None => {
                        files.push(path);
                        files.len() - 1
                    }
                };
                Entry::Record { file, record: row.record, span: row.span() }
            })
            .collect();
        Ok(ScenarioFiles { files, entries, dataset })
    }

    /// The scenarios of what a user names as a split's data: a dataset index (`.arrow`), or
    /// WOMD shards or AV2 scenario folders (files, folders, globs); one dataset, at least one
    /// scenario.
    pub fn from_inputs(inputs: &[String]) -> Result<Self, EvalError> {
        let files = if let [single] = inputs
            && single.ends_with(".arrow")
        {
            ScenarioFiles::from_index(&scenemotion_formats::index::read_index(std::path::Path::new(single))?)?
        } else {
            let (mut shards, mut folders) = (Vec::new(), Vec::new());
            for source in scenemotion_formats::inputs::sources(inputs)? {
                match source {
                    Source::Shard(p) => shards.push(p),
                    Source::Av2Scenario(p) => folders.push(p),
                }
            }
            match (shards.is_empty(), folders.is_empty()) {
                (false, false) => {
                    return Err(EvalError::Input(format!("{inputs:?} mixes WOMD shards and AV2 scenario folders")));
                }
                (true, false) => ScenarioFiles::from_av2_folders(&folders),
                _ => ScenarioFiles::from_shards(&shards)?,
            }
        };
        if files.is_empty() {
            return Err(EvalError::Input(format!("no scenarios in {inputs:?}")));
        }
        Ok(files)
    }

    /// Every record of the shards, in order; only the record headers are read here.
    pub fn from_shards(shards: &[PathBuf]) -> Result<Self, EvalError> {
        let mut entries = Vec::new();
        for (i, shard) in shards.iter().enumerate() {
            let spans = scan_records(shard)?;
            entries.extend(spans.into_iter().enumerate().map(|(r, span)| Entry::Record {
                file: i,
                record: r as u64,
                span,
            }));
        }
        Ok(ScenarioFiles { files: shards.to_vec(), entries, dataset: Dataset::Womd })
    }

    /// Argoverse 2 scenario folders, in the order given; each is read when its turn comes.
    pub fn from_av2_folders(folders: &[PathBuf]) -> Self {
        let entries = folders.iter().cloned().map(Entry::Folder).collect();
        ScenarioFiles { files: Vec::new(), entries, dataset: Dataset::Av2 }
    }

    pub fn dataset(&self) -> Dataset {
        self.dataset
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Keeps the first `n` scenarios.
    pub fn truncate(&mut self, n: usize) {
        self.entries.truncate(n);
    }
}

/// The ground truth a scenario's metrics read, by dataset.
#[derive(Clone, Debug, PartialEq)]
pub enum Truth {
    Womd(ScenarioTruth),
    Av2(Av2Truth),
}

impl Truth {
    pub fn of(s: &Scenario) -> Self {
        match s.dataset {
            Dataset::Womd => Truth::Womd(ScenarioTruth::of(s)),
            Dataset::Av2 => Truth::Av2(Av2Truth::of(s)),
        }
    }

    pub fn scenario_id(&self) -> &str {
        match self {
            Truth::Womd(t) => &t.scenario_id,
            Truth::Av2(t) => &t.scenario_id,
        }
    }

    /// The tracks to predict, in order: (id, state now).
    pub fn to_predict(&self) -> Vec<(i64, ObjectState)> {
        match self {
            Truth::Womd(t) => t.tracks_to_predict.iter().map(|&i| (t.tracks[i].id, t.tracks[i].current)).collect(),
            Truth::Av2(t) => t.tracks.iter().map(|tr| (tr.id, tr.current)).collect(),
        }
    }
}

/// One scenario as evaluation keeps it.
pub struct Prepared {
    pub truth: Truth,
    /// The whole scenario, only where the consumer asked for it (pictures).
    pub scenario: Option<Scenario>,
}

/// A chunk of consecutive scenarios: their truths and, for a model, their batch.
pub struct Chunk {
    /// Position of the chunk's first scenario in the split.
    pub first: usize,
    pub scenes: Vec<Prepared>,
    /// The chunk's views (`Ranking::Evaluation`, the dataset's dimensions), one scene per
    /// scenario, in order.
    pub batch: Option<AlignedBytes>,
}

enum Raw {
    Record(Vec<u8>, PathBuf, u64, u64),
    Folder(PathBuf),
}

/// Reads chunks of `chunk` scenarios in order; decoding and view building run on every thread.
pub struct ChunkReader {
    files: ScenarioFiles,
    open: Option<(usize, File)>,
    next: usize,
    chunk: usize,
    views: bool,
    keep_scenarios: bool,
}

impl ChunkReader {
    pub fn new(files: ScenarioFiles, chunk: usize, views: bool, keep_scenarios: bool) -> Self {
        ChunkReader { files, open: None, next: 0, chunk: chunk.max(1), views, keep_scenarios }
    }

    /// A record's bytes (read here, in order), or the folder to read on a worker thread.
    fn read_raw(&mut self, i: usize) -> Result<Raw, FormatError> {
        let (file, record, span) = match &self.files.entries[i] {
            Entry::Folder(dir) => return Ok(Raw::Folder(dir.clone())),
            Entry::Record { file, record, span } => (*file, *record, *span),
        };
        let path = &self.files.files[file];
        if self.open.as_ref().is_none_or(|(f, _)| *f != file) {
            self.open = Some((file, File::open(path).map_err(|e| FormatError::io(path, e))?));
        }
        let (_, handle) = self.open.as_mut().expect("opened above");
        Ok(Raw::Record(read_record_at(handle, path, record, span)?, path.clone(), record, span.offset))
    }

    /// The next chunk, or None at the end of the split.
    pub fn next_chunk(&mut self) -> Result<Option<Chunk>, EvalError> {
        if self.next >= self.files.len() {
            return Ok(None);
        }
        let first = self.next;
        let end = (first + self.chunk).min(self.files.len());
        // Reading records is sequential (one file handle, records in order); decoding them,
        // and reading AV2 folders, is not.
        let raw: Vec<Raw> = (first..end).map(|i| self.read_raw(i)).collect::<Result<_, _>>()?;
        self.next = end;
        let decoded: Vec<Scenario> =
            raw.into_par_iter()
                .map(|raw| match raw {
                    Raw::Record(bytes, path, record, offset) => decode_scenario(&bytes)
                        .map_err(|e| FormatError::Record { path, record, offset, kind: RecordErrorKind::Decode(e) }),
                    Raw::Folder(dir) => scenemotion_formats::av2::read_scenario_dir(&dir).map(|a| a.scenario),
                })
                .collect::<Result<_, _>>()?;
        let keep = self.keep_scenarios;
        let dims = dims_for(self.files.dataset);
        let batch = self.views.then(|| {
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
        let scenes =
            decoded.into_par_iter().map(|s| Prepared { truth: Truth::of(&s), scenario: keep.then_some(s) }).collect();
        Ok(Some(Chunk { first, scenes, batch }))
    }
}
