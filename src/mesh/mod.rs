//! Triangle meshes: the plain type, reading and writing (`io`), repair and normalisation (`repair`),
//! quadric simplification with a lift map (`simplify`), and remeshing onto a surface (`remesh`).

pub mod cut;
pub mod generate;
pub mod glue;
pub mod io;
pub mod remesh;
pub mod repair;
pub mod simplify;

/// A triangle mesh as plain arrays. Positions are f64 (the Laplacian and SHOT need the precision);
/// faces index `positions`. `colors` is an optional per-vertex RGB in [0, 1], used for visual output.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<[f64; 3]>,
    pub faces: Vec<[u32; 3]>,
    pub colors: Option<Vec<[f32; 3]>>,
}

impl TriMesh {
    pub fn new(positions: Vec<[f64; 3]>, faces: Vec<[u32; 3]>) -> Self {
        TriMesh {
            positions,
            faces,
            colors: None,
        }
    }
    pub fn n_vertices(&self) -> usize {
        self.positions.len()
    }
    pub fn n_faces(&self) -> usize {
        self.faces.len()
    }

    /// Six times the signed volume enclosed by the faces, as cones from the vertex centroid:
    /// positive when the winding makes the face normals point outward. For an open mesh (a scan
    /// with holes) the cones from the centroid still give the sign its meaning.
    pub fn signed_volume6(&self) -> f64 {
        let n = self.positions.len().max(1) as f64;
        let mut c = [0.0; 3];
        for p in &self.positions {
            for a in 0..3 {
                c[a] += p[a] / n;
            }
        }
        self.faces
            .iter()
            .map(|f| {
                let [a, b, d] = f.map(|i| {
                    let p = self.positions[i as usize];
                    [p[0] - c[0], p[1] - c[1], p[2] - c[2]]
                });
                a[0] * (b[1] * d[2] - b[2] * d[1]) - a[1] * (b[0] * d[2] - b[2] * d[0])
                    + a[2] * (b[0] * d[1] - b[1] * d[0])
            })
            .sum()
    }
}

/// Everything that can be wrong with an uploaded mesh. Each kind carries a message a user understands.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum MeshError {
    #[error("unknown mesh format: expected OBJ, glTF/GLB, PLY or OFF")]
    UnknownFormat,
    #[error("the mesh has no triangles")]
    NoTriangles,
    #[error("vertex {vertex} has a coordinate that is NaN or infinite")]
    NonFinite { vertex: usize },
    #[error("face {face} refers to vertex {index}, but the mesh has {vertices} vertices")]
    IndexOutOfRange {
        face: usize,
        index: i64,
        vertices: usize,
    },
    #[error("the mesh has {count} vertices, more than the limit of {limit}")]
    TooManyVertices { count: usize, limit: usize },
    #[error("the mesh has zero total surface area")]
    ZeroArea,
    /// The total surface area is not a finite f64 (coordinates of magnitude ~1e154 and more).
    #[error("the mesh's total surface area overflows (largest coordinate magnitude {max_abs:e}); scale the mesh down")]
    AreaOverflow { max_abs: f64 },
    #[error("the {format} file is truncated: {detail}")]
    Truncated {
        format: &'static str,
        detail: String,
    },
    #[error("malformed {format} file: {detail}")]
    Malformed {
        format: &'static str,
        detail: String,
    },
    #[error("the glTF file refers to an external resource '{}'; only embedded buffers (GLB binary chunk or data: URIs) are accepted", .uri.escape_debug())]
    ExternalUri { uri: String },
    #[error(
        "the glTF primitive mode {mode} is not supported; only TRIANGLES primitives are accepted"
    )]
    UnsupportedPrimitive { mode: String },
}

impl MeshError {
    /// A stable machine-readable name for the error kind (used in problem+json `type` URIs and CLI output).
    pub fn kind(&self) -> &'static str {
        match self {
            MeshError::UnknownFormat => "unknown-format",
            MeshError::NoTriangles => "no-triangles",
            MeshError::NonFinite { .. } => "non-finite-coordinate",
            MeshError::IndexOutOfRange { .. } => "index-out-of-range",
            MeshError::TooManyVertices { .. } => "too-many-vertices",
            MeshError::ZeroArea => "zero-area",
            MeshError::AreaOverflow { .. } => "area-overflow",
            MeshError::Truncated { .. } => "truncated",
            MeshError::Malformed { .. } => "malformed",
            MeshError::ExternalUri { .. } => "external-uri",
            MeshError::UnsupportedPrimitive { .. } => "unsupported-primitive",
        }
    }
}
