//! Data-parallel `scenemotion train` processes on this machine, over the TCP ring and over
//! shared memory: the job's update equals one process trained on the union of the ranks'
//! batches (and is the same bits on both transports), its history is rank 0's with the union's
//! loss, and a dead peer stops the others.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use scenemotion_e2e::{
    TINY_MODEL, Weights, free_port, generated_splits, largest_difference_from_the_union, newest_checkpoint,
    read_safetensors, run_ok, scenemotion_bin, workspace_root,
};

/// The tiny model without dropout (dropout masks differ between ranks), batches of
/// `batch_scenes`, one joint and one marginal epoch.
fn args(out: &Path, train: &str, batch_scenes: usize, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "train".into(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{train:?}]"),
        format!("data.batch_scenes={batch_scenes}"),
        "model.dropout=0.0".into(),
        "schedule.joint_epochs=1".into(),
        "schedule.marginal_epochs=1".into(),
        "metrics.addr=\"\"".into(),
        "distributed.bind_host=\"127.0.0.1\"".into(),
        "distributed.hash_every_steps=1".into(),
        "distributed.bucket_mb=0.1".into(),
    ];
    args.extend(TINY_MODEL.iter().chain(extra).map(|s| s.to_string()));
    args
}

fn spawn_rank(args: &[String], rank: usize, world_size: usize, port: u16) -> Child {
    Command::new(scenemotion_bin())
        .args(args)
        .env("RANK", rank.to_string())
        .env("WORLD_SIZE", world_size.to_string())
        .env("LOCAL_RANK", rank.to_string())
        .env("MASTER_ADDR", "127.0.0.1")
        .env("MASTER_PORT", port.to_string())
        .env("SCENEMOTION_JOB_TOKEN", "e2e-token")
        .env("RAYON_NUM_THREADS", "1")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("scenemotion starts")
}

fn finished(child: Child) -> Output {
    child.wait_with_output().expect("waits")
}

fn export(checkpoint: &Path, out: &Path) -> Weights {
    run_ok(&["model", "export", "--checkpoint", checkpoint.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    read_safetensors(out)
}

fn check_union(world_size: usize, transport: &str) -> Weights {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 12, 2);
    let job = dir.path().join("job");
    let port = free_port();
    let transport_override = format!("distributed.transport={transport:?}");
    let job_args = args(&job, &train, 2, &[&transport_override]);
    let ranks: Vec<Child> = (0..world_size).map(|r| spawn_rank(&job_args, r, world_size, port)).collect();
    for (rank, out) in ranks.into_iter().map(finished).enumerate() {
        assert!(out.status.success(), "rank {rank} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    // One process whose batches are the union of the ranks' batches (a job of one rank).
    let single = dir.path().join("single");
    let out = finished(spawn_rank(&args(&single, &train, 2 * world_size, &[]), 0, 1, free_port()));
    assert!(out.status.success(), "the single process failed:\n{}", String::from_utf8_lossy(&out.stderr));

    let (a, b) = (newest_checkpoint(&job).expect("a checkpoint"), newest_checkpoint(&single).expect("a checkpoint"));
    assert_eq!(a.file_name(), b.file_name(), "both took the same number of steps");
    let job_weights = export(&a, &dir.path().join("job.safetensors"));
    let single_weights = export(&b, &dir.path().join("single.safetensors"));
    assert_eq!(job_weights.len(), single_weights.len());
    let (worst, name) = largest_difference_from_the_union(&job_weights, &single_weights);
    assert!(worst <= 2e-4, "{world_size} ranks over {transport}: {name} differs by {worst:.2e} of its norm");
    // One history, rank 0's, with the job's loss: the union's, step for step.
    let files = scenemotion_telemetry::events::event_files(&job.join("events")).unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    let history = |run: &Path| scenemotion_telemetry::events::read_scalars(&run.join("events")).unwrap();
    let (job_loss, single_loss) = (history(&job)["train/loss"].clone(), history(&single)["train/loss"].clone());
    assert_eq!(job_loss.iter().map(|p| p.0).collect::<Vec<_>>(), single_loss.iter().map(|p| p.0).collect::<Vec<_>>());
    for ((step, a), (_, b)) in job_loss.iter().zip(&single_loss) {
        assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "step {step}: the job's loss {a}, the union's {b}");
    }
    eprintln!(
        "{world_size} ranks over {transport} against one process on the union: largest difference {worst:.2e} of a tensor's norm ({name})"
    );
    job_weights
}

/// Both transports make the union's update, and the same bits: their sums add in one order.
fn check_union_on_every_transport(world_size: usize) {
    let tcp = check_union(world_size, "tcp");
    let shm = check_union(world_size, "shm");
    for (name, x) in &tcp {
        let same = x.iter().zip(&shm[name]).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "{world_size} ranks: {name} differs between the TCP ring and shared memory");
    }
}

#[test]
fn two_trainers_make_the_update_of_the_union_of_their_batches() {
    check_union_on_every_transport(2);
}

#[test]
fn three_trainers_make_the_update_of_the_union_of_their_batches() {
    check_union_on_every_transport(3);
}

#[test]
fn a_killed_peer_stops_the_other_rank_with_an_error_naming_it() {
    for transport in ["tcp", "shm"] {
        killed_peer_over(transport);
    }
}

fn killed_peer_over(transport: &str) {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 24, 2);
    let job = dir.path().join("job");
    let port = free_port();
    let transport = format!("distributed.transport={transport:?}");
    let job_args = args(
        &job,
        &train,
        2,
        &["schedule.joint_epochs=20", "distributed.timeout_s=10", "checkpoint.every_steps=2", &transport],
    );
    let rank0 = spawn_rank(&job_args, 0, 2, port);
    let mut rank1 = spawn_rank(&job_args, 1, 2, port);
    // Let them train a little (rank 0 writes checkpoints), then kill rank 1.
    let started = Instant::now();
    while !job.join("checkpoints/step-00000004").exists() {
        assert!(started.elapsed() < Duration::from_secs(120), "the job made no progress");
        std::thread::sleep(Duration::from_millis(50));
    }
    rank1.kill().unwrap();
    let killed = Instant::now();
    let out = finished(rank0);
    assert!(killed.elapsed() < Duration::from_secs(15), "rank 0 took {:?} to stop", killed.elapsed());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "rank 0 should fail");
    assert!(stderr.contains("rank 1"), "{transport}: the error names the dead rank:\n{stderr}");
    let _ = rank1.wait();
}
