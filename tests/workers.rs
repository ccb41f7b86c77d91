//! Worker processes publishing to a trainer over iceoryx2: every batch arrives once, in order,
//! byte-identical to the in-process producer, and a killed worker restarted at the trainer's
//! position loses and repeats nothing.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use scenemotion_e2e::{free_port, python_module, run_ok, scenemotion_bin};
use scenemotion_formats::index::IndexedScenarios;
use scenemotion_samples::order::{Sampling, Share};
use scenemotion_samples::{Augmentation, Dims, Ranking};
use scenemotion_transport::shm::ShmSource;
use scenemotion_transport::{BatchSource, InProcess, IndexedSource, Plan, Position};

const BATCH_SCENES: usize = 4;
const EPOCHS: u64 = 2;
const SEED: u64 = 3;

struct Fixture {
    _dir: tempfile::TempDir,
    index: PathBuf,
    scenes: usize,
}

fn fixture(scenes: usize) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    run_ok(&["synth", "--out", data.to_str().unwrap(), "--scenarios", &scenes.to_string(), "--shards", "2"]);
    let index = dir.path().join("index.arrow");
    run_ok(&["index", data.to_str().unwrap(), "--out", index.to_str().unwrap()]);
    Fixture { _dir: dir, index, scenes }
}

fn plan(scenes: usize) -> Plan {
    Plan {
        seed: SEED,
        epochs: EPOCHS,
        sampling: Sampling::Shuffle,
        share: Share { rank: 0, world_size: 1, batch_scenes: BATCH_SCENES },
        dims: Dims::WOMD,
        augmentation: Some(Augmentation::PAPER),
        scenes,
    }
}

/// All batches of the run as the in-process producer builds them.
fn in_process_batches(index: &Path, scenes: usize) -> Vec<Vec<u8>> {
    let scenarios = IndexedScenarios::open(index).unwrap();
    let source = IndexedSource::new(scenarios, Dims::WOMD, Ranking::Training, false);
    let mut producer = InProcess::new(plan(scenes), Box::new(source), Position::default());
    let mut out = Vec::new();
    while let Some(batch) = producer.next_batch().unwrap() {
        out.push(batch.bytes().to_vec());
    }
    out
}

fn spawn_worker(index: &Path, job: &str, worker: usize, from: Position, log: &Path) -> Child {
    worker_command(index, job, worker, from, log).spawn().expect("worker starts")
}

fn worker_command(index: &Path, job: &str, worker: usize, from: Position, log: &Path) -> Command {
    let mut command = Command::new(scenemotion_bin());
    command
        .args(["worker", "--data", index.to_str().unwrap(), "--job", job])
        .args(["--worker", &worker.to_string(), "--workers", "2", "--from", &from.to_string()])
        .args([
            "--batch-scenes",
            &BATCH_SCENES.to_string(),
            "--epochs",
            &EPOCHS.to_string(),
            "--seed",
            &SEED.to_string(),
        ])
        .args(["--stall-timeout-s", "60"])
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap());
    command
}

fn http_get(addr: &str, path: &str) -> String {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    write!(stream, "GET {path} HTTP/1.0\r\n\r\n").unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    response
}

/// Panics with the workers' logs when the trainer side fails.
fn or_logs<T, E: std::fmt::Debug>(result: Result<T, E>, logs: &Path) -> T {
    result.unwrap_or_else(|e| {
        let mut text = String::new();
        for entry in std::fs::read_dir(logs).unwrap().flatten() {
            text += &format!(
                "--- {}\n{}\n",
                entry.path().display(),
                std::fs::read_to_string(entry.path()).unwrap_or_default()
            );
        }
        panic!("{e:?}\n{text}")
    })
}

/// One iceoryx2 node per process at a time: a node's dead-node cleanup judges liveness by file
/// locks, and a process can always take its own locks, so a second trainer node in this test
/// process would see the first as dead and remove it.
static ONE_NODE: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn job_name(test: &str) -> String {
    format!("{test}-{}", std::process::id())
}

fn check_one_epoch_each(received: &[Vec<u8>], scenes: usize) {
    let p = plan(scenes);
    for epoch in 0..EPOCHS {
        let mut seen = vec![0; scenes];
        for bytes in received {
            let b = scenemotion_samples::BatchRef::parse(bytes).unwrap();
            if b.epoch == epoch {
                for &pos in b.u64s(scenemotion_samples::Array::ScenePosition).unwrap() {
                    seen[p.order(epoch)[pos as usize]] += 1;
                }
            }
        }
        assert!(seen.iter().all(|&n| n == 1), "epoch {epoch}: every scene exactly once: {seen:?}");
    }
}

