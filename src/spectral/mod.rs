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

pub mod eigen;
pub mod export;
pub mod heat;
pub mod laplacian;
pub mod orientation_op;
pub mod quality;
pub mod tufted;

pub use eigen::{eigenbasis, orthonormality_max, residual_max, EigenOptions, Eigenbasis};
pub use heat::{
    heat_kernel_block, heat_kernel_signature, heat_trace, k_eff, k_eff_weyl, wave_kernel_signature,
    LowRankHeatKernel,
};
pub use laplacian::{cotan_stiffness, lumped_mass};
pub use quality::{triangle_quality, TriangleQuality};
pub use tufted::robust_laplacian;

/// Everything that can go wrong while building a Laplacian or solving its eigenproblem.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SpectralError {
    #[error("the mesh has no triangles")]
    NoTriangles,
    #[error("face {face} refers to vertex {index}, but the mesh has {vertices} vertices")]
    IndexOutOfRange {
        face: usize,
        index: u32,
        vertices: usize,
    },
    #[error("face {face} repeats a vertex index")]
    RepeatedVertex { face: usize },
    #[error("vertex {vertex} has a coordinate that is NaN or infinite")]
    NonFinite { vertex: usize },
    #[error("vertex {vertex} has mass {mass}: every vertex needs a positive finite mass (unreferenced vertex or zero-area fan?)")]
    NonPositiveMass { vertex: usize, mass: f64 },
    #[error("stiffness matrix is {rows} x {cols} but the mass has {mass} entries")]
    DimensionMismatch {
        rows: usize,
        cols: usize,
        mass: usize,
    },
    #[error("asked for {k} eigenpairs of a problem of dimension {n}")]
    TooManyEigenpairs { k: usize, n: usize },
    #[error("invalid option: {0}")]
    InvalidOption(String),
    #[error("sparse factorisation failed: {0}")]
    Factorisation(String),
    #[error("the eigensolver did not converge: {0}")]
    NoConvergence(String),
    #[error("heat time t = {0} must be positive and finite")]
    InvalidTime(f64),
    #[error("row or column index {index} is out of range for {n} vertices")]
    VertexOutOfRange { index: usize, n: usize },
}

/// Check that faces index `positions` and that coordinates are finite; shared by every builder.
pub(crate) fn validate_mesh(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
) -> Result<(), SpectralError> {
    if faces.is_empty() {
        return Err(SpectralError::NoTriangles);
    }
    for (v, p) in positions.iter().enumerate() {
        if !p.iter().all(|x| x.is_finite()) {
            return Err(SpectralError::NonFinite { vertex: v });
        }
    }
    let n = positions.len();
    for (f, tri) in faces.iter().enumerate() {
        for &i in tri {
            if i as usize >= n {
                return Err(SpectralError::IndexOutOfRange {
                    face: f,
                    index: i,
                    vertices: n,
                });
            }
        }
        if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] {
            return Err(SpectralError::RepeatedVertex { face: f });
        }
    }
    Ok(())
}
