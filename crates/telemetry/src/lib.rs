//! Prometheus metrics for scenemotion's processes: the metric names (they live here, once),
//! a registry per process with `job` and role labels, and a small HTTP endpoint serving
//! `/metrics` (text exposition format) and `/healthz`; and TensorBoard event files, the
//! history a run leaves behind.

pub mod events;
pub mod trainer;
pub mod worker;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use prometheus::{Encoder, Registry, TextEncoder};

#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    #[error("cannot listen for metrics on {addr}: {source}")]
    Bind { addr: String, source: std::io::Error },
    #[error("metric registration: {0}")]
    Register(#[from] prometheus::Error),
}

/// A registry whose metrics all carry the given constant labels (`job`, `rank`, ...).
pub fn registry(labels: &[(&str, String)]) -> Result<Registry, TelemetryError> {
    let labels = labels.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    Ok(Registry::new_custom(Some("scenemotion".into()), Some(labels))?)
}

/// How long a connection may take in all, from its acceptance to the response's last byte: a
/// deadline for the whole exchange, not for each read, so a client that trickles a byte at a
/// time is let go as surely as one that stalls.
const REQUEST_DEADLINE: Duration = Duration::from_secs(5);
/// The most bytes a request line and its headers may take (Prometheus sends a few hundred).
const MOST_REQUEST_BYTES: u64 = 16 * 1024;
/// Connections answered at once, each on a thread of its own.
const MOST_CONNECTIONS: usize = 16;
/// With every slot taken, a further connection is answered on the accepting thread within
/// this time: `/healthz` as usual (a liveness probe sends its request at once), anything else
/// `503`; a client too slow for it gets no answer.
const BUSY_DEADLINE: Duration = Duration::from_millis(250);

/// Serves `/metrics` and `/healthz` for `registry` on `addr` (port 0 picks a free port) from
/// a background thread; returns the bound address. Each connection is answered on a thread of
/// its own, so a client that stalls (or never sends its request) holds up only itself, for at
/// most REQUEST_DEADLINE: a scrape or a liveness probe beside it is answered at once. When
/// MOST_CONNECTIONS slow clients hold every slot, `/healthz` is still answered and a scrape
/// gets `503 Service Unavailable`, never a dropped connection.
pub fn serve(registry: Registry, addr: &str) -> Result<(SocketAddr, JoinHandle<()>), TelemetryError> {
    let listener = TcpListener::bind(addr).map_err(|source| TelemetryError::Bind { addr: addr.into(), source })?;
    let bound = listener.local_addr().map_err(|source| TelemetryError::Bind { addr: addr.into(), source })?;
    let open = Arc::new(AtomicUsize::new(0));
    let handle = std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            for stream in listener.incoming().flatten() {
                if open.fetch_add(1, Ordering::AcqRel) >= MOST_CONNECTIONS {
                    open.fetch_sub(1, Ordering::AcqRel);
                    if let Err(e) = respond(stream, None, Instant::now() + BUSY_DEADLINE) {
                        tracing::debug!("metrics request with every slot taken: {e}");
                    }
                    continue;
                }
                let (registry, slot) = (registry.clone(), Slot(Arc::clone(&open)));
                let answered = std::thread::Builder::new().name("metrics-request".into()).spawn(move || {
                    let _slot = slot;
                    if let Err(e) = respond(stream, Some(&registry), Instant::now() + REQUEST_DEADLINE) {
                        tracing::debug!("metrics request: {e}");
                    }
                });
                if let Err(e) = answered {
                    tracing::debug!("metrics request: no thread for it: {e}");
                }
            }
        })
        .map_err(|source| TelemetryError::Bind { addr: addr.into(), source })?;
    Ok((bound, handle))
}

/// One of the open connections, given back when its thread ends (or is never started).
struct Slot(Arc<AtomicUsize>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// A connection whose every read and write must end by `deadline`.
struct Deadlined<'a> {
    stream: &'a TcpStream,
    deadline: Instant,
}

impl Deadlined<'_> {
    /// The time left, or a time-out error once it is spent.
    fn left(&self) -> std::io::Result<Duration> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "the request's deadline passed"));
        }
        Ok(left)
    }
}

impl Read for Deadlined<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.stream.set_read_timeout(Some(self.left()?))?;
        self.stream.read(buf)
    }
}

impl Write for Deadlined<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.stream.set_write_timeout(Some(self.left()?))?;
        self.stream.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.stream.flush()
    }
}

/// Answers one request by `deadline`; without a registry (every slot taken) only `/healthz`
/// is served and the rest is told to come back.
fn respond(stream: TcpStream, registry: Option<&Registry>, deadline: Instant) -> std::io::Result<()> {
    let mut connection = Deadlined { stream: &stream, deadline };
    // Bounded, so that a client streaming bytes without an end cannot grow this process.
    let mut reader = BufReader::new((&mut connection).take(MOST_REQUEST_BYTES));
    let mut request_line = String::new();
    reader.read_line(&mut request_line)?;
    // Read the headers through the blank line: closing with unread request bytes would reset
    // the connection and the client could lose the response.
    let mut header = String::new();
    while reader.read_line(&mut header)? > 0 && header.trim_end() != "" {
        header.clear();
    }
    let too_large = reader.get_ref().limit() == 0;
    drop(reader);
    let path = request_line.split_whitespace().nth(1).unwrap_or("");
    let (status, content_type, body) = match (path, registry) {
        _ if too_large => {
            ("431 Request Header Fields Too Large", "text/plain".to_owned(), b"request too large\n".to_vec())
        }
        ("/healthz", _) => ("200 OK", "text/plain".to_owned(), b"ok\n".to_vec()),
        ("/metrics", Some(registry)) => {
            let mut body = Vec::new();
            let encoder = TextEncoder::new();
            encoder.encode(&registry.gather(), &mut body).map_err(std::io::Error::other)?;
            ("200 OK", encoder.format_type().to_owned(), body)
        }
        ("/metrics", None) => (
            "503 Service Unavailable",
            "text/plain".to_owned(),
            format!("{MOST_CONNECTIONS} connections are being answered; retry\n").into_bytes(),
        ),
        _ => ("404 Not Found", "text/plain".to_owned(), b"not found\n".to_vec()),
    };
    let retry = if status.starts_with("503") { "Retry-After: 1\r\n" } else { "" };
    write!(
        connection,
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n{retry}Connection: close\r\n\r\n",
        body.len()
    )?;
    connection.write_all(&body)
}

/// Histogram buckets for durations from 1 ms to about 30 s.
pub fn duration_buckets() -> Vec<f64> {
    prometheus::exponential_buckets(0.001, 2.0, 16).expect("valid buckets")
}
