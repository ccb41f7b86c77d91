//! Collective communication between the trainer processes of a job, ours because burn's
//! collectives work only inside one process on CUDA.
//!
//! A job finds itself through a rendezvous (`rendezvous`: torchrun-style variables, Slurm, or a
//! Kubernetes indexed Job): rank 0 runs a small store that collects every rank's data address
//! and host identity (host name and boot id) and hands out the table with a fresh session
//! nonce. Every connection proves it belongs to the job with a shared token; strangers are
//! refused and logged. Then the transport (`Transport`, `auto` by default):
//! - `tcp`: every rank in one ring (`ring`): a bandwidth-optimal all-reduce (reduce-scatter then
//!   all-gather, in chunks, sending and receiving at once), broadcast from rank 0, all-gather
//!   of a value.
//! - `shm`: every rank on one host, through one shared-memory segment (`shm`), with the ring's
//!   order of additions, so a sum is the same bits as over TCP.
//! - hierarchical (what `auto` picks for several hosts with several ranks each): the sum within
//!   each host through shared memory, a ring over TCP among one leader per host (its lowest
//!   rank), then the leaders' result to their host. Broadcast goes the same way; all-gathers
//!   of values are sums of one-hot vectors, which are exact.
//!
//! The sockets live on a communication thread with its own tokio runtime; callers submit
//! operations (in the same order on every rank) and may go on working until they need the
//! result, so copying gradients out of the device overlaps their reduction.
//!
//! Invariants: every wait has a time limit, so a dead or stalled peer stops every rank with an
//! error naming the peer; after an error the sockets are closed, which makes the neighbours
//! fail at once too. Only little-endian f32 travels as payload.

pub mod rendezvous;
mod ring;
mod shm;

pub use rendezvous::{Rendezvous, free_fixed_port};

use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use shm::host_identity;

#[derive(Clone, Debug, thiserror::Error)]
pub enum CollectiveError {
    #[error("rendezvous: {0}")]
    Rendezvous(String),
    #[error("peer: {0}")]
    Peer(String),
    #[error("refused: {0}")]
    Refused(String),
    #[error("ranks out of step: {0}")]
    Mismatch(String),
    #[error("the communication thread stopped after an earlier error: {0}")]
    Broken(String),
}

#[derive(Clone, Debug)]
pub struct Options {
    /// The job's shared secret; every connection must present it.
    pub token: String,
    /// How long any single send or receive may wait for a peer.
    pub timeout: Duration,
    /// How long joining (every rank reaching the store and its neighbours) may take.
    pub join_timeout: Duration,
    /// Bytes per message on the ring.
    pub chunk_bytes: usize,
    /// Interface the store and the data listener bind to.
    pub bind_host: String,
    pub transport: Transport,
    /// Bytes of a shared-memory piece per rank (each rank's segment holds three).
    pub shm_piece_bytes: usize,
    /// This host's identity (`host_identity()` by default): ranks with the same one share
    /// memory.
    pub host: String,
}

/// How ranks exchange data.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// Shared memory within a host, TCP between hosts (hierarchical when both are needed).
    #[default]
    Auto,
    /// Every rank in one TCP ring, wherever it is.
    Tcp,
    /// Shared memory only: every rank must be on one host.
    Shm,
}

impl std::str::FromStr for Transport {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Transport::Auto),
            "tcp" => Ok(Transport::Tcp),
            "shm" => Ok(Transport::Shm),
            other => Err(format!("unknown transport `{other}`: expected auto, tcp or shm")),
        }
    }
}

/// What a job ended up using.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Links {
    Tcp,
    Shm,
    Hierarchical,
}

impl Options {
    pub fn new(token: impl Into<String>) -> Self {
        Options {
            token: token.into(),
            timeout: Duration::from_secs(60),
            join_timeout: Duration::from_secs(300),
            chunk_bytes: 1 << 20,
            bind_host: "0.0.0.0".into(),
            transport: Transport::Auto,
            shm_piece_bytes: 256 << 10,
            host: host_identity(),
        }
    }
}

