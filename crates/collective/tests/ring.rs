//! Collectives between ranks on loopback, one thread per rank (each with its own ring
//! connections, exactly as separate processes would have).

use std::time::{Duration, Instant};

use scenemotion_collective::{Collective, CollectiveError, Options, Rendezvous};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn options(token: &str) -> Options {
    Options {
        timeout: Duration::from_secs(2),
        join_timeout: Duration::from_secs(20),
        chunk_bytes: 64,
        bind_host: "127.0.0.1".into(),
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

/// Runs `body` on every rank of a fresh job; returns each rank's result.
fn job<T: Send + 'static>(
    world_size: usize,
    body: impl Fn(usize, Collective) -> T + Send + Sync + Clone + 'static,
) -> Vec<T> {
    let port = free_port();
    let handles: Vec<_> = (0..world_size)
        .map(|rank| {
            let body = body.clone();
            std::thread::spawn(move || {
                let c = Collective::connect(&rendezvous(rank, world_size, port), options("secret")).expect("joins");
                body(rank, c)
            })
        })
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).collect()
}

#[test]
fn all_reduce_sums_exactly_for_2_3_and_4_ranks() {
    for n in [2, 3, 4] {
        // 1001 elements in 64-byte chunks: uneven segments, many chunks each.
        let results = job(n, |rank, c| {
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
    let results = job(3, |rank, c| {
        let mine: Vec<f32> = vec![rank as f32 + 1.0; 300];
        let got = c.broadcast(mine).wait().unwrap();
        let gathered = c.all_gather_u64(10 + rank as u64).wait().unwrap();
        c.barrier().unwrap();
        // Operations queue in order: submit two, then wait for both.
        let a = c.all_reduce_sum(vec![1.0; 10]);
        let b = c.all_reduce_sum(vec![2.0; 20]);
        (got, gathered, a.wait().unwrap(), b.wait().unwrap())
    });
    for (got, gathered, a, b) in results {
        assert_eq!(got, vec![1.0; 300]);
        assert_eq!(gathered, vec![10, 11, 12]);
        assert_eq!((a, b), (vec![3.0; 10], vec![6.0; 20]));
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
    let started = Instant::now();
    let results = job(3, |rank, c| {
        if rank == 2 {
            drop(c); // dies after joining
            return Ok(Vec::new());
        }
        c.all_reduce_sum(vec![1.0; 10_000]).wait()
    });
    assert!(started.elapsed() < Duration::from_secs(10), "took {:?}", started.elapsed());
    let e0 = results[0].as_ref().unwrap_err().to_string();
    assert!(e0.contains("rank 2"), "{e0}");
    assert!(results[1].is_err(), "rank 1 must stop too");
}

#[test]
fn a_stalled_peer_stops_every_other_rank_within_the_timeout() {
    let started = Instant::now();
    let results = job(3, move |rank, c| {
        if rank == 2 {
            std::thread::sleep(Duration::from_secs(6)); // alive, but never joins the collective
            return Ok(Vec::new());
        }
        let result = c.all_reduce_sum(vec![1.0; 1_000_000]).wait();
        assert!(started.elapsed() < Duration::from_secs(5), "rank {rank} waited {:?}", started.elapsed());
        result
    });
    let e0 = results[0].as_ref().unwrap_err().to_string();
    assert!(e0.contains("rank 2") && e0.contains("within 2 s"), "{e0}");
    assert!(results[1].is_err());
}
