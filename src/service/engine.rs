//! The seam between the service and the numerical modules. Every call the service makes into mesh IO,
//! preprocessing, FM-Net and matching goes through here, so that the routes stay thin and the wiring of a
//! newly landed module is a few lines in one place.
//!
//! A capability whose module is not in this build reports itself unavailable ([`available`]); its routes
//! answer problem+json 501 "not available in this build" instead of a result.

use crate::mesh::io::Format;
use crate::shape::PreprocessParams;
use serde_json::Value;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The module providing this is not part of this build.
    #[error("{0} is not available in this build")]
    Unavailable(&'static str),
    /// The input is invalid (HTTP 422): `kind` is a stable machine-readable name.
    #[error("{message}")]
    Invalid { kind: &'static str, message: String },
    /// The computation failed on valid input.
    #[error("{0}")]
    Failed(String),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Capability {
    /// `mesh::io::read_mesh`: vertex/face counts and validation at upload time.
    ReadMesh,
    /// `pipeline::preprocess` and the `Shape` file format.
    Preprocess,
    /// `fmnet` inference + `matching` (point map, ZoomOut, confidence).
    Match,
    /// `fmnet` training with progress, cancel and checkpoints.
    Train,
    /// `mesh::io::write_glb_scene`.
    Visualize,
    /// `fmnet` model loading (readiness of the default model).
    LoadModel,
}

impl Capability {
    pub fn describe(self) -> &'static str {
        match self {
            Capability::ReadMesh => "mesh reading (heatcorr::mesh::io)",
            Capability::Preprocess => "preprocessing (heatcorr::pipeline)",
            Capability::Match => {
                "correspondence (heatcorr::fmnet inference and heatcorr::matching)"
            }
            Capability::Train => "training (heatcorr::fmnet trainer)",
            Capability::Visualize => "GLB visualization (heatcorr::mesh::io::write_glb_scene)",
            Capability::LoadModel => "model loading (heatcorr::fmnet)",
        }
    }
}

/// Whether the module behind `c` is in this build.
pub fn available(c: Capability) -> bool {
    match c {
        Capability::ReadMesh => false,
        Capability::Preprocess => false,
        Capability::Match => false,
        Capability::Train => false,
        Capability::Visualize => false,
        Capability::LoadModel => false,
    }
}

fn unavailable<T>(c: Capability) -> Result<T, EngineError> {
    Err(EngineError::Unavailable(c.describe()))
}

/// The format named by a content type or a file name extension (a hint only; content decides).
pub fn format_hint(content_type: Option<&str>, file_name: Option<&str>) -> Option<Format> {
    let ct = content_type.map(|c| {
        c.split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
    });
    let by_type = match ct.as_deref() {
        Some("model/obj") | Some("text/x-obj") | Some("application/x-tgif") => Some(Format::Obj),
        Some("model/gltf-binary") => Some(Format::Glb),
        Some("model/gltf+json") => Some(Format::Gltf),
        Some("application/ply") | Some("model/ply") | Some("text/x-ply") => Some(Format::Ply),
        Some("model/off") | Some("text/x-off") => Some(Format::Off),
        _ => None,
    };
    by_type.or_else(|| {
        let ext = file_name?.rsplit('.').next()?.to_ascii_lowercase();
        match ext.as_str() {
            "obj" => Some(Format::Obj),
            "glb" => Some(Format::Glb),
            "gltf" => Some(Format::Gltf),
            "ply" => Some(Format::Ply),
            "off" => Some(Format::Off),
            _ => None,
        }
    })
}

/// What reading an upload tells before preprocessing.
#[derive(Debug, Clone)]
pub struct Inspected {
    pub format: Option<Format>,
    pub vertices: usize,
    pub faces: usize,
}

/// Read the upload (validating it and the vertex limit) without preprocessing.
pub fn inspect(
    _bytes: &[u8],
    _hint: Option<Format>,
    _max_vertices: usize,
) -> Result<Inspected, EngineError> {
    unavailable(Capability::ReadMesh)
}

/// A preprocessed upload: the serialised `Shape` and what the mesh record shows of it.
#[derive(Debug, Clone)]
pub struct Preprocessed {
    pub shape_bytes: Vec<u8>,
    pub warnings: Value,
    pub report: Value,
}

/// Preprocess an upload into a `Shape` (repair, normalise, simplify, eigenbasis, SHOT).
pub fn preprocess(
    _bytes: &[u8],
    _hint: Option<Format>,
    _params: &PreprocessParams,
) -> Result<Preprocessed, EngineError> {
    unavailable(Capability::Preprocess)
}

/// Options of one correspondence computation.
#[derive(Debug, Clone)]
pub struct MatchOptions {
    pub refine: String,
    pub reverse: bool,
}

/// A computed correspondence in the vertex order of the uploads.
#[derive(Debug, Clone)]
pub struct Matched {
    pub map: Vec<u32>,
    pub confidence: Vec<f32>,
    pub timings_ms: Value,
}

/// Compute the dense map from the source upload to the target upload with a model.
pub fn correspond(
    _model_dir: &std::path::Path,
    _source_shape: &[u8],
    _target_shape: &[u8],
    _opts: &MatchOptions,
) -> Result<Matched, EngineError> {
    unavailable(Capability::Match)
}

/// Source and target uploads as one GLB scene with matching vertex colours.
pub fn visualization_glb(
    _source_upload: &[u8],
    _target_upload: &[u8],
    _map: &[u32],
) -> Result<Vec<u8>, EngineError> {
    unavailable(Capability::Visualize)
}

/// Load a model directory (weights and card), checking it can serve.
pub fn load_model(_model_dir: &std::path::Path) -> Result<(), EngineError> {
    unavailable(Capability::LoadModel)
}

/// Encode a vector of u32 as a NumPy `.npy` file (format 1.0, little-endian `<u4`, 1-D).
pub fn npy_u32(values: &[u32]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '<u4', 'fortran_order': False, 'shape': ({},), }}",
        values.len()
    );
    // magic (6) + version (2) + header length (2) + header, padded with spaces to a multiple of 64, ending '\n'.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * values.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_data_round_trips() {
        for n in [0usize, 1, 7, 1000] {
            let v: Vec<u32> = (0..n as u32).map(|i| i * 3 + 1).collect();
            let b = npy_u32(&v);
            assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
            let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
            assert_eq!((10 + hl) % 64, 0);
            let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
            assert!(header.contains(&format!("'shape': ({n},)")));
            assert!(header.ends_with('\n'));
            let data: Vec<u32> = b[10 + hl..]
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            assert_eq!(data, v);
        }
    }

    #[test]
    fn hints_from_type_then_extension() {
        assert_eq!(
            format_hint(Some("model/gltf-binary"), Some("x.obj")),
            Some(Format::Glb)
        );
        assert_eq!(
            format_hint(Some("application/octet-stream"), Some("a.PLY")),
            Some(Format::Ply)
        );
        assert_eq!(format_hint(None, Some("noext")), None);
    }
}
