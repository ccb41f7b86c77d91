//! The metrics endpoint against clients that misbehave: one that stalls or trickles must not
//! hold up a scrape or a liveness probe, and one that sends without end must not grow the process.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

fn serving() -> SocketAddr {
    let registry = scenemotion_telemetry::registry(&[("job", "test".into())]).unwrap();
    let steps = prometheus::IntCounter::new("steps_total", "Steps taken").unwrap();
    registry.register(Box::new(steps.clone())).unwrap();
    steps.inc_by(3);
    scenemotion_telemetry::serve(registry, "127.0.0.1:0").unwrap().0
}

/// Sends `request` and reads the response until the server closes; fails if it takes longer
/// than `within`.
fn exchange(addr: SocketAddr, request: &[u8], within: Duration) -> String {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(within)).unwrap();
    stream.write_all(request).unwrap();
    let mut response = Vec::new();
    stream.read_to_end(&mut response).expect("a response within the time");
    String::from_utf8_lossy(&response).into_owned()
}

#[test]
fn a_stalled_client_holds_up_no_other_request() {
    let addr = serving();
    // Half a request, and then nothing.
    let mut stalled = TcpStream::connect(addr).unwrap();
    stalled.write_all(b"GET /metr").unwrap();
    // Well inside the server's 5 s for the stalled client, both are answered.
    let health = exchange(addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", Duration::from_secs(3));
    assert!(health.starts_with("HTTP/1.1 200 OK") && health.ends_with("ok\n"), "{health}");
    let metrics = exchange(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n", Duration::from_secs(3));
    assert!(metrics.contains("scenemotion_steps_total{job=\"test\"} 3"), "{metrics}");
    // The stalled client is let go in the end, unanswered.
    stalled.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let started = Instant::now();
    let mut rest = Vec::new();
    let _ = stalled.read_to_end(&mut rest);
    assert!(rest.is_empty() && started.elapsed() < Duration::from_secs(30), "{rest:?}");
}

#[test]
fn a_request_without_end_is_cut_off_and_refused() {
    let addr = serving();
    let mut stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    stream.write_all(b"GET /metrics HTTP/1.1\r\nX-Filler: ").unwrap();
    // Far more than a request may take; the server stops reading, so a write may fail.
    let filler = vec![b'a'; 64 * 1024];
    for _ in 0..16 {
        if stream.write_all(&filler).is_err() {
            break;
        }
    }
    let mut response = Vec::new();
    let _ = stream.read_to_end(&mut response);
    let response = String::from_utf8_lossy(&response);
    assert!(response.starts_with("HTTP/1.1 431"), "{response}");
    // The endpoint goes on answering.
    let health = exchange(addr, b"GET /healthz HTTP/1.1\r\n\r\n", Duration::from_secs(3));
    assert!(health.starts_with("HTTP/1.1 200 OK"), "{health}");
}

/// A client that sends one byte of its request every `pace` until the server lets it go;
/// returns how long it was held.
fn trickle(addr: SocketAddr, pace: Duration) -> std::thread::JoinHandle<Duration> {
    std::thread::spawn(move || {
        let started = Instant::now();
        let mut stream = TcpStream::connect(addr).unwrap();
        stream.set_nonblocking(true).unwrap();
        let request = b"GET /metrics HTTP/1.1\r\nHost: a-very-slow-client\r\n";
        for byte in request.iter().cycle().take(600) {
            if stream.write_all(&[*byte]).is_err() {
                break;
            }
            std::thread::sleep(pace);
            // Anything but "nothing yet" (the close, a reset) means the server let go.
            let mut probe = [0u8; 1];
            match stream.read(&mut probe) {
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                _ => break,
            }
        }
        started.elapsed()
    })
}

#[test]
fn clients_that_trickle_their_requests_hold_every_slot_yet_health_is_answered_and_scrapes_told_to_retry() {
    let addr = serving();
    // Every slot, each sending a byte of its request every half second: none ever completes it.
    let slow: Vec<_> = (0..16).map(|_| trickle(addr, Duration::from_millis(500))).collect();
    std::thread::sleep(Duration::from_secs(1));
    for _ in 0..3 {
        let health = exchange(addr, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", Duration::from_secs(2));
        assert!(health.starts_with("HTTP/1.1 200 OK") && health.ends_with("ok\n"), "{health}");
        let metrics = exchange(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n", Duration::from_secs(2));
        assert!(
            metrics.starts_with("HTTP/1.1 503 Service Unavailable") && metrics.contains("Retry-After: 1"),
            "{metrics}"
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    // The deadline is for the whole request: each trickling client is let go after about 5 s,
    // though it never paused for longer than half a second.
    for client in slow {
        let held = client.join().unwrap();
        assert!(held >= Duration::from_millis(4500) && held < Duration::from_secs(9), "held for {held:?}");
    }
    // With the slots free again, a scrape is served.
    let metrics = exchange(addr, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n", Duration::from_secs(3));
    assert!(metrics.contains("scenemotion_steps_total{job=\"test\"} 3"), "{metrics}");
}
