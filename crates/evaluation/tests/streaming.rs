//! The streaming evaluation against the in-memory one on the same generated scenes, and
//! submissions written in shards, read back and checked before they are written.

use std::path::{Path, PathBuf};

use burn::prelude::Device;
use scenemotion_evaluation::forecast::{TrackModes, submission_entry};
use scenemotion_evaluation::source::Truth;
use scenemotion_evaluation::submission::{SubmissionFiles, SubmissionWriter};
use scenemotion_evaluation::{Forecaster, Model, Options, ScenarioFiles, Scored};
use scenemotion_formats::Scenario;
use scenemotion_formats::submission::{ScenarioPredictions, Submission, decode_submission, encode_submission};
use scenemotion_metrics::{Accumulator, Report, ScenarioTruth, evaluate};
use scenemotion_model::{ModelConfig, SceneMotion};
use scenemotion_samples::{AlignedBytes, BatchRef, Dims, Layout, MemoryScenes, Ranking, collate};

const SEED: u64 = 41;

fn shard(dir: &Path, scenes: u64) -> (PathBuf, Vec<Scenario>) {
    let path = dir.join("validation.tfrecord-00000-of-00001");
    scenemotion_synth::write_shard(&path, SEED, 0..scenes, None).unwrap();
    (path, (0..scenes).map(|i| scenemotion_synth::generate(SEED, i)).collect())
}

fn tiny_model() -> Model {
    let config: ModelConfig =
        ModelConfig::from_toml(include_str!("../../../configs/model-tiny.toml")).expect("the tiny config parses");
    let device = Device::flex();
    device.seed(3);
    Model { model: SceneMotion::new(&config, &device), config, device }
}

/// Every scenario's submission entry and truth, through the streaming pipeline.
fn streamed(path: &Path, forecaster: &Forecaster, batch_scenes: usize) -> Vec<(ScenarioPredictions, ScenarioTruth)> {
    let files = ScenarioFiles::from_shards(&[path.to_owned()]).unwrap();
    let mut out = Vec::new();
    let options = Options { batch_scenes, keep_scenarios: false };
    let timing = scenemotion_evaluation::run(files, forecaster, options, &mut |s: Scored| {
        let Truth::Womd(truth) = s.truth else { panic!("a WOMD split") };
        out.push((submission_entry(&truth.scenario_id, s.tracks, false), truth));
        Ok(())
    })
    .unwrap();
    assert_eq!(timing.scenes, out.len());
    out
}

fn streamed_report(entries: &[(ScenarioPredictions, ScenarioTruth)]) -> Report {
    let mut acc = Accumulator::new();
    for (i, (p, truth)) in entries.iter().enumerate() {
        let (groups, _) = scenemotion_metrics::submission::scenario_groups(p, i, truth, 0).unwrap();
        acc.add(truth, &groups);
    }
    acc.report()
}

/// The model's predictions with every scenario in memory, one batch at a time, as the
/// commands computed them before streaming.
fn in_memory_model_submission(model: &Model, scenarios: &[Scenario], batch_scenes: usize) -> Submission {
    let dims = Dims::WOMD;
    let mut source = MemoryScenes { scenarios, dims, ranking: Ranking::Evaluation };
    let mut entries = Vec::new();
    let indices: Vec<usize> = (0..scenarios.len()).collect();
    for chunk in indices.chunks(batch_scenes) {
        let picks: Vec<(u64, usize)> = chunk.iter().map(|&i| (i as u64, i)).collect();
        let mut bytes = AlignedBytes::zeroed(Layout::new(dims, picks.len()).total_bytes);
        collate(bytes.as_mut_slice(), dims, &mut source, &picks, None, 0, 0).unwrap();
        let scenes = model.forecast(&BatchRef::parse(bytes.as_slice()).unwrap()).unwrap();
        for (scene, &i) in scenes.iter().zip(chunk) {
            let truth = Truth::of(&scenarios[i]);
            let tracks: Vec<(i64, TrackModes)> =
                scenemotion_evaluation::forecast::tracks_to_predict(scene, &truth).unwrap();
            entries.push(submission_entry(truth.scenario_id(), tracks, false));
        }
    }
    Submission { submission_type: 1, scenarios: entries, ..Default::default() }
}

#[test]
fn streaming_and_in_memory_evaluation_agree_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let (path, scenarios) = shard(dir.path(), 12);

    // The baseline: the same entries and the same report, to the bit.
    let cv = streamed(&path, &Forecaster::ConstantVelocity, 8);
    let truths: Vec<ScenarioTruth> = scenarios.iter().map(ScenarioTruth::of).collect();
    assert!(cv.iter().zip(&truths).all(|((_, a), b)| a == b), "the streamed truths are the scenarios'");
    let expected: Vec<ScenarioPredictions> = truths
        .iter()
        .map(|t| {
            let cv = scenemotion_evaluation::forecast::constant_velocity(&Truth::Womd(t.clone()));
            submission_entry(&t.scenario_id, cv, false)
        })
        .collect();
    assert!(cv.iter().map(|(p, _)| p).eq(expected.iter()));
    let submission = Submission { submission_type: 1, scenarios: expected, ..Default::default() };
    let (groups, _) = scenemotion_metrics::submission::groups(&submission, &scenarios).unwrap();
    assert_eq!(streamed_report(&cv), evaluate(&scenarios, &groups));

    // A model, in batches of 5 (the last one short): the same predictions as a forward pass over
    // batches built in memory, whatever the streaming batch size.
    let model = tiny_model();
    let in_memory = in_memory_model_submission(&model, &scenarios, 5);
    let forecaster = Forecaster::Model(Box::new(model));
    let streamed_5 = streamed(&path, &forecaster, 5);
    assert!(streamed_5.iter().map(|(p, _)| p).eq(in_memory.scenarios.iter()));
    let (groups, _) = scenemotion_metrics::submission::groups(&in_memory, &scenarios).unwrap();
    let report = streamed_report(&streamed_5);
    assert_eq!(report, evaluate(&scenarios, &groups));
    assert!(report["ALL"].min_ade > 0.0);
}

