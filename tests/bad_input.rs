//! Corrupted copies of a shard, one per kind of damage: each gives an error naming the file,
//! the record and its byte offset (never a panic), and `--skip-corrupt` counts and skips it.

use std::path::{Path, PathBuf};

use scenemotion_e2e::run;
use scenemotion_formats::tfrecord::{RecordWriter, masked_crc32c, scan_records};
use scenemotion_formats::{DecodeErrorKind, FormatError, RecordErrorKind, ScenarioReader, encode_scenario};

/// Three generated scenarios as encoded records.
fn records() -> Vec<Vec<u8>> {
    (0..3).map(|i| encode_scenario(&scenemotion_synth::generate(5, i))).collect()
}

fn write_shard(dir: &Path, name: &str, records: &[Vec<u8>]) -> PathBuf {
    let path = dir.join(name);
    let mut writer = RecordWriter::create(&path).unwrap();
    for r in records {
        writer.write(r).unwrap();
    }
    writer.finish().unwrap();
    path
}

/// Reads every record, collecting (record number, offset, kind) of the errors.
fn errors(path: &Path) -> (usize, Vec<(u64, u64, String)>) {
    let mut ok = 0;
    let mut errs = Vec::new();
    for item in ScenarioReader::open(path).unwrap() {
        match item {
            Ok(_) => ok += 1,
            Err(FormatError::Record { record, offset, kind, path: p }) => {
                assert_eq!(p, path, "the error names the file");
                errs.push((record, offset, format!("{kind:?}")));
            }
            Err(e) => panic!("unexpected error {e}"),
        }
    }
    (ok, errs)
}

/// The CLI fails with a message naming file, record and offset, and passes with --skip-corrupt.
fn check_cli(path: &Path, record: u64, offset: u64, good_records: usize) {
    let file = path.to_str().unwrap();
    let out = run(&["inspect", file]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains(file) && stderr.contains(&format!("record {record} at byte {offset}")), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let out = run(&["inspect", "--json", "--skip-corrupt", file]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).lines().count(), good_records);
    assert!(String::from_utf8_lossy(&out.stderr).contains("skipped 1 corrupt records"));
}

#[test]
fn a_data_crc_mismatch_names_the_record_and_the_rest_still_reads() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_shard(dir.path(), "crc.tfrecord", &records());
    let spans = scan_records(&path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[spans[1].offset as usize + 12 + 100] ^= 0x40;
    std::fs::write(&path, &bytes).unwrap();
    let (ok, errs) = errors(&path);
    assert_eq!(ok, 2);
    assert_eq!(errs.len(), 1);
    assert_eq!((errs[0].0, errs[0].1), (1, spans[1].offset));
    assert!(errs[0].2.starts_with("DataCrc"));
    check_cli(&path, 1, spans[1].offset, 2);
}

#[test]
fn a_length_crc_mismatch_resynchronises_on_the_next_record() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_shard(dir.path(), "length_crc.tfrecord", &records());
    let spans = scan_records(&path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[spans[1].offset as usize + 9] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let (ok, errs) = errors(&path);
    assert_eq!(ok, 2, "records 0 and 2 survive");
    assert_eq!(errs.len(), 1);
    assert!(errs[0].2.starts_with("LengthCrc"));
    check_cli(&path, 1, spans[1].offset, 2);
}

#[test]
fn a_truncated_file_reports_the_cut_record() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_shard(dir.path(), "truncated.tfrecord", &records());
    let spans = scan_records(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..spans[2].offset as usize + 5000]).unwrap();
    let (ok, errs) = errors(&path);
    assert_eq!(ok, 2);
    assert_eq!((errs[0].0, errs[0].1), (2, spans[2].offset));
    assert!(errs[0].2.starts_with("LengthPastEnd"));
    check_cli(&path, 2, spans[2].offset, 2);

    // Cut inside the header of the last record.
    std::fs::write(&path, &bytes[..spans[2].offset as usize + 5]).unwrap();
    let (ok, errs) = errors(&path);
    assert_eq!(ok, 2);
    assert!(errs[0].2.starts_with("TruncatedHeader"));
}

