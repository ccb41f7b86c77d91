//! Arbitrary bytes as a TFRecord file: reading every record (skipping bad ones, as
//! `--skip-corrupt` does) and decoding it must never panic, and must terminate.
#![no_main]

use std::io::Cursor;
use std::path::Path;

use libfuzzer_sys::fuzz_target;
use scenemotion_formats::tfrecord::RecordReader;
use scenemotion_formats::womd::{decode_scenario, decode_summary};

fuzz_target!(|data: &[u8]| {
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
});
