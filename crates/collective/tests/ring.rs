//! Collectives between ranks on this machine, one thread per rank (each with its own ring
//! connections and shared-memory mapping, exactly as separate processes would have), over
//! every transport; hosts are told apart by the identity each rank presents.

use std::time::{Duration, Instant};

use scenemotion_collective::{Collective, CollectiveError, Links, Options, Rendezvous, Transport};

const TRANSPORTS: [Transport; 2] = [Transport::Tcp, Transport::Shm];

fn free_port() -> u16 {
    scenemotion_collective::free_fixed_port().unwrap()
}

fn options(token: &str) -> Options {
    Options {
        timeout: Duration::from_secs(2),
        join_timeout: Duration::from_secs(20),
        chunk_bytes: 64,
        bind_host: "127.0.0.1".into(),
        // Small pieces: many per operation, and pieces that split the ring's segments.
        shm_piece_bytes: 1000,
        ..Options::new(token)
    }
}

fn rendezvous(rank: usize, world_size: usize, port: u16) -> Rendezvous {
    Rendezvous {
        rank,
        world_size,
        local_rank: rank,
        master_addr: "127.0.0.1".into(),
        master_port: port,
        origin: "test",
    }
}

/// Runs `body` on every rank of a fresh job over `transport`, rank r on host `hosts(r)`;
/// returns each rank's result.
fn job_on<T: Send + 'static>(
    world_size: usize,
    transport: Transport,
    hosts: fn(usize) -> String,
    body: impl Fn(usize, Collective) -> T + Send + Sync + Clone + 'static,
) -> Vec<T> {
    let port = free_port();
    let handles: Vec<_> = (0..world_size)
        .map(|rank| {
            let body = body.clone();
            std::thread::spawn(move || {
                let options = Options { transport, host: hosts(rank), ..options("secret") };
                let c = Collective::connect(&rendezvous(rank, world_size, port), options).expect("joins");
                body(rank, c)
            })
        })
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).collect()
}

fn one_host(_: usize) -> String {
    "this-host".into()
}

fn job<T: Send + 'static>(
    world_size: usize,
    transport: Transport,
    body: impl Fn(usize, Collective) -> T + Send + Sync + Clone + 'static,
) -> Vec<T> {
    job_on(world_size, transport, one_host, body)
}

#[test]
fn all_reduce_sums_exactly_for_2_3_and_4_ranks() {
    for n in [2, 3, 4] {
        // 1001 elements in 64-byte chunks: uneven segments, many chunks each.
        let results = job(n, Transport::Tcp, |rank, c| {
            let data: Vec<f32> = (0..1001).map(|i| (i % 7) as f32 + rank as f32 * 100.0).collect();
            let summed = c.all_reduce_sum(data).wait().unwrap();
            (summed, c.bytes_sent())
        });
        let expected: Vec<f32> = (0..1001).map(|i| (0..n).map(|r| (i % 7) as f32 + r as f32 * 100.0).sum()).collect();
        for (rank, (summed, sent)) in results.iter().enumerate() {
            assert_eq!(summed, &expected, "{n} ranks, rank {rank}");
            // Bandwidth-optimal: 2 (N - 1) / N of the data (segments are uneven by an element).
            let optimal = 2.0 * (n as f64 - 1.0) / n as f64 * 1001.0 * 4.0;
            assert!(
                (*sent as f64 - 17.0 - optimal).abs() <= 8.0 * n as f64,
                "{n} ranks, rank {rank}: sent {sent}, optimal {optimal}"
            );
        }
    }
}

#[test]
fn broadcast_all_gather_and_barrier() {
    for transport in TRANSPORTS {
        broadcast_all_gather_and_barrier_over(transport);
    }
}

