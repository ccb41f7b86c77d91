//! `scenemotion submit`, `metrics` and `eval` on the real WOMD sample: a submission written
//! and read back, the JSON breakdowns, and clear errors for inconsistent submissions.

use std::path::Path;

use scenemotion_e2e::{run, run_ok, shared_data, womd_sample};
use scenemotion_formats::submission::{Submission, decode_submission, encode_submission};

/// A change that makes a submission inconsistent.
type Corruption = Box<dyn Fn(&mut Submission)>;

fn write(path: &Path, s: &Submission) {
    std::fs::write(path, encode_submission(s)).unwrap();
}

#[test]
fn a_constant_velocity_submission_reads_back_and_scores() {
    let Some(data) = shared_data("a_constant_velocity_submission_reads_back_and_scores") else { return };
    let sample = womd_sample(&data);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("cv.bin");
    let (sample, file_str) = (sample.to_str().unwrap(), file.to_str().unwrap());
    run_ok(&["submit", "--model", "constant-velocity", "--data", sample, "--out", file_str]);
    let s = decode_submission(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(s.submission_type, 1);
    assert_eq!(s.scenarios.len(), 1);
    let p = &s.scenarios[0];
    assert!(!p.single.is_empty() && p.joint.is_empty());
    for o in &p.single {
        assert_eq!(o.trajectories.len(), 1);
        assert_eq!(o.trajectories[0].trajectory.center_x.len(), 16);
    }
    assert_eq!(encode_submission(&s), std::fs::read(&file).unwrap(), "re-encodes byte for byte");

    let json: serde_json::Value =
        serde_json::from_str(&run_ok(&["metrics", "--submission", file_str, "--data", sample, "--json"])).unwrap();
    for key in ["TYPE_VEHICLE_5", "TYPE_VEHICLE_9", "TYPE_VEHICLE_15", "TYPE_PEDESTRIAN_5", "TYPE_CYCLIST_15", "ALL"] {
        for field in
            ["min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision", "soft_mean_average_precision"]
        {
            assert!(json[key][field].is_number(), "{key}.{field} in {json}");
        }
    }
    // minFDE grows with the horizon for a constant-velocity guess.
    let fde = |k: &str| json[k]["min_fde"].as_f64().unwrap();
    assert!(fde("TYPE_VEHICLE_5") < fde("TYPE_VEHICLE_9") && fde("TYPE_VEHICLE_9") < fde("TYPE_VEHICLE_15"), "{json}");
    // eval = submit + metrics.
    let eval: serde_json::Value =
        serde_json::from_str(&run_ok(&["eval", "--model", "constant-velocity", "--data", sample, "--json"])).unwrap();
    assert_eq!(eval, json);

    // Joint: one joint prediction of the tracks to predict.
    let joint = dir.path().join("joint.bin");
    run_ok(&["submit", "--model", "constant-velocity", "--data", sample, "--out", joint.to_str().unwrap(), "--joint"]);
    let j = decode_submission(&std::fs::read(&joint).unwrap()).unwrap();
    assert_eq!(j.submission_type, 2);
    assert_eq!(j.scenarios[0].joint.len(), 1);
    assert_eq!(j.scenarios[0].joint[0].objects.len(), p.single.len());
    run_ok(&["metrics", "--submission", joint.to_str().unwrap(), "--data", sample, "--json"]);
}

#[test]
fn inconsistent_submissions_are_refused_naming_the_entry() {
    let Some(data) = shared_data("inconsistent_submissions_are_refused_naming_the_entry") else { return };
    let sample = womd_sample(&data);
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.bin");
    run_ok(&[
        "submit",
        "--model",
        "constant-velocity",
        "--data",
        sample.to_str().unwrap(),
        "--out",
        good.to_str().unwrap(),
    ]);
    let base = decode_submission(&std::fs::read(&good).unwrap()).unwrap();
    let object = base.scenarios[0].single[0].object_id;
    let cases: Vec<(&str, Corruption, &str)> = vec![
        ("unknown scenario", Box::new(|s| s.scenarios[0].scenario_id = "nope".into()), "scenario nope"),
        ("unknown object", Box::new(|s| s.scenarios[0].single[0].object_id = 987_654_321), "object 987654321"),
        (
            "short trajectory",
            Box::new(|s| s.scenarios[0].single[0].trajectories[0].trajectory.center_x.pop().map(drop).unwrap_or(())),
            "15 x and 16 y points",
        ),
        (
            "seven modes",
            Box::new(|s| {
                let t = s.scenarios[0].single[0].trajectories[0].clone();
                s.scenarios[0].single[0].trajectories = vec![t; 7];
            }),
            "7 trajectories, at most 6",
        ),
        (
            "NaN",
            Box::new(|s| s.scenarios[0].single[0].trajectories[0].trajectory.center_y[3] = f32::NAN),
            "point 3 is not finite",
        ),
        (
            "missing track",
            Box::new(|s| {
                s.scenarios[0].single.remove(0);
            }),
            "no prediction for track",
        ),
    ];
    for (what, corrupt, expected) in cases {
        let mut s = base.clone();
        corrupt(&mut s);
        let file = dir.path().join("bad.bin");
        write(&file, &s);
        let out = run(&["metrics", "--submission", file.to_str().unwrap(), "--data", sample.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: accepted");
        assert!(stderr.contains(expected), "{what}: expected `{expected}` in:\n{stderr}");
        if what != "unknown scenario" && what != "missing track" {
            assert!(
                stderr.contains(&format!("object {}", if what == "unknown object" { 987_654_321 } else { object })),
                "{what}: {stderr}"
            );
        }
    }
    // Not a submission at all.
    let junk = dir.path().join("junk.bin");
    std::fs::write(&junk, b"\xff\xff\xff").unwrap();
    let out = run(&["metrics", "--submission", junk.to_str().unwrap(), "--data", sample.to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("not a valid submission"));
}
