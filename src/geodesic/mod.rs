//! Geodesic distances on triangle meshes: the heat method (Crane, Weischedel, Wardetzky 2013) on faer
//! sparse Cholesky factors, and Dijkstra on mesh edges for comparison (it overestimates).
//!
//! Evaluation code takes any `SourceDistances`, so that an exact polyhedral method can be added later
//! and tests can plug in analytic distances.

pub mod dijkstra;
mod error;
pub mod heat_method;
pub use heat_method::{Boundary, GeodesicSolver, HeatMethodOptions};

pub use dijkstra::{dijkstra_edge_distances, dijkstra_edge_distances_from};
pub use error::GeodesicError;

use faer::Mat;

/// Something that gives the distances from a set of source vertices to every vertex.
pub trait SourceDistances {
    /// Number of vertices of the surface.
    fn n_vertices(&self) -> usize;
    /// An n x sources.len() matrix: column j holds the distances from `sources[j]` to every vertex
    /// (`f64::INFINITY` where a vertex is unreachable).
    fn distances_from(&self, sources: &[usize]) -> Result<Mat<f64>, GeodesicError>;
    /// Which method, for reports ("heat method, t = 1 h^2", ...).
    fn method(&self) -> String;
}
