//! TensorBoard event files: the scalar history of a run, in the format TensorBoard and the
//! trackers that import it read (TFRecord framing around `tensorflow.Event` protobufs).
//!
//! A folder holds one file per process that wrote to it, named `events.out.tfevents.<unix
//! seconds>.<host>.<pid>.<n>` so that names sort by start time. A resumed run first cuts every
//! older file back to the step it resumes from (dropping a torn last record of a killed
//! process too), then writes a `SessionLog.START` at its first new step: each step is then in
//! the history once, for every reader, and TensorBoard, which purges what follows a restart
//! itself, agrees.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use scenemotion_formats::FormatError;
use scenemotion_formats::tfrecord::{RecordWriter, masked_crc32c};
use scenemotion_formats::wire::{Reader, WireError, Writer};

/// The version string TensorBoard expects in a file's first event (version 2 turns on its
/// restart handling through `SessionLog`).
pub const FILE_VERSION: &str = "brain.Event:2";

const SESSION_START: i64 = 1;

/// The suffix of a file being rewritten by `cut_after`.
const TEMPORARY: &str = ".cut-tmp";

#[derive(Debug, thiserror::Error)]
pub enum EventsError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("{}: event {record} does not decode: {error}", path.display())]
    Decode { path: PathBuf, record: usize, error: WireError },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> EventsError + '_ {
    move |source| EventsError::Io { path: path.to_owned(), source }
}

/// One decoded event: its step, wall time and what it carries.
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    pub wall_time: f64,
    pub step: i64,
    pub what: What,
}

#[derive(Clone, Debug, PartialEq)]
pub enum What {
    FileVersion(String),
    /// Tagged scalars (`Summary.Value.simple_value`).
    Scalars(Vec<(String, f32)>),
    /// A process (re)started the run at this step.
    Start,
    /// Anything else TensorBoard writes (graphs, histograms, images): kept as it is.
    Other,
}

impl Event {
    fn encode(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.f64(1, self.wall_time);
        w.int(2, self.step);
        match &self.what {
            What::FileVersion(version) => w.bytes(3, version.as_bytes()),
            What::Scalars(values) => w.message(5, |summary| {
                for (tag, value) in values {
                    summary.message(1, |v| {
                        v.bytes(1, tag.as_bytes());
                        v.f32(2, *value);
                    });
                }
            }),
            What::Start => w.message(7, |log| log.int(1, SESSION_START)),
            What::Other => {}
        }
        w.buf
    }

    fn decode(bytes: &[u8]) -> Result<Self, WireError> {
        let mut r = Reader::new(bytes);
        let mut event = Event { wall_time: 0.0, step: 0, what: What::Other };
        while let Some((field, wire_type)) = r.key()? {
            match field {
                1 => event.wall_time = r.f64(wire_type)?,
                2 => event.step = r.int(wire_type)?,
                3 => event.what = What::FileVersion(r.string()?),
                5 => event.what = What::Scalars(decode_summary(r.nested()?)?),
                7 => {
                    let mut log = r.nested()?;
                    let mut status = 0;
                    while let Some((field, wire_type)) = log.key()? {
                        match field {
                            1 => status = log.int(wire_type)?,
                            _ => log.skip(wire_type)?,
                        }
                    }
                    if status == SESSION_START {
                        event.what = What::Start;
                    }
                }
                _ => r.skip(wire_type)?,
            }
        }
        Ok(event)
    }
}

