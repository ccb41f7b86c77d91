//! The ranks of one host, through one shared-memory segment in `/dev/shm`.
//!
//! Each rank has a control block (counters, each on its own cache line) and three buffers of
//! a piece each. An all-reduce goes piece by piece; in a piece, local rank k owns the k-th of
//! L equal sub-ranges. Every rank copies into its buffer the parts that other ranks own (its
//! own part stays in its private memory), the owner sums its part from every rank's copy and
//! writes the sum to its private result and its buffer, and every rank copies the other
//! owners' sums out. A rank copies the next piece in before it waits on the current one, so
//! copies and sums of different ranks overlap; three buffers keep a piece readable until every
//! rank is done with it.
//!
//! Sums add the ranks' values in the order the TCP ring does (for an element of the ring's
//! segment s: rank s, s + 1, ... around), so both transports give the same bits.
//!
//! The segment's name is the SHA-256 of the job's token, the session's nonce and the host, its
//! file is the user's alone (mode 0600), and it is unlinked as soon as every local rank has
//! mapped it, so nothing is left behind when the job dies; segments of earlier sessions that
//! died while joining are removed by the next leader. Every wait has a time limit, notices a
//! peer that died or left, and a rank that fails marks the segment broken so that the others
//! stop at once with its message.

use std::fs::File;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::CollectiveError;

const SHM_DIR: &str = "/dev/shm";
const PREFIX: &str = "scenemotion-";
const MAGIC: u64 = u64::from_le_bytes(*b"SMSHM001");
const HEADER_BYTES: usize = 4096;
const CONTROL_BYTES: usize = 1024;
const BUFFERS: usize = 3;
const LINE: usize = 64;
const MESSAGE_BYTES: usize = 1024;

// Header offsets.
const H_MAGIC: usize = 0;
const H_MEMBERS: usize = 8;
const H_PIECE: usize = 16;
const H_PROOF: usize = 24;
const H_CREATOR: usize = 32;
const H_BROKEN: usize = 64;
const H_MESSAGE: usize = 128;

// Control-block offsets (each counter on its own line).
const C_PID: usize = 0;
const C_STATE: usize = LINE;
const C_OP_SEQUENCE: usize = 2 * LINE;
const C_OP_SHAPE: usize = 3 * LINE;
const C_DONE: usize = 4 * LINE;
const C_COPIED: usize = 5 * LINE;
const C_REDUCED: usize = 8 * LINE;

const JOINED: u64 = 1;
const LEFT: u64 = 2;

/// Operation codes in each rank's control block, checked by the others.
const OP_ALL_REDUCE: u64 = 1;
const OP_BROADCAST: u64 = 2;

/// What names a segment: the job's token, the session's nonce, the host.
pub struct SegmentKey<'a> {
    pub token: &'a str,
    pub nonce: u64,
    pub host: &'a str,
}

impl SegmentKey<'_> {
    /// SHA-256 of the purpose and the key's fields, each length-prefixed so that no two keys
    /// write the same bytes; the same on every build and host, as both ends must agree.
    fn digest(&self, purpose: &str) -> [u8; 32] {
        use sha2::Digest;
        let mut h = sha2::Sha256::new();
        for field in [purpose.as_bytes(), self.token.as_bytes(), &self.nonce.to_le_bytes(), self.host.as_bytes()] {
            h.update((field.len() as u64).to_le_bytes());
            h.update(field);
        }
        h.finalize().into()
    }

    /// 128 bits from the token: a process without it cannot name the segment.
    fn file_name(&self) -> String {
        let name: String = self.digest("name").iter().take(16).map(|b| format!("{b:02x}")).collect();
        format!("{PREFIX}{name}")
    }

    fn proof(&self) -> u64 {
        u64::from_le_bytes(self.digest("proof")[..8].try_into().expect("8 of 32 bytes"))
    }
}

/// This host's identity: its host name and boot id (an address alone can be shared by
/// containers and namespaces that do not share memory).
pub fn host_identity() -> String {
    let read = |p: &str| std::fs::read_to_string(p).map(|s| s.trim().to_owned()).unwrap_or_default();
    format!("{}/{}", read("/proc/sys/kernel/hostname"), read("/proc/sys/kernel/random/boot_id"))
}

fn pid_alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 sends nothing; it only checks that the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

