//! Arbitrary bytes as a TFRecord file (`scenemotion_fuzz::record_reader`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| scenemotion_fuzz::record_reader(data));
