//! `scenemotion bench allreduce`: the all-reduce of a gradient-sized buffer between rank
//! processes on this machine (as trainers are), over each transport asked for, against the
//! bound 2 (N - 1) / N * S / B, with B this machine's measured memory-copy bandwidth.
//!
//! The command starts one copy of itself per rank (`SCENEMOTION_BENCH_RANK` marks them, with the
//! torchrun-style variables of a job); each rank prints its timings as one JSON line. Every job
//! runs `--runs` times, each time with fresh processes, and each run is printed beside the
//! round trip of a cache line between two of the machine's CPUs measured just before and after
//! it: on a virtual machine the host may move its virtual CPUs between cores that share a cache
//! and cores that do not, and shared memory crosses between ranks several times slower then.
//! Each run also prints the share of the CPU time the host gave to its other guests (steal).

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use scenemotion_collective::{Collective, Options, Rendezvous, Transport};

use crate::shared::numbers;

#[derive(clap::Args)]
pub struct Args {
    /// Rank counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,4")]
    ranks: Vec<usize>,
    /// Transports to measure: `tcp` (one ring over loopback), `shm` (shared memory), `auto`.
    #[arg(long, value_delimiter = ',', default_value = "tcp,shm")]
    transport: Vec<Transport>,
    /// Buffer size in MB (the default model's gradients: 18,989,457 f32, 76 MB).
    #[arg(long, default_value_t = 75.96, value_parser = numbers::positive)]
    megabytes: f64,
    /// Timed all-reduces after one warm-up.
    #[arg(long, default_value_t = 10, value_parser = numbers::count::<usize>)]
    iterations: usize,
    /// Ring message size in KB.
    #[arg(long, default_value_t = 1024, value_parser = numbers::count::<usize>)]
    chunk_kb: usize,
    /// Shared-memory piece per rank in KB (the trainer's default: 256, which measured best here).
    #[arg(long, default_value_t = 256, value_parser = numbers::count::<usize>)]
    shm_piece_kb: usize,
    /// Also reduce the buffer in buckets of this many MB, submitted back to back as the trainer
    /// does (its `distributed.bucket_mb`, 25 by default); 0: the whole buffer only.
    #[arg(long, default_value_t = 25.0, value_parser = numbers::non_negative)]
    bucket_mb: f64,
    /// Runs of every measurement, each with fresh rank processes.
    #[arg(long, default_value_t = 3, value_parser = numbers::count::<usize>)]
    runs: usize,
}

const CHILD: &str = "SCENEMOTION_BENCH_RANK";

/// Single-threaded copy bandwidth in bytes/s: the best of a few passes over `bytes`.
fn copy_bandwidth(bytes: usize) -> f64 {
    let src = vec![1u8; bytes];
    let mut dst = vec![0u8; bytes];
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        dst.copy_from_slice(&src);
        std::hint::black_box(&dst);
        best = best.min(t.elapsed().as_secs_f64());
    }
    bytes as f64 / best
}

fn elements(args: &Args) -> usize {
    (args.megabytes * 1e6 / 4.0) as usize
}

/// Elements of a bucket when the buffer is reduced in buckets (as the trainer converts MB).
fn bucket_elements(args: &Args) -> Option<usize> {
    let n = (args.bucket_mb * 1e6 / 4.0) as usize;
    (n > 0 && n < elements(args)).then_some(n)
}

