//! The geodesic module's error (its own file so that the fuzz crate, which compiles the mesh
//! readers and what `mesh::cut` needs, takes the same type).

/// Everything that can go wrong when computing geodesic distances.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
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
