//! The wire side: rank 0's store, the authenticated ring connections, and the ring
//! algorithms. Runs inside the communication thread's tokio runtime.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};

use crate::{CollectiveError, Options, Rendezvous};

const STORE_MAGIC: &[u8; 8] = b"SMSTORE2";
const RING_MAGIC: &[u8; 8] = b"SMRING01";
/// Status bytes the store answers a hello with.
const ACCEPTED: u8 = 1;
const REFUSED: u8 = 0;

/// Operation codes in the header that precedes each collective on the ring.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Op {
    AllReduce = 1,
    Broadcast = 2,
    AllGather = 3,
}

/// What the store tells every rank: the session's nonce and, per rank, its data address and
/// its host's identity.
pub struct Table {
    pub nonce: u64,
    pub addrs: Vec<SocketAddr>,
    pub hosts: Vec<String>,
}

/// A ring over some of the job's ranks (all of them, or one per host): `rank` and
/// `world_size` are positions in it, `ranks` maps them to the job's ranks for messages.
pub struct Ring {
    pub rank: usize,
    pub world_size: usize,
    ranks: Vec<usize>,
    left: OwnedReadHalf,
    right: OwnedWriteHalf,
    left_addr: SocketAddr,
    right_addr: SocketAddr,
    timeout: Duration,
    chunk_elements: usize,
    sequence: u64,
    pub bytes_sent: u64,
    scratch: Vec<f32>,
}

async fn within<T>(
    timeout: Duration,
    what: impl FnOnce() -> String,
    fut: impl std::future::Future<Output = std::io::Result<T>>,
) -> Result<T, CollectiveError> {
    match tokio::time::timeout(timeout, fut).await {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(CollectiveError::Peer(format!("{}: {e}", what()))),
        Err(_) => Err(CollectiveError::Peer(format!("{}: no answer within {} s", what(), timeout.as_secs_f64()))),
    }
}

async fn write_hello(stream: &mut TcpStream, magic: &[u8; 8], token: &str, fields: &[u64]) -> std::io::Result<()> {
    stream.write_all(&hello_bytes(magic, token, fields)).await
}

fn hello_bytes(magic: &[u8; 8], token: &str, fields: &[u64]) -> Vec<u8> {
    let mut msg = Vec::with_capacity(64);
    msg.extend_from_slice(magic);
    msg.extend_from_slice(&(token.len() as u32).to_le_bytes());
    msg.extend_from_slice(token.as_bytes());
    for f in fields {
        msg.extend_from_slice(&f.to_le_bytes());
    }
    msg
}

/// A length-prefixed string on a stream, at most 4 KB.
async fn read_text(stream: &mut TcpStream) -> std::io::Result<String> {
    let len = stream.read_u32_le().await? as usize;
    if len > 4096 {
        return Err(std::io::Error::other(format!("a {len}-byte string")));
    }
    let mut bytes = vec![0u8; len];
    stream.read_exact(&mut bytes).await?;
    String::from_utf8(bytes).map_err(|_| std::io::Error::other("not UTF-8"))
}

