//! Reading and writing meshes from bytes. The format is detected from the content (magic bytes and
//! headers); a file extension or content type is only a hint. Nothing here ever opens a path named
//! inside a file (OBJ material libraries, glTF external URIs).

use super::{MeshError, TriMesh};

/// Mesh file formats heatcorr reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    Obj,
    /// glTF 2.0 JSON (`.gltf`), buffers as `data:` URIs only.
    Gltf,
    /// glTF 2.0 binary container (`.glb`).
    Glb,
    Ply,
    Off,
}

/// Limits applied while reading, before memory is allocated for counts a file claims.
#[derive(Clone, Debug)]
pub struct ReadOptions {
    pub max_vertices: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            max_vertices: 2_000_000,
        }
    }
}

// CONTRACT (filled in by the mesh-io work):
// pub fn detect_format(bytes: &[u8]) -> Option<Format>
// pub fn read_mesh(bytes: &[u8], hint: Option<Format>, opts: &ReadOptions) -> Result<TriMesh, MeshError>
// pub fn write_mesh(mesh: &TriMesh, format: Format) -> Vec<u8>
#[allow(unused)]
fn _contract(_: &TriMesh) -> Result<(), MeshError> {
    Ok(())
}
