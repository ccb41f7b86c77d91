//! Moves real-size batches from a child process to this one, through iceoryx2 shared memory
//! and through a Unix socket, and reports batches/s, GB/s and latency for both.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use scenemotion_samples::order::{Sampling, Share};
use scenemotion_samples::{Dims, Layout, SampleError, SceneMut, SceneSource};
use scenemotion_transport::shm::{BatchPublisher, ShmSource};
use scenemotion_transport::{BatchSource, Plan, Position};

use crate::shared::numbers;

#[derive(clap::Args)]
pub struct Args {
    /// Scenes per batch.
    #[arg(long, default_value_t = 28, value_parser = numbers::count::<usize>)]
    batch_scenes: usize,
    /// Batches to send through each transport.
    #[arg(long, default_value_t = 300, value_parser = numbers::count::<u64>)]
    batches: u64,
    /// Internal: run as the sending process of the given transport (`shm` or a socket path).
    #[arg(long, hide = true)]
    send: Option<String>,
}

/// Scenes with nothing in them: the benchmark measures moving bytes, not building them.
struct Blank(usize);

impl SceneSource for Blank {
    fn len(&self) -> usize {
        self.0
    }

    fn dims(&self) -> Dims {
        Dims::WOMD
    }

    fn fill(&mut self, _: usize, _: &mut SceneMut<'_>) -> Result<bool, SampleError> {
        Ok(true)
    }
}

fn plan(args: &Args) -> Plan {
    Plan {
        seed: 0,
        epochs: 1,
        sampling: Sampling::Shuffle,
        share: Share { rank: 0, world_size: 1, batch_scenes: args.batch_scenes },
        dims: Dims::WOMD,
        augmentation: None,
        scenes: args.batch_scenes * args.batches as usize,
    }
}

fn now_nanos() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).expect("after 1970").as_nanos() as u64
}

const JOB: &str = "bench-transport";

pub fn run(args: Args) -> anyhow::Result<()> {
    let plan = plan(&args);
    let bytes = plan.max_batch_bytes();
    if let Some(target) = &args.send {
        return send(&args, &plan, target, bytes);
    }
    println!(
        "{} batches of {} scenes ({:.1} MB each), worker process -> trainer process",
        args.batches,
        args.batch_scenes,
        bytes as f64 / 1e6
    );
    // iceoryx2: the trainer subscribes first, then the worker process publishes.
    let mut source = ShmSource::new(JOB, 0, 1, plan.clone(), Position::default(), Duration::from_secs(60))?;
    let mut child = spawn(&args, "shm")?;
    let mut latencies = Vec::new();
    let started = Instant::now();
    while let Some(batch) = source.next_batch()? {
        let sent = u64::from_le_bytes(batch.bytes()[bytes - 8..].try_into()?);
        latencies.push(now_nanos().saturating_sub(sent));
    }
    report("iceoryx2 (zero-copy)", started.elapsed(), bytes, &mut latencies);
    wait(&mut child)?;

    let path = std::env::temp_dir().join(format!("scenemotion-bench-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)?;
    let mut child = spawn(&args, path.to_str().expect("utf-8 temp path"))?;
    let (mut stream, _) = listener.accept()?;
    let mut buffer = vec![0u8; bytes];
    let mut latencies = Vec::new();
    let started = Instant::now();
    for _ in 0..args.batches {
        stream.read_exact(&mut buffer)?;
        let sent = u64::from_le_bytes(buffer[bytes - 8..].try_into()?);
        latencies.push(now_nanos().saturating_sub(sent));
    }
    report("Unix socket (copied)", started.elapsed(), bytes, &mut latencies);
    wait(&mut child)?;
    let _ = std::fs::remove_file(&path);
    Ok(())
}

fn spawn(args: &Args, target: &str) -> anyhow::Result<Child> {
    Ok(Command::new(std::env::current_exe()?)
        .args(["bench", "transport", "--send", target])
        .args(["--batch-scenes", &args.batch_scenes.to_string(), "--batches", &args.batches.to_string()])
        .stdin(Stdio::null())
        .spawn()?)
}

fn wait(child: &mut Child) -> anyhow::Result<()> {
    let status = child.wait()?;
    anyhow::ensure!(status.success(), "the sending process failed: {status}");
    Ok(())
}

fn report(label: &str, elapsed: Duration, bytes: usize, latencies: &mut [u64]) {
    latencies.sort_unstable();
    let n = latencies.len() as f64;
    let seconds = elapsed.as_secs_f64();
    println!(
        "{label:<22} {:>8.1} batches/s {:>6.2} GB/s  latency p50 {:.3} ms, p99 {:.3} ms",
        n / seconds,
        n * bytes as f64 / seconds / 1e9,
        latencies[latencies.len() / 2] as f64 / 1e6,
        latencies[(latencies.len() * 99 / 100).min(latencies.len() - 1)] as f64 / 1e6
    );
}

/// The sending side: builds (blank) batches and stamps the send time into their last bytes.
fn send(args: &Args, plan: &Plan, target: &str, bytes: usize) -> anyhow::Result<()> {
    let order = plan.order(0);
    let mut blank = Blank(plan.scenes);
    if target == "shm" {
        let mut publisher = BatchPublisher::new(JOB, 0, 0, bytes, Duration::from_secs(60), &NEVER_STOPPED)?;
        for batch in 0..args.batches {
            publisher.publish(bytes, |buf| {
                plan.build(&mut blank, &order, Position { epoch: 0, batch }, buf)?;
                buf[bytes - 8..].copy_from_slice(&now_nanos().to_le_bytes());
                Ok::<_, scenemotion_transport::TransportError>(())
            })??;
        }
        return Ok(());
    }
    let mut stream = UnixStream::connect(target)?;
    let mut buffer = scenemotion_samples::AlignedBytes::zeroed(Layout::new(plan.dims, args.batch_scenes).total_bytes);
    for batch in 0..args.batches {
        let buf = buffer.as_mut_slice();
        plan.build(&mut blank, &order, Position { epoch: 0, batch }, buf)?;
        buf[bytes - 8..].copy_from_slice(&now_nanos().to_le_bytes());
        stream.write_all(buf)?;
    }
    Ok(())
}

/// The benchmark's worker runs to its last batch.
static NEVER_STOPPED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
