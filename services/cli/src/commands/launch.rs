//! `scenemotion launch`: a whole data-parallel job on this machine. Starts R trainer ranks
//! and W preprocessing workers per rank (each publishing to its rank's iceoryx2 service),
//! merges their logs with a prefix, writes Prometheus file-based service discovery for them,
//! and supervises: a dead worker is restarted at its trainer's position; a dead trainer stops
//! the job, which restarts from the last checkpoint (a bounded number of times). A stop
//! request (SIGTERM, SIGINT, SIGUSR1) goes to the trainers, which finish their step and save;
//! then the workers stop, and the launcher exits with the "stopped, resumable" status.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use scenemotion_checkpoint as checkpoint;
use scenemotion_training::TrainConfig;
use scenemotion_transport::Position;

use crate::shared::numbers;
use crate::shared::stop::{self, STOPPED_EXIT_CODE, Signals, StoppedOnRequest};

#[derive(clap::Args)]
pub struct Args {
    /// The run config (TOML), as for `scenemotion train`.
    #[arg(long)]
    config: PathBuf,
    /// Trainer ranks (one per GPU, or CPU trainers).
    #[arg(long, default_value_t = 1)]
    trainers: usize,
    /// Preprocessing workers per trainer (0: each trainer builds its batches in process).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Times the job restarts from its last checkpoint after a trainer dies.
    #[arg(long, default_value_t = 3)]
    max_restarts: usize,
    /// Times one worker is restarted before the job gives up.
    #[arg(long, default_value_t = 10)]
    max_worker_restarts: usize,
    /// First metrics port: trainer r serves on BASE + r, worker w of trainer r on
    /// BASE + trainers + r * workers + w.
    #[arg(long, default_value_t = 19100)]
    metrics_base_port: u16,
    /// CPU threads per trainer (RAYON_NUM_THREADS); by default the cores shared out.
    #[arg(long, value_parser = numbers::count::<usize>)]
    threads_per_trainer: Option<usize>,
    /// Seconds the trainers get, after a stop request, to finish their step and write its
    /// checkpoint before they are killed.
    #[arg(long, default_value_t = 300)]
    stop_grace_s: u64,
    /// Overrides of the config, as for `scenemotion train`.
    overrides: Vec<String>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    Trainer(usize),
    Worker(usize, usize),
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Role::Trainer(r) => write!(f, "trainer {r}"),
            Role::Worker(r, w) => write!(f, "worker {r}.{w}"),
        }
    }
}

struct Process {
    role: Role,
    child: Child,
    /// The threads copying its output; joined once it exits, so no last line is lost.
    output: Vec<JoinHandle<()>>,
    restarts: usize,
    done: bool,
}

impl Process {
    fn new(role: Role, (child, output): (Child, Vec<JoinHandle<()>>), restarts: usize) -> Self {
        Process { role, child, output, restarts, done: false }
    }

    /// Marks it done once it has exited, after its last output line.
    fn finished(&mut self) {
        self.done = true;
        for t in self.output.drain(..) {
            let _ = t.join();
        }
    }
}

struct Job {
    args: Args,
    config_path: PathBuf,
    config: TrainConfig,
    token: String,
    master_port: u16,
    threads: usize,
}

fn random_token() -> anyhow::Result<String> {
    let mut bytes = [0u8; 16];
    std::io::Read::read_exact(&mut std::fs::File::open("/dev/urandom")?, &mut bytes)?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Forwards a child's output line by line with a prefix, until the child closes it.
fn forward(prefix: String, stream: impl std::io::Read + Send + 'static, to_stdout: bool) -> JoinHandle<()> {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines().map_while(Result::ok) {
            if to_stdout {
                println!("[{prefix}] {line}");
            } else {
                eprintln!("[{prefix}] {line}");
            }
        }
    })
}

