//! One module per command (or group of subcommands), each thin over its library crates.

pub mod bench;
pub mod devices;
pub mod eval;
pub mod index;
pub mod inspect;
pub mod interactions;
pub mod launch;
pub mod metrics;
pub mod model;
pub mod plot;
pub mod preprocess;
pub mod render;
pub mod smoke;
pub mod submit;
pub mod synth;
pub mod train;
pub mod worker;
