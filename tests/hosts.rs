//! A job on two hosts: two network namespaces of this machine joined by a veth pair, each
//! with its own host name, running two Slurm tasks (`deploy/slurm/task.sh`: a worker, then a
//! trainer) each. The ranks reduce hierarchically (shared memory within a host, TCP between
//! the hosts' leaders); the job makes the update of one process on the union of the batches;
//! a stranger without the token is refused; when one host's trainer is killed, or the link
//! between the hosts is cut in the middle of the job, the other ranks stop within
//! `distributed.timeout_s` naming the rank they lost, and the relaunched job (the link mended)
//! resumes from the last checkpoint.
//!
//! Needs root and `ip` (iproute2) and `unshare` (util-linux); skips without them.

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use scenemotion_e2e::{
    TINY_MODEL, generated_splits, largest_difference_from_the_union, newest_checkpoint, program, read_safetensors,
    root, run_ok, scenemotion_bin, skip, workspace_root,
};

/// Two test hosts on a network of their own.
struct Hosts {
    names: [String; 2],
    addrs: [&'static str; 2],
    /// Host 0's end of the veth pair.
    link: String,
}

const HOST_NAMES: [&str; 2] = ["smhost-a", "smhost-b"];

fn ip(args: &[&str]) -> bool {
    Command::new("ip").args(args).status().is_ok_and(|s| s.success())
}

impl Hosts {
    fn create(test: &str) -> Option<Hosts> {
        if !root(test, "network namespaces")
            || program(test, "unshare", "util-linux").is_none()
            || program(test, "ip", "iproute2").is_none()
        {
            return None;
        }
        let tag = std::process::id() % 100_000;
        let names = [format!("sma{tag}"), format!("smb{tag}")];
        let (va, vb) = (format!("va{tag}"), format!("vb{tag}"));
        let addrs = ["10.221.7.1", "10.221.7.2"];
        let hosts = Hosts { names, addrs, link: va.clone() };
        let ok = ip(&["netns", "add", &hosts.names[0]])
            && ip(&["netns", "add", &hosts.names[1]])
            && ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb])
            && ip(&["link", "set", &va, "netns", &hosts.names[0]])
            && ip(&["link", "set", &vb, "netns", &hosts.names[1]])
            && ip(&["-n", &hosts.names[0], "addr", "add", "10.221.7.1/24", "dev", &va])
            && ip(&["-n", &hosts.names[1], "addr", "add", "10.221.7.2/24", "dev", &vb])
            && [(&hosts.names[0], &va), (&hosts.names[1], &vb)].iter().all(|(ns, dev)| {
                ip(&["-n", ns, "link", "set", dev, "up"]) && ip(&["-n", ns, "link", "set", "lo", "up"])
            });
        if !ok {
            skip(test, "the test hosts' network namespaces could not be made", "run as root with iproute2's `ip`");
            return None;
        }
        Some(hosts)
    }

    /// Cuts the link between the hosts (packets are dropped; no process notices) or mends it.
    fn set_link(&self, up: bool) {
        let state = if up { "up" } else { "down" };
        assert!(ip(&["-n", &self.names[0], "link", "set", &self.link, state]), "setting the link {state}");
    }

    /// A command that runs on host `h`: in its network namespace, under its host name.
    fn command(&self, h: usize, program: &Path, args: &[String]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[h], "unshare", "--uts", "--", "sh", "-c"])
            .arg(format!("hostname {} && exec \"$0\" \"$@\"", HOST_NAMES[h]))
            .arg(program)
            .args(args);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace removes its end of the veth pair, and with it the other.
        for ns in &self.names {
            ip(&["netns", "del", ns]);
        }
    }
}

/// One Slurm task (rank `rank`, the `local`-th on host `h`) through the deploy script, in its own
/// process group so that its worker goes with it.
fn task(hosts: &Hosts, h: usize, rank: usize, local: usize, port: u16, token: &str, overrides: &[String]) -> Child {
    let script = workspace_root().join("deploy/slurm/task.sh");
    let mut args = vec![workspace_root().join("configs/smoke.toml").display().to_string(), "1".into()];
    args.extend(overrides.iter().cloned());
    let bin_dir = scenemotion_bin().parent().unwrap().to_owned();
    let path = format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap_or_default());
    hosts
        .command(h, Path::new("bash"), &std::iter::once(script.display().to_string()).chain(args).collect::<Vec<_>>())
        .env("PATH", path)
        .env("JOB_NAME", format!("hosts{}", std::process::id()))
        .env("SLURM_PROCID", rank.to_string())
        .env("SLURM_NTASKS", "4")
        .env("SLURM_LOCALID", local.to_string())
        .env("SLURM_CPUS_PER_TASK", "1")
        .env("SLURM_JOB_NODELIST", format!("{},{}", HOST_NAMES[0], HOST_NAMES[1]))
        .env("MASTER_ADDR", hosts.addrs[0])
        .env("MASTER_PORT", port.to_string())
        .env("SCENEMOTION_JOB_TOKEN", token)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0)
        .spawn()
        .expect("a task starts")
}

