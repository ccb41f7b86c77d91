//! `scenemotion launch` supervising a job on this machine: a dead worker is restarted where
//! its trainer needs it, a dead or frozen trainer restarts the job from its checkpoint, a stop
//! request (Ctrl-C, SIGTERM) saves the step the trainers are on and stops everything, and a
//! real Prometheus server scrapes both trainers through the launcher's service discovery.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use scenemotion_e2e::{
    TINY_MODEL, assert_same_weights, final_weights, free_port, generated_splits, program, scenemotion_bin,
    workspace_root,
};

static JOBS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

struct Launch {
    child: Child,
    lines: mpsc::Receiver<String>,
    log: Vec<String>,
}

fn launch(out: &Path, train: &str, trainers: usize, workers: usize, extra: &[&str]) -> Launch {
    let mut args: Vec<String> = vec![
        "launch".into(),
        "--config".into(),
        workspace_root().join("configs/smoke.toml").display().to_string(),
        "--trainers".into(),
        trainers.to_string(),
        "--workers".into(),
        workers.to_string(),
        "--metrics-base-port".into(),
        free_port().to_string(),
        "--threads-per-trainer".into(),
        "1".into(),
        format!("run.out={:?}", out.display().to_string()),
        // A job name of its own: iceoryx2 services are named after the job.
        format!(
            "run.job=\"launch-e2e-{}-{}\"",
            std::process::id(),
            JOBS.fetch_add(1, std::sync::atomic::Ordering::SeqCst)
        ),
        format!("data.train=[{train:?}]"),
        "data.batch_scenes=2".into(),
        "checkpoint.every_steps=2".into(),
        "checkpoint.keep_last=2".into(),
        "distributed.bind_host=\"127.0.0.1\"".into(),
        // Every wait of the job ends well inside the tests' own waits, so that a hang shows in
        // the log as the wait that timed out (and a restart), not as a silent test timeout.
        "distributed.timeout_s=10".into(),
        "distributed.join_timeout_s=30".into(),
        "data.stall_timeout_s=20".into(),
    ];
    args.extend(TINY_MODEL.iter().chain(extra).map(|s| s.to_string()));
    let mut child = Command::new(scenemotion_bin())
        .args(&args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("launch starts");
    let (tx, lines) = mpsc::channel();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    Launch { child, lines, log: Vec::new() }
}

impl Launch {
    /// Reads log lines until one contains `needle`; returns it.
    fn wait_for(&mut self, needle: &str, within: Duration) -> String {
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => {
                    self.log.push(line.clone());
                    if line.contains(needle) {
                        return line;
                    }
                }
                Err(_) => panic!("no `{needle}` in the launcher's log:\n{}", self.log.join("\n")),
            }
        }
    }

    fn pid_of(&mut self, role: &str) -> i32 {
        let line = self.wait_for(&format!("started {role} pid="), Duration::from_secs(60));
        line.split("pid=").nth(1).and_then(|s| s.split_whitespace().next()).unwrap().parse().unwrap()
    }

    /// Waits until `path` exists, keeping the launcher's log to show if it never does.
    fn wait_for_file(&mut self, path: &Path, within: Duration) {
        let deadline = Instant::now() + within;
        while !path.exists() {
            while let Ok(line) = self.lines.try_recv() {
                self.log.push(line);
            }
            assert!(
                Instant::now() < deadline,
                "{} did not appear; the launcher's log:\n{}",
                path.display(),
                self.log.join("\n")
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Waits for the launcher to exit; returns success and the whole log.
    fn finish(self, within: Duration) -> (bool, String) {
        let (code, log) = self.finish_with_code(within);
        (code == Some(0), log)
    }

    /// Waits for the launcher to exit; returns its exit code and the whole log.
    fn finish_with_code(mut self, within: Duration) -> (Option<i32>, String) {
        let deadline = Instant::now() + within;
        loop {
            while let Ok(line) = self.lines.try_recv() {
                self.log.push(line);
            }
            if let Some(status) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(200));
                while let Ok(line) = self.lines.try_recv() {
                    self.log.push(line);
                }
                return (status.code(), self.log.join("\n"));
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("the launcher did not finish:\n{}", self.log.join("\n"));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

fn kill(pid: i32, signal: &str) {
    let status = Command::new("kill").args([signal, &pid.to_string()]).status().unwrap();
    assert!(status.success(), "kill {signal} {pid}");
}

fn alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| !s.contains(") Z "))
}

#[test]
fn a_taken_or_impossible_metrics_port_stops_the_launch_before_anything_starts() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 4, 2);
    let out = dir.path().join("run");
    let try_launch = |base: u16| {
        let output = Command::new(scenemotion_bin())
            .args(["launch", "--config"])
            .arg(workspace_root().join("configs/smoke.toml"))
            .args(["--trainers", "2", "--workers", "1", "--metrics-base-port", &base.to_string()])
            .arg(format!("run.out={:?}", out.display().to_string()))
            .arg(format!("data.train=[{train:?}]"))
            .output()
            .expect("launch runs");
        (output.status, String::from_utf8_lossy(&output.stderr).into_owned())
    };
    // Trainer 1's port (base + 1) is held here, as by another job.
    let base = free_port();
    let holder = std::net::TcpListener::bind(("127.0.0.1", base + 1));
    let (status, log) = try_launch(base);
    assert!(!status.success(), "{log}");
    let last = base + 3;
    let expected = format!("metrics port {} of trainer 1 is not free on 127.0.0.1", base + 1);
    assert!(log.contains(&expected) && log.contains(&format!("ports {base}-{last}")), "{log}");
    assert!(!log.contains("started trainer") && !out.exists(), "nothing starts, nothing is written: {log}");
    drop(holder);
    // 2 trainers with a worker each need 4 ports: from 65533 they would run past 65535.
    let (status, log) = try_launch(65533);
    assert!(!status.success(), "{log}");
    assert!(log.contains("need ports 65533-65536, past 65535"), "{log}");
}

