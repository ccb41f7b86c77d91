//! Collective communication between the trainer processes of a job, ours because burn's
//! collectives work only inside one process on CUDA.
//!
//! A job finds itself through a rendezvous (`rendezvous`: torchrun-style variables, Slurm, or a
//! Kubernetes indexed Job): rank 0 runs a small store that collects every rank's data address
//! and hands out the table; then each rank connects to its right neighbour in a ring. Every
//! connection proves it belongs to the job with a shared token; strangers are refused and
//! logged. On the ring: a bandwidth-optimal all-reduce (reduce-scatter then all-gather, in
//! chunks, sending and receiving at once), broadcast from rank 0, all-gather of a value, and a
//! barrier.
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

pub use rendezvous::Rendezvous;

use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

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
}

impl Options {
    pub fn new(token: impl Into<String>) -> Self {
        Options {
            token: token.into(),
            timeout: Duration::from_secs(60),
            join_timeout: Duration::from_secs(300),
            chunk_bytes: 1 << 20,
            bind_host: "0.0.0.0".into(),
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
    requests: Option<mpsc::Sender<Request>>,
    thread: Option<JoinHandle<()>>,
}

impl Collective {
    /// Joins the job described by `rv`; returns once every rank has joined and the ring is up.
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
                let ring = if rv_thread.world_size == 1 {
                    None
                } else {
                    match runtime.block_on(ring::Ring::connect(&rv_thread, &options)) {
                        Ok(ring) => Some(ring),
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    }
                };
                let _ = ready_tx.send(Ok(()));
                serve(runtime, ring, inbox);
            })
            .map_err(|e| CollectiveError::Peer(format!("starting the communication thread: {e}")))?;
        ready_rx.recv().unwrap_or_else(|_| Err(CollectiveError::Broken("the communication thread died".into())))?;
        tracing::debug!(rank = rv.rank, world_size = rv.world_size, "ring up");
        Ok(Collective { rank: rv.rank, world_size: rv.world_size, requests: Some(requests), thread: Some(thread) })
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

/// The communication thread: runs requests in order; after the first error it closes the
/// ring (so the neighbours notice at once) and answers every later request with that error.
fn serve(runtime: tokio::runtime::Runtime, ring: Option<ring::Ring>, inbox: mpsc::Receiver<Request>) {
    let mut state = Served { ring, broken: None, bytes_sent: 0 };
    for request in inbox {
        match request {
            Request::AllReduce(mut data, reply) => {
                let result =
                    state.run(&runtime, |r| Box::pin(async move { r.all_reduce_sum(&mut data).await.map(|()| data) }));
                let _ = reply.send(result);
            }
            Request::Broadcast(mut data, reply) => {
                let result =
                    state.run(&runtime, |r| Box::pin(async move { r.broadcast(&mut data).await.map(|()| data) }));
                let _ = reply.send(result);
            }
            Request::AllGather(value, reply) => {
                let result = state.run(&runtime, move |r| Box::pin(r.all_gather_u64(value)));
                let _ = reply.send(result);
            }
            Request::BytesSent(reply) => {
                let _ = reply.send(state.ring.as_ref().map_or(state.bytes_sent, |r| r.bytes_sent));
            }
        }
    }
}

type RingFuture<'a, T> = std::pin::Pin<Box<dyn std::future::Future<Output = Result<T, CollectiveError>> + 'a>>;

struct Served {
    ring: Option<ring::Ring>,
    broken: Option<CollectiveError>,
    bytes_sent: u64,
}

impl Served {
    /// Runs `op` on the ring.
    fn run<T>(
        &mut self,
        runtime: &tokio::runtime::Runtime,
        op: impl for<'a> FnOnce(&'a mut ring::Ring) -> RingFuture<'a, T>,
    ) -> Result<T, CollectiveError> {
        if let Some(e) = &self.broken {
            return Err(e.clone());
        }
        let Some(ring) = self.ring.as_mut() else {
            return Err(CollectiveError::Broken("no ring".into()));
        };
        let result = runtime.block_on(op(ring));
        if let Err(e) = &result {
            tracing::error!("collective: {e}");
            self.bytes_sent = ring.bytes_sent;
            self.ring = None;
            self.broken = Some(CollectiveError::Broken(e.to_string()));
        }
        result
    }
}
