//! Challenge submissions at dataset scale: written an entry at a time, each entry checked
//! against its ground truth first, into one `.bin` file or a `.tar.gz` of shards; and read
//! back by scanning the files once and then decoding each entry when its scenario comes.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use scenemotion_formats::FormatError;
use scenemotion_formats::submission::{
    ScenarioPredictions, Submission, decode_entry, encode_entry, encode_metadata, scan_submission,
};
use scenemotion_metrics::submission::{SubmissionError, duplicate_scenario, scenario_groups, unknown_scenario};
use scenemotion_metrics::{GroupPrediction, ScenarioTruth};

use crate::EvalError;

/// The challenge site's limit is per file; shards stay well under it by default.
pub const DEFAULT_SHARD_BYTES: u64 = 256 << 20;

/// Whether a path names a gzipped tar of shards (else a single serialized submission).
pub fn is_tar_gz(path: &Path) -> bool {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name.ends_with(".tar.gz") || name.ends_with(".tgz")
}

/// Checks one entry as the challenge expects it before it is written: every track to predict
/// has predictions, at most 6 modes of 16 finite points, finite scores, and joint scores in
/// [0, 1].
pub fn check_entry(
    p: &ScenarioPredictions,
    entry: usize,
    truth: &ScenarioTruth,
) -> Result<Vec<GroupPrediction>, SubmissionError> {
    let (groups, _) = scenario_groups(p, entry, truth, 0)?;
    for (k, joint) in p.joint.iter().enumerate() {
        if !(0.0..=1.0).contains(&joint.confidence) {
            return Err(SubmissionError {
                entry: format!("scenario {} (scenario_predictions[{entry}]), joint trajectory {k}", p.scenario_id),
                message: format!("confidence {} is outside [0, 1]", joint.confidence),
            });
        }
    }
    Ok(groups)
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> EvalError + '_ {
    move |e| EvalError::Format(FormatError::io(path, e))
}

/// Writes a submission an entry at a time. Nothing appears at `out` until `finish`, which
/// renames the complete file into place; the bytes are a function of the entries and the
/// metadata alone (tar headers and the gzip header carry no time, owner or host).
pub struct SubmissionWriter {
    out: PathBuf,
    metadata: Vec<u8>,
    shard_bytes: u64,
    /// Finished and current shards, in a folder beside `out` that goes away with the writer.
    dir: tempfile::TempDir,
    shards: Vec<PathBuf>,
    current: Option<(BufWriter<File>, u64)>,
    entries: usize,
}

impl SubmissionWriter {
    /// `metadata` is written into every shard (its `scenarios` are not read); `shard_bytes`
    /// bounds the entries of a `.tar.gz` shard (a `.bin` is one file whatever its size).
    pub fn create(out: &Path, metadata: &Submission, shard_bytes: u64) -> Result<Self, EvalError> {
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let dir = tempfile::Builder::new().prefix(".partial-submission").tempdir_in(parent).map_err(io(parent))?;
        Ok(SubmissionWriter {
            out: out.to_owned(),
            metadata: encode_metadata(metadata),
            shard_bytes: if is_tar_gz(out) { shard_bytes.max(1) } else { u64::MAX },
            dir,
            shards: Vec::new(),
            current: None,
            entries: 0,
        })
    }

    /// Entries written so far.
    pub fn entries(&self) -> usize {
        self.entries
    }

    /// Checks `p` against its scenario's ground truth and appends it; returns its groups
    /// for the metrics.
    pub fn add(&mut self, p: &ScenarioPredictions, truth: &ScenarioTruth) -> Result<Vec<GroupPrediction>, EvalError> {
        let groups = check_entry(p, self.entries, truth)?;
        let bytes = encode_entry(p);
        if self.current.as_ref().is_some_and(|(_, n)| *n > 0 && n + bytes.len() as u64 > self.shard_bytes) {
            self.close_shard()?;
        }
        if self.current.is_none() {
            self.open_shard()?;
        }
        let (w, n) = self.current.as_mut().expect("opened above");
        let path = self.shards.last().expect("a shard is open");
        w.write_all(&bytes).map_err(io(path))?;
        *n += bytes.len() as u64;
        self.entries += 1;
        Ok(groups)
    }

    fn open_shard(&mut self) -> Result<(), EvalError> {
        let path = self.dir.path().join(format!("shard-{:05}", self.shards.len()));
        let file = File::create(&path).map_err(io(&path))?;
        self.shards.push(path);
        self.current = Some((BufWriter::new(file), 0));
        Ok(())
    }

    fn close_shard(&mut self) -> Result<(), EvalError> {
        if let Some((mut w, _)) = self.current.take() {
            let path = self.shards.last().expect("a shard is open");
            w.write_all(&self.metadata).map_err(io(path))?;
            w.into_inner().map_err(|e| io(path)(e.into_error()))?.sync_all().map_err(io(path))?;
        }
        Ok(())
    }