fn broadcast_all_gather_and_barrier_over(transport: Transport) {
    let results = job(3, transport, |rank, c| {
        let mine: Vec<f32> = vec![rank as f32 + 1.0; 300];
        let got = c.broadcast(mine).wait().unwrap();
        let gathered = c.all_gather_u64(10 + rank as u64).wait().unwrap();
        // Bytes of every value, of lengths that are and are not multiples of three, one empty.
        let bytes: Vec<u8> = (0..[1000, 0, 7][rank]).map(|i| (i * 37 + rank) as u8).collect();
        let all_bytes = c.all_gather_bytes(&bytes).unwrap();
        assert_eq!(all_bytes.len(), 3);
        for (r, b) in all_bytes.iter().enumerate() {
            let expected: Vec<u8> = (0..[1000, 0, 7][r]).map(|i| (i * 37 + r) as u8).collect();
            assert_eq!(*b, expected, "rank {r}'s bytes");
        }
        c.barrier().unwrap();
        // Operations queue in order: submit two, then wait for both.
        let a = c.all_reduce_sum(vec![1.0; 10]);
        let b = c.all_reduce_sum(vec![2.0; 20]);
        (got, gathered, a.wait().unwrap(), b.wait().unwrap())
    });
    for (got, gathered, a, b) in results {
        assert_eq!(got, vec![1.0; 300], "{transport:?}");
        assert_eq!(gathered, vec![10, 11, 12], "{transport:?}");
        assert_eq!((a, b), (vec![3.0; 10], vec![6.0; 20]), "{transport:?}");
    }
}

#[test]
fn a_connection_without_the_token_is_refused_and_the_job_still_forms() {
    use std::io::{Read, Write};
    let port = free_port();
    let rank = move |rank: usize| {
        std::thread::spawn(move || {
            let c = Collective::connect(&rendezvous(rank, 2, port), options("secret"))?;
            c.all_reduce_sum(vec![1.0; 4]).wait()
        })
    };
    // Rank 0 opens the store; a stranger (the right greeting, the wrong token) comes before
    // rank 1, while the store still listens.
    let rank0 = rank(0);
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut stream = loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            Ok(s) => break s,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => panic!("{e}"),
        }
    };
    let mut hello = b"SMSTORE1".to_vec();
    hello.extend_from_slice(&5u32.to_le_bytes());
    hello.extend_from_slice(b"guess");
    for v in [1u64, 2, 4000] {
        hello.extend_from_slice(&v.to_le_bytes());
    }
    stream.write_all(&hello).unwrap();
    let mut status = [9u8];
    stream.read_exact(&mut status).unwrap();
    assert_eq!(status[0], 0, "the store answers a stranger with a refusal");
    let rank1 = rank(1);
    for r in [rank0, rank1] {
        assert_eq!(r.join().unwrap().unwrap(), vec![2.0; 4]);
    }

    // A rank with the wrong token cannot join.
    let port = free_port();
    let good = std::thread::spawn(move || {
        Collective::connect(
            &rendezvous(0, 2, port),
            Options { join_timeout: Duration::from_secs(3), ..options("secret") },
        )
        .map(|_| ())
    });
    let bad = Collective::connect(&rendezvous(1, 2, port), options("wrong")).map(|_| ());
    assert!(matches!(bad, Err(CollectiveError::Refused(_))), "{bad:?}");
    assert!(good.join().unwrap().is_err(), "rank 0 gives up when rank 1 never joins");
}

#[test]
fn a_dead_peer_stops_every_other_rank_with_an_error_naming_it() {
    for transport in TRANSPORTS {
        a_dead_peer_stops_every_other_rank_over(transport);
    }
}

fn a_dead_peer_stops_every_other_rank_over(transport: Transport) {
    let started = Instant::now();
    let results = job(3, transport, |rank, c| {
        if rank == 2 {
            drop(c); // dies after joining
            return Ok(Vec::new());
        }
        c.all_reduce_sum(vec![1.0; 10_000]).wait()
    });
    assert!(started.elapsed() < Duration::from_secs(10), "took {:?}", started.elapsed());
    let e0 = results[0].as_ref().unwrap_err().to_string();
    assert!(e0.contains("rank 2"), "{transport:?}: {e0}");
    assert!(results[1].is_err(), "{transport:?}: rank 1 must stop too");
}

#[test]
fn a_stalled_peer_stops_every_other_rank_within_the_timeout() {
    for transport in TRANSPORTS {
        a_stalled_peer_stops_every_other_rank_over(transport);
    }
}

fn a_stalled_peer_stops_every_other_rank_over(transport: Transport) {
    let started = Instant::now();
    let results = job(3, transport, move |rank, c| {
        if rank == 2 {
            std::thread::sleep(Duration::from_secs(6)); // alive, but never joins the collective
            return Ok(Vec::new());
        }
        let result = c.all_reduce_sum(vec![1.0; 1_000_000]).wait();
        assert!(started.elapsed() < Duration::from_secs(5), "rank {rank} waited {:?}", started.elapsed());
        result
    });
    let e0 = results[0].as_ref().unwrap_err().to_string();
    assert!(e0.contains("rank 2") && e0.contains("within 2 s"), "{transport:?}: {e0}");
    assert!(results[1].is_err());
}

