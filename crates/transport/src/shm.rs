//! Shared-memory transport with iceoryx2: one publish-subscribe service per (trainer rank,
//! worker), so each trainer reads its workers' batches strictly in order. A worker loans a
//! slice of shared memory, builds the batch in place and sends it; the trainer reads it where
//! it lies.
//!
//! Guarding against iceoryx2's pitfalls: the publisher waits for its subscriber before the
//! first send (messages sent before a subscriber connects are lost) and checks that every send
//! reached it; a full subscriber queue blocks the worker (nothing is dropped), but a dead or
//! stalled trainer makes it fail after a time limit instead of waiting forever; stale resources
//! of dead processes are removed on start; free space in `/dev/shm` is checked up front, since
//! a too-small tmpfs is not noticed at creation and kills the writer with SIGBUS later.
//!
//! One process holds one iceoryx2 node at a time: dead-node cleanup judges liveness by file
//! locks, and a process can always take its own locks, so it would take its own second node for
//! dead and remove it.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSub;
use scenemotion_samples::BatchRef;

use crate::{BatchSource, Plan, Position, Received, ReceivedBatch, TransportError};

/// Batches a trainer's queue holds per worker before the worker blocks.
pub const QUEUE_DEPTH: usize = 2;

pub type SharedSample = Sample<ipc::Service, [u8], ()>;
type PubSubFactory = PubSub<ipc::Service, [u8], ()>;

/// The service carrying worker `worker`'s batches for trainer `rank` of job `job`.
pub fn service_name(job: &str, rank: usize, worker: usize) -> String {
    format!("scenemotion/{job}/rank{rank}/worker{worker}")
}

fn node(name: &str) -> Result<Node<ipc::Service>, TransportError> {
    let name: NodeName = name.try_into().map_err(|e| TransportError::ipc("node name", e))?;
    let node = NodeBuilder::new()
        .name(&name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| TransportError::ipc("node", e))?;
    // Remove what dead processes (a killed worker or trainer) left behind.
    node.try_cleanup_dead_nodes();
    Ok(node)
}

fn service(node: &Node<ipc::Service>, name: &str) -> Result<PubSubFactory, TransportError> {
    let name: ServiceName = name.try_into().map_err(|e| TransportError::ipc("service name", e))?;
    node.service_builder(&name)
        .publish_subscribe::<[u8]>()
        .payload_alignment(Alignment::new(64).expect("power of two"))
        .subscriber_max_buffer_size(QUEUE_DEPTH)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        // A full queue must block the worker, never overwrite a batch the trainer has not read.
        .enable_safe_overflow(false)
        .max_publishers(2)
        .max_subscribers(1)
        .open_or_create()
        .map_err(|e| TransportError::ipc("service", e))
}

/// Fails early, before anything is mapped, when `/dev/shm` cannot hold the worst case of
/// `publishers` workers publishing batches of `batch_bytes`.
pub fn check_shm_space(batch_bytes: usize, publishers: usize) -> Result<(), TransportError> {
    // Worst case per publisher: (loans + subscriber queue + borrowed) samples of full size.
    // Its segment is sparse until written, so every publisher of the host is counted at once:
    // checked one by one, each would pass and the last to fill its pages would die of SIGBUS.
    let needed = (publishers * (1 + QUEUE_DEPTH + 2) * batch_bytes) as u64;
    let stat = match rustix::fs::statvfs("/dev/shm") {
        Ok(stat) => stat,
        // No /dev/shm to measure: iceoryx2 reports what it finds when it maps its segments.
        Err(rustix::io::Errno::NOENT) => return Ok(()),
        Err(e) => {
            return Err(TransportError::Ipc { what: "shared memory", message: format!("measuring /dev/shm: {e}") });
        }
    };
    let free = stat.f_bavail * stat.f_frsize;
    if free < needed {
        return Err(TransportError::ShmTooSmall { path: "/dev/shm".into(), free, needed });
    }
    Ok(())
}

/// A worker's end: publishes batches to one trainer.
pub struct BatchPublisher {
    _node: Node<ipc::Service>,
    service: PubSubFactory,
    publisher: Publisher<ipc::Service, [u8], ()>,
    trainer_gone: Arc<AtomicBool>,
    stop: &'static AtomicBool,
    connected: bool,
    connect_timeout: Duration,
}