fn metadata() -> Submission {
    Submission {
        submission_type: 1,
        account_name: "someone@example.org".into(),
        unique_method_name: "SceneMotion".into(),
        authors: vec!["A. Author".into(), "B. Author".into()],
        affiliation: "A lab".into(),
        description: "a test".into(),
        method_link: "https://example.org".into(),
        uses_lidar_data: false,
        uses_camera_data: false,
        uses_public_model_pretraining: true,
        num_model_parameters: "332177".into(),
        public_model_names: vec!["none".into()],
        scenarios: Vec::new(),
    }
}

#[test]
fn a_tar_gz_of_shards_round_trips_with_its_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = shard(dir.path(), 9);
    let entries = streamed(&path, &Forecaster::ConstantVelocity, 4);
    let out = dir.path().join("cv.tar.gz");
    let write = |out: &Path, shard_bytes: u64| {
        let mut w = SubmissionWriter::create(out, &metadata(), shard_bytes).unwrap();
        for (p, truth) in &entries {
            w.add(p, truth).unwrap();
        }
        w.finish().unwrap()
    };
    // Small shards: several, each a whole submission with the metadata.
    let shards = write(&out, 4_000);
    assert!(shards > 1, "{shards} shard(s)");
    let mut read = SubmissionFiles::open(std::slice::from_ref(&out)).unwrap();
    assert_eq!(read.len(), entries.len());
    assert_eq!(read.metadata, metadata());
    for (p, _) in &entries {
        assert_eq!(&read.take(&p.scenario_id).unwrap().unwrap().0, p);
    }
    read.check_all_used().unwrap();
    // The same entries give the same bytes, and no staging files stay behind.
    let again = dir.path().join("again").join("cv.tar.gz");
    std::fs::create_dir(again.parent().unwrap()).unwrap();
    write(&again, 4_000);
    assert_eq!(std::fs::read(&out).unwrap(), std::fs::read(&again).unwrap());
    assert_eq!(std::fs::read_dir(again.parent().unwrap()).unwrap().count(), 1);

    // A `.bin` is one serialized submission: the entries in order, then the metadata.
    let bin = dir.path().join("cv.bin");
    assert_eq!(write(&bin, 4_000), 1);
    let whole = Submission { scenarios: entries.iter().map(|(p, _)| p.clone()).collect(), ..metadata() };
    assert_eq!(std::fs::read(&bin).unwrap(), encode_submission(&whole));
    assert_eq!(decode_submission(&std::fs::read(&bin).unwrap()).unwrap(), whole);
}

#[test]
fn an_entry_that_breaks_the_challenges_rules_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = shard(dir.path(), 2);
    let entries = streamed(&path, &Forecaster::ConstantVelocity, 2);
    let (good, truth) = &entries[0];
    let cv = scenemotion_evaluation::forecast::constant_velocity(&Truth::Womd(truth.clone()));
    let joint = submission_entry(&good.scenario_id, cv, true);
    let cases: Vec<(&str, ScenarioPredictions, &str)> = vec![
        (
            "seven modes",
            {
                let mut p = good.clone();
                let t = p.single[0].trajectories[0].clone();
                p.single[0].trajectories = vec![t; 7];
                p
            },
            "at most 6",
        ),
        (
            "a NaN",
            {
                let mut p = good.clone();
                p.single[0].trajectories[0].trajectory.center_x[2] = f32::NAN;
                p
            },
            "not finite",
        ),
        (
            "15 points",
            {
                let mut p = good.clone();
                p.single[0].trajectories[0].trajectory.center_y.pop();
                p
            },
            "16 expected",
        ),
        (
            "a missing track",
            {
                let mut p = good.clone();
                p.single.pop();
                p
            },
            "no prediction for track",
        ),
        (
            "a joint score above 1",
            {
                let mut p = joint.clone();
                p.joint[0].confidence = 1.5;
                p
            },
            "outside [0, 1]",
        ),
    ];
    for (what, bad, expected) in cases {
        let out = dir.path().join("bad.tar.gz");
        let mut w = SubmissionWriter::create(&out, &metadata(), 1 << 20).unwrap();
        let err = w.add(&bad, truth).expect_err(what).to_string();
        assert!(err.contains(expected), "{what}: {err}");
        assert!(err.contains(&good.scenario_id), "{what}: names the scenario: {err}");
        drop(w);
        assert!(!out.exists(), "{what}: nothing is written");
    }
    assert!(
        std::fs::read_dir(dir.path()).unwrap().all(|e| !e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with(".partial"))
    );
}
