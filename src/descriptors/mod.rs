//! Per-vertex shape descriptors: SHOT (the network's input) and the wave kernel signature (for the
//! orientation-aware training term).

pub mod diffusion;
pub mod normals;
pub mod shot;
pub mod wks;

pub use normals::{vertex_normals, NormalWeighting};
pub use shot::{shot, FrameWeighting, HistogramBinning, ShotDescriptors, ShotParams, SHOT_DIM};
