//! Errors with the context a user needs: file, record number, byte offset, field.

use std::path::{Path, PathBuf};

use crate::wire::{WireError, WireErrorKind};

/// An error reading or writing one of the dataset formats.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: empty file", path.display())]
    EmptyFile { path: PathBuf },
    /// Shards are read by their length, which only a regular file has.
    #[error("{}: {what}, not a regular file: a shard is read by its length; copy it to a file first", path.display())]
    NotRegular { path: PathBuf, what: &'static str },
    #[error("{}: record {record} at byte {offset}: {kind}", path.display())]
    Record { path: PathBuf, record: u64, offset: u64, kind: RecordErrorKind },
    #[error("{}: {message}", path.display())]
    Av2 { path: PathBuf, message: String },
    #[error("{}: {message}", path.display())]
    Index { path: PathBuf, message: String },
    /// A file, folder or glob given as data that does not resolve to any.
    #[error("{input}: {message}")]
    Input { input: String, message: String },
    #[error("no scenarios in {inputs}: there is nothing to read")]
    NoScenarios { inputs: String },
    /// A file whose bytes do not match the digest its writer recorded.
    #[error("{}: {message}", path.display())]
    Damaged { path: PathBuf, message: String },
    /// A challenge submission file that does not decode.
    #[error("{}: not a valid submission: field at byte {offset}: {error}", path.display())]
    Submission { path: PathBuf, offset: u64, error: DecodeError },
}

impl FormatError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        FormatError::Io { path: path.to_owned(), source }
    }

    /// True for errors confined to one record (or one AV2 scenario folder), after which the
    /// rest of a split can still be read.
    pub fn is_record_error(&self) -> bool {
        matches!(self, FormatError::Record { .. } | FormatError::Av2 { .. } | FormatError::Damaged { .. })
    }
}

/// What is wrong with one TFRecord record.
#[derive(Debug, thiserror::Error)]
pub enum RecordErrorKind {
    #[error("truncated header: 12 bytes needed, {available} left")]
    TruncatedHeader { available: u64 },
    #[error("length CRC mismatch (stored {stored:#010x}, computed {computed:#010x})")]
    LengthCrc { stored: u32, computed: u32 },
    #[error("length {length} runs past the end of the file ({available} bytes left)")]
    LengthPastEnd { length: u64, available: u64 },
    #[error("data CRC mismatch (stored {stored:#010x}, computed {computed:#010x})")]
    DataCrc { stored: u32, computed: u32 },
    #[error("cannot decode Scenario: {0}")]
    Decode(#[from] DecodeError),
}

/// A protobuf message that does not decode, or decodes to an unusable scenario.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}{kind}{}", field_prefix(field), position_suffix(*position))]
pub struct DecodeError {
    /// Dotted path of the field, like `tracks[3].states[10].center_x` (empty at the top level).
    pub field: String,
    /// Byte position inside the record, where the error is a wire error.
    pub position: Option<usize>,
    pub kind: DecodeErrorKind,
}

fn field_prefix(field: &str) -> String {
    if field.is_empty() { String::new() } else { format!("{field}: ") }
}

fn position_suffix(position: Option<usize>) -> String {
    position.map(|p| format!(" (byte {p} of the record)")).unwrap_or_default()
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DecodeErrorKind {
    #[error("{0}")]
    Wire(WireErrorKind),
    #[error("{states} states but {timestamps} timestamps")]
    StateCount { states: usize, timestamps: usize },
    #[error("value {value} is not finite")]
    NonFinite { value: f64 },
    #[error("index {index} is out of range (0..{len})")]
    OutOfRange { index: i64, len: usize },
    #[error("no timestamps")]
    NoTimestamps,
    #[error("no tracks")]
    NoTracks,
    #[error("a scenario holds both single and joint predictions")]
    Mixed,
}

impl DecodeError {
    pub fn new(field: &str, kind: DecodeErrorKind) -> Self {
        DecodeError { field: field.to_owned(), position: None, kind }
    }

    /// Prefixes the field path with the enclosing field, as the error travels outwards.
    pub fn within(mut self, name: &str) -> Self {
        self.field = if self.field.is_empty() { name.to_owned() } else { format!("{name}.{}", self.field) };
        self
    }

    pub fn within_index(self, name: &str, index: usize) -> Self {
        self.within(&format!("{name}[{index}]"))
    }
}

impl From<WireError> for DecodeError {
    fn from(err: WireError) -> Self {
        DecodeError { field: String::new(), position: Some(err.position), kind: DecodeErrorKind::Wire(err.kind) }
    }
}