/// Values whose sums depend on the order of the additions.
fn awkward(rank: usize, len: usize) -> Vec<f32> {
    let mut x = 0x9e37_79b9_u32.wrapping_mul(rank as u32 + 1);
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x as f32 / u32::MAX as f32 - 0.5) * 10f32.powi((x % 7) as i32 - 3)
        })
        .collect()
}

#[test]
fn shared_memory_and_the_tcp_ring_give_the_same_bits() {
    for n in [2, 3, 4] {
        for len in [1, 7, 1001, 5000] {
            let sums: Vec<Vec<Vec<f32>>> = TRANSPORTS
                .iter()
                .map(|&t| {
                    job(n, t, move |rank, c| {
                        assert_eq!(c.links, if t == Transport::Tcp { Links::Tcp } else { Links::Shm });
                        // Two operations: the second reuses buffers of the first.
                        let once = c.all_reduce_sum(awkward(rank, len)).wait().unwrap();
                        c.all_reduce_sum(once).wait().unwrap()
                    })
                })
                .collect();
            for rank in 0..n {
                let (tcp, shm) = (&sums[0][rank], &sums[1][rank]);
                assert!(
                    tcp.iter().zip(shm).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{n} ranks, {len} elements, rank {rank}"
                );
                assert_eq!(tcp, &sums[0][0], "every rank has the same sum");
            }
        }
    }
}

fn two_hosts(rank: usize) -> String {
    format!("host-{}", usize::from(rank >= 2))
}

#[test]
fn ranks_on_two_hosts_reduce_hierarchically() {
    let results = job_on(5, Transport::Auto, two_hosts, |rank, c| {
        let links = c.links;
        let data: Vec<f32> = (0..3001).map(|i| (i % 11) as f32 + rank as f32).collect();
        let sum = c.all_reduce_sum(data).wait().unwrap();
        let weights = c.broadcast(vec![rank as f32 + 0.5; 2500]).wait().unwrap();
        let gathered = c.all_gather_u64(u64::MAX - rank as u64).wait().unwrap();
        (links, sum, weights, gathered)
    });
    let expected: Vec<f32> = (0..3001).map(|i| (0..5).map(|r| (i % 11) as f32 + r as f32).sum()).collect();
    for (links, sum, weights, gathered) in results {
        assert_eq!(links, Links::Hierarchical);
        assert_eq!(sum, expected);
        assert_eq!(weights, vec![0.5; 2500]);
        assert_eq!(gathered, (0..5).map(|r| u64::MAX - r).collect::<Vec<_>>());
    }
    // One rank per host: a plain ring; shared memory alone cannot span two hosts.
    let links = job_on(2, Transport::Auto, |r| format!("host-{r}"), |_, c| c.links);
    assert_eq!(links, [Links::Tcp, Links::Tcp]);
    let port = free_port();
    let ranks: Vec<_> = (0..2)
        .map(|rank| {
            std::thread::spawn(move || {
                let options = Options { transport: Transport::Shm, host: format!("host-{rank}"), ..options("secret") };
                Collective::connect(&rendezvous(rank, 2, port), options).map(|_| ())
            })
        })
        .collect();
    for r in ranks {
        let e = r.join().unwrap().unwrap_err().to_string();
        assert!(e.contains("every rank on one host"), "{e}");
    }
}

#[test]
fn a_dead_host_stops_the_ranks_of_the_other_one() {
    let started = Instant::now();
    let results = job_on(4, Transport::Auto, two_hosts, |rank, c| {
        if rank == 2 {
            drop(c); // host 1's leader dies after joining
            return Ok(Vec::new());
        }
        c.all_reduce_sum(vec![1.0; 10_000]).wait()
    });
    assert!(started.elapsed() < Duration::from_secs(10), "took {:?}", started.elapsed());
    for rank in [0, 1, 3] {
        let e = results[rank].as_ref().unwrap_err().to_string();
        assert!(e.contains("rank 2"), "rank {rank}: {e}");
    }
}