#[test]
fn a_dead_worker_is_restarted_where_its_trainer_needs_it() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 24, 2);
    let out = dir.path().join("run");
    let mut job = launch(&out, &train, 1, 2, &["schedule.joint_epochs=3", "schedule.marginal_epochs=1"]);
    let worker = job.pid_of("worker 0.1");
    job.wait_for_file(&out.join("checkpoints/step-00000004"), Duration::from_secs(120));
    kill(worker, "-KILL");
    // 4 epochs of 12 batches; the trainer errs on any lost or repeated batch.
    let (ok, log) = job.finish(Duration::from_secs(300));
    assert!(ok, "{log}");
    assert!(log.contains("worker 0.1 died") && log.contains("restarting it at its trainer's position"), "{log}");
    assert!(log.contains("trainer 0 finished"), "{log}");
    assert!(out.join("checkpoints/step-00000048/model.bpk").is_file(), "all 48 steps: {log}");
}

#[test]
fn a_dead_trainer_restarts_the_job_from_its_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let out = dir.path().join("run");
    let mut job = launch(&out, &train, 2, 1, &["schedule.joint_epochs=3", "schedule.marginal_epochs=1"]);
    let trainer = job.pid_of("trainer 1");
    job.wait_for_file(&out.join("checkpoints/step-00000004"), Duration::from_secs(120));
    kill(trainer, "-KILL");
    let (ok, log) = job.finish(Duration::from_secs(300));
    assert!(ok, "{log}");
    assert!(log.contains("trainer 1 died") && log.contains("restarting the job from its last checkpoint"), "{log}");
    assert!(log.contains("resuming from"), "{log}");
    // 16 scenes over 2 ranks in batches of 2: 4 steps an epoch, 16 in all.
    assert!(out.join("checkpoints/step-00000016/model.bpk").is_file(), "{log}");
}

