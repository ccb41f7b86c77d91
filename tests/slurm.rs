//! The deploy scripts (`deploy/slurm/`) submitted to a real Slurm that the test starts
//! (`tests/slurm/cluster.sh`: munged, slurmctld and one or two slurmd, each node a host of its
//! own in a network namespace). The files are submitted as a cluster gets them; only
//! `--gpus-per-task=0 --cpus-per-task=1 --ntasks-per-node=N` on the command line fit them to
//! this machine, which has no GPU. What must hold: a one-node job completes with the weights of
//! `scenemotion launch`; resubmitted, it exits at once; a job on two nodes ends with the same
//! weights; a time limit, the operator's requeue and a `scancel --signal=TERM` each cost the
//! step in flight and nothing else; a lost node ends the job, and the resubmission resumes.
//!
//! Needs root, Debian's `slurm-wlm` and `munge`, and iproute2; fails under
//! `SCENEMOTION_REQUIRE_ALL` without them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use scenemotion_e2e::{
    TINY_MODEL, assert_same_weights, final_weights, free_port, generated_splits, http_get,
    largest_difference_from_the_union, newest_checkpoint, program, root, run_ok, scenemotion_bin, workspace_root,
};

/// The clusters share this machine's two cores: one job at a time keeps the timings honest.
static ONE_CLUSTER_AT_A_TIME: Mutex<()> = Mutex::new(());

/// A Slurm cluster of `nodes` hosts, stopped and removed when dropped (also when a test fails).
struct Cluster {
    dir: tempfile::TempDir,
    nodes: Vec<String>,
}

fn harness() -> PathBuf {
    workspace_root().join("tests/slurm/cluster.sh")
}

impl Cluster {
    fn start(test: &str, nodes: usize) -> Option<Cluster> {
        if !root(test, "network namespaces, munged and slurmd")
            || ["sbatch", "scontrol", "sinfo", "slurmctld", "slurmd"]
                .iter()
                .any(|p| program(test, p, "slurm-wlm (apt-get install slurm-wlm)").is_none())
            || program(test, "munged", "munge (apt-get install munge)").is_none()
            || program(test, "ip", "iproute2").is_none()
        {
            return None;
        }
        let dir = tempfile::tempdir().unwrap();
        let started = Instant::now();
        let out = Command::new("bash")
            .arg(harness())
            .args(["start", dir.path().join("cluster").to_str().unwrap(), &nodes.to_string()])
            .output()
            .unwrap();
        let cluster = Cluster { dir, nodes: String::from_utf8_lossy(&out.stdout).lines().map(String::from).collect() };
        assert!(out.status.success(), "the cluster did not start:\n{}", String::from_utf8_lossy(&out.stderr));
        assert_eq!(cluster.nodes.len(), nodes, "one name a node");
        eprintln!("a Slurm of {nodes} node(s) up and idle in {:?}: {:?}", started.elapsed(), cluster.nodes);
        Some(cluster)
    }

    fn cluster_dir(&self) -> PathBuf {
        self.dir.path().join("cluster")
    }

