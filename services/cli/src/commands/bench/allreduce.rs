//! `scenemotion bench allreduce`: the all-reduce of a gradient-sized buffer between rank
//! processes on this machine (as trainers are), over each transport asked for, against the
//! bound 2 (N - 1) / N * S / B, with B this machine's measured memory-copy bandwidth.
//!
//! The command starts one copy of itself per rank (`SCENEMOTION_BENCH_RANK` marks them, with the
//! torchrun-style variables of a job); each rank prints its timings as one JSON line.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use scenemotion_collective::{Collective, Options, Rendezvous, Transport};

#[derive(clap::Args)]
pub struct Args {
    /// Rank counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,4")]
    ranks: Vec<usize>,
    /// Transports to measure: `tcp` (one ring over loopback), `shm` (shared memory), `auto`.
    #[arg(long, value_delimiter = ',', default_value = "tcp,shm")]
    transport: Vec<Transport>,
    /// Buffer size in MB (the default model's gradients: 18,989,457 f32, 76 MB).
    #[arg(long, default_value_t = 75.96)]
    megabytes: f64,
    /// Timed all-reduces after one warm-up.
    #[arg(long, default_value_t = 10)]
    iterations: usize,
    /// Ring message size in KB.
    #[arg(long, default_value_t = 1024)]
    chunk_kb: usize,
    /// Shared-memory piece per rank in KB (the trainer's default: 256, which measured best here).
    #[arg(long, default_value_t = 256)]
    shm_piece_kb: usize,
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
    let mut data = vec![rv.rank as f32; n];
    let mut times = Vec::new();
    for i in 0..=args.iterations {
        c.barrier()?;
        let t = Instant::now();
        data = c.all_reduce_sum(data).wait()?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let w = rv.world_size;
    let expected = (0..w).map(|r| r as f32).sum::<f32>() * (w as f32).powi(args.iterations as i32);
    anyhow::ensure!(data[0] == expected && data[n - 1] == expected, "wrong sum {} (expected {expected})", data[0]);
    println!("{}", serde_json::json!({ "links": format!("{:?}", c.links), "seconds": times }));
    Ok(())
}

/// Runs `n` rank processes over `transport`; the slowest rank's time of each iteration.
fn job(args: &Args, n: usize, transport: Transport) -> anyhow::Result<(String, Vec<Duration>)> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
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
    let bytes = elements(&args) * 4;
    let bandwidth = copy_bandwidth(bytes);
    println!(
        "buffer {:.1} MB ({} f32), one process per rank; TCP ring chunks of {} KB",
        bytes as f64 / 1e6,
        elements(&args),
        args.chunk_kb
    );
    println!("memory-copy bandwidth B (one core): {:.2} GB/s", bandwidth / 1e9);
    for &transport in &args.transport {
        for &n in &args.ranks {
            anyhow::ensure!(n >= 2, "an all-reduce needs at least 2 ranks");
            let (links, slowest) = job(&args, n, transport)?;
            let median = slowest[slowest.len() / 2].as_secs_f64();
            let factor = 2.0 * (n as f64 - 1.0) / n as f64;
            let bound = factor * bytes as f64 / bandwidth;
            println!(
                "{transport:?} ({links}), {n} ranks: median {:.1} ms (best {:.1} ms); algorithm bandwidth {:.2} GB/s, bus bandwidth {:.2} GB/s; bound 2(N-1)/N*S/B = {:.1} ms ({:.1}x of it)",
                median * 1e3,
                slowest[0].as_secs_f64() * 1e3,
                bytes as f64 / median / 1e9,
                factor * bytes as f64 / median / 1e9,
                bound * 1e3,
                median / bound
            );
        }
    }
    Ok(())
}