#[test]
fn ctrl_c_stops_the_launcher_and_every_process_it_started() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let out = dir.path().join("run");
    let mut job = launch(&out, &train, 2, 1, &["schedule.joint_epochs=200"]);
    let pids: Vec<i32> = ["trainer 0", "worker 0.0", "trainer 1", "worker 1.0"].iter().map(|r| job.pid_of(r)).collect();
    job.wait_for_file(&out.join("checkpoints/step-00000002"), Duration::from_secs(120));
    kill(job.child.id() as i32, "-INT");
    let started = Instant::now();
    let (ok, log) = job.finish(Duration::from_secs(30));
    assert!(!ok, "an interrupted job does not report success");
    assert!(started.elapsed() < Duration::from_secs(20), "{log}");
    for pid in pids {
        assert!(!alive(pid), "process {pid} outlived the launcher");
    }
}

#[test]
fn prometheus_scrapes_both_trainers_of_a_launched_job() {
    let Some(prometheus) = program("prometheus_scrapes_both_trainers_of_a_launched_job", "prometheus", "prometheus")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let out = dir.path().join("run");
    let mut job = launch(&out, &train, 2, 1, &["schedule.joint_epochs=200"]);
    job.wait_for("launching job", Duration::from_secs(30));
    let (mut server, addr) = start_prometheus(&prometheus, dir.path(), &out);
    let deadline = Instant::now() + Duration::from_secs(90);
    let ranks = loop {
        let ranks: Vec<String> = promql(&addr, "scenemotion_train_loss")
            .unwrap_or_default()
            .iter()
            .filter_map(|m| m["rank"].as_str().map(str::to_string))
            .collect();
        if ranks.len() >= 2 || Instant::now() > deadline {
            break ranks;
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    let _ = server.kill();
    let _ = server.wait();
    kill(job.child.id() as i32, "-INT");
    let _ = job.finish(Duration::from_secs(30));
    let mut ranks = ranks;
    ranks.sort();
    assert_eq!(ranks, vec!["0", "1"], "Prometheus should hold the loss series of both ranks");
}

#[test]
fn workers_and_trainers_killed_at_random_moments_lose_and_repeat_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let extra = ["schedule.joint_epochs=12", "schedule.marginal_epochs=4", "--max-restarts", "8"];

    let calm = dir.path().join("calm");
    let (ok, log) = launch(&calm, &train, 2, 1, &extra).finish(Duration::from_secs(300));
    assert!(ok, "{log}");
    let (calm_step, calm_weights) = final_weights(&calm, dir.path());

    // The same job, with a worker or a trainer SIGKILLed every 0.2 to 1.0 s, four times.
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64;
    eprintln!("kill schedule seed {seed}");
    let mut rng = seed | 1;
    let mut next = move |n: u64| {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng % n
    };
    let stormy = dir.path().join("stormy");
    let mut job = launch(&stormy, &train, 2, 1, &extra);
    let mut pids: std::collections::BTreeMap<String, i32> = std::collections::BTreeMap::new();
    let mut kills = Vec::new();
    while kills.len() < 4 {
        let wait = Duration::from_millis(200 + next(800));
        let until = Instant::now() + wait;
        while Instant::now() < until {
            while let Ok(line) = job.lines.try_recv() {
                if let Some(rest) = line.split("started ").nth(1)
                    && let Some((role, pid)) = rest.split_once(" pid=")
                {
                    let pid = pid.split_whitespace().next().unwrap().parse().unwrap();
                    pids.insert(role.to_owned(), pid);
                }
                job.log.push(line);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if job.child.try_wait().unwrap().is_some() {
            break;
        }
        let living: Vec<(&String, &i32)> = pids.iter().filter(|(_, pid)| alive(**pid)).collect();
        if living.is_empty() {
            continue;
        }
        let (role, pid) = living[next(living.len() as u64) as usize];
        kill(*pid, "-KILL");
        kills.push(role.clone());
    }
    let (ok, log) = job.finish(Duration::from_secs(600));
    assert!(ok, "killed {kills:?}:\n{log}");
    assert!(kills.len() >= 2, "the job ended before it could be disturbed: killed {kills:?}");
    if kills.iter().any(|k| k.starts_with("trainer")) {
        assert!(log.contains("restarting the job from its last checkpoint"), "{log}");
    }
    if kills.iter().any(|k| k.starts_with("worker")) {
        assert!(log.contains("died"), "{log}");
    }

    // Checkpoints, resumes and re-sent batches changed nothing: the same weights, bit for bit.
    let (stormy_step, stormy_weights) = final_weights(&stormy, dir.path());
    assert_eq!(calm_step, stormy_step, "killed {kills:?}");
    assert_same_weights(&calm_weights, &stormy_weights, &format!("after the kills {kills:?}"));
    eprintln!("killed {kills:?}; final weights identical to the undisturbed run's at {calm_step}");
}

#[test]
fn a_job_stopped_by_sigterm_saves_its_step_and_resumes_to_an_undisturbed_jobs_weights() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    // 4 steps an epoch over 2 ranks, 40 in all; no periodic checkpoint.
    let extra = ["schedule.joint_epochs=8", "schedule.marginal_epochs=2", "checkpoint.every_steps=1000"];
    let calm = dir.path().join("calm");
    let (ok, log) = launch(&calm, &train, 2, 1, &extra).finish(Duration::from_secs(300));
    assert!(ok, "{log}");
    let (calm_step, calm_weights) = final_weights(&calm, dir.path());
    assert_eq!(calm_step, "step-00000040");

    let stopped = dir.path().join("stopped");
    let mut job = launch(&stopped, &train, 2, 1, &extra);
    let workers = [job.pid_of("worker 0.0"), job.pid_of("worker 1.0")];
    job.wait_for("training on", Duration::from_secs(60));
    std::thread::sleep(Duration::from_millis(1500));
    kill(job.child.id() as i32, "-TERM");
    let asked = Instant::now();
    let (code, log) = job.finish_with_code(Duration::from_secs(120));
    eprintln!("SIGTERM to the launcher's exit: {} ms", asked.elapsed().as_millis());
    assert_eq!(code, Some(75), "stopped, resumable:\n{log}");
    assert!(log.contains("stop requested (SIGTERM)") && log.contains("job stopped on request"), "{log}");
    assert!(log.contains("stopped on request while") || log.contains("stopped on request (SIGTERM)"), "{log}");
    for pid in workers {
        assert!(!alive(pid), "worker {pid} outlived the launcher");
    }
    let newest = scenemotion_e2e::newest_checkpoint(&stopped).expect("the stopped step's checkpoint");
    let name = newest.file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.as_str() > "step-00000000" && name.as_str() < "step-00000040", "{name}:\n{log}");

    let (ok, log) = launch(&stopped, &train, 2, 1, &extra).finish(Duration::from_secs(300));
    assert!(ok, "{log}");
    assert!(log.contains("resuming from"), "{log}");
    let (step, weights) = final_weights(&stopped, dir.path());
    assert_eq!(step, calm_step);
    assert_same_weights(&calm_weights, &weights, &format!("after the stop at {name}"));
    eprintln!("stopped at {name}; resumed to weights identical to the undisturbed job's");
}

#[test]
fn a_frozen_trainer_is_named_within_the_collective_time_limit_and_the_job_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let (train, _) = generated_splits(&dir.path().join("data"), 16, 2);
    let out = dir.path().join("run");
    let extra = ["schedule.joint_epochs=4", "schedule.marginal_epochs=1"];
    let mut job = launch(&out, &train, 2, 0, &extra);
    let frozen = job.pid_of("trainer 1");
    job.wait_for_file(&out.join("checkpoints/step-00000002"), Duration::from_secs(120));
    kill(frozen, "-STOP");
    let stopped_at = Instant::now();
    // distributed.timeout_s = 10: trainer 0 gives up on its silent peer and names it.
    let line = job.wait_for("no answer within", Duration::from_secs(60));
    let detected = stopped_at.elapsed();
    job.wait_for("restarting the job from its last checkpoint", Duration::from_secs(60));
    let restarted = stopped_at.elapsed();
    eprintln!(
        "a frozen trainer named in {} ms, the job restarting in {} ms",
        detected.as_millis(),
        restarted.as_millis()
    );
    assert!(detected < Duration::from_secs(20), "{line}");
    let (ok, log) = job.finish(Duration::from_secs(300));
    assert!(ok, "{log}");
    assert!(log.contains("rank 1") && log.contains("no answer within"), "the frozen rank is named:\n{log}");
    assert!(!alive(frozen), "the frozen trainer was killed");
    // 16 scenes over 2 ranks in batches of 2: 4 steps an epoch, 20 in all.
    assert!(out.join("checkpoints/step-00000020/model.bpk").is_file(), "{log}");
}

