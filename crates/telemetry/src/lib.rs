//! Prometheus metrics for scenemotion's processes: the metric names (they live here, once),
//! a registry per process with `job` and role labels, and a small HTTP endpoint serving
//! `/metrics` (text exposition format) and `/healthz`; and TensorBoard event files, the
//! history a run leaves behind.

pub mod events;
pub mod trainer;
pub mod worker;

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::thread::JoinHandle;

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

/// Serves `/metrics` and `/healthz` for `registry` on `addr` (port 0 picks a free port) from
/// a background thread; returns the bound address.
pub fn serve(registry: Registry, addr: &str) -> Result<(SocketAddr, JoinHandle<()>), TelemetryError> {
    let listener = TcpListener::bind(addr).map_err(|source| TelemetryError::Bind { addr: addr.into(), source })?;
    let bound = listener.local_addr().map_err(|source| TelemetryError::Bind { addr: addr.into(), source })?;
    let handle = std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            for stream in listener.incoming().flatten() {
                if let Err(e) = respond(stream, &registry) {
                    tracing::debug!("metrics request: {e}");
                }
            }
        })
        .map_err(|source| TelemetryError::Bind { addr: addr.into(), source })?;
    Ok((bound, handle))
}

fn respond(mut stream: TcpStream, registry: &Registry) -> std::io::Result<()> {
    let mut reader = BufReader::new(&stream);
    let mut request_line = String::new();
    reader.read_line(&mut request_line)?;
    // Read the headers through the blank line: closing with unread request bytes would reset
    // the connection and the client could lose the response.
    let mut header = String::new();
    while reader.read_line(&mut header)? > 0 && header.trim_end() != "" {
        header.clear();
    }
    let path = request_line.split_whitespace().nth(1).unwrap_or("");
    let (status, content_type, body) = match path {
        "/metrics" => {
            let mut body = Vec::new();
            let encoder = TextEncoder::new();
            encoder.encode(&registry.gather(), &mut body).map_err(std::io::Error::other)?;
            ("200 OK", encoder.format_type().to_owned(), body)
        }
        "/healthz" => ("200 OK", "text/plain".to_owned(), b"ok\n".to_vec()),
        _ => ("404 Not Found", "text/plain".to_owned(), b"not found\n".to_vec()),
    };
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )?;
    stream.write_all(&body)
}

/// Histogram buckets for durations from 1 ms to about 30 s.
pub fn duration_buckets() -> Vec<f64> {
    prometheus::exponential_buckets(0.001, 2.0, 16).expect("valid buckets")
}
