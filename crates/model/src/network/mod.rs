//! The network: SceneMotion's layers, encoder and decoders (`scene_motion`), built from the
//! operations in `ops` and never from a kernel directly; its inputs (`input`), loss (`loss`)
//! and post-processing (`predict`).

pub mod encoder;
pub mod input;
pub mod layers;
pub mod loss;
pub mod predict;
pub mod scene_motion;
