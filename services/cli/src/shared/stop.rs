//! Stopping on request. SIGTERM (what Slurm sends at a time limit and Kubernetes at eviction),
//! SIGINT (Ctrl-C) and SIGUSR1 (Slurm's `--signal`) set a flag that the long-running commands
//! read between units of work; they then finish what is in flight, save, and exit with
//! `STOPPED_EXIT_CODE`, which tells "stopped on request, resumable" apart from a failure.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

/// The exit status of a run stopped on request that `--resume auto` continues (sysexits'
/// EX_TEMPFAIL: try again later). The Slurm scripts requeue on it, the Kubernetes Job
/// restarts its pod on it without counting a failure.
pub const STOPPED_EXIT_CODE: u8 = 75;

static REQUESTED: AtomicBool = AtomicBool::new(false);
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(signal: libc::c_int) {
    SIGNAL.store(signal, Ordering::SeqCst);
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Which signals ask this process to stop.
pub enum Signals {
    /// SIGTERM, SIGINT and SIGUSR1: a trainer, or a launcher, which saves before it exits.
    StopAndSave,
    /// SIGTERM and SIGINT; SIGUSR1 is ignored: a worker, which has nothing to save and serves
    /// its trainer until the trainer's last step.
    Stop,
}

/// Routes the signals to the stop flag (instead of ending the process at once).
pub fn install(signals: Signals) {
    let handler = on_signal as *const () as libc::sighandler_t;
    // SAFETY: the handler only stores to atomics, which is async-signal-safe; installing it
    // before any work starts.
    unsafe {
        libc::signal(libc::SIGTERM, handler);
        libc::signal(libc::SIGINT, handler);
        libc::signal(
            libc::SIGUSR1,
            match signals {
                Signals::StopAndSave => handler,
                Signals::Stop => libc::SIG_IGN,
            },
        );
    }
}

/// The flag the signals set.
pub fn flag() -> &'static AtomicBool {
    &REQUESTED
}

/// The signal that asked to stop, if one did.
pub fn requested() -> Option<libc::c_int> {
    REQUESTED.load(Ordering::SeqCst).then(|| SIGNAL.load(Ordering::SeqCst))
}

/// The name of the signal that asked to stop, if one did.
pub fn requested_by() -> Option<&'static str> {
    requested().map(name)
}

pub fn name(signal: libc::c_int) -> &'static str {
    match signal {
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGUSR1 => "SIGUSR1",
        _ => "a signal",
    }
}

/// The error a command returns when it stopped on request; `main` exits with
/// `STOPPED_EXIT_CODE` for it.
#[derive(Debug)]
pub struct StoppedOnRequest(pub String);

impl std::fmt::Display for StoppedOnRequest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for StoppedOnRequest {}