/// A summary's scalar values; values of other kinds (images, histograms, tensors) are skipped.
fn decode_summary(mut r: Reader<'_>) -> Result<Vec<(String, f32)>, WireError> {
    let mut values = Vec::new();
    while let Some((field, wire_type)) = r.key()? {
        if field != 1 {
            r.skip(wire_type)?;
            continue;
        }
        let mut v = r.nested()?;
        let (mut tag, mut value) = (String::new(), None);
        while let Some((field, wire_type)) = v.key()? {
            match field {
                1 => tag = v.string()?,
                2 => value = Some(v.f32(wire_type)?),
                _ => v.skip(wire_type)?,
            }
        }
        if let Some(value) = value {
            values.push((tag, value));
        }
    }
    Ok(values)
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Appends events to a new file of a folder.
pub struct EventWriter {
    records: RecordWriter<BufWriter<File>>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates the folder if needed and a new event file in it, beginning with the file version.
    pub fn create(dir: &Path) -> Result<Self, EventsError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .ok()
            .map(|h| h.trim().replace(['/', '.'], "-"))
            .filter(|h| !h.is_empty())
            .unwrap_or_else(|| "localhost".into());
        let pid = std::process::id();
        // A process that resumes twice within a second names a second file, not the first again.
        let path = (0u32..)
            .map(|n| dir.join(format!("events.out.tfevents.{secs:010}.{host}.{pid}.{n}")))
            .find(|p| !p.exists())
            .expect("an unused file name");
        let file = File::create_new(&path).map_err(io(&path))?;
        let mut writer = EventWriter { records: RecordWriter::new(BufWriter::new(file), &path), path };
        writer.write(&Event { wall_time: now(), step: 0, what: What::FileVersion(FILE_VERSION.into()) })?;
        Ok(writer)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, event: &Event) -> Result<(), EventsError> {
        Ok(self.records.write(&event.encode())?)
    }

    /// One event with the given tagged values at `step`; non-finite values are written as they
    /// are (TensorBoard shows them as gaps).
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> Result<(), EventsError> {
        let values = values.iter().map(|(tag, v)| ((*tag).to_owned(), *v as f32)).collect();
        self.write(&Event { wall_time: now(), step: step as i64, what: What::Scalars(values) })
    }

    /// Marks that the run (re)starts at `step`: readers drop what an earlier process wrote from
    /// that step on.
    pub fn start(&mut self, step: u64) -> Result<(), EventsError> {
        self.write(&Event { wall_time: now(), step: step as i64, what: What::Start })
    }

    /// Hands what is buffered to the operating system (readers see it).
    pub fn flush(&mut self) -> Result<(), EventsError> {
        Ok(self.records.flush()?)
    }

    /// Flushes and waits until the file is on disk (before a checkpoint, so that every step
    /// the checkpoint holds is in the history).
    pub fn sync(&mut self) -> Result<(), EventsError> {
        self.flush()?;
        self.records.get_ref().get_ref().sync_data().map_err(io(&self.path))
    }
}

/// The event files of a folder, in the order their names sort (start time).
pub fn event_files(dir: &Path) -> Result<Vec<PathBuf>, EventsError> {
    let mut files = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(files),
        Err(e) => return Err(io(dir)(e)),
    };
    for entry in entries {
        let path = entry.map_err(io(dir))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        // A cut's temporary file (left by a process killed while cutting) is never read.
        if name.contains("tfevents") && !name.ends_with(TEMPORARY) && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// A file's events, and the bytes after the last whole record (a record cut short by a killed
/// writer, or damaged).
pub struct FileEvents {
    pub events: Vec<Event>,
    pub torn_bytes: usize,
}

/// Reads one event file; stops at the first record that is cut short or fails its checksums.
pub fn read_file(path: &Path) -> Result<FileEvents, EventsError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let mut events = Vec::new();
    let mut at = 0;
    while let Some(data) = whole_record(&bytes[at..]) {
        let event = Event::decode(data).map_err(|error| EventsError::Decode {
            path: path.to_owned(),
            record: events.len(),
            error,
        })?;
        events.push(event);
        at += data.len() + 16;
    }
    Ok(FileEvents { events, torn_bytes: bytes.len() - at })
}

