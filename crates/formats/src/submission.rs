//! Waymo's motion challenge submission (`motion_submission.proto`, DATA.md): predictions per
//! scenario, either one set of scored trajectories per object (motion) or joint trajectories
//! of several objects (interaction). Trajectories hold 16 points, scenario steps 15, 20, ..., 90.

use crate::error::{DecodeError, DecodeErrorKind, FormatError};
use crate::wire::{Reader, WireType, Writer};

type Result<T> = std::result::Result<T, DecodeError>;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Submission {
    /// 1 motion (marginal), 2 interaction (joint).
    pub submission_type: i64,
    pub account_name: String,
    pub unique_method_name: String,
    pub authors: Vec<String>,
    pub affiliation: String,
    pub description: String,
    pub method_link: String,
    pub uses_lidar_data: bool,
    pub uses_camera_data: bool,
    pub uses_public_model_pretraining: bool,
    pub num_model_parameters: String,
    pub public_model_names: Vec<String>,
    pub scenarios: Vec<ScenarioPredictions>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScenarioPredictions {
    pub scenario_id: String,
    /// `single_predictions`: per object, its scored trajectories.
    pub single: Vec<ObjectPrediction>,
    /// `joint_prediction`: scored joint trajectories of several objects.
    pub joint: Vec<JointTrajectory>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ObjectPrediction {
    pub object_id: i64,
    pub trajectories: Vec<ScoredTrajectory>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ScoredTrajectory {
    pub trajectory: Trajectory,
    pub confidence: f32,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    pub center_x: Vec<f32>,
    pub center_y: Vec<f32>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointTrajectory {
    pub objects: Vec<(i64, Trajectory)>,
    pub confidence: f32,
}

fn decode_trajectory(mut r: Reader<'_>) -> Result<Trajectory> {
    let mut t = Trajectory::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            2 => r.repeated_f32(wt, &mut t.center_x).map_err(|e| DecodeError::from(e).within("center_x"))?,
            3 => r.repeated_f32(wt, &mut t.center_y).map_err(|e| DecodeError::from(e).within("center_y"))?,
            _ => r.skip(wt)?,
        }
    }
    Ok(t)
}

fn decode_scored(mut r: Reader<'_>) -> Result<ScoredTrajectory> {
    let mut s = ScoredTrajectory::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => {
                r.expect(wt, WireType::Len)?;
                s.trajectory = decode_trajectory(r.nested()?).map_err(|e| e.within("trajectory"))?;
            }
            2 => s.confidence = r.f32(wt).map_err(|e| DecodeError::from(e).within("confidence"))?,
            _ => r.skip(wt)?,
        }
    }
    Ok(s)
}

fn decode_object(mut r: Reader<'_>) -> Result<ObjectPrediction> {
    let mut o = ObjectPrediction::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => o.object_id = r.int(wt).map_err(|e| DecodeError::from(e).within("object_id"))?,
            2 => {
                let i = o.trajectories.len();
                r.expect(wt, WireType::Len)?;
                o.trajectories.push(decode_scored(r.nested()?).map_err(|e| e.within_index("trajectories", i))?);
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(o)
}

fn decode_object_trajectory(mut r: Reader<'_>) -> Result<(i64, Trajectory)> {
    let (mut id, mut t) = (0, Trajectory::default());
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => id = r.int(wt).map_err(|e| DecodeError::from(e).within("object_id"))?,
            2 => {
                r.expect(wt, WireType::Len)?;
                t = decode_trajectory(r.nested()?).map_err(|e| e.within("trajectory"))?;
            }
            _ => r.skip(wt)?,
        }
    }
    Ok((id, t))
}

fn decode_joint(mut r: Reader<'_>) -> Result<JointTrajectory> {
    let mut j = JointTrajectory::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            2 => {
                let i = j.objects.len();
                r.expect(wt, WireType::Len)?;
                j.objects.push(decode_object_trajectory(r.nested()?).map_err(|e| e.within_index("trajectories", i))?);
            }
            3 => j.confidence = r.f32(wt).map_err(|e| DecodeError::from(e).within("confidence"))?,
            _ => r.skip(wt)?,
        }
    }
    Ok(j)
}

/// Reads a message whose repeated field `field` holds messages decoded by `item`.
fn decode_list<T>(mut r: Reader<'_>, field: u32, name: &str, item: fn(Reader<'_>) -> Result<T>) -> Result<Vec<T>> {
    let mut out = Vec::new();
    while let Some((f, wt)) = r.key()? {
        if f == field {
            r.expect(wt, WireType::Len)?;
            let i = out.len();
            out.push(item(r.nested()?).map_err(|e| e.within_index(name, i))?);
        } else {
            r.skip(wt)?;
        }
    }
    Ok(out)
}