enum Request {
    AllReduce(Vec<f32>, mpsc::Sender<Result<Vec<f32>, CollectiveError>>),
    Broadcast(Vec<f32>, mpsc::Sender<Result<Vec<f32>, CollectiveError>>),
    AllGather(u64, mpsc::Sender<Result<Vec<u64>, CollectiveError>>),
    BytesSent(mpsc::Sender<u64>),
}

/// A result that the communication thread delivers later.
pub struct Pending<T>(mpsc::Receiver<Result<T, CollectiveError>>);

impl<T> Pending<T> {
    fn ready(value: T) -> Self {
        let (tx, rx) = mpsc::channel();
        let _ = tx.send(Ok(value));
        Pending(rx)
    }

    pub fn wait(self) -> Result<T, CollectiveError> {
        self.0.recv().unwrap_or_else(|_| Err(CollectiveError::Broken("the communication thread is gone".into())))
    }
}

/// This rank's end of the job's ring.
pub struct Collective {
    pub rank: usize,
    pub world_size: usize,
    pub links: Links,
    requests: Option<mpsc::Sender<Request>>,
    thread: Option<JoinHandle<()>>,
}

impl Collective {
    /// Joins the job described by `rv`; returns once every rank has joined and its links are up.
    pub fn connect(rv: &Rendezvous, options: Options) -> Result<Self, CollectiveError> {
        let (requests, inbox) = mpsc::channel::<Request>();
        let (ready_tx, ready_rx) = mpsc::channel();
        let rv_thread = rv.clone();
        let thread = std::thread::Builder::new()
            .name(format!("collective-{}", rv.rank))
            .spawn(move || {
                let runtime = match tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build() {
                    Ok(rt) => rt,
                    Err(e) => {
                        let _ = ready_tx.send(Err(CollectiveError::Peer(format!("tokio runtime: {e}"))));
                        return;
                    }
                };
                let connected = if rv_thread.world_size == 1 {
                    Ok(Connected::single())
                } else {
                    connect(&runtime, &rv_thread, &options)
                };
                match connected {
                    Ok(c) => {
                        let _ = ready_tx.send(Ok(c.links));
                        serve(runtime, c, inbox);
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| CollectiveError::Peer(format!("starting the communication thread: {e}")))?;
        let links =
            ready_rx.recv().unwrap_or_else(|_| Err(CollectiveError::Broken("the communication thread died".into())))?;
        tracing::debug!(rank = rv.rank, world_size = rv.world_size, ?links, "collective up");
        Ok(Collective {
            rank: rv.rank,
            world_size: rv.world_size,
            links,
            requests: Some(requests),
            thread: Some(thread),
        })
    }

    fn submit<T>(&self, make: impl FnOnce(mpsc::Sender<Result<T, CollectiveError>>) -> Request) -> Pending<T> {
        let (tx, rx) = mpsc::channel();
        if let Some(requests) = &self.requests {
            let _ = requests.send(make(tx));
        }
        Pending(rx)
    }

    /// Starts summing `data` over all ranks; every rank must submit the same sequence of
    /// operations with the same lengths.
    pub fn all_reduce_sum(&self, data: Vec<f32>) -> Pending<Vec<f32>> {
        if self.world_size == 1 {
            return Pending::ready(data);
        }
        self.submit(|tx| Request::AllReduce(data, tx))
    }

    /// Rank 0's `data` on every rank.
    pub fn broadcast(&self, data: Vec<f32>) -> Pending<Vec<f32>> {
        if self.world_size == 1 {
            return Pending::ready(data);
        }
        self.submit(|tx| Request::Broadcast(data, tx))
    }

    /// Every rank's `value`, indexed by rank.
    pub fn all_gather_u64(&self, value: u64) -> Pending<Vec<u64>> {
        if self.world_size == 1 {
            return Pending::ready(vec![value]);
        }
        self.submit(|tx| Request::AllGather(value, tx))
    }

    /// Every rank's `bytes`, indexed by rank; ranks may give different lengths. Built on the
    /// sum: after gathering the lengths, each rank writes its bytes, three to an f32 (an
    /// integer below 2^24, exact in f32), at its own place in a buffer of zeros, and the sum of
    /// one integer and zeros is that integer in any order of summation.
    pub fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>, CollectiveError> {
        if self.world_size == 1 {
            return Ok(vec![bytes.to_vec()]);
        }
        let lengths = self.all_gather_u64(bytes.len() as u64).wait()?;
        let words: Vec<usize> = lengths.iter().map(|&len| (len as usize).div_ceil(3)).collect();
        let starts: Vec<usize> = words.iter().scan(0, |at, &w| Some(std::mem::replace(at, *at + w))).collect();
        let mut buffer = vec![0f32; words.iter().sum()];
        for (word, three) in buffer[starts[self.rank]..].iter_mut().zip(bytes.chunks(3)) {
            let value = three.iter().rev().fold(0u32, |v, &b| (v << 8) | u32::from(b));
            *word = value as f32;
        }
        let summed = self.all_reduce_sum(buffer).wait()?;
        Ok(lengths
            .iter()
            .zip(starts)
            .map(|(&len, start)| {
                let mut out = Vec::with_capacity(len as usize);
                for &word in &summed[start..start + (len as usize).div_ceil(3)] {
                    out.extend_from_slice(&(word as u32).to_le_bytes()[..3]);
                }
                out.truncate(len as usize);
                out
            })
            .collect())
    }

    /// Returns when every rank has reached it.
    pub fn barrier(&self) -> Result<(), CollectiveError> {
        self.all_gather_u64(0).wait().map(|_| ())
    }

    /// Payload and header bytes this rank has sent so far.
    pub fn bytes_sent(&self) -> u64 {
        let (tx, rx) = mpsc::channel();
        if let Some(requests) = &self.requests {
            let _ = requests.send(Request::BytesSent(tx));
        }
        rx.recv().unwrap_or(0)
    }
}

impl Drop for Collective {
    fn drop(&mut self) {
        self.requests.take();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// This rank's links, as `connect` made them.
struct Connected {
    links: Links,
    ring: Option<ring::Ring>,
    local: Option<shm::LocalGroup>,
    world_size: usize,
    rank: usize,
}

impl Connected {
    fn single() -> Self {
        Connected { links: Links::Tcp, ring: None, local: None, world_size: 1, rank: 0 }
    }
}

/// Rendezvous, then the links the transport asks for.
fn connect(runtime: &tokio::runtime::Runtime, rv: &Rendezvous, opts: &Options) -> Result<Connected, CollectiveError> {
    let deadline = Instant::now() + opts.join_timeout;
    let (table, data) = runtime.block_on(ring::rendezvous(rv, opts, &opts.host, deadline))?;
    let n = rv.world_size;
    let local: Vec<usize> = (0..n).filter(|&r| table.hosts[r] == table.hosts[rv.rank]).collect();
    let leaders: Vec<usize> = (0..n).filter(|&r| (0..r).all(|q| table.hosts[q] != table.hosts[r])).collect();
    let links = match opts.transport {
        Transport::Tcp => Links::Tcp,
        Transport::Shm if leaders.len() == 1 => Links::Shm,
        Transport::Shm => {
            return Err(CollectiveError::Rendezvous(format!(
                "distributed.transport = \"shm\" needs every rank on one host; the ranks are on {} hosts",
                leaders.len()
            )));
        }
        Transport::Auto if leaders.len() == 1 => Links::Shm,
        Transport::Auto if leaders.len() == n => Links::Tcp,
        Transport::Auto => Links::Hierarchical,
    };
    tracing::info!(rank = rv.rank, ?links, hosts = leaders.len(), local_ranks = local.len(), "links between ranks");
    let ring_members = match links {
        Links::Tcp => Some((0..n).collect::<Vec<_>>()),
        Links::Hierarchical if leaders.contains(&rv.rank) => Some(leaders),
        _ => None,
    };
    let ring = match ring_members {
        Some(members) => Some(runtime.block_on(ring::Ring::connect(rv.rank, members, &table, data, opts, deadline))?),
        None => {
            drop(data);
            None
        }
    };
    let local = match links {
        Links::Shm | Links::Hierarchical if local.len() > 1 => {
            let me = local.iter().position(|&r| r == rv.rank).expect("a member of its own host");
            let key = shm::SegmentKey { token: &opts.token, nonce: table.nonce, host: &table.hosts[rv.rank] };
            Some(shm::LocalGroup::join(local, me, &key, opts.shm_piece_bytes, opts.timeout, deadline)?)
        }
        _ => None,
    };
    Ok(Connected { links, ring, local, world_size: n, rank: rv.rank })
}

/// The communication thread: runs requests in order; after the first error it closes the
/// links (so the neighbours notice at once) and answers every later request with that error.
fn serve(runtime: tokio::runtime::Runtime, links: Connected, inbox: mpsc::Receiver<Request>) {
    let mut state = Served { links: Some(links), broken: None, bytes_sent: 0 };
    for request in inbox {
        match request {
            Request::AllReduce(mut data, reply) => {
                let _ = reply.send(state.run(|c| all_reduce(&runtime, c, &mut data)).map(|()| data));
            }
            Request::Broadcast(mut data, reply) => {
                let _ = reply.send(state.run(|c| broadcast(&runtime, c, &mut data)).map(|()| data));
            }
            Request::AllGather(value, reply) => {
                let _ = reply.send(state.run(|c| all_gather_u64(&runtime, c, value)));
            }
            Request::BytesSent(reply) => {
                let _ = reply.send(state.links.as_ref().map_or(state.bytes_sent, bytes_sent));
            }
        }
    }
}

fn bytes_sent(c: &Connected) -> u64 {
    c.ring.as_ref().map_or(0, |r| r.bytes_sent) + c.local.as_ref().map_or(0, |l| l.bytes_written)
}

fn all_reduce(rt: &tokio::runtime::Runtime, c: &mut Connected, data: &mut [f32]) -> Result<(), CollectiveError> {
    if let Some(local) = c.local.as_mut() {
        local.all_reduce_sum(data)?;
    }
    if let Some(ring) = c.ring.as_mut() {
        rt.block_on(ring.all_reduce_sum(data))?;
    }
    if c.links == Links::Hierarchical
        && let Some(local) = c.local.as_mut()
    {
        local.broadcast_from_first(data)?;
    }
    Ok(())
}

fn broadcast(rt: &tokio::runtime::Runtime, c: &mut Connected, data: &mut [f32]) -> Result<(), CollectiveError> {
    // Rank 0 leads its host and comes first in the leaders' ring.
    if let Some(ring) = c.ring.as_mut() {
        rt.block_on(ring.broadcast(data))?;
    }
    if let Some(local) = c.local.as_mut() {
        local.broadcast_from_first(data)?;
    }
    Ok(())
}

/// Every rank's value: over the TCP ring directly; otherwise as a sum in which each rank fills
/// only its own slot, 16 bits to an f32, which adds exactly.
fn all_gather_u64(rt: &tokio::runtime::Runtime, c: &mut Connected, value: u64) -> Result<Vec<u64>, CollectiveError> {
    if c.links == Links::Tcp
        && let Some(ring) = c.ring.as_mut()
    {
        return rt.block_on(ring.all_gather_u64(value));
    }
    let (n, rank) = (c.world_size, c.rank);
    let mut slots = vec![0f32; 4 * n];
    for (k, slot) in slots[4 * rank..4 * rank + 4].iter_mut().enumerate() {
        *slot = ((value >> (16 * k)) & 0xffff) as f32;
    }
    all_reduce(rt, c, &mut slots)?;
    Ok(slots.chunks_exact(4).map(|s| s.iter().enumerate().map(|(k, &v)| (v as u64) << (16 * k)).sum()).collect())
}

struct Served {
    links: Option<Connected>,
    broken: Option<CollectiveError>,
    bytes_sent: u64,
}

impl Served {
    /// Runs `op` on the links.
    fn run<T>(&mut self, op: impl FnOnce(&mut Connected) -> Result<T, CollectiveError>) -> Result<T, CollectiveError> {
        if let Some(e) = &self.broken {
            return Err(e.clone());
        }
        let Some(links) = self.links.as_mut() else {
            return Err(CollectiveError::Broken("no links".into()));
        };
        let result = op(links);
        if let Err(e) = &result {
            tracing::error!("collective: {e}");
            if let Some(local) = &links.local {
                local.mark_broken(&e.to_string());
            }
            self.bytes_sent = bytes_sent(links);
            self.links = None;
            self.broken = Some(CollectiveError::Broken(e.to_string()));
        }
        result
    }
}
