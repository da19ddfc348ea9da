//! The stand-in for heatcorr's `geodesic` module: only what `src/mesh/cut.rs` uses, from the main
//! crate's own files.

#[path = "../../../src/geodesic/error.rs"]
mod error;
pub use error::GeodesicError;

#[path = "../../../src/geodesic/dijkstra.rs"]
mod dijkstra;
pub use dijkstra::*;