struct Mapping {
    ptr: *mut u8,
    len: usize,
}

// SAFETY: the mapping is plain shared memory; concurrent access goes through atomics or through
// buffer regions that the protocol hands to one writer at a time.
unsafe impl Send for Mapping {}

impl Mapping {
    fn new(file: &File, len: usize) -> std::io::Result<Self> {
        use std::os::fd::AsRawFd;
        // SAFETY: mapping a file we opened read-write, of at least `len` bytes.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Mapping { ptr: ptr.cast(), len })
    }

    fn atomic(&self, offset: usize) -> &AtomicU64 {
        assert!(offset.is_multiple_of(8) && offset + 8 <= self.len);
        // SAFETY: in bounds, aligned, and the segment lives as long as `self`.
        unsafe { &*self.ptr.add(offset).cast::<AtomicU64>() }
    }

    fn floats(&self, offset: usize, len: usize) -> *mut f32 {
        assert!(offset.is_multiple_of(4) && offset + 4 * len <= self.len);
        // SAFETY: in bounds.
        unsafe { self.ptr.add(offset).cast::<f32>() }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: unmapping what `new` mapped.
        unsafe { libc::munmap(self.ptr.cast(), self.len) };
    }
}

fn segment_bytes(members: usize, piece: usize) -> usize {
    HEADER_BYTES + members * CONTROL_BYTES + members * BUFFERS * piece * 4
}

fn shm_error(message: String) -> CollectiveError {
    CollectiveError::Peer(format!("shared memory: {message}"))
}

/// Removes segments of this user whose creator is gone (sessions that died while joining).
fn remove_stale(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if !name.starts_with(PREFIX) && !name.starts_with(&format!(".{PREFIX}")) {
            continue;
        }
        let path = entry.path();
        let Ok(file) = File::open(&path) else { continue };
        let mut header = [0u8; 40];
        if std::io::Read::read_exact(&mut &file, &mut header).is_err() {
            continue;
        }
        let magic = u64::from_le_bytes(header[H_MAGIC..H_MAGIC + 8].try_into().expect("8 bytes"));
        let creator = u64::from_le_bytes(header[H_CREATOR..H_CREATOR + 8].try_into().expect("8 bytes")) as i32;
        if magic == MAGIC && creator > 0 && !pid_alive(creator) {
            tracing::info!(
                "removing a stale shared-memory segment {} (its creator, pid {creator}, is gone)",
                path.display()
            );
            let _ = std::fs::remove_file(&path);
        }
    }
}

/// This rank's part of its host's group.
pub struct LocalGroup {
    map: Mapping,
    /// Global ranks of the group, in local order.
    members: Vec<usize>,
    me: usize,
    piece: usize,
    timeout: Duration,
    pids: Vec<i32>,
    generation: u64,
    sequence: u64,
    pub bytes_written: u64,
}

