//! What each fuzz target checks, as plain functions: the targets call them on the fuzzer's
//! inputs, and `tests/corpus.rs` calls them on the committed seeds and on every input that
//! once failed, on stable Rust.

use std::io::Cursor;
use std::path::Path;

use scenemotion_formats::tfrecord::RecordReader;
use scenemotion_formats::womd::{decode_scenario, decode_summary, encode_scenario};

/// Arbitrary bytes as a TFRecord file: reading every record (skipping bad ones, as
/// `--skip-corrupt` does) and decoding it never panics, and ends.
pub fn record_reader(data: &[u8]) {
    let mut reader = RecordReader::new(Cursor::new(data), Path::new("fuzz.tfrecord"), data.len() as u64);
    let mut records = 0usize;
    while let Some(record) = reader.next() {
        records += 1;
        assert!(records <= data.len() + 1, "each record consumes bytes");
        if let Ok(record) = record {
            let _ = decode_summary(record.data);
            let _ = decode_scenario(record.data);
        }
    }
}

/// Arbitrary bytes as a Scenario protobuf: decoding never panics, and whatever decodes
/// re-encodes to bytes that decode to the same scenario.
pub fn scenario_decoder(data: &[u8]) {
    let summary = decode_summary(data);
    if let Ok(scenario) = decode_scenario(data) {
        let summary = summary.expect("a decodable scenario has a summary");
        assert_eq!(summary.num_tracks as usize, scenario.tracks.len());
        let again = decode_scenario(&encode_scenario(&scenario)).expect("our encoding decodes");
        assert_eq!(again, scenario);
    }
}