    /// A Slurm client command of this cluster.
    fn client(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.cluster_dir().join("slurm.conf"));
        c
    }

    fn client_ok(&self, program: &str, args: &[&str]) -> String {
        let out = self.client(program).args(args).output().unwrap();
        assert!(out.status.success(), "{program} {args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Submits `script` from the repository root, as a user there would, with the job's
    /// output in the test's folder; returns the job id.
    fn sbatch(&self, script: &str, sbatch_args: &[&str], job_args: &[String], env: &[(&str, &str)]) -> u32 {
        let bin_dir = scenemotion_bin().parent().unwrap().to_owned();
        let path = format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap_or_default());
        let output = format!("--output={}/job-%j.out", self.dir.path().display());
        let out = self
            .client("sbatch")
            .current_dir(workspace_root())
            .env("PATH", path)
            .envs(env.iter().copied())
            .args(["--parsable", &output, "--gpus-per-task=0", "--cpus-per-task=1"])
            .args(sbatch_args)
            .arg(script)
            .arg("configs/smoke.toml")
            .args(job_args)
            .output()
            .unwrap();
        assert!(out.status.success(), "sbatch {script}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).trim().split(';').next().unwrap().parse().expect("a job id")
    }

    /// The job's record as `scontrol show job` gives it: field to value.
    fn job(&self, id: u32) -> HashMap<String, String> {
        let line = self.client_ok("scontrol", &["show", "job", "-o", &id.to_string()]);
        line.split_whitespace().filter_map(|f| f.split_once('=')).map(|(k, v)| (k.into(), v.into())).collect()
    }

    fn state(&self, id: u32) -> String {
        self.job(id)["JobState"].clone()
    }

    /// Waits until the job's state is one of `states`; returns it.
    fn wait_for(&self, id: u32, states: &[&str], limit: Duration) -> String {
        let started = Instant::now();
        loop {
            let state = self.state(id);
            if states.contains(&state.as_str()) {
                return state;
            }
            assert!(
                started.elapsed() < limit,
                "job {id} still {state} after {limit:?}; its output:\n{}",
                self.output(id)
            );
            std::thread::sleep(Duration::from_millis(250));
        }
    }

    /// Waits until the job's run is over for good (not requeued): its final state.
    fn wait_until_done(&self, id: u32, limit: Duration) -> String {
        self.wait_for(id, &["COMPLETED", "FAILED", "NODE_FAIL", "CANCELLED", "TIMEOUT", "OUT_OF_MEMORY"], limit)
    }

    /// The job's output file: every start of it, appended.
    fn output(&self, id: u32) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("job-{id}.out"))).unwrap_or_default()
    }

    /// Slurm's completion records of the job (jobcomp/filetxt: one line each time it ended).
    fn completions(&self, id: u32) -> Vec<HashMap<String, String>> {
        let text = std::fs::read_to_string(self.cluster_dir().join("log/jobcomp.txt")).unwrap_or_default();
        text.lines()
            .map(|l| {
                l.split_whitespace().filter_map(|f| f.split_once('=')).map(|(k, v)| (k.into(), v.into())).collect()
            })
            .filter(|r: &HashMap<String, String>| r.get("JobId").is_some_and(|j| *j == id.to_string()))
            .collect()
    }

    /// The job's completion records, one line each: state, exit code, when, where.
    fn records(&self, id: u32) -> String {
        let fields = ["JobId", "JobState", "ExitCode", "StartTime", "EndTime", "NodeList"];
        let line = |r: &HashMap<String, String>| {
            fields.iter().map(|f| format!("{f}={}", r.get(*f).map_or("", String::as_str))).collect::<Vec<_>>().join(" ")
        };
        self.completions(id).iter().map(line).collect::<Vec<_>>().join("\n  ")
    }

    fn harness(&self, command: &str, node: usize) {
        let dir = self.cluster_dir();
        let status =
            Command::new("bash").arg(harness()).args([command, dir.to_str().unwrap(), &node.to_string()]).status();
        assert!(status.unwrap().success(), "cluster.sh {command} {node}");
    }

    /// The address of node `i` (the test reaches it across the bridge).
    fn node_addr(&self, i: usize) -> String {
        let hosts = std::fs::read_to_string("/etc/hosts").unwrap();
        let line = hosts.lines().find(|l| l.split_whitespace().nth(1) == Some(self.nodes[i].as_str()));
        line.and_then(|l| l.split_whitespace().next()).expect("the node's /etc/hosts line").to_string()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash").arg(harness()).args(["stop", self.cluster_dir().to_str().unwrap()]).status();
    }
}

/// The run's overrides: the tiny model on the generated split, a schedule of `steps` steps at
/// world size 2 (4 batches an epoch), a checkpoint every 20.
fn run_overrides(out: &Path, train: &str, steps: u64) -> Vec<String> {
    assert_eq!(steps % BATCHES_PER_EPOCH, 0);
    let mut o: Vec<String> = vec![
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{train:?}]"),
        "data.batch_scenes=2".into(),
        "model.dropout=0.0".into(),
        format!("schedule.joint_epochs={}", steps / BATCHES_PER_EPOCH),
        "schedule.marginal_epochs=0".into(),
        "checkpoint.every_steps=20".into(),
        "distributed.timeout_s=10".into(),
    ];
    o.extend(TINY_MODEL.iter().map(|s| s.to_string()));
    o
}