/// Ranks 0 and 1 on host 0, ranks 2 and 3 on host 1.
fn host_of(rank: usize) -> (usize, usize) {
    (rank / 2, rank % 2)
}

/// Kills a task: its trainer and its worker.
fn stop(child: &mut Child) {
    // SAFETY: signalling the child's own process group.
    unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
    let _ = child.wait();
}

/// Waits for a task's trainer, then ends its worker (which holds the output pipes too).
fn finished(mut child: Child) -> Output {
    use std::io::Read;
    let read = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            let _ = pipe.read_to_end(&mut bytes);
            bytes
        })
    };
    let stdout = read(Box::new(child.stdout.take().unwrap()));
    let stderr = read(Box::new(child.stderr.take().unwrap()));
    let status = child.wait().unwrap();
    // SAFETY: signalling the child's own process group.
    unsafe { libc::kill(-(child.id() as i32), libc::SIGKILL) };
    Output { status, stdout: stdout.join().unwrap(), stderr: stderr.join().unwrap() }
}

fn overrides(out: &Path, train: &str, extra: &[&str]) -> Vec<String> {
    let mut o: Vec<String> = vec![
        format!("run.out={:?}", out.display().to_string()),
        format!("data.train=[{train:?}]"),
        "data.batch_scenes=2".into(),
        "model.dropout=0.0".into(),
        "schedule.joint_epochs=1".into(),
        "schedule.marginal_epochs=1".into(),
        "distributed.hash_every_steps=1".into(),
        "distributed.bucket_mb=0.1".into(),
        "distributed.timeout_s=10".into(),
        "distributed.join_timeout_s=60".into(),
    ];
    o.extend(TINY_MODEL.iter().chain(extra).map(|s| s.to_string()));
    o
}

fn free_port() -> u16 {
    // The store listens in host 0's namespace, where nothing else runs.
    20_000 + (std::process::id() % 20_000) as u16
}

/// The four tasks of a 30-epoch job checkpointing every 2 steps, once it has written step 6.
fn start_long_job(hosts: &Hosts, out: &Path, train: &str, port: u16, token: &str) -> Vec<Child> {
    let o = overrides(out, train, &["schedule.joint_epochs=30", "checkpoint.every_steps=2"]);
    let tasks = (0..4).map(|r| task(hosts, r / 2, r, r % 2, port, token, &o)).collect();
    let started = Instant::now();
    while !out.join("checkpoints/step-00000006").exists() {
        assert!(started.elapsed() < Duration::from_secs(180), "the job made no progress");
        std::thread::sleep(Duration::from_millis(50));
    }
    tasks
}