impl LocalGroup {
    /// Joins the group of `members` (global ranks, local order; `me` indexes it). The first
    /// member creates the segment; every member waits for all to join, until `deadline`.
    pub fn join(
        members: Vec<usize>,
        me: usize,
        key: &SegmentKey<'_>,
        piece_bytes: usize,
        timeout: Duration,
        deadline: Instant,
    ) -> Result<Self, CollectiveError> {
        let l = members.len();
        let piece = (piece_bytes / 4).max(l * 16).div_ceil(16) * 16;
        let bytes = segment_bytes(l, piece);
        let dir = PathBuf::from(SHM_DIR);
        let path = dir.join(key.file_name());
        let io = |what: &str, e: std::io::Error| shm_error(format!("{what} {}: {e}", path.display()));
        let map = if me == 0 {
            remove_stale(&dir);
            check_free_space(&dir, bytes)?;
            let staging = dir.join(format!(".{}.{}", key.file_name(), std::process::id()));
            let file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create_new(true)
                .mode(0o600)
                .open(&staging)
                .map_err(|e| io("creating", e))?;
            reserve(&file, bytes).inspect_err(|_| {
                let _ = std::fs::remove_file(&staging);
            })?;
            let map = Mapping::new(&file, bytes).map_err(|e| io("mapping", e))?;
            map.atomic(H_MEMBERS).store(l as u64, Ordering::Relaxed);
            map.atomic(H_PIECE).store(piece as u64, Ordering::Relaxed);
            map.atomic(H_PROOF).store(key.proof(), Ordering::Relaxed);
            map.atomic(H_CREATOR).store(u64::from(std::process::id()), Ordering::Relaxed);
            map.atomic(H_MAGIC).store(MAGIC, Ordering::Release);
            std::fs::rename(&staging, &path).map_err(|e| io("publishing", e))?;
            map
        } else {
            loop {
                match open_published(&path, bytes, key.proof()) {
                    Ok(Some(map)) => break map,
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                    Ok(None) => {
                        return Err(shm_error(format!(
                            "rank {} (this host's first) did not publish {} in time",
                            members[0],
                            path.display()
                        )));
                    }
                    Err(e) => return Err(shm_error(format!("{}: {e}", path.display()))),
                }
            }
        };
        let mut group = LocalGroup {
            map,
            members,
            me,
            piece,
            timeout,
            pids: vec![0; l],
            generation: 0,
            sequence: 0,
            bytes_written: 0,
        };
        group.control(me, C_PID).store(u64::from(std::process::id()), Ordering::Relaxed);
        group.control(me, C_STATE).store(JOINED, Ordering::Release);
        for k in 0..l {
            // A member may already have left again: its operations will say so.
            while group.control(k, C_STATE).load(Ordering::Acquire) < JOINED {
                if Instant::now() > deadline {
                    let _ = if me == 0 { std::fs::remove_file(&path) } else { Ok(()) };
                    return Err(shm_error(format!(
                        "rank {} did not join this host's segment in time",
                        group.members[k]
                    )));
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            group.pids[k] = group.control(k, C_PID).load(Ordering::Relaxed) as i32;
        }
        if me == 0 {
            // Every rank has it mapped: the name is no longer needed, and nothing can be left.
            std::fs::remove_file(&path).map_err(|e| io("unlinking", e))?;
        }
        Ok(group)
    }

    pub fn len(&self) -> usize {
        self.members.len()
    }

    fn control(&self, member: usize, offset: usize) -> &AtomicU64 {
        self.map.atomic(HEADER_BYTES + member * CONTROL_BYTES + offset)
    }

    fn buffer(&self, member: usize, b: usize) -> *mut f32 {
        let offset = HEADER_BYTES + self.members.len() * CONTROL_BYTES + (member * BUFFERS + b) * self.piece * 4;
        self.map.floats(offset, self.piece)
    }

    /// Tells the host's other ranks that this one failed (over another link), so that they
    /// stop at once with its message.
    pub fn mark_broken(&self, message: &str) {
        if self.map.atomic(H_BROKEN).load(Ordering::Acquire) == 0 {
            self.fail(message.to_owned());
        }
    }

    /// Marks the segment broken with `message` (the first failure wins) and returns the error.
    fn fail(&self, message: String) -> CollectiveError {
        let me = self.members[self.me] as u64;
        if self.map.atomic(H_BROKEN).compare_exchange(0, me + 1, Ordering::AcqRel, Ordering::Acquire).is_ok() {
            let text = message.as_bytes();
            let n = text.len().min(MESSAGE_BYTES - 8);
            let base = self.map.floats(H_MESSAGE, MESSAGE_BYTES / 4).cast::<u8>();
            // SAFETY: the message area is written once, by the rank that set the broken flag.
            unsafe {
                std::ptr::copy_nonoverlapping((n as u64).to_le_bytes().as_ptr(), base, 8);
                std::ptr::copy_nonoverlapping(text.as_ptr(), base.add(8), n);
            }
            self.map.atomic(H_BROKEN + 8).store(1, Ordering::Release);
        }
        CollectiveError::Peer(message)
    }

    fn broken_message(&self) -> Option<String> {
        let by = self.map.atomic(H_BROKEN).load(Ordering::Acquire);
        if by == 0 {
            return None;
        }
        // Wait briefly for the message to be complete.
        let start = Instant::now();
        while self.map.atomic(H_BROKEN + 8).load(Ordering::Acquire) == 0 && start.elapsed() < Duration::from_millis(100)
        {
            std::hint::spin_loop();
        }
        let base = self.map.floats(H_MESSAGE, MESSAGE_BYTES / 4).cast::<u8>();
        // SAFETY: read after the writer's release store.
        let text = unsafe {
            let mut len = [0u8; 8];
            std::ptr::copy_nonoverlapping(base, len.as_mut_ptr(), 8);
            let n = (u64::from_le_bytes(len) as usize).min(MESSAGE_BYTES - 8);
            std::slice::from_raw_parts(base.add(8), n).to_vec()
        };
        Some(format!("rank {} failed: {}", by - 1, String::from_utf8_lossy(&text)))
    }

    /// Waits until `ready`, for at most the timeout; fails at once when the segment is broken
    /// or `member` died or left.
    fn wait(&self, member: usize, what: &str, ready: impl Fn(&Self) -> bool) -> Result<(), CollectiveError> {
        let started = Instant::now();
        let mut spins = 0u32;
        let mut checked = started;
        loop {
            if ready(self) {
                return Ok(());
            }
            spins += 1;
            if spins < 256 {
                std::hint::spin_loop();
                continue;
            }
            if spins < 4096 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(50));
            }
            let now = Instant::now();
            if now.duration_since(checked) < Duration::from_millis(5) {
                continue;
            }
            checked = now;
            // A member may publish and then leave between two looks: look again first.
            if ready(self) {
                return Ok(());
            }
            if let Some(message) = self.broken_message() {
                return Err(CollectiveError::Peer(message));
            }
            let rank = self.members[member];
            if self.control(member, C_STATE).load(Ordering::Acquire) == LEFT {
                return Err(self.fail(format!("rank {rank} left the job (waiting for {what})")));
            }
            let pid = self.pids[member];
            if pid != self.pids[self.me] && !pid_alive(pid) {
                return Err(self.fail(format!("rank {rank} (pid {pid}) died (waiting for {what})")));
            }
            if now.duration_since(started) > self.timeout {
                return Err(self.fail(format!(
                    "rank {rank}: no answer within {} s (waiting for {what})",
                    self.timeout.as_secs_f64()
                )));
            }
        }
    }