/// The data of the record at the start of `bytes`, if it is whole and its checksums hold.
fn whole_record(bytes: &[u8]) -> Option<&[u8]> {
    let header = bytes.get(..12)?;
    let length = u64::from_le_bytes(header[..8].try_into().ok()?);
    if masked_crc32c(&header[..8]) != u32::from_le_bytes(header[8..12].try_into().ok()?) {
        return None;
    }
    let end = 12usize.checked_add(usize::try_from(length).ok()?)?;
    let data = bytes.get(12..end)?;
    let footer = bytes.get(end..end + 4)?;
    (masked_crc32c(data) == u32::from_le_bytes(footer.try_into().ok()?)).then_some(data)
}

/// What `cut_after` did to a folder.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cut {
    /// Events of steps after the resumed one, dropped.
    pub events: usize,
    /// Bytes of torn records, dropped.
    pub torn_bytes: usize,
}

/// Rewrites every event file of `dir` without the events of steps after `step` and without a
/// torn last record (each file through a temporary file and a rename); files it need not change
/// are left alone.
pub fn cut_after(dir: &Path, step: u64) -> Result<Cut, EventsError> {
    let mut cut = Cut::default();
    for path in event_files(dir)? {
        let file = read_file(&path)?;
        let before = file.events.len();
        let kept: Vec<&Event> =
            file.events.iter().filter(|e| matches!(e.what, What::FileVersion(_)) || e.step <= step as i64).collect();
        if kept.len() == before && file.torn_bytes == 0 {
            continue;
        }
        cut.events += before - kept.len();
        cut.torn_bytes += file.torn_bytes;
        let temporary = PathBuf::from(format!("{}{TEMPORARY}", path.display()));
        let mut records =
            RecordWriter::new(BufWriter::new(File::create(&temporary).map_err(io(&temporary))?), &temporary);
        for event in kept {
            records.write(&event.encode())?;
        }
        let file = records.finish()?;
        file.get_ref().sync_all().map_err(io(&temporary))?;
        std::fs::rename(&temporary, &path).map_err(io(&path))?;
    }
    Ok(cut)
}

/// Every tag's (step, value) points of a folder's event files, in step order, as TensorBoard
/// reads them: a `Start` at step s drops the points of steps s and later written before it.
pub fn read_scalars(dir: &Path) -> Result<BTreeMap<String, Vec<(i64, f64)>>, EventsError> {
    let mut series: BTreeMap<String, Vec<(i64, f64)>> = BTreeMap::new();
    for path in event_files(dir)? {
        for event in read_file(&path)?.events {
            match event.what {
                What::Scalars(values) => {
                    for (tag, value) in values {
                        series.entry(tag).or_default().push((event.step, f64::from(value)));
                    }
                }
                What::Start => {
                    for points in series.values_mut() {
                        points.retain(|&(s, _)| s < event.step);
                    }
                }
                What::FileVersion(_) | What::Other => {}
            }
        }
    }
    for points in series.values_mut() {
        points.sort_by_key(|&(s, _)| s);
    }
    series.retain(|_, points| !points.is_empty());
    Ok(series)
}

/// An event file whose history stops before its end: a record cut short or failing its
/// checksums, and everything after it, is not read.
#[derive(Debug, PartialEq)]
pub struct TornFile {
    pub path: PathBuf,
    /// Where the first unreadable record starts, in bytes.
    pub whole_bytes: usize,
    pub torn_bytes: usize,
    /// The step of the last event read, if any.
    pub last_step: Option<i64>,
}