#[test]
fn two_workers_deliver_every_batch_once_in_order_identical_to_in_process() {
    let f = fixture(24);
    let expected = in_process_batches(&f.index, f.scenes);
    assert_eq!(expected.len(), 12);
    let _node = ONE_NODE.lock().unwrap_or_else(|e| e.into_inner());
    let job = job_name("order");
    let mut source = ShmSource::new(&job, 0, 2, plan(f.scenes), Position::default(), Duration::from_secs(20)).unwrap();
    let logs = tempfile::tempdir().unwrap();
    let metrics_addr = format!("127.0.0.1:{}", free_port());
    let mut first = worker_command(&f.index, &job, 0, Position::default(), &logs.path().join("w0"));
    first.args(["--metrics-addr", &metrics_addr]);
    let mut workers: Vec<Child> =
        vec![first.spawn().unwrap(), spawn_worker(&f.index, &job, 1, Position::default(), &logs.path().join("w1"))];
    let mut received = Vec::new();
    while let Some(batch) = or_logs(source.next_batch(), logs.path()) {
        if received.len() == 2 {
            let metrics = http_get(&metrics_addr, "/metrics");
            for name in [
                "scenemotion_worker_scenes_built_total",
                "scenemotion_worker_batches_published_total",
                "scenemotion_worker_batch_build_seconds_bucket",
                "scenemotion_worker_publish_wait_seconds_count",
                "scenemotion_worker_skipped_scenes_total",
            ] {
                let job_label = format!("job=\"{job}\"");
                let found = metrics.lines().any(|l| {
                    l.starts_with(&format!("{name}{{"))
                        && l.contains(&job_label)
                        && l.contains("rank=\"0\"")
                        && l.contains("worker=\"0\"")
                });
                assert!(found, "{name} with job, rank and worker labels in\n{metrics}");
            }
            assert!(http_get(&metrics_addr, "/healthz").ends_with("ok\n"));
        }
        let b = batch.batch().unwrap();
        let k = received.len() as u64;
        assert_eq!((b.epoch, b.batch_index), (k / 6, k % 6), "in order");
        received.push(batch.bytes().to_vec());
    }
    for (w, worker) in workers.iter_mut().enumerate() {
        let status = worker.wait().unwrap();
        let log = std::fs::read_to_string(logs.path().join(format!("w{w}"))).unwrap();
        assert!(status.success(), "worker {w}: {status}\n{log}");
    }
    assert_eq!(received.len(), expected.len());
    for (k, (got, want)) in received.iter().zip(&expected).enumerate() {
        assert!(got == want, "batch {k} differs from the in-process producer's");
    }
    check_one_epoch_each(&received, f.scenes);
}

#[test]
fn a_killed_worker_restarted_at_the_trainers_position_loses_and_repeats_nothing() {
    let f = fixture(24);
    let expected = in_process_batches(&f.index, f.scenes);
    let _node = ONE_NODE.lock().unwrap_or_else(|e| e.into_inner());
    let job = job_name("restart");
    let mut source = ShmSource::new(&job, 0, 2, plan(f.scenes), Position::default(), Duration::from_secs(20)).unwrap();
    let logs = tempfile::tempdir().unwrap();
    let mut workers: Vec<Child> = (0..2)
        .map(|w| spawn_worker(&f.index, &job, w, Position::default(), &logs.path().join(format!("w{w}"))))
        .collect();
    let mut received = Vec::new();
    for _ in 0..3 {
        received.push(or_logs(source.next_batch(), logs.path()).unwrap().bytes().to_vec());
    }
    // Worker 1 dies mid-epoch, with batches queued and one perhaps half built.
    workers[1].kill().unwrap();
    workers[1].wait().unwrap();
    let resume = source.position().unwrap();
    assert_eq!(resume, Position { epoch: 0, batch: 3 });
    workers[1] = spawn_worker(&f.index, &job, 1, resume, &logs.path().join("w1-restarted"));
    while let Some(batch) = or_logs(source.next_batch(), logs.path()) {
        received.push(batch.bytes().to_vec());
    }
    for (w, worker) in workers.iter_mut().enumerate() {
        assert!(worker.wait().unwrap().success(), "worker {w}");
    }
    assert_eq!(received.len(), expected.len(), "no batch lost or repeated");
    for (k, (got, want)) in received.iter().zip(&expected).enumerate() {
        assert!(got == want, "batch {k} differs from the in-process producer's");
    }
    check_one_epoch_each(&received, f.scenes);
}