impl BatchPublisher {
    /// `stall_timeout`: how long a send may wait for a trainer that does not take batches;
    /// `stop`, once set, ends such a wait with `TransportError::Stopped`.
    pub fn new(
        job: &str,
        rank: usize,
        worker: usize,
        max_batch_bytes: usize,
        stall_timeout: Duration,
        stop: &'static AtomicBool,
    ) -> Result<Self, TransportError> {
        check_shm_space(max_batch_bytes, 1)?;
        let node = node(&format!("scenemotion-{job}-worker-{rank}-{worker}"))?;
        let service = service(&node, &service_name(job, rank, worker))?;
        let trainer_gone = Arc::new(AtomicBool::new(false));
        let gone = trainer_gone.clone();
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_batch_bytes)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                if stop.load(Ordering::Relaxed) {
                    return BackpressureAction::DiscardDataAndFail;
                }
                if info.elapsed_time > stall_timeout {
                    gone.store(true, Ordering::Relaxed);
                    return BackpressureAction::DiscardDataAndFail;
                }
                std::thread::sleep(Duration::from_micros(200));
                BackpressureAction::Retry
            })
            .create()
            .map_err(|e| TransportError::ipc("publisher", e))?;
        Ok(BatchPublisher {
            _node: node,
            service,
            publisher,
            trainer_gone,
            stop,
            connected: false,
            connect_timeout: stall_timeout,
        })
    }

    /// Waits until the trainer's subscriber is there, so no batch is sent into the void.
    fn wait_for_subscriber(&mut self) -> Result<(), TransportError> {
        let started = Instant::now();
        while self.service.dynamic_config().number_of_subscribers() == 0 {
            if self.stop.load(Ordering::Relaxed) {
                return Err(TransportError::Stopped);
            }
            if started.elapsed() > self.connect_timeout {
                return Err(TransportError::TrainerGone(format!(
                    "no trainer subscribed within {} s",
                    self.connect_timeout.as_secs()
                )));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        self.publisher.update_connections().map_err(|e| TransportError::ipc("connect", e))?;
        self.connected = true;
        Ok(())
    }

    /// Loans `bytes` of shared memory, lets `build` write the batch in place, and sends it.
    /// Blocks while the trainer's queue is full; returns how long the send waited. A send
    /// that reached nobody (a connection not yet complete) is built and sent again, up to the
    /// stall timeout.
    pub fn publish<E>(
        &mut self,
        bytes: usize,
        mut build: impl FnMut(&mut [u8]) -> Result<(), E>,
    ) -> Result<Result<Duration, E>, TransportError> {
        let started = Instant::now();
        loop {
            if !self.connected {
                self.wait_for_subscriber()?;
            }
            let sample = self.publisher.loan_slice_uninit(bytes).map_err(|e| TransportError::ipc("loan", e))?;
            let mut sample = sample.write_from_fn(|_| 0u8);
            if let Err(e) = build(sample.payload_mut()) {
                return Ok(Err(e));
            }
            let sending = Instant::now();
            match sample.send() {
                Ok(n) if n > 0 => return Ok(Ok(sending.elapsed())),
                // Reached nobody: the connection is being (re)established, for instance while the
                // trainer's subscriber takes in a restarted worker. Build and send it again; a
                // copy that arrives twice is dropped by the trainer as stale.
                Ok(_) if self.stop.load(Ordering::Relaxed) => return Err(TransportError::Stopped),
                Ok(_) if started.elapsed() < self.connect_timeout => {
                    std::thread::sleep(Duration::from_millis(5));
                    self.publisher.update_connections().map_err(|e| TransportError::ipc("connect", e))?;
                }
                Ok(_) => {
                    return Err(TransportError::TrainerGone(format!(
                        "no batch reached the trainer's subscriber for {} s",
                        self.connect_timeout.as_secs()
                    )));
                }
                Err(_) if self.stop.load(Ordering::Relaxed) => return Err(TransportError::Stopped),
                Err(e) if self.trainer_gone.load(Ordering::Relaxed) => {
                    return Err(TransportError::TrainerGone(format!(
                        "it took no batch within the stall timeout ({e:?})"
                    )));
                }
                Err(e) => return Err(TransportError::ipc("send", e)),
            }
        }
    }
}

/// A trainer's end: reads the batches of its `workers` workers in plan order.
pub struct ShmSource {
    _node: Node<ipc::Service>,
    subscribers: Vec<Subscriber<ipc::Service, [u8], ()>>,
    plan: Plan,
    next: Option<Position>,
    stall_timeout: Duration,
    /// Batches dropped because they were older than the one expected: the repeats a restarted
    /// worker's predecessor had already queued.
    pub stale_dropped: u64,
}

impl ShmSource {
    pub fn new(
        job: &str,
        rank: usize,
        workers: usize,
        plan: Plan,
        from: Position,
        stall_timeout: Duration,
    ) -> Result<Self, TransportError> {
        let node = node(&format!("scenemotion-{job}-trainer-{rank}"))?;
        let mut subscribers = Vec::with_capacity(workers);
        for worker in 0..workers {
            let service = service(&node, &service_name(job, rank, worker))?;
            subscribers.push(
                service
                    .subscriber_builder()
                    .buffer_size(QUEUE_DEPTH)
                    .create()
                    .map_err(|e| TransportError::ipc("subscriber", e))?,
            );
        }
        let next = Some(from).filter(|p| plan.contains(*p));
        Ok(ShmSource { _node: node, subscribers, plan, next, stall_timeout, stale_dropped: 0 })
    }
}

fn position_of(sample: &SharedSample, worker: usize) -> Result<Position, TransportError> {
    let batch = BatchRef::parse(sample.payload()).map_err(|source| TransportError::Layout { worker, source })?;
    Ok(Position { epoch: batch.epoch, batch: batch.batch_index })
}

impl BatchSource for ShmSource {
    fn next_batch(&mut self) -> Result<Option<ReceivedBatch<'_>>, TransportError> {
        let Some(expected) = self.next else { return Ok(None) };
        let worker = self.plan.worker_of(expected, self.subscribers.len());
        let subscriber = &self.subscribers[worker];
        let started = Instant::now();
        let mut idle = 0u32;
        loop {
            match subscriber.receive().map_err(|e| TransportError::ipc("receive", e))? {
                Some(sample) => {
                    let got = position_of(&sample, worker)?;
                    if got < expected {
                        self.stale_dropped += 1;
                        continue;
                    }
                    if got > expected {
                        return Err(TransportError::Gap { worker, expected, got });
                    }
                    self.next = self.plan.next(expected);
                    return Ok(Some(ReceivedBatch { inner: Received::Shared(sample) }));
                }
                None => {
                    if started.elapsed() > self.stall_timeout {
                        return Err(TransportError::Stalled {
                            worker,
                            expected,
                            seconds: self.stall_timeout.as_secs(),
                        });
                    }
                    // Spin briefly for low latency, then back off.
                    idle += 1;
                    if idle < 200 {
                        std::hint::spin_loop();
                    } else {
                        std::thread::sleep(Duration::from_micros(100));
                    }
                }
            }
        }
    }

    fn position(&self) -> Option<Position> {
        self.next
    }
}