fn decode_scenario_predictions(mut r: Reader<'_>) -> Result<ScenarioPredictions> {
    let mut s = ScenarioPredictions::default();
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => {
                r.expect(wt, WireType::Len)?;
                s.scenario_id = r.string().map_err(|e| DecodeError::from(e).within("scenario_id"))?;
            }
            2 => {
                r.expect(wt, WireType::Len)?;
                let set = decode_list(r.nested()?, 1, "predictions", decode_object)
                    .map_err(|e| e.within("single_predictions"))?;
                s.single.extend(set);
            }
            3 => {
                r.expect(wt, WireType::Len)?;
                let joint = decode_list(r.nested()?, 1, "joint_trajectories", decode_joint)
                    .map_err(|e| e.within("joint_prediction"))?;
                s.joint.extend(joint);
            }
            _ => r.skip(wt)?,
        }
    }
    Ok(s)
}

/// Decodes a serialized `MotionChallengeSubmission`.
pub fn decode_submission(bytes: &[u8]) -> Result<Submission> {
    let mut r = Reader::new(bytes);
    let mut s = Submission::default();
    let string = |r: &mut Reader<'_>, wt, name: &str| -> Result<String> {
        r.expect(wt, WireType::Len)?;
        r.string().map_err(|e| DecodeError::from(e).within(name))
    };
    while let Some((field, wt)) = r.key()? {
        match field {
            1 => {
                let i = s.scenarios.len();
                r.expect(wt, WireType::Len)?;
                s.scenarios.push(
                    decode_scenario_predictions(r.nested()?).map_err(|e| e.within_index("scenario_predictions", i))?,
                );
            }
            2 => s.submission_type = r.int(wt).map_err(|e| DecodeError::from(e).within("submission_type"))?,
            3 => s.account_name = string(&mut r, wt, "account_name")?,
            4 => s.unique_method_name = string(&mut r, wt, "unique_method_name")?,
            5 => s.authors.push(string(&mut r, wt, "authors")?),
            6 => s.affiliation = string(&mut r, wt, "affiliation")?,
            7 => s.description = string(&mut r, wt, "description")?,
            8 => s.method_link = string(&mut r, wt, "method_link")?,
            9 => s.uses_lidar_data = r.bool(wt).map_err(|e| DecodeError::from(e).within("uses_lidar_data"))?,
            10 => s.uses_camera_data = r.bool(wt).map_err(|e| DecodeError::from(e).within("uses_camera_data"))?,
            11 => {
                s.uses_public_model_pretraining =
                    r.bool(wt).map_err(|e| DecodeError::from(e).within("uses_public_model_pretraining"))?
            }
            12 => s.num_model_parameters = string(&mut r, wt, "num_model_parameters")?,
            13 => s.public_model_names.push(string(&mut r, wt, "public_model_names")?),
            _ => r.skip(wt)?,
        }
    }
    if s.scenarios.iter().any(|p| !p.single.is_empty() && !p.joint.is_empty()) {
        return Err(DecodeError::new("scenario_predictions", DecodeErrorKind::Mixed));
    }
    Ok(s)
}

fn encode_trajectory(w: &mut Writer, field: u32, t: &Trajectory) {
    w.message(field, |w| {
        w.packed_f32(2, &t.center_x);
        w.packed_f32(3, &t.center_y);
    });
}

/// One `scenario_predictions` entry as it sits in a `MotionChallengeSubmission`: the tagged,
/// length-delimited field 1. A submission is its entries followed by its metadata, so shards
/// can be written an entry at a time.
pub fn encode_entry(p: &ScenarioPredictions) -> Vec<u8> {
    let mut w = Writer::new();
    w.message(1, |w| {
        w.bytes(1, p.scenario_id.as_bytes());
        if !p.joint.is_empty() {
            w.message(3, |w| {
                for j in &p.joint {
                    w.message(1, |w| {
                        for (id, t) in &j.objects {
                            w.message(2, |w| {
                                w.int(1, *id);
                                encode_trajectory(w, 2, t);
                            });
                        }
                        w.f32(3, j.confidence);
                    });
                }
            });
        } else {
            w.message(2, |w| {
                for o in &p.single {
                    w.message(1, |w| {
                        w.int(1, o.object_id);
                        for t in &o.trajectories {
                            w.message(2, |w| {
                                encode_trajectory(w, 1, &t.trajectory);
                                w.f32(2, t.confidence);
                            });
                        }
                    });
                }
            });
        }
    });
    w.buf
}

/// The fields of a `MotionChallengeSubmission` after its entries (2 to 13); `s.scenarios` is
/// not read.
pub fn encode_metadata(s: &Submission) -> Vec<u8> {
    let mut w = Writer::new();
    w.int(2, s.submission_type);
    for (field, value) in [
        (3, &s.account_name),
        (4, &s.unique_method_name),
        (6, &s.affiliation),
        (7, &s.description),
        (8, &s.method_link),
        (12, &s.num_model_parameters),
    ] {
        if !value.is_empty() {
            w.bytes(field, value.as_bytes());
        }
    }
    for a in &s.authors {
        w.bytes(5, a.as_bytes());
    }
    w.bool(9, s.uses_lidar_data);
    w.bool(10, s.uses_camera_data);
    w.bool(11, s.uses_public_model_pretraining);
    for n in &s.public_model_names {
        w.bytes(13, n.as_bytes());
    }
    w.buf
}

