//! The stand-in for heatcorr's `geodesic` module: only what `src/mesh/cut.rs` uses.

/// The same variants as `heatcorr::geodesic::GeodesicError` (src/geodesic/mod.rs).
#[derive(Debug, thiserror::Error)]
pub enum GeodesicError {
    #[error("source vertex {index} is out of range (the mesh has {len} vertices)")]
    SourceOutOfRange { index: usize, len: usize },
    #[error("invalid mesh: {what}")]
    InvalidMesh { what: String },
    #[error("invalid parameter: {what}")]
    InvalidParameter { what: String },
    #[error("sparse factorisation failed: {what}")]
    Factorisation { what: String },
}

#[path = "../../../src/geodesic/dijkstra.rs"]
mod dijkstra;
pub use dijkstra::*;
