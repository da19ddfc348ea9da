//! Spectral geometry: the Laplace-Beltrami operator (cotangent and robust), its eigenbasis, heat kernels.

use serde::{Deserialize, Serialize};

/// Which discrete Laplace-Beltrami operator.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LaplacianKind {
    /// Cotangent stiffness with a lumped mass (MassKind).
    Cotan,
    /// Intrinsic-Delaunay Laplacian on the tufted cover (Sharp & Crane 2020).
    Robust,
}

/// Lumped (diagonal) mass matrix variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MassKind {
    /// One third of the area of each incident triangle.
    Barycentric,
    /// Mixed Voronoi areas (Meyer et al. 2003).
    Voronoi,
}