/// The same run started by `scenemotion launch` on this machine: `trainers` trainers, a worker
/// each.
fn launched(out: &Path, train: &str, steps: u64, trainers: usize) -> PathBuf {
    let config = workspace_root().join("configs/smoke.toml");
    let mut args: Vec<String> = vec![
        "launch".into(),
        "--config".into(),
        config.display().to_string(),
        "--trainers".into(),
        trainers.to_string(),
        "--workers".into(),
        "1".into(),
        "--metrics-base-port".into(),
        free_port().to_string(),
        "--threads-per-trainer".into(),
        "1".into(),
    ];
    args.extend(run_overrides(out, train, steps));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    run_ok(&args);
    out.to_owned()
}

fn wait_for_file(path: &Path, limit: Duration) {
    let started = Instant::now();
    while !path.exists() {
        assert!(started.elapsed() < limit, "{} did not appear within {limit:?}", path.display());
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn checkpoint(out: &Path, step: u64) -> PathBuf {
    out.join(format!("checkpoints/step-{step:08}"))
}

/// Two tasks on one node, as the README hands the script to a lab.
const ONE_NODE: &str = "deploy/slurm/one-node.sbatch";
const MULTI_NODE: &str = "deploy/slurm/multi-node.sbatch";
/// 16 scenes, 2 a batch, 2 ranks.
const BATCHES_PER_EPOCH: u64 = 4;
const SHORT: u64 = 40;
const MEDIUM: u64 = 200;
/// The time-limit case needs a run that outlasts the signal's arrival (10 to 40 s into a start,
/// by Slurm's 30 s checks): the steps of a minute of work on this machine, found by a timed run
/// of `CALIBRATION` steps, and never fewer than `LONG_AT_LEAST`.
const CALIBRATION: u64 = 200;
const LONG_AT_LEAST: u64 = 700;
const LONG_SECONDS: f64 = 60.0;

#[test]
fn jobs_on_one_node_and_on_two_complete_with_the_weights_of_launch_and_a_lost_node_is_resumed() {
    let test = "jobs_on_one_node_and_on_two_complete_with_the_weights_of_launch_and_a_lost_node_is_resumed";
    let _one = ONE_CLUSTER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(cluster) = Cluster::start(test, 2) else { return };
    let work = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&work.path().join("data"), 16, 2);
    let one_worker = [("WORKERS", "1")];

    // The reference: the same world size launched on this machine.
    let reference = launched(&work.path().join("launched"), &train, SHORT, 2);
    let (_, reference) = final_weights(&reference, work.path());

    // One node, two tasks: Slurm records it COMPLETED with exit code 0, and the run's
    // checkpoint and history are there.
    let one = work.path().join("one-node");
    let started = Instant::now();
    let job = cluster.sbatch(ONE_NODE, &["--ntasks-per-node=2"], &run_overrides(&one, &train, SHORT), &one_worker);
    assert_eq!(cluster.wait_until_done(job, Duration::from_secs(120)), "COMPLETED", "{}", cluster.output(job));
    let record = cluster.job(job);
    assert_eq!((record["ExitCode"].as_str(), record["NumTasks"].as_str()), ("0:0", "2"), "{record:?}");
    let completions = cluster.completions(job);
    assert_eq!(completions.len(), 1, "one completion record: {completions:?}");
    assert_eq!(completions[0]["JobState"], "COMPLETED");
    eprintln!("one-node job {job}: COMPLETED, exit code 0:0, {:?} from submission", started.elapsed());
    eprintln!("  {}", cluster.records(job));
    assert!(checkpoint(&one, SHORT).is_dir(), "the final checkpoint");
    let events = std::fs::read_dir(one.join("events")).unwrap().count();
    assert!(events >= 1, "the TensorBoard history");
    let (_, weights) = final_weights(&one, work.path());
    assert_same_weights(&weights, &reference, "the one-node job against launch");

    // Resubmitted, the finished run exits 0 at once and says so.
    let started = Instant::now();
    let again = cluster.sbatch(ONE_NODE, &["--ntasks-per-node=2"], &run_overrides(&one, &train, SHORT), &one_worker);
    assert_eq!(cluster.wait_until_done(again, Duration::from_secs(60)), "COMPLETED");
    let output = cluster.output(again);
    assert!(output.contains("run already complete"), "{output}");
    assert!(!output.contains("requeueing"), "{output}");
    eprintln!("the finished run resubmitted as job {again}: COMPLETED in {:?}", started.elapsed());

    // Two nodes, a task each: the rendezvous from Slurm's variables alone, one rank per host,
    // and the weights of the one-node job.
    let two = work.path().join("two-nodes");
    let job = cluster.sbatch(MULTI_NODE, &["--ntasks-per-node=1"], &run_overrides(&two, &train, SHORT), &one_worker);
    assert_eq!(cluster.wait_until_done(job, Duration::from_secs(120)), "COMPLETED", "{}", cluster.output(job));
    let record = cluster.job(job);
    let ran_on = cluster.client_ok("scontrol", &["show", "hostnames", &record["NodeList"]]);
    assert_eq!(ran_on.lines().collect::<Vec<_>>(), cluster.nodes, "one task on each node");
    let output = cluster.output(job);
    assert!(output.contains("hosts=2"), "the ranks did not see two hosts:\n{output}");
    let (_, weights) = final_weights(&two, work.path());
    assert_same_weights(&weights, &reference, "the two-node job against the one-node job");
    eprintln!("two-node job {job}: COMPLETED on {}, weights equal to the one-node job's", record["NodeList"]);
    eprintln!("  {}", cluster.records(job));

    // Two nodes, two tasks each: the hierarchical all-reduce (shared memory within a node, TCP
    // between the nodes' leaders) against four trainers launched on one machine (the same
    // epochs: 20 steps at world size 4).
    let (_, launched_four) = final_weights(&launched(&work.path().join("launched-4"), &train, SHORT, 4), work.path());
    let four = work.path().join("two-by-two");
    let job = cluster.sbatch(MULTI_NODE, &["--ntasks-per-node=2"], &run_overrides(&four, &train, SHORT), &one_worker);
    assert_eq!(cluster.wait_until_done(job, Duration::from_secs(180)), "COMPLETED", "{}", cluster.output(job));
    let output = cluster.output(job);
    assert!(output.contains("Hierarchical"), "the ranks did not reduce hierarchically:\n{output}");
    let (step, weights) = final_weights(&four, work.path());
    assert_eq!(step, "step-00000020");
    // The hierarchy sums each node's pair first, one machine's shared memory all four in rank
    // order: the bits may differ, within the bound docs/distributed.md gives for summation order.
    let (worst, name) = largest_difference_from_the_union(&weights, &launched_four);
    assert!(worst <= 2e-4, "{name} differs by {worst:.2e} of its norm");
    eprintln!(
        "two-node job {job}, two tasks a node: reduced hierarchically; against 4 launched trainers, the largest difference {worst:.2e} of a tensor's norm ({name})"
    );
    eprintln!("  {}", cluster.records(job));

    // A node lost: node 1's slurmd and its task killed once the job has checkpointed. Rank 0
    // stops naming the rank it lost; Slurm marks the node down, records the job's run as
    // NODE_FAIL and, the job being requeueable, requeues it; with the host back it resumes from
    // the newest checkpoint.
    let lost = work.path().join("lost");
    let job = cluster.sbatch(MULTI_NODE, &["--ntasks-per-node=1"], &run_overrides(&lost, &train, MEDIUM), &one_worker);
    wait_for_file(&checkpoint(&lost, 40), Duration::from_secs(120));
    cluster.harness("kill-node", 1);
    let killed = Instant::now();
    let started = Instant::now();
    while cluster.completions(job).is_empty() {
        assert!(started.elapsed() < Duration::from_secs(120), "no record of the run's end:\n{}", cluster.output(job));
        std::thread::sleep(Duration::from_millis(250));
    }
    let recorded_after = killed.elapsed();
    assert_eq!(cluster.completions(job)[0]["JobState"], "NODE_FAIL", "{:?}", cluster.completions(job));
    let output = cluster.output(job);
    let error = output.lines().find(|l| l.starts_with("error") && l.contains("rank 1"));
    let error = error.unwrap_or_else(|| panic!("rank 0 did not stop naming the rank it lost:\n{output}"));
    assert_eq!(cluster.wait_for(job, &["PENDING"], Duration::from_secs(60)), "PENDING", "requeued by Slurm");
    eprintln!(
        "node 1 killed: rank 0 stopped with `{error}`; Slurm recorded NODE_FAIL after {recorded_after:?} and requeued job {job}"
    );

    let resumed_from = newest_checkpoint(&lost).unwrap();
    cluster.harness("revive-node", 1);
    let revived = Instant::now();
    assert_eq!(cluster.wait_until_done(job, Duration::from_secs(180)), "COMPLETED", "{}", cluster.output(job));
    let output = cluster.output(job);
    for part in [format!("job {job}: start 2"), format!("resuming from {}", resumed_from.display())] {
        assert!(output.contains(&part), "the output lacks `{part}`:\n{output}");
    }
    assert!(checkpoint(&lost, MEDIUM).is_dir());
    eprintln!(
        "node 1 back: job {job} resumed from {} and COMPLETED {:?} later",
        resumed_from.display(),
        revived.elapsed()
    );
    eprintln!("  {}", cluster.records(job));
}

#[test]
fn a_time_limit_a_requeue_and_a_preemption_each_cost_only_the_step_in_flight() {
    let test = "a_time_limit_a_requeue_and_a_preemption_each_cost_only_the_step_in_flight";
    let _one = ONE_CLUSTER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(cluster) = Cluster::start(test, 1) else { return };
    let work = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&work.path().join("data"), 16, 2);
    let targets = work.path().join("targets");
    let env = [("WORKERS", "1"), ("SCENEMOTION_TARGETS_DIR", targets.to_str().unwrap())];

    let started = Instant::now();
    launched(&work.path().join("calibration"), &train, CALIBRATION, 2);
    let per_second = CALIBRATION as f64 / started.elapsed().as_secs_f64();
    let long = ((LONG_SECONDS * per_second) as u64).div_ceil(BATCHES_PER_EPOCH) * BATCHES_PER_EPOCH;
    let long = long.max(LONG_AT_LEAST);
    let started = Instant::now();
    let reference = launched(&work.path().join("launched"), &train, long, 2);
    eprintln!(
        "the undisturbed run ({long} steps, launched; {per_second:.1} steps/s with start-up in the calibration): {:?}",
        started.elapsed()
    );
    let (_, reference) = final_weights(&reference, work.path());

    // A time limit of a minute, the signal 20 s before it (Slurm sends it up to a minute early,
    // at the first of its 30 s checks that finds the job within lead + 30 s of its limit):
    // the trainers save the step in flight, the job requeues itself and resumes.
    let limited = work.path().join("time-limit");
    let started = Instant::now();
    let job = cluster.sbatch(
        ONE_NODE,
        &["--ntasks-per-node=2", "--time=1", "--signal=USR1@20"],
        &run_overrides(&limited, &train, long),
        &env,
    );
    assert_eq!(cluster.wait_until_done(job, Duration::from_secs(400)), "COMPLETED", "{}", cluster.output(job));
    let output = cluster.output(job);
    let restarts: u32 = cluster.job(job)["Restarts"].parse().unwrap();
    assert!(restarts >= 1, "the job was not requeued:\n{output}");
    for part in [
        format!("job {job}: start 1"),
        "stopped on request (SIGUSR1)".into(),
        format!("requeueing job {job}"),
        format!("job {job}: start 2"),
        "resuming from".into(),
    ] {
        assert!(output.contains(&part), "the output lacks `{part}`:\n{output}");
    }
    let (_, weights) = final_weights(&limited, work.path());
    assert_same_weights(&weights, &reference, "the time-limited job against the undisturbed run");
    eprintln!(
        "time-limited job {job}: {restarts} requeue(s), COMPLETED {:?} after submission; {}",
        started.elapsed(),
        signal_to_checkpoint(&output)
    );
    eprintln!("  {}", cluster.records(job));

    // The operator: `scontrol requeue` once the job has checkpointed, then
    // `scancel --signal=TERM` in its second start.
    let preempted = work.path().join("preempted");
    let started = Instant::now();
    let job = cluster.sbatch(ONE_NODE, &["--ntasks-per-node=2"], &run_overrides(&preempted, &train, long), &env);
    wait_for_file(&checkpoint(&preempted, 20), Duration::from_secs(120));

    // Meanwhile, a running task answers a scrape on its local rank's port, and its targets
    // file lists it and its worker under the node's name.
    let node = cluster.node_addr(0);
    for (local, port) in [(0, 19100), (1, 19101), (0, 19200), (1, 19201)] {
        let (status, body) = http_get(&format!("{node}:{port}"), "/metrics").unwrap();
        assert!(status.contains("200") && body.contains("scenemotion_"), "local rank {local}, port {port}: {status}");
    }
    let listed = std::fs::read_to_string(targets.join(format!("scenemotion-{job}-rank1.json"))).unwrap();
    let listed: serde_json::Value = serde_json::from_str(&listed).unwrap();
    assert_eq!(listed[0]["targets"][0], format!("{}:19101", cluster.nodes[0]));
    assert_eq!(listed[1]["targets"][0], format!("{}:19201", cluster.nodes[0]));

    cluster.client_ok("scontrol", &["requeue", &job.to_string()]);
    let requeued = Instant::now();
    cluster.wait_for(job, &["PENDING"], Duration::from_secs(60));
    let requeue_left = requeued.elapsed();
    cluster.wait_for(job, &["RUNNING"], Duration::from_secs(120));
    let back_after = requeued.elapsed();
    eprintln!("`scontrol requeue {job}`: pending after {requeue_left:?}, running again after {back_after:?}");
    let resumed_at = newest_checkpoint(&preempted).unwrap();
    wait_for_file(&checkpoint(&preempted, step_of(&resumed_at) / 20 * 20 + 40), Duration::from_secs(120));
    cluster.client_ok("scancel", &["--signal=TERM", &job.to_string()]);
    let terminated = Instant::now();
    cluster.wait_for(job, &["PENDING"], Duration::from_secs(60));
    eprintln!("`scancel --signal=TERM {job}`: requeued by its batch script after {:?}", terminated.elapsed());
    assert_eq!(cluster.wait_until_done(job, Duration::from_secs(300)), "COMPLETED", "{}", cluster.output(job));
    let output = cluster.output(job);
    assert_eq!(cluster.job(job)["Restarts"], "2", "{output}");
    let stops = output.matches("stopped on request (SIGTERM) at step").count();
    assert_eq!(stops, 4, "both stops, both ranks' trainers:\n{output}");
    assert!(output.contains(&format!("job {job}: start 3")), "{output}");
    let (_, weights) = final_weights(&preempted, work.path());
    assert_same_weights(&weights, &reference, "the requeued and preempted job against the undisturbed run");
    eprintln!("requeued and preempted job {job}: COMPLETED {:?} after submission", started.elapsed());
    eprintln!("  {}", cluster.records(job));
    assert!(std::fs::read_dir(&targets).unwrap().next().is_none(), "the tasks removed their targets files");
}

fn step_of(checkpoint: &Path) -> u64 {
    checkpoint.file_name().unwrap().to_string_lossy()["step-".len()..].parse().unwrap()
}

/// From a job's output, the first stop's line: at which step, with which checkpoint.
fn signal_to_checkpoint(output: &str) -> String {
    output.lines().find(|l| l.starts_with("stopped on request (")).unwrap_or("no stop line").to_string()
}
