pub mod allreduce_bench;
pub mod bench;
pub mod data;
pub mod devices;
pub mod evaluate;
pub mod index;
pub mod inspect;
pub mod latency_bench;
pub mod launch;
pub mod model;
pub mod model_bench;
pub mod preprocess;
pub mod smoke;
pub mod synth;
pub mod train;
pub mod transport_bench;
pub mod worker;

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
