//! The preprocessed shape and its versioned file format.
//!
//! CONTRACT (implemented by the pipeline work; the service and FM-Net rely on these fields):

use crate::mesh::repair::{Normalisation, Warning};
use crate::mesh::TriMesh;
use crate::spectral::{LaplacianKind, MassKind};
use serde::{Deserialize, Serialize};

/// Parameters that change preprocessing results. Stored with every cached shape and every model so a
/// model is never used with preprocessing it was not trained with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PreprocessParams {
    /// Number of Laplace-Beltrami eigenpairs.
    pub k: usize,
    /// Meshes with more (repaired) vertices are simplified to this many; the answer is lifted back.
    pub vertex_budget: usize,
    /// Uploads with more vertices are refused.
    pub max_vertices: usize,
    /// SHOT support radius as a fraction of sqrt(area) (on the unit-area shape: the radius itself).
    pub shot_radius: f64,
    /// `None`: cotangent, or robust when validation finds non-manifold elements.
    pub laplacian: Option<LaplacianKind>,
    pub mass: MassKind,
}

/// Where an uploaded vertex lies on the processing mesh: a triangle and barycentric weights, and the
/// nearest processing vertex.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LiftPoint {
    pub triangle: u32,
    pub bary: [f32; 3],
    pub nearest: u32,
}

/// A preprocessed shape: everything the network and the matching need, in one value.
#[derive(Clone, Debug)]
pub struct Shape {
    pub params: PreprocessParams,
    /// Hex SHA-256 of the uploaded bytes.
    pub content_hash: String,
    pub upload_vertices: usize,
    pub upload_faces: usize,
    /// For every uploaded vertex, where it lies on the processing mesh.
    pub upload_lift: Vec<LiftPoint>,
    /// For every processing vertex, an uploaded vertex at the same position.
    pub processing_to_upload: Vec<u32>,
    /// The processing mesh: repaired, simplified if over budget, centred and scaled to unit area.
    pub mesh: TriMesh,
    pub normalisation: Normalisation,
    pub warnings: Vec<Warning>,
    pub laplacian: LaplacianKind,
    /// Lumped mass (diagonal of M), one per processing vertex.
    pub mass: Vec<f64>,
    /// The k smallest eigenvalues of W phi = lambda M phi, ascending.
    pub eigenvalues: Vec<f64>,
    /// n x k, M-orthonormal.
    pub eigenvectors: faer::Mat<f64>,
    /// n x 352 row-major SHOT descriptors (zeros where invalid).
    pub shot: Vec<f32>,
    pub shot_invalid: Vec<bool>,
}