/// Reads a hello; `None` when the magic or the token is wrong (a stranger).
async fn read_hello(
    stream: &mut TcpStream,
    magic: &[u8; 8],
    token: &str,
    fields: usize,
) -> std::io::Result<Option<Vec<u64>>> {
    let mut head = [0u8; 12];
    stream.read_exact(&mut head).await?;
    let len = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes")) as usize;
    if &head[..8] != magic || len > 4096 {
        return Ok(None);
    }
    let mut got = vec![0u8; len];
    stream.read_exact(&mut got).await?;
    // Compare without an early exit, so timing tells a stranger nothing about the token.
    let same = got.len() == token.len() && got.iter().zip(token.as_bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0;
    let mut values = Vec::with_capacity(fields);
    for _ in 0..fields {
        values.push(stream.read_u64_le().await?);
    }
    Ok(same.then_some(values))
}

/// Rank 0's store: accepts one hello per rank (refusing and logging strangers), then sends
/// every rank the table of data addresses.
pub async fn serve_store(
    listener: TcpListener,
    world_size: usize,
    token: String,
    deadline: Instant,
) -> Result<(), CollectiveError> {
    let mut ranks: Vec<Option<(TcpStream, SocketAddr, String)>> = (0..world_size).map(|_| None).collect();
    while ranks.iter().any(Option::is_none) {
        let left = deadline.saturating_duration_since(Instant::now());
        let missing: Vec<usize> = ranks.iter().enumerate().filter(|(_, r)| r.is_none()).map(|(i, _)| i).collect();
        let (mut stream, peer) =
            within(left, || format!("store: waiting for ranks {missing:?} to join"), listener.accept()).await?;
        let hello = within(
            Duration::from_secs(10),
            || format!("store: hello from {peer}"),
            read_hello(&mut stream, STORE_MAGIC, &token, 3),
        )
        .await;
        match hello {
            Ok(Some(v)) => {
                let (rank, size, port) = (v[0] as usize, v[1] as usize, v[2] as u16);
                let host =
                    match within(Duration::from_secs(10), || format!("store: host of {peer}"), read_text(&mut stream))
                        .await
                    {
                        Ok(host) => host,
                        Err(e) => {
                            tracing::warn!(%peer, "store: dropped a connection: {e}");
                            continue;
                        }
                    };
                if size != world_size || rank >= world_size || ranks[rank].is_some() {
                    tracing::warn!(%peer, rank, size, "store: refused a rank that does not fit this job (world size {world_size})");
                    let _ = stream.write_u8(REFUSED).await;
                    continue;
                }
                ranks[rank] = Some((stream, SocketAddr::new(peer.ip(), port), host));
            }
            Ok(None) => {
                tracing::warn!(%peer, "store: refused a connection without the job's token");
                let _ = stream.write_u8(REFUSED).await;
            }
            Err(e) => tracing::warn!(%peer, "store: dropped a connection: {e}"),
        }
    }
    // A fresh nonce per session, from the operating system's random source, names its
    // shared-memory segments apart from any earlier one's.
    let mut nonce = [0u8; 8];
    rustix::rand::getrandom(&mut nonce, rustix::rand::GetRandomFlags::empty())
        .map_err(|e| CollectiveError::Peer(format!("the operating system's random source: {e}")))?;
    let nonce = u64::from_le_bytes(nonce);
    let mut lines = vec![format!("{nonce:016x}")];
    lines.extend(ranks.iter().map(|r| {
        let (_, addr, host) = r.as_ref().expect("all joined");
        format!("{addr}\t{host}")
    }));
    let encoded = lines.join("\n");
    for (stream, addr, _) in ranks.iter_mut().map(|r| r.as_mut().expect("all joined")) {
        let mut msg = vec![ACCEPTED];
        msg.extend_from_slice(&(encoded.len() as u32).to_le_bytes());
        msg.extend_from_slice(encoded.as_bytes());
        let addr = *addr;
        within(Duration::from_secs(10), || format!("store: sending the table to {addr}"), stream.write_all(&msg))
            .await?;
    }
    Ok(())
}

pub async fn join_store(
    rv: &Rendezvous,
    opts: &Options,
    data_port: u16,
    host: &str,
    deadline: Instant,
) -> Result<Table, CollectiveError> {
    let store = format!("{}:{}", rv.master_addr, rv.master_port);
    // Rank 0 may not be listening yet: retry until the deadline.
    let mut stream = loop {
        match TcpStream::connect(&store).await {
            Ok(s) => break s,
            Err(e) if Instant::now() < deadline => {
                tracing::debug!("store {store} not reachable yet: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => return Err(CollectiveError::Peer(format!("rank 0's store at {store}: {e}"))),
        }
    };
    stream.set_nodelay(true).map_err(|e| CollectiveError::Peer(format!("store {store}: {e}")))?;
    let fields = [rv.rank as u64, rv.world_size as u64, u64::from(data_port)];
    let mut hello = hello_bytes(STORE_MAGIC, &opts.token, &fields);
    hello.extend_from_slice(&(host.len() as u32).to_le_bytes());
    hello.extend_from_slice(host.as_bytes());
    within(opts.timeout, || format!("joining the store at {store}"), stream.write_all(&hello)).await?;
    let left = deadline.saturating_duration_since(Instant::now()).max(opts.timeout);
    let status = within(left, || format!("waiting at the store {store} for every rank"), stream.read_u8()).await?;
    if status != ACCEPTED {
        return Err(CollectiveError::Refused(format!(
            "the store at {store} refused rank {}: wrong token, wrong world size, or the rank is taken",
            rv.rank
        )));
    }
    let len = within(opts.timeout, || format!("store {store}"), stream.read_u32_le()).await? as usize;
    let mut table = vec![0u8; len];
    within(opts.timeout, || format!("store {store}"), stream.read_exact(&mut table)).await?;
    let table = String::from_utf8(table).map_err(|_| CollectiveError::Peer("store sent a bad table".into()))?;
    let bad = |l: &str| CollectiveError::Peer(format!("store sent a bad table line {l:?}"));
    let mut lines = table.lines();
    let first = lines.next().unwrap_or("");
    let nonce = u64::from_str_radix(first, 16).map_err(|_| bad(first))?;
    let (mut addrs, mut hosts) = (Vec::new(), Vec::new());
    for l in lines {
        let (addr, host) = l.split_once('\t').ok_or_else(|| bad(l))?;
        addrs.push(addr.parse().map_err(|_| bad(l))?);
        hosts.push(host.to_owned());
    }
    if addrs.len() != rv.world_size {
        return Err(bad(&table));
    }
    Ok(Table { nonce, addrs, hosts })
}

/// Binds this rank's data listener and, on rank 0, starts the store; then registers with the
/// store and returns the table with the listener.
pub async fn rendezvous(
    rv: &Rendezvous,
    opts: &Options,
    host: &str,
    deadline: Instant,
) -> Result<(Table, TcpListener), CollectiveError> {
    let io = |what: &str, e: std::io::Error| CollectiveError::Peer(format!("{what}: {e}"));
    let data = TcpListener::bind((opts.bind_host.as_str(), 0)).await.map_err(|e| io("data listener", e))?;
    let data_port = data.local_addr().map_err(|e| io("data listener", e))?.port();
    let store = if rv.rank == 0 {
        let listener = TcpListener::bind((opts.bind_host.as_str(), rv.master_port))
            .await
            .map_err(|e| io(&format!("store on port {}", rv.master_port), e))?;
        Some(tokio::spawn(serve_store(listener, rv.world_size, opts.token.clone(), deadline)))
    } else {
        None
    };
    let table = join_store(rv, opts, data_port, host, deadline).await?;
    if let Some(store) = store {
        store.await.map_err(|e| CollectiveError::Peer(format!("store task: {e}")))??;
    }
    Ok((table, data))
}

impl Ring {
    /// Connects the ring of `members` (job ranks, in ring order; this rank among them) to
    /// its right neighbour and accepts the left one on `data`, both authenticated.
    pub async fn connect(
        rank: usize,
        members: Vec<usize>,
        table: &Table,
        data: TcpListener,
        opts: &Options,
        deadline: Instant,
    ) -> Result<Ring, CollectiveError> {
        let io = |what: &str, e: std::io::Error| CollectiveError::Peer(format!("{what}: {e}"));
        let n = members.len();
        let me = members.iter().position(|&r| r == rank).expect("a member of its own ring");
        let (right_rank, left_rank) = (members[(me + 1) % n], members[(me + n - 1) % n]);
        let right_addr = table.addrs[right_rank];
        let connect_right = async {
            let mut stream = loop {
                match TcpStream::connect(right_addr).await {
                    Ok(s) => break s,
                    Err(e) if Instant::now() < deadline => {
                        tracing::debug!("rank {right_rank} at {right_addr} not reachable yet: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                    Err(e) => {
                        return Err(CollectiveError::Peer(format!(
                            "connecting to rank {right_rank} at {right_addr}: {e}"
                        )));
                    }
                }
            };
            stream.set_nodelay(true).map_err(|e| io("ring", e))?;
            let what = || format!("greeting rank {right_rank} at {right_addr}");
            within(opts.timeout, what, write_hello(&mut stream, RING_MAGIC, &opts.token, &[rank as u64])).await?;
            Ok(stream)
        };
        let accept_left = async {
            loop {
                let left = deadline.saturating_duration_since(Instant::now());
                let (mut stream, peer) =
                    within(left, || format!("waiting for rank {left_rank} to connect"), data.accept()).await?;
                let what = || format!("hello from {peer}");
                match within(Duration::from_secs(10), what, read_hello(&mut stream, RING_MAGIC, &opts.token, 1)).await {
                    Ok(Some(v)) if v[0] as usize == left_rank => {
                        stream.set_nodelay(true).map_err(|e| io("ring", e))?;
                        return Ok::<_, CollectiveError>((stream, peer));
                    }
                    Ok(Some(v)) => {
                        tracing::warn!(%peer, rank = v[0], "refused a ring connection from rank {} (expected rank {left_rank})", v[0])
                    }
                    Ok(None) => tracing::warn!(%peer, "refused a ring connection without the job's token"),
                    Err(e) => tracing::warn!(%peer, "dropped a ring connection: {e}"),
                }
            }
        };
        let (right, left) = tokio::join!(connect_right, accept_left);
        let (right, (left, left_addr)) = (right?, left?);
        let (left, _) = left.into_split();
        let (_, right) = right.into_split();
        Ok(Ring {
            rank: me,
            world_size: n,
            ranks: members,
            left,
            right,
            left_addr,
            right_addr,
            timeout: opts.timeout,
            chunk_elements: (opts.chunk_bytes / 4).max(1),
            sequence: 0,
            bytes_sent: 0,
            scratch: Vec::new(),
        })
    }

    /// The job rank of the left neighbour (for messages).
    fn left_rank(&self) -> usize {
        self.ranks[(self.rank + self.world_size - 1) % self.world_size]
    }

    fn right_rank(&self) -> usize {
        self.ranks[(self.rank + 1) % self.world_size]
    }

    /// Exchanges the header of the next collective with both neighbours: the same operation
    /// and length everywhere, or an error (ranks out of step, or different gradient layouts).
    async fn header(&mut self, op: Op, len: usize) -> Result<(), CollectiveError> {
        self.sequence += 1;
        let mut out = [0u8; 17];
        out[0] = op as u8;
        out[1..9].copy_from_slice(&self.sequence.to_le_bytes());
        out[9..17].copy_from_slice(&(len as u64).to_le_bytes());
        let mut got = [0u8; 17];
        let (right, left) = (self.right_rank(), self.left_rank());
        let (ra, la) = (self.right_addr, self.left_addr);
        let timeout = self.timeout;
        let send = within(timeout, || format!("sending to rank {right} ({ra})"), self.right.write_all(&out));
        let recv = within(timeout, || format!("receiving from rank {left} ({la})"), self.left.read_exact(&mut got));
        let (s, r) = tokio::join!(send, recv);
        s?;
        r?;
        self.bytes_sent += 17;
        if got != out {
            return Err(CollectiveError::Mismatch(format!(
                "rank {left} started operation {} #{} on {} elements, rank {} operation {op:?} #{} on {len}",
                got[0],
                u64::from_le_bytes(got[1..9].try_into().expect("8 bytes")),
                u64::from_le_bytes(got[9..17].try_into().expect("8 bytes")),
                self.ranks[self.rank],
                self.sequence
            )));
        }
        Ok(())
    }

    /// Sends `send` to the right neighbour while receiving as many elements from the left
    /// one, chunk by chunk; each received chunk is added into `recv` (or copied).
    async fn exchange(&mut self, send: &[f32], recv: &mut [f32], add: bool) -> Result<(), CollectiveError> {
        let chunk = self.chunk_elements;
        let (right, left) = (self.right_rank(), self.left_rank());
        let (ra, la) = (self.right_addr, self.left_addr);
        let timeout = self.timeout;
        let right_half = &mut self.right;
        let left_half = &mut self.left;
        self.scratch.resize(chunk.min(recv.len()).max(1), 0.0);
        let scratch = &mut self.scratch;
        let sending = async move {
            for piece in send.chunks(chunk) {
                within(
                    timeout,
                    || format!("sending to rank {right} ({ra})"),
                    right_half.write_all(bytemuck::cast_slice(piece)),
                )
                .await?;
            }
            Ok::<_, CollectiveError>(())
        };
        let receiving = async move {
            for piece in recv.chunks_mut(chunk) {
                let buf = &mut scratch[..piece.len()];
                within(
                    timeout,
                    || format!("receiving from rank {left} ({la})"),
                    left_half.read_exact(bytemuck::cast_slice_mut(buf)),
                )
                .await?;
                if add {
                    piece.iter_mut().zip(buf.iter()).for_each(|(p, b)| *p += *b);
                } else {
                    piece.copy_from_slice(buf);
                }
            }
            Ok::<_, CollectiveError>(())
        };
        let (s, r) = tokio::join!(sending, receiving);
        s?;
        r?;
        self.bytes_sent += (send.len() * 4) as u64;
        Ok(())
    }

    /// Sum over ranks, in place: reduce-scatter then all-gather, each rank sending
    /// 2 (N - 1) / N of the data.
    pub async fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<(), CollectiveError> {
        let n = self.world_size;
        if n == 1 {
            return Ok(());
        }
        self.header(Op::AllReduce, data.len()).await?;
        let len = data.len();
        let bounds = move |i: usize| (i * len / n, (i + 1) * len / n);
        let r = self.rank;
        for step in 0..n - 1 {
            let (send, recv) = ((r + n - step) % n, (r + 2 * n - step - 1) % n);
            let (send, recv) = disjoint(data, bounds(send), bounds(recv));
            self.exchange(send, recv, true).await?;
        }
        for step in 0..n - 1 {
            let (send, recv) = ((r + 1 + n - step) % n, (r + n - step) % n);
            let (send, recv) = disjoint(data, bounds(send), bounds(recv));
            self.exchange(send, recv, false).await?;
        }
        Ok(())
    }

    /// Rank 0's `data` to every rank, passed along the ring in chunks.
    pub async fn broadcast(&mut self, data: &mut [f32]) -> Result<(), CollectiveError> {
        let n = self.world_size;
        if n == 1 {
            return Ok(());
        }
        self.header(Op::Broadcast, data.len()).await?;
        let (right, left) = (self.right_rank(), self.left_rank());
        let (ra, la) = (self.right_addr, self.left_addr);
        let timeout = self.timeout;
        let last = self.rank == n - 1;
        for piece in data.chunks_mut(self.chunk_elements) {
            if self.rank != 0 {
                within(
                    timeout,
                    || format!("receiving from rank {left} ({la})"),
                    self.left.read_exact(bytemuck::cast_slice_mut(piece)),
                )
                .await?;
            }
            if !last {
                within(
                    timeout,
                    || format!("sending to rank {right} ({ra})"),
                    self.right.write_all(bytemuck::cast_slice(piece)),
                )
                .await?;
                self.bytes_sent += (piece.len() * 4) as u64;
            }
        }
        Ok(())
    }

    /// Every rank's `value`, indexed by rank.
    pub async fn all_gather_u64(&mut self, value: u64) -> Result<Vec<u64>, CollectiveError> {
        let n = self.world_size;
        let mut values = vec![0u64; n];
        values[self.rank] = value;
        if n == 1 {
            return Ok(values);
        }
        self.header(Op::AllGather, n).await?;
        let (right, left) = (self.right_rank(), self.left_rank());
        let (ra, la) = (self.right_addr, self.left_addr);
        let timeout = self.timeout;
        for step in 0..n - 1 {
            let (send, recv) = ((self.rank + n - step) % n, (self.rank + 2 * n - step - 1) % n);
            let out = values[send].to_le_bytes();
            let mut got = [0u8; 8];
            let s = within(timeout, || format!("sending to rank {right} ({ra})"), self.right.write_all(&out));
            let r = within(timeout, || format!("receiving from rank {left} ({la})"), self.left.read_exact(&mut got));
            let (s, r) = tokio::join!(s, r);
            s?;
            r?;
            values[recv] = u64::from_le_bytes(got);
            self.bytes_sent += 8;
        }
        Ok(values)
    }
}

/// Two disjoint ranges of `data`, the first shared and the second mutable.
fn disjoint(data: &mut [f32], a: (usize, usize), b: (usize, usize)) -> (&[f32], &mut [f32]) {
    // Segments are empty where there are fewer elements than ranks; an empty one may start
    // where the other does.
    if a.1 <= b.0 {
        let (head, tail) = data.split_at_mut(b.0);
        (&head[a.0..a.1], &mut tail[..b.1 - b.0])
    } else {
        let (head, tail) = data.split_at_mut(a.0);
        (&tail[..a.1 - a.0], &mut head[b.0..b.1])
    }
}