/// One rank (a child process): joins the job its environment names and times the all-reduces.
fn rank(args: &Args) -> anyhow::Result<()> {
    let rv = Rendezvous::from_env()?.context("a bench rank needs RANK, WORLD_SIZE and MASTER_PORT")?;
    let [transport] = args.transport[..] else { anyhow::bail!("a bench rank takes one transport") };
    let options = Options {
        chunk_bytes: args.chunk_kb * 1024,
        bind_host: "127.0.0.1".into(),
        transport,
        shm_piece_bytes: args.shm_piece_kb * 1024,
        ..Options::new(std::env::var("SCENEMOTION_JOB_TOKEN").unwrap_or_default())
    };
    let c = Collective::connect(&rv, options)?;
    let n = elements(args);
    let per_bucket = bucket_elements(args).unwrap_or(n);
    let mut buckets: Vec<Vec<f32>> =
        (0..n).step_by(per_bucket).map(|a| vec![rv.rank as f32; per_bucket.min(n - a)]).collect();
    let mut times = Vec::new();
    for i in 0..=args.iterations {
        c.barrier()?;
        let t = Instant::now();
        let pending: Vec<_> = buckets.drain(..).map(|b| c.all_reduce_sum(b)).collect();
        buckets = pending.into_iter().map(|p| p.wait()).collect::<Result<_, _>>()?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let w = rv.world_size;
    let expected = (0..w).map(|r| r as f32).sum::<f32>() * (w as f32).powi(args.iterations as i32);
    for b in &buckets {
        let (first, last) = (b[0], b[b.len() - 1]);
        anyhow::ensure!(first == expected && last == expected, "wrong sum {first}, {last} (expected {expected})");
    }
    println!("{}", serde_json::json!({ "links": format!("{:?}", c.links), "seconds": times }));
    Ok(())
}

/// Runs `n` rank processes over `transport`, with buckets of `bucket_mb` (0: one buffer); the
/// slowest rank's time of each iteration.
fn job(args: &Args, n: usize, transport: Transport, bucket_mb: f64) -> anyhow::Result<(String, Vec<Duration>)> {
    let port = scenemotion_collective::free_fixed_port()?;
    let exe = std::env::current_exe()?;
    let transport = match transport {
        Transport::Tcp => "tcp",
        Transport::Shm => "shm",
        Transport::Auto => "auto",
    };
    let children: Vec<_> = (0..n)
        .map(|r| {
            Command::new(&exe)
                .args(["bench", "allreduce", "--transport", transport])
                .args(["--megabytes", &args.megabytes.to_string(), "--iterations", &args.iterations.to_string()])
                .args(["--chunk-kb", &args.chunk_kb.to_string(), "--shm-piece-kb", &args.shm_piece_kb.to_string()])
                .args(["--bucket-mb", &bucket_mb.to_string()])
                .env(CHILD, "1")
                .env("RANK", r.to_string())
                .env("LOCAL_RANK", r.to_string())
                .env("WORLD_SIZE", n.to_string())
                .env("MASTER_ADDR", "127.0.0.1")
                .env("MASTER_PORT", port.to_string())
                .env("SCENEMOTION_JOB_TOKEN", format!("bench-{}-{port}", std::process::id()))
                .stdout(Stdio::piped())
                .spawn()
                .context("starting a rank process")
        })
        .collect::<anyhow::Result<_>>()?;
    let mut slowest = vec![Duration::ZERO; args.iterations];
    let mut links = String::new();
    for (r, child) in children.into_iter().enumerate() {
        let out = child.wait_with_output()?;
        anyhow::ensure!(out.status.success(), "rank {r} failed ({})", out.status);
        let line: serde_json::Value =
            serde_json::from_slice(&out.stdout).with_context(|| format!("rank {r}'s report"))?;
        links = line["links"].as_str().unwrap_or("").to_owned();
        let seconds = line["seconds"].as_array().context("rank report without timings")?;
        for (s, t) in slowest.iter_mut().zip(seconds) {
            *s = (*s).max(Duration::from_secs_f64(t.as_f64().unwrap_or(0.0)));
        }
    }
    slowest.sort();
    Ok((links, slowest))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if std::env::var_os(CHILD).is_some() {
        return rank(&args);
    }
    anyhow::ensure!(elements(&args) > 0, "--megabytes {}: the buffer must hold at least one f32", args.megabytes);
    let bytes = elements(&args) * 4;
    let bandwidth = copy_bandwidth(bytes);
    println!("{}", super::processor());
    println!(
        "buffer {:.1} MB ({} f32), one process per rank; TCP ring chunks of {} KB, shared-memory pieces of {} KB",
        bytes as f64 / 1e6,
        elements(&args),
        args.chunk_kb,
        args.shm_piece_kb
    );
    println!("memory-copy bandwidth B (one core): {:.2} GB/s", bandwidth / 1e9);
    let mut layouts = vec![(0.0, "one buffer".to_owned())];
    if let Some(per) = bucket_elements(&args) {
        layouts.push((args.bucket_mb, format!("{} buckets of {} MB", elements(&args).div_ceil(per), args.bucket_mb)));
    }
    for &transport in &args.transport {
        for &n in &args.ranks {
            anyhow::ensure!(n >= 2, "an all-reduce needs at least 2 ranks");
            for (bucket_mb, layout) in &layouts {
                let factor = 2.0 * (n as f64 - 1.0) / n as f64;
                let bound = factor * bytes as f64 / bandwidth;
                println!("{transport:?}, {n} ranks, {layout}: bound 2(N-1)/N*S/B = {:.1} ms", bound * 1e3);
                let mut medians = Vec::new();
                for run in 1..=args.runs {
                    let before = super::placement::cache_line_round_trip();
                    let ticks = super::placement::CpuTicks::now();
                    let (links, slowest) = job(&args, n, transport, *bucket_mb)?;
                    let steal = super::placement::steal_since(ticks)
                        .map_or_else(|| "host steal unknown".to_owned(), |s| format!("host steal {s:.0} %"));
                    let round_trip = match (before, super::placement::cache_line_round_trip()) {
                        (Some((a, b, t0)), Some((_, _, t1))) => format!(
                            "CPUs {a} and {b} hand a cache line back and forth in {:.0} ns before the run, {:.0} ns after",
                            t0 * 1e9,
                            t1 * 1e9
                        ),
                        _ => "no cache-line round trip (fewer than 2 CPUs to pin)".to_owned(),
                    };
                    let median = slowest[slowest.len() / 2].as_secs_f64();
                    medians.push(median);
                    println!(
                        "  run {run} ({links}): median {:.1} ms (best {:.1} ms), bus bandwidth {:.2} GB/s, {:.1}x the bound, {steal}; {round_trip}",
                        median * 1e3,
                        slowest[0].as_secs_f64() * 1e3,
                        factor * bytes as f64 / median / 1e9,
                        median / bound
                    );
                }
                let (low, high) = medians.iter().fold((f64::INFINITY, 0f64), |(l, h), &m| (l.min(m), h.max(m)));
                println!(
                    "  medians over {} runs: {:.1}-{:.1} ms (the slowest run {:.2}x the fastest)",
                    medians.len(),
                    low * 1e3,
                    high * 1e3,
                    high / low
                );
            }
        }
    }
    Ok(())
}
