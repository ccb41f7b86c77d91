//! Where the host runs this machine's virtual CPUs, as the benches print it beside each run:
//! the round trip of a cache line between two CPUs (tens of nanoseconds where they share a
//! cache, hundreds where they do not) and the share of the CPU time the host gave to its
//! other guests (steal).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// One cache line, alone on its line.
#[repr(align(64))]
struct Line(AtomicU64);

/// Pins the calling thread to `cpu`; false where the system refuses.
fn pin(cpu: usize) -> bool {
    // SAFETY: a zeroed cpu_set_t is an empty set; the calls read and write only the set given.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

/// The CPUs this process may run on.
fn allowed_cpus() -> Vec<usize> {
    // SAFETY: as in `pin`.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Vec::new();
        }
        (0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect()
    }
}

/// The round trip of a cache line between the first two CPUs this process may run on, in
/// seconds (two threads pinned to them hand one counter back and forth), with the CPUs; None
/// with fewer than two CPUs, where pinning is refused, or when it takes over a second.
pub fn cache_line_round_trip() -> Option<(usize, usize, f64)> {
    const WARM_UP: u64 = 1_000;
    const ROUNDS: u64 = 20_000;
    let (a, b) = match allowed_cpus()[..] {
        [a, b, ..] => (a, b),
        _ => return None,
    };
    let line = Line(AtomicU64::new(0));
    let give_up = AtomicBool::new(false);
    let deadline = Instant::now() + Duration::from_secs(1);
    // Waits until the line holds `value`; false once either side gave up.
    let await_value = |value: u64| {
        let mut spins = 0u32;
        while line.0.load(Ordering::Acquire) != value {
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(4096) && (give_up.load(Ordering::Relaxed) || Instant::now() > deadline) {
                give_up.store(true, Ordering::Relaxed);
                return false;
            }
        }
        true
    };
    std::thread::scope(|s| {
        s.spawn(|| {
            if !pin(b) {
                give_up.store(true, Ordering::Relaxed);
                return;
            }
            for i in 0..WARM_UP + ROUNDS {
                if !await_value(2 * i + 1) {
                    return;
                }
                line.0.store(2 * i + 2, Ordering::Release);
            }
        });
        let timer = s.spawn(|| {
            if !pin(a) {
                give_up.store(true, Ordering::Relaxed);
                return None;
            }
            let mut started = Instant::now();
            for i in 0..WARM_UP + ROUNDS {
                if i == WARM_UP {
                    started = Instant::now();
                }
                line.0.store(2 * i + 1, Ordering::Release);
                if !await_value(2 * i + 2) {
                    return None;
                }
            }
            Some(started.elapsed().as_secs_f64() / ROUNDS as f64)
        });
        timer.join().ok().flatten().map(|t| (a, b, t))
    })
}

/// The machine's CPU time so far in clock ticks, summed over its CPUs (`/proc/stat`): all of
/// it, and what the hypervisor gave to others while this machine had work ("steal").
#[derive(Clone, Copy)]
pub struct CpuTicks {
    total: u64,
    steal: u64,
}

impl CpuTicks {
    /// None where `/proc/stat` cannot be read (not Linux).
    pub fn now() -> Option<Self> {
        let stat = std::fs::read_to_string("/proc/stat").ok()?;
        let fields: Vec<u64> = stat
            .lines()
            .next()?
            .strip_prefix("cpu ")?
            .split_whitespace()
            .map(|f| f.parse().ok())
            .collect::<Option<_>>()?;
        // user nice system idle iowait irq softirq steal (guest time is inside user already).
        let counted = fields.get(..8)?;
        Some(CpuTicks { total: counted.iter().sum(), steal: counted[7] })
    }

    /// The share of the CPU time since `earlier` that the host took, in percent; None when
    /// either reading is missing or no tick passed.
    fn stolen_since(self, earlier: Option<Self>) -> Option<f64> {
        let earlier = earlier?;
        let total = self.total.checked_sub(earlier.total).filter(|&t| t > 0)?;
        Some(100.0 * self.steal.saturating_sub(earlier.steal) as f64 / total as f64)
    }
}

/// The host's share of the CPU time since `earlier`, in percent: a run slowed by the host's
/// other guests tells itself apart from a slow change.
pub fn steal_since(earlier: Option<CpuTicks>) -> Option<f64> {
    CpuTicks::now().and_then(|now| now.stolen_since(earlier))
}