/// The event files of `dir` whose history stops early, so that a reader can say what it did
/// not show.
pub fn torn_files(dir: &Path) -> Result<Vec<TornFile>, EventsError> {
    let mut torn = Vec::new();
    for path in event_files(dir)? {
        let file = read_file(&path)?;
        if file.torn_bytes > 0 {
            let whole_bytes = std::fs::metadata(&path).map_err(io(&path))?.len() as usize - file.torn_bytes;
            let last_step = file.events.iter().rev().find(|e| !matches!(e.what, What::FileVersion(_))).map(|e| e.step);
            torn.push(TornFile { path, whole_bytes, torn_bytes: file.torn_bytes, last_step });
        }
    }
    Ok(torn)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_round_trip_in_step_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(1, &[("train/loss", 3.5), ("train/learning_rate", 1e-4)]).unwrap();
        w.scalars(2, &[("train/loss", 2.25)]).unwrap();
        w.sync().unwrap();
        let file = read_file(w.path()).unwrap();
        assert_eq!(file.torn_bytes, 0);
        assert_eq!(file.events[0].what, What::FileVersion(FILE_VERSION.into()));
        let series = read_scalars(dir.path()).unwrap();
        assert_eq!(series["train/loss"], vec![(1, 3.5), (2, 2.25)]);
        assert_eq!(series["train/learning_rate"], vec![(1, f64::from(1e-4f32))]);
    }

    #[test]
    fn a_resume_cuts_the_later_steps_and_the_torn_tail_of_older_files() {
        let dir = tempfile::tempdir().unwrap();
        let mut first = EventWriter::create(dir.path()).unwrap();
        for step in 1..=5 {
            first.scalars(step, &[("train/loss", step as f64)]).unwrap();
        }
        first.flush().unwrap();
        let path = first.path().to_owned();
        drop(first);
        // A killed writer's half record.
        let mut bytes = std::fs::read(&path).unwrap();
        let whole = bytes.len();
        bytes.extend_from_within(20..40);
        std::fs::write(&path, &bytes).unwrap();

        let cut = cut_after(dir.path(), 3).unwrap();
        assert_eq!(cut, Cut { events: 2, torn_bytes: bytes.len() - whole });
        assert_eq!(cut_after(dir.path(), 3).unwrap(), Cut::default());
        let mut second = EventWriter::create(dir.path()).unwrap();
        second.start(4).unwrap();
        second.scalars(4, &[("train/loss", 40.0)]).unwrap();
        second.flush().unwrap();
        assert_eq!(event_files(dir.path()).unwrap().len(), 2);
        // What a process killed in the middle of a cut leaves is not history.
        let leftover = format!("{}{TEMPORARY}", event_files(dir.path()).unwrap()[0].display());
        std::fs::copy(&path, &leftover).unwrap();
        assert_eq!(event_files(dir.path()).unwrap().len(), 2);
        assert_eq!(read_scalars(dir.path()).unwrap()["train/loss"], vec![(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0)]);
    }

    #[test]
    fn a_start_hides_what_an_uncut_file_holds_after_it() {
        let dir = tempfile::tempdir().unwrap();
        let mut first = EventWriter::create(dir.path()).unwrap();
        for step in 1..=4 {
            first.scalars(step, &[("val/min_ade", step as f64)]).unwrap();
        }
        first.flush().unwrap();
        let mut second = EventWriter::create(dir.path()).unwrap();
        second.start(3).unwrap();
        second.scalars(3, &[("val/min_ade", 0.5)]).unwrap();
        second.flush().unwrap();
        assert_eq!(read_scalars(dir.path()).unwrap()["val/min_ade"], vec![(1, 1.0), (2, 2.0), (3, 0.5)]);
    }

    #[test]
    fn a_damaged_record_ends_the_file_and_a_missing_folder_is_empty() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(1, &[("a", 1.0)]).unwrap();
        w.scalars(2, &[("a", 2.0)]).unwrap();
        w.flush().unwrap();
        let mut bytes = std::fs::read(w.path()).unwrap();
        let last = bytes.len() - 6;
        bytes[last] ^= 1;
        std::fs::write(w.path(), &bytes).unwrap();
        let file = read_file(w.path()).unwrap();
        assert_eq!(file.events.len(), 2);
        assert!(file.torn_bytes > 0);
        let torn = torn_files(dir.path()).unwrap();
        assert_eq!(torn.len(), 1);
        assert_eq!((torn[0].torn_bytes, torn[0].last_step), (file.torn_bytes, Some(file.events[1].step)));
        assert!(read_scalars(&dir.path().join("none")).unwrap().is_empty());
    }
}
