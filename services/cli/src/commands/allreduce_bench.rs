//! `scenemotion bench allreduce`: the ring all-reduce of a gradient-sized buffer between ranks
//! on this machine (one thread and ring connection per rank over loopback TCP, as separate
//! processes would have), against the bound 2 (N - 1) / N * S / B, with B this machine's
//! measured memory-copy bandwidth.

use std::time::{Duration, Instant};

use scenemotion_collective::{Collective, Options, Rendezvous};

#[derive(clap::Args)]
pub struct Args {
    /// Rank counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "2,4")]
    ranks: Vec<usize>,
    /// Buffer size in MB (the default model's gradients: 18,989,457 f32, 76 MB).
    #[arg(long, default_value_t = 75.96)]
    megabytes: f64,
    /// Timed all-reduces after one warm-up.
    #[arg(long, default_value_t = 5)]
    iterations: usize,
    /// Ring message size in KB.
    #[arg(long, default_value_t = 1024)]
    chunk_kb: usize,
}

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

pub fn run(args: Args) -> anyhow::Result<()> {
    let elements = (args.megabytes * 1e6 / 4.0) as usize;
    let bytes = elements * 4;
    let bandwidth = copy_bandwidth(bytes);
    println!(
        "buffer {:.1} MB ({elements} f32), ring all-reduce (reduce-scatter + all-gather) over loopback TCP, chunks of {} KB",
        bytes as f64 / 1e6,
        args.chunk_kb
    );
    println!("memory-copy bandwidth B (one core): {:.2} GB/s", bandwidth / 1e9);
    for &n in &args.ranks {
        anyhow::ensure!(n >= 2, "an all-reduce needs at least 2 ranks");
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let (iterations, chunk) = (args.iterations, args.chunk_kb * 1024);
        let handles: Vec<_> = (0..n)
            .map(|rank| {
                std::thread::spawn(move || -> anyhow::Result<Vec<Duration>> {
                    let rv = Rendezvous {
                        rank,
                        world_size: n,
                        local_rank: rank,
                        master_addr: "127.0.0.1".into(),
                        master_port: port,
                        origin: "bench",
                    };
                    let options =
                        Options { chunk_bytes: chunk, bind_host: "127.0.0.1".into(), ..Options::new("bench") };
                    let c = Collective::connect(&rv, options)?;
                    let mut data = vec![rank as f32; elements];
                    let mut times = Vec::new();
                    for i in 0..=iterations {
                        c.barrier()?;
                        let t = Instant::now();
                        data = c.all_reduce_sum(data).wait()?;
                        if i > 0 {
                            times.push(t.elapsed());
                        }
                    }
                    let expected = (0..n).map(|r| r as f32).sum::<f32>() * (n as f32).powi(iterations as i32);
                    anyhow::ensure!(data[0] == expected && data[elements - 1] == expected, "wrong sum");
                    Ok(times)
                })
            })
            .collect();
        let mut slowest = vec![Duration::ZERO; args.iterations];
        for h in handles {
            let times = h.join().map_err(|_| anyhow::anyhow!("a rank panicked"))??;
            for (s, t) in slowest.iter_mut().zip(times) {
                *s = (*s).max(t);
            }
        }
        slowest.sort();
        let median = slowest[slowest.len() / 2].as_secs_f64();
        let factor = 2.0 * (n as f64 - 1.0) / n as f64;
        let bound = factor * bytes as f64 / bandwidth;
        println!(
            "{n} ranks: median {:.1} ms (best {:.1} ms); algorithm bandwidth {:.2} GB/s, bus bandwidth {:.2} GB/s; bound 2(N-1)/N*S/B = {:.1} ms ({:.1}x of it)",
            median * 1e3,
            slowest[0].as_secs_f64() * 1e3,
            bytes as f64 / median / 1e9,
            factor * bytes as f64 / median / 1e9,
            bound * 1e3,
            median / bound
        );
    }
    Ok(())
}
