//! What several commands share: the device and what is loaded onto it, input discovery, the
//! data flags, generated sets, a trainer's whole run, the evaluation pipeline's flags and
//! reports, memory measurements, the parsers of numeric flags, stopping on request, progress
//! bars and the check that a report's path can be written. Imports no command.

pub mod data;
pub mod device;
pub mod evaluation;
pub mod generated;
pub mod inputs;
pub mod memory;
pub mod numbers;
pub mod stop;
pub mod training;
#[cfg(feature = "wgpu")]
pub mod vulkan;

use std::path::Path;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

/// Whether `name` can be one file or folder name and nothing more: letters, digits, `-`, `_` and
/// `.`, and not `.` or `..`. Names from flags or data that become part of a path must be, so that
/// nothing is written outside the folder the user gave.
pub fn is_plain_name(name: &str) -> bool {
    !name.is_empty()
        && name != "."
        && name != ".."
        && name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// Fails now, naming the path, where a file written at the end of a long command could not be:
/// the run is not lost to a typo. Leaves nothing behind (a file made to find out is removed).
pub fn check_writable(path: &Path) -> anyhow::Result<()> {
    let existed = path.exists();
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .with_context(|| format!("{} cannot be written (it is checked before the work)", path.display()))?;
    if !existed {
        std::fs::remove_file(path).with_context(|| format!("removing {}", path.display()))?;
    }
    Ok(())
}

/// A progress bar on standard error (drawn only when it is a terminal).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_owned());
    bar
}