/// Encodes a `MotionChallengeSubmission`.
pub fn encode_submission(s: &Submission) -> Vec<u8> {
    let mut out: Vec<u8> = s.scenarios.iter().flat_map(encode_entry).collect();
    out.extend(encode_metadata(s));
    out
}

/// Decodes one entry's message (the payload of a field-1 record, see [`scan_submission`]).
pub fn decode_entry(bytes: &[u8]) -> Result<ScenarioPredictions> {
    let p = decode_scenario_predictions(Reader::new(bytes))?;
    if !p.single.is_empty() && !p.joint.is_empty() {
        return Err(DecodeError::new("", DecodeErrorKind::Mixed));
    }
    Ok(p)
}

/// Where one entry of a submission file is: its payload's bytes and its scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct EntrySpan {
    pub offset: u64,
    pub length: u64,
    pub scenario_id: String,
}

/// A submission file read front to back, counting bytes.
struct FileCursor {
    reader: std::io::BufReader<std::fs::File>,
    path: std::path::PathBuf,
    offset: u64,
}

impl FileCursor {
    fn fail(&self, at: u64, kind: crate::wire::WireErrorKind) -> FormatError {
        FormatError::Submission {
            path: self.path.clone(),
            offset: at,
            error: DecodeError::new("", DecodeErrorKind::Wire(kind)),
        }
    }

    fn read(&mut self, buf: &mut [u8], at: u64) -> std::result::Result<(), FormatError> {
        use std::io::Read;
        self.reader.read_exact(buf).map_err(|e| match e.kind() {
            std::io::ErrorKind::UnexpectedEof => self.fail(at, crate::wire::WireErrorKind::Truncated),
            _ => FormatError::io(&self.path, e),
        })?;
        self.offset += buf.len() as u64;
        Ok(())
    }

    /// A varint's value and bytes; None at a clean end of the file.
    fn varint(&mut self, at: u64) -> std::result::Result<Option<(u64, Vec<u8>)>, FormatError> {
        use std::io::BufRead;
        let at_end = self.reader.fill_buf().map_err(|e| FormatError::io(&self.path, e))?.is_empty();
        if at_end {
            return Ok(None);
        }
        let mut bytes = Vec::with_capacity(10);
        let mut value = 0u64;
        loop {
            let mut b = [0u8];
            self.read(&mut b, at)?;
            bytes.push(b[0]);
            if bytes.len() > 10 {
                return Err(self.fail(at, crate::wire::WireErrorKind::MalformedVarint));
            }
            value |= u64::from(b[0] & 0x7f) << (7 * (bytes.len() - 1));
            if b[0] & 0x80 == 0 {
                return Ok(Some((value, bytes)));
            }
        }
    }

    fn bytes(&mut self, n: u64, at: u64) -> std::result::Result<Vec<u8>, FormatError> {
        let mut buf = vec![0u8; n as usize];
        self.read(&mut buf, at)?;
        Ok(buf)
    }
}

/// A submission file read without holding it: its metadata (`scenarios` empty) and where each
/// entry is. Every entry is decoded once on the way, so a malformed one is an error here.
pub fn scan_submission(path: &std::path::Path) -> std::result::Result<(Submission, Vec<EntrySpan>), FormatError> {
    use crate::wire::WireErrorKind;
    let file = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    let reader = std::io::BufReader::with_capacity(1 << 20, file);
    let mut c = FileCursor { reader, path: path.to_owned(), offset: 0 };
    let mut metadata = Vec::new();
    let mut entries = Vec::new();
    loop {
        let at = c.offset;
        let Some((key, mut raw)) = c.varint(at)? else { break };
        let (field, wire) = (key >> 3, key & 7);
        if field == 0 {
            return Err(c.fail(at, WireErrorKind::ZeroFieldNumber));
        }
        match wire {
            0 => raw.extend(c.varint(at)?.ok_or_else(|| c.fail(at, WireErrorKind::Truncated))?.1),
            1 => raw.extend(c.bytes(8, at)?),
            5 => raw.extend(c.bytes(4, at)?),
            2 => {
                let (length, length_bytes) = c.varint(at)?.ok_or_else(|| c.fail(at, WireErrorKind::Truncated))?;
                let offset = c.offset;
                let payload = c.bytes(length, at)?;
                if field == 1 {
                    let entry = decode_entry(&payload).map_err(|e| FormatError::Submission {
                        path: path.to_owned(),
                        offset: at,
                        error: e.within_index("scenario_predictions", entries.len()),
                    })?;
                    entries.push(EntrySpan { offset, length, scenario_id: entry.scenario_id });
                    continue;
                }
                raw.extend(length_bytes);
                raw.extend(payload);
            }
            other => return Err(c.fail(at, WireErrorKind::UnsupportedWireType(other))),
        }
        metadata.extend(raw);
    }
    let metadata = decode_submission(&metadata).map_err(|error| FormatError::Submission {
        path: path.to_owned(),
        offset: 0,
        error,
    })?;
    Ok((metadata, entries))
}
