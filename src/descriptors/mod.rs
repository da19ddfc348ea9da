//! Per-vertex shape descriptors: SHOT (the network's input).

pub mod normals;
pub mod shot;

pub use normals::{vertex_normals, NormalWeighting};
pub use shot::{shot, FrameWeighting, HistogramBinning, ShotDescriptors, ShotParams, SHOT_DIM};
