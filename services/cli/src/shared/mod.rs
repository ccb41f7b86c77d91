//! What several commands share: the device and what is loaded onto it, input discovery, the
//! data flags, generated sets, a trainer's whole run, the evaluation pipeline's flags and
//! reports, memory measurements, the parsers of numeric flags, stopping on request and progress bars. Imports no command.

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

use indicatif::{ProgressBar, ProgressStyle};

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