    /// Completes the last shard and puts the submission at `out`; returns the shard count.
    pub fn finish(mut self) -> Result<usize, EvalError> {
        if self.shards.is_empty() {
            // A submission without entries is still a valid message: the metadata alone.
            self.open_shard()?;
        }
        self.close_shard()?;
        let staged = self.dir.path().join("out");
        if is_tar_gz(&self.out) {
            let stem = self.out.file_name().and_then(|n| n.to_str()).unwrap_or("submission");
            let stem = stem.trim_end_matches(".tar.gz").trim_end_matches(".tgz");
            let file = File::create(&staged).map_err(io(&staged))?;
            let gz = flate2::GzBuilder::new().mtime(0).write(BufWriter::new(file), flate2::Compression::default());
            let mut tar = tar::Builder::new(gz);
            tar.mode(tar::HeaderMode::Deterministic);
            let n = self.shards.len();
            for (i, shard) in self.shards.iter().enumerate() {
                let mut f = File::open(shard).map_err(io(shard))?;
                let len = f.metadata().map_err(io(shard))?.len();
                let mut header = tar::Header::new_gnu();
                header.set_size(len);
                header.set_mode(0o644);
                header.set_mtime(0);
                header.set_entry_type(tar::EntryType::Regular);
                header.set_cksum();
                let name = format!("{stem}.bin-{i:05}-of-{n:05}");
                tar.append_data(&mut header, &name, &mut f).map_err(io(&staged))?;
            }
            let gz = tar.into_inner().map_err(io(&staged))?;
            let file = gz.finish().map_err(io(&staged))?.into_inner().map_err(|e| io(&staged)(e.into_error()))?;
            file.sync_all().map_err(io(&staged))?;
        } else {
            std::fs::rename(&self.shards[0], &staged).map_err(io(&staged))?;
        }
        std::fs::rename(&staged, &self.out).map_err(io(&self.out))?;
        Ok(self.shards.len())
    }
}

/// The entries of one or more submission files (`.bin`, or `.tar.gz` of shards, unpacked into
/// a temporary folder), found by a scan; each is decoded when asked for.
pub struct SubmissionFiles {
    /// Shards of `.tar.gz` inputs live here while the reader does.
    _unpacked: Option<tempfile::TempDir>,
    files: Vec<PathBuf>,
    open: Option<(usize, File)>,
    /// Scenario id -> (file, payload offset, length, entry number over all files).
    entries: HashMap<String, (usize, u64, u64, usize)>,
    /// Entry number -> scenario id, to name what was not asked for.
    order: Vec<String>,
    used: Vec<bool>,
    pub metadata: Submission,
}

impl SubmissionFiles {
    pub fn open(paths: &[PathBuf]) -> Result<Self, EvalError> {
        let mut files = Vec::new();
        let mut unpacked: Option<tempfile::TempDir> = None;
        for path in paths {
            if !is_tar_gz(path) {
                files.push(path.clone());
                continue;
            }
            let dir = match &unpacked {
                Some(d) => d.path().to_owned(),
                None => unpacked.insert(tempfile::tempdir().map_err(io(path))?).path().to_owned(),
            };
            let gz = flate2::read::GzDecoder::new(File::open(path).map_err(io(path))?);
            let mut archive = tar::Archive::new(gz);
            let mut members: Vec<(String, PathBuf)> = Vec::new();
            for entry in archive.entries().map_err(io(path))? {
                let mut entry = entry.map_err(io(path))?;
                if entry.header().entry_type() != tar::EntryType::Regular {
                    continue;
                }
                let name = entry.path().map_err(io(path))?.display().to_string();
                let target = dir.join(format!("{:05}", files.len() + members.len()));
                let mut out = File::create(&target).map_err(io(&target))?;
                std::io::copy(&mut entry, &mut out).map_err(io(path))?;
                members.push((name, target));
            }
            if members.is_empty() {
                return Err(EvalError::Input(format!("{}: the archive holds no submission shard", path.display())));
            }
            // Shards in the order of their names, as the challenge site reads them.
            members.sort();
            files.extend(members.into_iter().map(|(_, p)| p));
        }
        let mut entries = HashMap::new();
        let mut order = Vec::new();
        let mut metadata = Submission::default();
        for (f, file) in files.iter().enumerate() {
            let (meta, spans) = scan_submission(file)?;
            metadata = meta;
            for span in spans {
                let n = order.len();
                if entries.insert(span.scenario_id.clone(), (f, span.offset, span.length, n)).is_some() {
                    return Err(duplicate_scenario(&span.scenario_id, n).into());
                }
                order.push(span.scenario_id);
            }
        }
        let used = vec![false; order.len()];
        Ok(SubmissionFiles { _unpacked: unpacked, files, open: None, entries, order, used, metadata })
    }

    pub fn len(&self) -> usize {
        self.order.len()
    }

    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// The entry of a scenario (and its entry number), if the submission has one.
    pub fn take(&mut self, scenario_id: &str) -> Result<Option<(ScenarioPredictions, usize)>, EvalError> {
        let Some(&(f, offset, length, n)) = self.entries.get(scenario_id) else { return Ok(None) };
        let path = &self.files[f];
        if self.open.as_ref().is_none_or(|(o, _)| *o != f) {
            self.open = Some((f, File::open(path).map_err(io(path))?));
        }
        let (_, file) = self.open.as_mut().expect("opened above");
        file.seek(SeekFrom::Start(offset)).map_err(io(path))?;
        let mut bytes = vec![0u8; length as usize];
        file.read_exact(&mut bytes).map_err(io(path))?;
        let p = decode_entry(&bytes).map_err(|error| FormatError::Submission {
            path: path.clone(),
            offset,
            error: error.within_index("scenario_predictions", n),
        })?;
        self.used[n] = true;
        Ok(Some((p, n)))
    }

    /// An error for the first entry whose scenario was never asked for.
    pub fn check_all_used(&self) -> Result<(), EvalError> {
        match self.used.iter().position(|u| !u) {
            Some(n) => Err(unknown_scenario(&self.order[n], n).into()),
            None => Ok(()),
        }
    }
}