#[test]
fn a_length_past_the_end_of_the_file_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_shard(dir.path(), "long.tfrecord", &records());
    let spans = scan_records(&path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let at = spans[1].offset as usize;
    let length = (1u64 << 40).to_le_bytes();
    bytes[at..at + 8].copy_from_slice(&length);
    bytes[at + 8..at + 12].copy_from_slice(&masked_crc32c(&length).to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let (ok, errs) = errors(&path);
    assert_eq!(ok, 1, "reading stops: nothing after a bad length can be trusted");
    assert!(errs[0].2.starts_with("LengthPastEnd"), "{errs:?}");
    let scan = scan_records(&path).unwrap_err().to_string();
    assert!(scan.contains(&format!("record 1 at byte {at}: length {}", 1u64 << 40)), "{scan}");
}

fn decode_error_of(record: Vec<u8>) -> DecodeErrorKind {
    let dir = tempfile::tempdir().unwrap();
    let mut all = records();
    all[1] = record;
    let path = write_shard(dir.path(), "bad.tfrecord", &all);
    let spans = scan_records(&path).unwrap();
    let mut reader = ScenarioReader::open(&path).unwrap();
    reader.next().unwrap().unwrap();
    let err = reader.next().unwrap().unwrap_err();
    let FormatError::Record { record, offset, kind: RecordErrorKind::Decode(decode), .. } = &err else {
        panic!("not a decode error: {err}")
    };
    assert_eq!((*record, *offset), (1, spans[1].offset));
    assert!(reader.next().unwrap().is_ok(), "the record after a bad one still reads");
    check_cli(&path, 1, spans[1].offset, 2);
    decode.kind.clone()
}

#[test]
fn a_malformed_varint_is_a_decode_error() {
    let kind = decode_error_of(vec![0xff; 11]);
    assert_eq!(kind, DecodeErrorKind::Wire(scenemotion_formats::wire::WireErrorKind::MalformedVarint));
}

#[test]
fn a_wrong_wire_type_is_a_decode_error() {
    // scenario_id (field 5) sent as a varint.
    let kind = decode_error_of(vec![5 << 3, 1]);
    assert!(
        matches!(kind, DecodeErrorKind::Wire(scenemotion_formats::wire::WireErrorKind::WrongWireType { .. })),
        "{kind:?}"
    );
}

#[test]
fn a_track_with_too_few_states_is_a_decode_error() {
    let mut s = scenemotion_synth::generate(5, 1);
    s.tracks[2].states.pop();
    let kind = decode_error_of(encode_scenario(&s));
    assert_eq!(kind, DecodeErrorKind::StateCount { states: 90, timestamps: 91 });
}

#[test]
fn a_nan_coordinate_is_a_decode_error_naming_the_field() {
    let mut s = scenemotion_synth::generate(5, 1);
    s.tracks[3].states[7].center_y = f64::NAN;
    let dir = tempfile::tempdir().unwrap();
    let path = write_shard(dir.path(), "nan.tfrecord", &[encode_scenario(&s)]);
    let err = ScenarioReader::open(&path).unwrap().next().unwrap().unwrap_err().to_string();
    assert!(err.contains("record 0 at byte 0") && err.contains("tracks[3].states[7].center_y"), "{err}");
    let mut s = scenemotion_synth::generate(5, 1);
    if let scenemotion_formats::MapFeatureKind::Lane(lane) = &mut s.map_features[0].kind {
        lane.polyline[4].x = f64::INFINITY;
    }
    assert_eq!(decode_error_of(encode_scenario(&s)), DecodeErrorKind::NonFinite { value: f64::INFINITY });
}

#[test]
fn an_empty_file_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.tfrecord");
    std::fs::write(&path, b"").unwrap();
    let err = ScenarioReader::open(&path).err().expect("an error").to_string();
    assert_eq!(err, format!("{}: empty file", path.display()));
    let out = run(&["index", path.to_str().unwrap(), "--out", dir.path().join("i.arrow").to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("empty file"));
}