/// Relaunches the job of `out`: it must resume from its newest checkpoint and train 2 more
/// steps. Returns that checkpoint and the step it resumed at.
fn relaunch(hosts: &Hosts, out: &Path, train: &str, port: u16, token: &str) -> (std::path::PathBuf, u64) {
    let resumed_from = newest_checkpoint(out).unwrap();
    let step: u64 = resumed_from.file_name().unwrap().to_string_lossy()["step-".len()..].parse().unwrap();
    let o = overrides(
        out,
        train,
        &["schedule.joint_epochs=30", "checkpoint.every_steps=2", &format!("schedule.max_steps={}", step + 2)],
    );
    let tasks: Vec<Child> = (0..4).map(|r| task(hosts, r / 2, r, r % 2, port, token, &o)).collect();
    let outputs: Vec<Output> = tasks.into_iter().map(finished).collect();
    for (rank, out) in outputs.iter().enumerate() {
        assert!(out.status.success(), "relaunched rank {rank} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    }
    let rank0 = String::from_utf8_lossy(&outputs[0].stderr);
    assert!(rank0.contains(&format!("resuming from {}", resumed_from.display())), "{rank0}");
    assert!(out.join(format!("checkpoints/step-{:08}", step + 2)).exists(), "the relaunched job trained on");
    (resumed_from, step)
}

#[test]
fn a_job_on_two_hosts_reduces_hierarchically_survives_a_dead_host_and_resumes() {
    let Some(hosts) = Hosts::create("a_job_on_two_hosts_reduces_hierarchically_survives_a_dead_host_and_resumes")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let token = "two-hosts-token";

    // The job: host 0's tasks first, then a stranger from host 1 while the store still waits.
    let job = dir.path().join("job");
    let o = overrides(&job, &train, &[]);
    let port = free_port();
    let mut tasks: Vec<Option<Child>> = (0..4).map(|_| None).collect();
    for rank in [0, 1] {
        let (h, l) = host_of(rank);
        tasks[rank] = Some(task(&hosts, h, rank, l, port, token, &o));
    }
    let stranger = {
        let mut args = vec![
            "train".to_string(),
            "--config".into(),
            workspace_root().join("configs/smoke.toml").display().to_string(),
        ];
        args.extend(o.iter().cloned());
        args.push("metrics.addr=\"\"".into());
        args.push(format!("run.out={:?}", dir.path().join("stranger").display().to_string()));
        hosts
            .command(1, &scenemotion_bin(), &args)
            .env("RANK", "3")
            .env("WORLD_SIZE", "4")
            .env("MASTER_ADDR", hosts.addrs[0])
            .env("MASTER_PORT", port.to_string())
            .env("SCENEMOTION_JOB_TOKEN", "not-the-token")
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let refused = String::from_utf8_lossy(&stranger.stderr);
    assert!(!stranger.status.success() && refused.contains("refused"), "the stranger got in:\n{refused}");
    for rank in [2, 3] {
        let (h, l) = host_of(rank);
        tasks[rank] = Some(task(&hosts, h, rank, l, port, token, &o));
    }
    let outputs: Vec<Output> = tasks.into_iter().map(|t| finished(t.unwrap())).collect();
    for (rank, out) in outputs.iter().enumerate() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "rank {rank} failed:\n{stderr}");
        assert!(stderr.contains("Hierarchical"), "rank {rank} did not reduce hierarchically:\n{stderr}");
    }
    let rank0 = String::from_utf8_lossy(&outputs[0].stderr);
    assert!(rank0.contains("refused a connection without the job's token"), "{rank0}");

    // One process on the union of the four ranks' batches.
    let single = dir.path().join("single");
    let mut args =
        vec!["train".to_string(), "--config".into(), workspace_root().join("configs/smoke.toml").display().to_string()];
    args.extend(overrides(&single, &train, &["data.batch_scenes=8", "metrics.addr=\"\""]));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    run_ok(&args);
    let (a, b) = (newest_checkpoint(&job).unwrap(), newest_checkpoint(&single).unwrap());
    assert_eq!(a.file_name(), b.file_name(), "both took the same number of steps");
    let export = |c: &Path, name: &str| {
        let out = dir.path().join(name);
        run_ok(&["model", "export", "--checkpoint", c.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        read_safetensors(&out)
    };
    let (x, y) = (export(&a, "job.safetensors"), export(&b, "single.safetensors"));
    let (worst, name) = largest_difference_from_the_union(&x, &y);
    assert!(worst <= 2e-4, "{name} differs by {worst:.2e} of its norm");
    eprintln!(
        "two hosts, four ranks against one process on the union: largest difference {worst:.2e} of a tensor's norm ({name})"
    );

    // A longer job; host 1's leader dies after a few checkpoints.
    let long = dir.path().join("long");
    let port = port + 1;
    let mut tasks = start_long_job(&hosts, &long, &train, port, token);
    let mut victim = tasks.remove(2);
    stop(&mut victim);
    let killed = Instant::now();
    for (rank, t) in [0, 1, 3].into_iter().zip(tasks) {
        let out = finished(t);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "rank {rank} went on without rank 2");
        assert!(stderr.contains("rank 2"), "rank {rank}'s error does not name rank 2:\n{stderr}");
    }
    assert!(killed.elapsed() < Duration::from_secs(10 + 5), "the others took {:?} to stop", killed.elapsed());
    eprintln!("the other ranks stopped {:?} after rank 2 was killed", killed.elapsed());

    // Relaunched, the job resumes from its newest checkpoint and goes on.
    let (resumed_from, step) = relaunch(&hosts, &long, &train, port + 1, token);
    eprintln!("relaunched from {} and trained to step {}", resumed_from.display(), step + 2);

    // The link between the hosts is cut in the middle of a job: every rank stops within the
    // time limit, naming the rank across the cut; mended, the relaunch resumes.
    let cut = dir.path().join("cut");
    let port = port + 2;
    let tasks = start_long_job(&hosts, &cut, &train, port, token);
    hosts.set_link(false);
    let cut_at = Instant::now();
    let mut stopped_after = Duration::ZERO;
    for (rank, t) in tasks.into_iter().enumerate() {
        let out = finished(t);
        stopped_after = stopped_after.max(cut_at.elapsed());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "rank {rank} went on across a cut link");
        // The hosts' leaders (ranks 0 and 2) hold the link: each names the other. The others
        // wait on their own leader and may name it, having hit the same time limit.
        if rank % 2 == 0 {
            let across = if rank == 0 { "rank 2" } else { "rank 0" };
            assert!(stderr.contains(across), "rank {rank}'s error does not name {across}:\n{stderr}");
            eprintln!(
                "rank {rank}: {}",
                stderr.lines().filter(|l| l.starts_with("error")).collect::<Vec<_>>().join(" ")
            );
        }
    }
    assert!(stopped_after < Duration::from_secs(10 + 10), "the ranks took {stopped_after:?} to stop");
    eprintln!("every rank stopped {stopped_after:?} after the link was cut");
    hosts.set_link(true);
    let (resumed_from, step) = relaunch(&hosts, &cut, &train, port + 1, token);
    eprintln!("mended, the job resumed from {} and trained to step {}", resumed_from.display(), step + 2);
}
