//! Repair and validation: weld vertices with identical positions, drop degenerate and duplicate faces
//! and unreferenced vertices, report topological warnings, and normalise to unit area.
//!
//! CONTRACT (implemented by the mesh-io work):
//! - `pub fn repair(mesh: &TriMesh) -> Result<Repaired, MeshError>`
//! - `pub fn normalise(mesh: &TriMesh) -> Result<(TriMesh, Normalisation), MeshError>`

use super::TriMesh;
use serde::{Deserialize, Serialize};

/// Things worth knowing about a mesh that do not stop processing.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Warning {
    BoundaryEdges { count: usize },
    NonManifoldEdges { count: usize },
    NonManifoldVertices { count: usize },
    ConnectedComponents { count: usize },
    InconsistentOrientation { count: usize },
}

/// The similarity that maps the repaired mesh onto its unit-area normalised copy:
/// `x_unit = (x - centre) * scale`, with `centre` the area-weighted centroid.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub centre: [f64; 3],
    pub scale: f64,
}

/// The repaired mesh and, for every vertex of the input, the repaired vertex it became.
#[derive(Clone, Debug)]
pub struct Repaired {
    pub mesh: TriMesh,
    /// `input_to_repaired[i]` = index in `mesh` of input vertex i. Unreferenced input vertices map to
    /// the nearest repaired vertex, so every input vertex has an answer.
    pub input_to_repaired: Vec<u32>,
    pub warnings: Vec<Warning>,
    pub welded_vertices: usize,
    pub removed_degenerate_faces: usize,
    pub removed_duplicate_faces: usize,
    pub removed_unreferenced_vertices: usize,
}
