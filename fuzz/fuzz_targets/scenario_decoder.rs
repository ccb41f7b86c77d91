//! Arbitrary bytes as a Scenario protobuf: decoding never panics, and whatever decodes
//! re-encodes to bytes that decode to the same scenario.
#![no_main]

use libfuzzer_sys::fuzz_target;
use scenemotion_formats::womd::decode_summary;
use scenemotion_formats::{decode_scenario, encode_scenario};

fuzz_target!(|data: &[u8]| {
    let summary = decode_summary(data);
    if let Ok(scenario) = decode_scenario(data) {
        let summary = summary.expect("a decodable scenario has a summary");
        assert_eq!(summary.num_tracks as usize, scenario.tracks.len());
        let again = decode_scenario(&encode_scenario(&scenario)).expect("our encoding decodes");
        assert_eq!(again, scenario);
    }
});