    /// Announces an operation; the others compare it with theirs.
    fn begin(&mut self, op: u64, len: usize) -> (u64, u64) {
        self.sequence += 1;
        let shape = ((len as u64) << 8) | op;
        self.control(self.me, C_OP_SHAPE).store(shape, Ordering::Relaxed);
        self.control(self.me, C_OP_SEQUENCE).store(self.sequence, Ordering::Release);
        (self.sequence, shape)
    }

    /// Checks that `member`, having started the current operation, started the same one.
    fn check(&self, member: usize, sequence: u64, shape: u64) -> Result<(), CollectiveError> {
        let (s, h) = (
            self.control(member, C_OP_SEQUENCE).load(Ordering::Acquire),
            self.control(member, C_OP_SHAPE).load(Ordering::Relaxed),
        );
        if (s, h) != (sequence, shape) {
            return Err(self.fail(format!(
                "rank {} is at operation {} #{s} on {} elements, rank {} at {} #{sequence} on {}",
                self.members[member],
                h & 0xff,
                h >> 8,
                self.members[self.me],
                shape & 0xff,
                shape >> 8
            )));
        }
        Ok(())
    }

    /// Waits until every other member has finished reading the buffers of generation `g`.
    fn wait_released(&self, g: u64) -> Result<(), CollectiveError> {
        for k in (0..self.len()).filter(|&k| k != self.me) {
            self.wait(k, "a buffer to be free", |s| s.control(k, C_DONE).load(Ordering::Acquire) >= g)?;
        }
        Ok(())
    }

    /// Sum over the group, in place (see the module documentation for the order).
    pub fn all_reduce_sum(&mut self, data: &mut [f32]) -> Result<(), CollectiveError> {
        let l = self.len();
        let len = data.len();
        let (sequence, shape) = self.begin(OP_ALL_REDUCE, len);
        if len == 0 || l == 1 {
            return Ok(());
        }
        let pieces: Vec<(usize, usize)> =
            (0..len.div_ceil(self.piece)).map(|i| (i * self.piece, ((i + 1) * self.piece).min(len))).collect();
        let first = self.generation + 1;
        self.copy_in(data, pieces[0], first)?;
        for (i, &piece) in pieces.iter().enumerate() {
            let g = first + i as u64;
            if let Some(&next) = pieces.get(i + 1) {
                self.copy_in(data, next, g + 1)?;
            }
            if i == 0 {
                for k in (0..l).filter(|&k| k != self.me) {
                    self.wait(k, "the operation to start", |s| {
                        s.control(k, C_OP_SEQUENCE).load(Ordering::Acquire) >= sequence
                    })?;
                    self.check(k, sequence, shape)?;
                }
            }
            self.reduce(data, piece, g, len)?;
            self.gather(data, piece, g)?;
            self.control(self.me, C_DONE).store(g, Ordering::Release);
        }
        self.generation = first + pieces.len() as u64 - 1;
        Ok(())
    }

