//! Golden tests: every value of the expected JSON files shipped with the sample data.

use scenemotion_e2e::{assert_json_includes, av2_sample, shared_data, womd_sample};
use scenemotion_formats::report::{Av2Report, WomdReport};
use scenemotion_formats::tfrecord::scan_records;
use scenemotion_formats::{ScenarioReader, av2, decode_scenario, encode_scenario};

fn read_json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).expect("expected JSON")).expect("valid JSON")
}

#[test]
fn womd_sample_matches_every_expected_value() {
    let Some(data) = shared_data("womd_sample_matches_every_expected_value") else { return };
    let path = womd_sample(&data);
    let spans = scan_records(&path).expect("scan");
    let mut reader = ScenarioReader::open(&path).expect("open");
    let (location, scenario) = reader.next().expect("one record").expect("decodes");
    assert!(reader.next().is_none(), "exactly one record");
    assert_eq!(spans[0].offset, location.offset);
    assert_eq!(spans[0].length as usize, location.bytes);
    let report = WomdReport::new(&scenario, location.record, location.offset, location.bytes, spans.len());
    let actual = serde_json::to_value(&report).expect("serialise");
    let expected = read_json(&data.join("womd/motion_data_one_scenario.expected.json"));
    assert_json_includes(&actual, &expected, "womd", 1e-12);
}

#[test]
fn womd_sample_survives_an_encode_decode_round_trip() {
    let Some(data) = shared_data("womd_sample_survives_an_encode_decode_round_trip") else { return };
    let (_, scenario) = ScenarioReader::open(&womd_sample(&data)).unwrap().next().unwrap().unwrap();
    let encoded = encode_scenario(&scenario);
    let decoded = decode_scenario(&encoded).expect("our encoding decodes");
    assert_eq!(decoded, scenario, "every decoded field survives re-encoding");
    assert_eq!(encode_scenario(&decoded), encoded, "re-encoding is byte-identical");
}

#[test]
fn av2_sample_matches_every_expected_value() {
    let Some(data) = shared_data("av2_sample_matches_every_expected_value") else { return };
    let scenario = av2::read_scenario_dir(&av2_sample(&data)).expect("reads");
    let actual = serde_json::to_value(Av2Report::new(&scenario)).expect("serialise");
    let expected = read_json(&data.join("av2/expected.json"));
    // Headings and velocities are stored as f32, as WOMD stores them; positions stay f64.
    assert_json_includes(&actual, &expected, "av2", 1e-7);
}

#[test]
fn av2_sample_maps_onto_scenario_types() {
    let Some(data) = shared_data("av2_sample_maps_onto_scenario_types") else { return };
    let a = av2::read_scenario_dir(&av2_sample(&data)).expect("reads");
    let s = &a.scenario;
    assert_eq!(s.num_steps(), 110);
    assert_eq!(s.current_time_index, 49);
    assert_eq!(a.track_names[s.sdc_track_index], "AV");
    let focal = a.track_names.iter().position(|n| *n == a.focal_track_id).unwrap();
    assert_eq!(s.objects_of_interest, vec![s.tracks[focal].id]);
    // Scored and focal tracks (categories 2 and 3) are the ones to predict: 1 + 1 here.
    assert_eq!(s.tracks_to_predict.len(), 2);
    assert!(s.tracks_to_predict.iter().any(|r| r.track_index == focal));
    let lanes = s.map_features.iter().filter(|f| f.kind.name() == "lane").count();
    let crosswalks = s.map_features.iter().filter(|f| f.kind.name() == "crosswalk").count();
    let edges = s.map_features.iter().filter(|f| f.kind.name() == "road_edge").count();
    assert_eq!((lanes, crosswalks, edges), (71, 6, 2));
    assert!(s.map_features.iter().any(|f| f.kind.name() == "road_line"));
    scenemotion_formats::womd::validate(s).expect("a valid scenario");
    // Lane polylines are resampled to WOMD's 0.5 m spacing.
    for f in &s.map_features {
        if let scenemotion_formats::MapFeatureKind::Lane(lane) = &f.kind {
            for w in lane.polyline.windows(2) {
                let d = ((w[1].x - w[0].x).powi(2) + (w[1].y - w[0].y).powi(2)).sqrt();
                assert!(d <= 0.5 + 1e-6, "lane {} spacing {d}", f.id);
            }
        }
    }
}