/// A real Prometheus in `dir` with the project's rules, scraping every second what the
/// launcher's discovery for the run folder `run_out` lists; returns it and its address.
fn start_prometheus(prometheus: &Path, dir: &Path, run_out: &Path) -> (Child, String) {
    let config = dir.join("prometheus.yml");
    std::fs::write(
        &config,
        format!(
            "global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\nrule_files: [{:?}]\nscrape_configs:\n  - job_name: scenemotion\n    honor_labels: true\n    file_sd_configs:\n      - files: [{:?}]\n        refresh_interval: 1s\n",
            workspace_root().join("deploy/prometheus/rules.yml").display().to_string(),
            run_out.join("prometheus/targets.json").display().to_string()
        ),
    )
    .unwrap();
    let port = free_port();
    let server = Command::new(prometheus)
        .arg(format!("--config.file={}", config.display()))
        .arg(format!("--storage.tsdb.path={}", dir.join("tsdb").display()))
        .arg(format!("--web.listen-address=127.0.0.1:{port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("prometheus starts");
    (server, format!("127.0.0.1:{port}"))
}

/// A PromQL query through Prometheus's HTTP API: the result's series (their label sets), or
/// the error Prometheus gave.
fn promql(addr: &str, query: &str) -> Result<Vec<serde_json::Value>, String> {
    use std::io::{Read, Write};
    let encoded: String = query
        .bytes()
        .map(|b| if b.is_ascii_alphanumeric() { (b as char).to_string() } else { format!("%{b:02X}") })
        .collect();
    let mut stream = std::net::TcpStream::connect(addr).map_err(|e| e.to_string())?;
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    // HTTP/1.0: a body without chunked framing.
    write!(stream, "GET /api/v1/query?query={encoded} HTTP/1.0\r\nHost: {addr}\r\n\r\n").map_err(|e| e.to_string())?;
    let mut response = String::new();
    stream.read_to_string(&mut response).map_err(|e| e.to_string())?;
    let body = response.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    let v: serde_json::Value = serde_json::from_str(body).map_err(|e| format!("{e}: {body}"))?;
    if v["status"] != "success" {
        return Err(format!("{query}: {body}"));
    }
    Ok(v["data"]["result"].as_array().cloned().unwrap_or_default().iter().map(|r| r["metric"].clone()).collect())
}

#[test]
fn every_dashboard_panel_and_alert_runs_on_a_live_prometheus_scraping_a_launched_job() {
    let test = "every_dashboard_panel_and_alert_runs_on_a_live_prometheus_scraping_a_launched_job";
    let Some(prometheus) = program(test, "prometheus", "prometheus") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = generated_splits(&dir.path().join("data"), 16, 4);
    let out = dir.path().join("run");
    let mut job = launch(
        &out,
        &train,
        2,
        1,
        &["schedule.joint_epochs=400", "validation.every_epochs=1", &format!("data.val=[{val:?}]")],
    );
    let job_name = job.wait_for("launching job", Duration::from_secs(30));
    let job_name = job_name.split("launching job ").nth(1).unwrap().split(';').next().unwrap().to_string();
    let root = workspace_root();
    let (mut server, addr) = start_prometheus(&prometheus, dir.path(), &out);

    // Every panel's queries, with the dashboard's $job variable filled in.
    let dashboard: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(root.join("deploy/grafana/dashboards/scenemotion.json")).unwrap(),
    )
    .unwrap();
    let mut panels: Vec<(String, String)> = Vec::new();
    for panel in dashboard["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().into_iter().flatten() {
            let expr = target["expr"].as_str().unwrap().replace("$job", &job_name);
            panels.push((panel["title"].as_str().unwrap().to_string(), expr));
        }
    }
    // Which series each panel must show: both trainers, or both trainers' workers; rank 0's
    // alone where the panel asks for it; the job as a whole for sums over it.
    let wants = |title: &str, expr: &str| -> Option<&'static str> {
        if title.contains("DCGM") {
            None // NVIDIA's exporter: no GPU here
        } else if expr.contains("rank=\"0\"") || expr.starts_with("scenemotion:train_scenes_per_second") {
            Some("one")
        } else {
            Some("ranks")
        }
    };
    // Until every panel has its series (rates need two scrapes, rules an evaluation, the
    // validation and checkpoint panels their first epoch).
    let deadline = Instant::now() + Duration::from_secs(150);
    let missing = loop {
        let missing: Vec<String> = panels
            .iter()
            .filter_map(|(title, expr)| {
                let want = wants(title, expr)?;
                let series = match promql(&addr, expr) {
                    Ok(s) => s,
                    Err(e) => return Some(format!("{title}: {e}")),
                };
                let ranks: std::collections::BTreeSet<String> =
                    series.iter().filter_map(|m| m["rank"].as_str().map(str::to_owned)).collect();
                let ok = match want {
                    "one" => !series.is_empty(),
                    _ => ranks.contains("0") && ranks.contains("1"),
                };
                (!ok).then(|| format!("{title}: {expr} gave {series:?}"))
            })
            .collect();
        if missing.is_empty() || Instant::now() > deadline {
            break missing;
        }
        std::thread::sleep(Duration::from_secs(1));
    };
    // Every alert's expression evaluates (a healthy job need not raise any).
    let rules = std::fs::read_to_string(root.join("deploy/prometheus/rules.yml")).unwrap();
    let alerts: Vec<String> =
        rules.lines().map(str::trim).filter_map(|l| l.strip_prefix("expr: ")).map(str::to_owned).collect();
    let failing: Vec<String> = alerts.iter().filter_map(|e| promql(&addr, e).err()).collect();
    // The workers' series, scraped through the launcher's discovery.
    let workers = promql(&addr, &format!("scenemotion_worker_batches_published_total{{job=\"{job_name}\"}}")).unwrap();
    let _ = server.kill();
    let _ = server.wait();
    kill(job.child.id() as i32, "-INT");
    let _ = job.finish(Duration::from_secs(60));
    assert!(missing.is_empty(), "panels without their series:\n{}", missing.join("\n"));
    assert!(failing.is_empty(), "rule expressions Prometheus refused:\n{}", failing.join("\n"));
    let ranks: std::collections::BTreeSet<&str> = workers.iter().filter_map(|m| m["rank"].as_str()).collect();
    assert_eq!(ranks.len(), 2, "both trainers' workers scraped: {workers:?}");
    eprintln!("{} panel queries and {} rule expressions ran against a live Prometheus", panels.len(), alerts.len());
}