    /// The sub-range of a piece that member `k` owns.
    fn owned(&self, (p0, p1): (usize, usize), k: usize) -> (usize, usize) {
        let (m, l) = (p1 - p0, self.len());
        (p0 + k * m / l, p0 + (k + 1) * m / l)
    }

    /// Copies the parts of a piece that others own into this rank's buffer of generation `g`.
    fn copy_in(&mut self, data: &[f32], piece: (usize, usize), g: u64) -> Result<(), CollectiveError> {
        if g > BUFFERS as u64 {
            self.wait_released(g - BUFFERS as u64)?;
        }
        let b = (g % BUFFERS as u64) as usize;
        let buffer = self.buffer(self.me, b);
        for k in (0..self.len()).filter(|&k| k != self.me) {
            let (a, z) = self.owned(piece, k);
            // SAFETY: this rank's own buffer, which nobody reads until `copied` says so.
            unsafe { std::ptr::copy_nonoverlapping(data[a..z].as_ptr(), buffer.add(a - piece.0), z - a) };
            self.bytes_written += ((z - a) * 4) as u64;
        }
        self.control(self.me, C_COPIED + b * LINE).store(g, Ordering::Release);
        Ok(())
    }

    /// Sums this rank's part of a piece from every member's copy, in the ring's order.
    fn reduce(&mut self, data: &mut [f32], piece: (usize, usize), g: u64, len: usize) -> Result<(), CollectiveError> {
        let l = self.len();
        let b = (g % BUFFERS as u64) as usize;
        for k in (0..l).filter(|&k| k != self.me) {
            self.wait(k, "its copy of a piece", |s| s.control(k, C_COPIED + b * LINE).load(Ordering::Acquire) >= g)?;
        }
        let (a, z) = self.owned(piece, self.me);
        let sources: Vec<*const f32> = (0..l).map(|k| self.buffer(k, b).cast_const()).collect();
        let mine = self.buffer(self.me, b);
        // The ring's segments: element e is summed starting at the rank whose segment holds it.
        let segment_start = |s: usize| s * len / l;
        let mut e = a;
        let mut acc = [0f32; 1024];
        while e < z {
            let s = (0..l).rev().find(|&s| segment_start(s) <= e).expect("segment 0 starts at 0");
            let end = z.min(segment_start(s + 1)).min(e + acc.len());
            let n = end - e;
            for t in 0..l {
                let k = (s + t) % l;
                let src: &[f32] = if k == self.me {
                    &data[e..end]
                } else {
                    // SAFETY: member k's buffer holds this range for generation g (it said so),
                    // and it is not written again before this rank marks it done.
                    unsafe { std::slice::from_raw_parts(sources[k].add(e - piece.0), n) }
                };
                if t == 0 {
                    acc[..n].copy_from_slice(src);
                } else {
                    acc[..n].iter_mut().zip(src).for_each(|(x, y)| *x += *y);
                }
            }
            data[e..end].copy_from_slice(&acc[..n]);
            // SAFETY: this rank's own buffer, in the range it owns.
            unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr(), mine.add(e - piece.0), n) };
            e = end;
        }
        self.bytes_written += ((z - a) * 4) as u64;
        self.control(self.me, C_REDUCED + b * LINE).store(g, Ordering::Release);
        Ok(())
    }

    /// Copies every other owner's sums of a piece into `data`.
    fn gather(&self, data: &mut [f32], piece: (usize, usize), g: u64) -> Result<(), CollectiveError> {
        let b = (g % BUFFERS as u64) as usize;
        for k in (0..self.len()).filter(|&k| k != self.me) {
            self.wait(k, "its sums of a piece", |s| s.control(k, C_REDUCED + b * LINE).load(Ordering::Acquire) >= g)?;
            let (a, z) = self.owned(piece, k);
            // SAFETY: member k's sums for generation g, published by its release store.
            unsafe {
                std::ptr::copy_nonoverlapping(self.buffer(k, b).add(a - piece.0), data[a..z].as_mut_ptr(), z - a)
            };
        }
        Ok(())
    }

    /// The first member's `data` to every member, in place.
    pub fn broadcast_from_first(&mut self, data: &mut [f32]) -> Result<(), CollectiveError> {
        let len = data.len();
        let (sequence, shape) = self.begin(OP_BROADCAST, len);
        if len == 0 || self.len() == 1 {
            return Ok(());
        }
        let pieces = len.div_ceil(self.piece);
        for i in 0..pieces {
            let g = self.generation + 1 + i as u64;
            let b = (g % BUFFERS as u64) as usize;
            let (p0, p1) = (i * self.piece, ((i + 1) * self.piece).min(len));
            if self.me == 0 {
                if i == 0 {
                    // The others cannot be ahead (they need this data), so each is checked
                    // once it has started.
                    for k in 1..self.len() {
                        let started = |s: &Self| s.control(k, C_OP_SEQUENCE).load(Ordering::Acquire) >= sequence;
                        self.wait(k, "the broadcast to start", started)?;
                        self.check(k, sequence, shape)?;
                    }
                }
                if g > BUFFERS as u64 {
                    self.wait_released(g - BUFFERS as u64)?;
                }
                // SAFETY: this rank's own buffer, free (every member is done with it).
                unsafe { std::ptr::copy_nonoverlapping(data[p0..p1].as_ptr(), self.buffer(0, b), p1 - p0) };
                self.bytes_written += ((p1 - p0) * 4) as u64;
                self.control(0, C_COPIED + b * LINE).store(g, Ordering::Release);
            } else {
                self.wait(0, "its broadcast", |s| s.control(0, C_COPIED + b * LINE).load(Ordering::Acquire) >= g)?;
                // SAFETY: the first member's buffer for generation g.
                unsafe { std::ptr::copy_nonoverlapping(self.buffer(0, b), data[p0..p1].as_mut_ptr(), p1 - p0) };
            }
            self.control(self.me, C_DONE).store(g, Ordering::Release);
        }
        self.generation += pieces as u64;
        Ok(())
    }
}

