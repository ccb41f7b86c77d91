//! Arbitrary bytes as a Scenario protobuf (`scenemotion_fuzz::scenario_decoder`).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| scenemotion_fuzz::scenario_decoder(data));
