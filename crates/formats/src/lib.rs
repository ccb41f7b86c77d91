//! Dataset formats for scenemotion: TFRecord framing, WOMD `Scenario` protobufs, Argoverse 2
//! scenarios, and the Arrow dataset index, all mapped onto one set of scenario types.
//!
//! Invariant: nothing here panics on input bytes. Every malformed input becomes a
//! [`FormatError`] that names the file, the record and the byte offset.

pub mod av2;
pub mod av2_writer;
pub mod error;
pub mod index;
pub mod inputs;
pub mod parquet_digest;
pub mod report;
pub mod scenario;
pub mod submission;
pub mod tfrecord;
pub mod whole_file;
pub mod wire;
pub mod womd;

pub use error::{DecodeError, DecodeErrorKind, FormatError, RecordErrorKind};
pub use scenario::*;
pub use womd::{ScenarioReader, decode_scenario, encode_scenario};