fn send_signal(child: &Child, sig: libc::c_int) {
    // SAFETY: kill(2) on a pid this process spawned and has not reaped yet.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

impl Job {
    fn metrics_port(&self, role: Role) -> u16 {
        let base = self.args.metrics_base_port;
        match role {
            Role::Trainer(r) => base + r as u16,
            Role::Worker(r, w) => base + (self.args.trainers + r * self.args.workers + w) as u16,
        }
    }

    /// Every process of the job, trainer by trainer, each followed by its workers.
    fn roles(&self) -> impl Iterator<Item = Role> + use<> {
        let workers = self.args.workers;
        (0..self.args.trainers)
            .flat_map(move |r| std::iter::once(Role::Trainer(r)).chain((0..workers).map(move |w| Role::Worker(r, w))))
    }

    /// Fails before anything starts where a metrics port would lie past 65535 or is taken on
    /// this machine (another job's, say): a trainer that cannot serve its metrics exits, and
    /// every restart of the job would meet the same port until it gave up.
    fn check_metrics_ports(&self) -> anyhow::Result<()> {
        let base = usize::from(self.args.metrics_base_port);
        let count = self.args.trainers * (1 + self.args.workers);
        let last = base + count - 1;
        anyhow::ensure!(
            last <= usize::from(u16::MAX),
            "--metrics-base-port {base}: the job's {count} processes need ports {base}-{last}, past 65535"
        );
        for role in self.roles() {
            let port = self.metrics_port(role);
            if let Err(e) = std::net::TcpListener::bind(("127.0.0.1", port)) {
                bail!(
                    "metrics port {port} of {role} is not free on 127.0.0.1 ({e}); the job needs ports {base}-{last}: \
                     choose others with --metrics-base-port"
                );
            }
        }
        Ok(())
    }

    fn spawn(&self, role: Role, from: Position) -> anyhow::Result<(Child, Vec<JoinHandle<()>>)> {
        let exe = std::env::current_exe().context("finding the scenemotion binary")?;
        let mut cmd = Command::new(exe);
        let c = &self.config;
        match role {
            Role::Trainer(rank) => {
                cmd.arg("train").arg("--config").arg(&self.config_path).args(["--resume", "auto"]);
                cmd.args(&self.args.overrides);
                if self.args.workers > 0 {
                    cmd.arg("data.source=\"workers\"").arg(format!("data.workers={}", self.args.workers));
                }
                // Each trainer adds its local rank to the port it is given.
                cmd.arg(format!("metrics.addr=\"127.0.0.1:{}\"", self.args.metrics_base_port));
                cmd.env("RANK", rank.to_string())
                    .env("WORLD_SIZE", self.args.trainers.to_string())
                    .env("LOCAL_RANK", rank.to_string())
                    .env("MASTER_ADDR", "127.0.0.1")
                    .env("MASTER_PORT", self.master_port.to_string())
                    .env("SCENEMOTION_JOB_TOKEN", &self.token)
                    .env("RAYON_NUM_THREADS", self.threads.to_string());
            }
            Role::Worker(rank, w) => {
                // The worker reads the data and the plan from the same config and overrides.
                cmd.arg("worker").arg("--config").arg(&self.config_path);
                cmd.args(["--worker", &w.to_string(), "--workers", &self.args.workers.to_string()])
                    .args(["--from", &from.to_string()])
                    .args(["--stall-timeout-s", &c.data.stall_timeout_s.to_string()])
                    .args(["--metrics-addr", &format!("127.0.0.1:{}", self.metrics_port(role))])
                    .args(&self.args.overrides);
                cmd.env("RANK", rank.to_string())
                    .env("WORLD_SIZE", self.args.trainers.to_string())
                    .env("RAYON_NUM_THREADS", "1");
            }
        }
        // A process group of its own: a terminal's Ctrl-C reaches the launcher alone, which stops
        // the trainers before the workers that feed them.
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting {role}"))?;
        let output = vec![
            forward(role.to_string(), child.stdout.take().expect("piped"), true),
            forward(role.to_string(), child.stderr.take().expect("piped"), false),
        ];
        tracing::info!(pid = child.id(), from = %from, "started {role}");
        Ok((child, output))
    }

    /// Where the run stands on disk: the next batch of the newest checkpoint.
    fn checkpoint_position(&self) -> anyhow::Result<Position> {
        let root = Path::new(&self.config.run.out).join("checkpoints");
        Ok(checkpoint::resume_position(&root)?)
    }

    /// The next batch trainer `rank` needs, read from its metrics; the checkpoint's position
    /// when it cannot be read (older batches a worker sends again are dropped by the trainer).
    fn trainer_position(&self, rank: usize) -> Position {
        let read = || -> Option<Position> {
            let body = http_get(&format!("127.0.0.1:{}", self.metrics_port(Role::Trainer(rank))), "/metrics")?;
            let value = |name: &str| -> Option<u64> {
                body.lines()
                    .find(|l| l.starts_with(name) && l[name.len()..].starts_with('{'))?
                    .rsplit(' ')
                    .next()?
                    .parse::<f64>()
                    .ok()
                    .map(|v| v as u64)
            };
            Some(Position {
                epoch: value("scenemotion_train_next_epoch")?,
                batch: value("scenemotion_train_next_batch")?,
            })
        };
        read().or_else(|| self.checkpoint_position().ok()).unwrap_or_default()
    }

    /// Prometheus file-based service discovery for every process of the job.
    fn write_targets(&self) -> anyhow::Result<PathBuf> {
        let dir = Path::new(&self.config.run.out).join("prometheus");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let groups: Vec<_> = self
            .roles()
            .map(|role| {
                let label = if matches!(role, Role::Trainer(_)) { "trainer" } else { "worker" };
                serde_json::json!({
                    "targets": [format!("127.0.0.1:{}", self.metrics_port(role))],
                    "labels": {"role": label},
                })
            })
            .collect();
        let path = dir.join("targets.json");
        let partial = dir.join(".targets.json.partial");
        std::fs::write(&partial, serde_json::to_string_pretty(&groups)?)?;
        std::fs::rename(&partial, &path)?;
        Ok(path)
    }

    fn start_all(&mut self) -> anyhow::Result<Vec<Process>> {
        self.master_port = scenemotion_collective::free_fixed_port()?;
        let from = self.checkpoint_position()?;
        self.roles().map(|role| Ok(Process::new(role, self.spawn(role, from)?, 0))).collect()
    }
}

/// Asks every process to stop (SIGTERM), then kills what is left after `grace`.
fn stop_all(procs: &mut [Process], grace: Duration) {
    for p in procs.iter_mut().filter(|p| !p.done) {
        send_signal(&p.child, libc::SIGTERM);
        // A stopped (frozen) process takes no signal until it runs again.
        send_signal(&p.child, libc::SIGCONT);
    }
    let deadline = Instant::now() + grace;
    for p in procs.iter_mut().filter(|p| !p.done) {
        while Instant::now() < deadline {
            if let Ok(Some(_)) = p.child.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = p.child.kill();
        let _ = p.child.wait();
        p.finished();
    }
}

/// A stop on request: the trainers get `signal` (they finish their step, agree, save and exit
/// with the stopped status) and `grace` to do it; then the workers stop. Returns the stopped
/// error, which exits with that status too, or an error naming a trainer that failed.
fn stop_job(procs: &mut [Process], signal: libc::c_int, grace: Duration) -> anyhow::Result<()> {
    let trainers = |p: &&mut Process| matches!(p.role, Role::Trainer(_));
    for p in procs.iter_mut().filter(trainers).filter(|p| !p.done) {
        send_signal(&p.child, signal);
    }
    let deadline = Instant::now() + grace;
    let mut failed = Vec::new();
    for p in procs.iter_mut().filter(trainers) {
        // A child reaped already keeps its status for try_wait.
        let status = loop {
            if let Ok(Some(status)) = p.child.try_wait() {
                break Some(status);
            }
            if Instant::now() >= deadline {
                break None;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        match status {
            Some(s) if s.success() || s.code() == Some(i32::from(STOPPED_EXIT_CODE)) => {}
            Some(s) => failed.push(format!("{} ({s})", p.role)),
            None => {
                let _ = p.child.kill();
                let _ = p.child.wait();
                failed.push(format!("{} (killed after the {} s grace period)", p.role, grace.as_secs()));
            }
        }
        p.finished();
    }
    stop_all(procs, Duration::from_secs(10));
    if !failed.is_empty() {
        bail!("stopping on request: {} did not stop cleanly", failed.join(", "));
    }
    Err(StoppedOnRequest(format!(
        "job stopped on request ({}): every trainer saved its step; `scenemotion launch` with the same config resumes it (exit status {STOPPED_EXIT_CODE})",
        stop::name(signal)
    ))
    .into())
}

fn http_get(addr: &str, path: &str) -> Option<String> {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect_timeout(&addr.parse().ok()?, Duration::from_secs(2)).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    stream.write_all(format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes()).ok()?;
    let mut response = String::new();
    stream.read_to_string(&mut response).ok()?;
    response.split_once("\r\n\r\n").map(|(_, body)| body.to_string())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.trainers > 0, "--trainers must be at least 1");
    let text = std::fs::read_to_string(&args.config).with_context(|| format!("reading {}", args.config.display()))?;
    let config = TrainConfig::parse(&text, &args.overrides)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = args.threads_per_trainer.unwrap_or((cores / args.trainers).max(1));
    let mut job =
        Job { config_path: args.config.clone(), config, token: random_token()?, master_port: 0, threads, args };
    stop::install(Signals::StopAndSave);
    let grace = Duration::from_secs(job.args.stop_grace_s);
    if job.args.workers > 0 {
        // Every worker of every trainer on this machine, counted at once.
        let batch_bytes =
            scenemotion_samples::Layout::new(job.config.data.dataset.dims(), job.config.data.batch_scenes).total_bytes;
        scenemotion_transport::shm::check_shm_space(batch_bytes, job.args.trainers * job.args.workers)?;
    }
    job.check_metrics_ports()?;
    let targets = job.write_targets()?;
    tracing::info!(
        trainers = job.args.trainers,
        workers_per_trainer = job.args.workers,
        threads_per_trainer = threads,
        "launching job {}; Prometheus targets in {}",
        job.config.run.job,
        targets.display()
    );
    println!("{}", crate::shared::training::history_line(&job.config.run.out));
    let mut restarts = 0;
    let mut procs = job.start_all()?;
    loop {
        if let Some(signal) = stop::requested() {
            tracing::warn!(
                "stop requested ({}): the trainers finish their step and save, then the workers stop",
                stop::name(signal)
            );
            return stop_job(&mut procs, signal, grace);
        }
        let mut trainer_failed = None;
        for i in 0..procs.len() {
            let p = &mut procs[i];
            if p.done {
                continue;
            }
            let Some(status) = p.child.try_wait()? else { continue };
            match p.role {
                _ if status.success() => {
                    p.finished();
                    tracing::info!("{} finished", p.role);
                }
                Role::Trainer(r) if status.code() == Some(i32::from(STOPPED_EXIT_CODE)) => {
                    // Asked to stop by someone else (the ranks agree, so all of them stop).
                    tracing::warn!("trainer {r} stopped on request: stopping the job");
                    return stop_job(&mut procs, libc::SIGTERM, grace);
                }
                Role::Trainer(r) => {
                    p.finished();
                    trainer_failed = Some((r, status));
                }
                Role::Worker(r, w) => {
                    if p.restarts >= job.args.max_worker_restarts {
                        stop_all(&mut procs, Duration::from_secs(10));
                        bail!("worker {r}.{w} failed {} times ({status})", job.args.max_worker_restarts + 1);
                    }
                    let from = job.trainer_position(r);
                    tracing::warn!("worker {r}.{w} died ({status}): restarting it at its trainer's position {from}");
                    p.finished();
                    let restarts = p.restarts + 1;
                    procs[i] = Process::new(Role::Worker(r, w), job.spawn(Role::Worker(r, w), from)?, restarts);
                }
            }
        }
        if let Some((rank, status)) = trainer_failed {
            stop_all(&mut procs, Duration::from_secs(10));
            if restarts >= job.args.max_restarts {
                bail!("trainer {rank} failed ({status}) and the job was restarted {restarts} times already");
            }
            restarts += 1;
            tracing::warn!(
                "trainer {rank} died ({status}): restarting the job from its last checkpoint (restart {restarts} of {})",
                job.args.max_restarts
            );
            procs = job.start_all()?;
            continue;
        }
        let trainers_done = procs.iter().filter(|p| matches!(p.role, Role::Trainer(_))).all(|p| p.done);
        if trainers_done {
            // Workers finish with their last batch; stop any that still wait.
            stop_all(&mut procs, Duration::from_secs(10));
            tracing::info!("job {} complete", job.config.run.job);
            println!("{}", crate::shared::training::history_line(&job.config.run.out));
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}