#[test]
fn corrupt_records_are_counted_and_their_slots_marked_skipped() {
    let f = fixture(8);
    let rows = scenemotion_formats::index::read_index(&f.index).unwrap();
    // Damage one record after indexing: the worker finds it when it reads the scene.
    let victim = rows[5].clone();
    let mut bytes = std::fs::read(&victim.file).unwrap();
    bytes[victim.offset as usize + 12 + 50] ^= 0xff;
    std::fs::write(&victim.file, bytes).unwrap();
    let scenarios = IndexedScenarios::new(rows.clone());
    let mut producer = InProcess::new(
        plan(f.scenes),
        Box::new(IndexedSource::new(scenarios, Dims::WOMD, Ranking::Training, true)),
        Position::default(),
    );
    let mut skipped = Vec::new();
    while let Some(batch) = producer.next_batch().unwrap() {
        let b = batch.batch().unwrap();
        let status = b.u8s(scenemotion_samples::Array::SceneStatus);
        for (k, &s) in status.iter().enumerate() {
            if s == 1 {
                skipped.push(b.scenario_id(k).to_owned());
                let views = &b.u8s(scenemotion_samples::Array::ViewValid)[k * 8..(k + 1) * 8];
                assert!(views.iter().all(|&v| v == 0), "a skipped scene has no valid view");
            }
        }
    }
    assert_eq!(skipped, vec![victim.scenario_id.clone(), victim.scenario_id.clone()], "once per epoch");

    let scenarios = IndexedScenarios::new(rows);
    let mut strict = InProcess::new(
        plan(f.scenes),
        Box::new(IndexedSource::new(scenarios, Dims::WOMD, Ranking::Training, false)),
        Position::default(),
    );
    let err = loop {
        match strict.next_batch() {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the corrupt record must stop a strict run"),
            Err(e) => break e.to_string(),
        }
    };
    assert!(err.contains(&format!("record {} at byte {}", victim.record, victim.offset)), "{err}");
}

#[test]
fn a_worker_with_unusable_settings_stops_with_a_clear_error() {
    let f = fixture(4);
    let out = scenemotion_e2e::run(&["worker", "--data", f.index.to_str().unwrap(), "--worker", "2", "--workers", "2"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--worker must be below --workers"));
    let out = scenemotion_e2e::run(&["worker", "--data", f.index.to_str().unwrap(), "--sampling", "draws=-1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("the fraction must be positive"));
}

#[test]
fn the_preprocessed_cache_feeds_the_same_batches_and_pyarrow_reads_it() {
    let f = fixture(10);
    let cache = f._dir.path().join("cache");
    run_ok(&[
        "preprocess",
        "--data",
        f.index.to_str().unwrap(),
        "--out",
        cache.to_str().unwrap(),
        "--scenes-per-shard",
        "4",
    ]);
    let from_cache = {
        let source = scenemotion_samples::cache::SampleCache::open(&cache).unwrap();
        let mut producer = InProcess::new(plan(f.scenes), Box::new(source), Position::default());
        let mut out = Vec::new();
        while let Some(batch) = producer.next_batch().unwrap() {
            out.push(batch.bytes().to_vec());
        }
        out
    };
    assert!(from_cache == in_process_batches(&f.index, f.scenes), "cache and raw scenarios give the same batches");
    if !python_module(
        "the_preprocessed_cache_feeds_the_same_batches_and_pyarrow_reads_it",
        "pyarrow",
        "-r tests/requirements.txt",
    ) {
        return;
    }
    let script = format!(
        "import pyarrow.ipc as ipc, glob\nrows = 0\nfor p in sorted(glob.glob('{}/samples-*.arrow')):\n    t = ipc.open_file(p).read_all()\n    rows += t.num_rows\n    assert len(t['MapCont'][0]) == 8 * 128 * 20 * 7, len(t['MapCont'][0])\nprint(rows)",
        cache.display()
    );
    let out = Command::new("python3").args(["-c", &script]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "10");
}