impl Drop for LocalGroup {
    fn drop(&mut self) {
        self.control(self.me, C_STATE).store(LEFT, Ordering::Release);
    }
}

/// Opens a published segment: None while it is not there yet.
fn open_published(path: &Path, bytes: usize, proof: u64) -> std::io::Result<Option<Mapping>> {
    let file = match std::fs::OpenOptions::new().read(true).write(true).open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e),
    };
    let size = file.metadata()?.len() as usize;
    if size != bytes {
        return Err(std::io::Error::other(format!("{size} bytes, {bytes} expected: another job's segment?")));
    }
    let map = Mapping::new(&file, bytes)?;
    if map.atomic(H_MAGIC).load(Ordering::Acquire) != MAGIC || map.atomic(H_PROOF).load(Ordering::Relaxed) != proof {
        return Err(std::io::Error::other("not this job's segment"));
    }
    Ok(Some(map))
}

/// Reserves the segment's pages now, so that a full `/dev/shm` is an error here and not a
/// SIGBUS later.
fn reserve(file: &File, bytes: usize) -> Result<(), CollectiveError> {
    use std::os::fd::AsRawFd;
    // SAFETY: a plain system call on a file we own.
    let r = unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, bytes as libc::off_t) };
    if r != 0 {
        return Err(shm_error(format!(
            "cannot reserve {:.0} MB in {SHM_DIR}: {} (give the container a larger /dev/shm)",
            bytes as f64 / 1e6,
            std::io::Error::from_raw_os_error(r)
        )));
    }
    Ok(())
}

fn check_free_space(dir: &Path, bytes: usize) -> Result<(), CollectiveError> {
    let stat = rustix::fs::statvfs(dir).map_err(|e| shm_error(format!("measuring {}: {e}", dir.display())))?;
    let free = stat.f_bavail * stat.f_frsize;
    if free < bytes as u64 {
        return Err(shm_error(format!(
            "this host's ranks need {:.0} MB in {}, {:.0} MB are free (a container's default 64 MB is too small)",
            bytes as f64 / 1e6,
            dir.display(),
            free as f64 / 1e6
        )));
    }
    Ok(())
}
