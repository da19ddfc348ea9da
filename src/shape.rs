//! The preprocessed shape and its versioned file format.
//!
//! File layout (little endian), version 1:
//! `b"HCSHAPE\0"`, `u32` version, `u64` header length, a JSON header (parameters, counts, normalisation,
//! warnings, Laplacian kind), then the arrays in a fixed order (positions f64, faces u32, upload lift,
//! processing-to-upload u32, mass f64, eigenvalues f64, eigenvectors f64 column-major, SHOT f32,
//! SHOT-invalid u8), and a SHA-256 of everything before it. The checksum turns a torn or altered file
//! into an error instead of a wrong shape.

use crate::mesh::repair::{Normalisation, Warning};
use crate::mesh::TriMesh;
use crate::spectral::{LaplacianKind, MassKind};
use serde::{Deserialize, Serialize};

/// Parameters that change preprocessing results (limits such as the largest accepted upload are not
/// among them: see [`crate::mesh::io::ReadOptions`]). Stored with every cached shape and every model so a
/// model is never used with preprocessing it was not trained with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessParams {
    /// Number of Laplace-Beltrami eigenpairs.
    pub k: usize,
    /// Meshes with more (repaired) vertices are simplified to this many; the answer is lifted back.
    pub vertex_budget: usize,
    /// SHOT support radius as a fraction of sqrt(area) (on the unit-area shape: the radius itself).
    pub shot_radius: f64,
    /// `None`: cotangent, or robust when validation finds non-manifold elements.
    pub laplacian: Option<LaplacianKind>,
    pub mass: MassKind,
}

impl PreprocessParams {
    /// Whether a network trained on shapes preprocessed with `trained` reads shapes preprocessed with
    /// `self`: every parameter equal but the number of eigenpairs, which may differ because the first
    /// k pairs do not depend on how many more were computed (the model's own k is checked apart).
    pub fn network_compatible(&self, trained: &PreprocessParams) -> bool {
        PreprocessParams {
            k: trained.k,
            ..self.clone()
        } == *trained
    }
}

impl Default for PreprocessParams {
    /// k = 150 eigenpairs (the paper uses 120-150); vertex budget 8000 (FAUST registrations, 6890
    /// vertices, are processed at full resolution, as the paper infers at original resolution);
    /// SHOT radius 0.09 sqrt(area) (inside the 5-10% range of the references; the value of the
    /// shared reference descriptors, so the implementation can be checked at the default).
    fn default() -> Self {
        PreprocessParams {
            k: 150,
            vertex_budget: 8000,
            shot_radius: 0.09,
            laplacian: None,
            mass: MassKind::Barycentric,
        }
    }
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
    /// The orientation-aware operators of the shape in its first `k` eigenfunctions, when they
    /// were computed with it (`heatcorr preprocess`): a model whose functional-map size and
    /// operator count match reads them instead of computing them ([`crate::correspond`]).
    pub orientation: Option<OrientationOperators>,
}

/// A shape's orientation-aware operators `D_i` (k x k each) in its first `k` eigenfunctions, as
/// `crate::fmnet::data::wks_orientation_operators` computes them: a function of the shape alone (its
/// mesh and eigenpairs), kept with it like its descriptors.
#[derive(Clone, Debug, PartialEq)]
pub struct OrientationOperators {
    pub k: usize,
    pub ops: Vec<faer::Mat<f64>>,
}

const MAGIC: &[u8; 8] = b"HCSHAPE\0";
/// Version of the on-disk shape format; bump it when the layout or the meaning of a field changes.
/// Version 2 added the orientation operators and replaced the trailing SHA-256 of version 1 by a
/// CRC-32C; version 1 files (the service's stored shapes among them) are still read.
pub const SHAPE_FORMAT_VERSION: u32 = 2;

/// Why a shape file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ShapeFileError {
    #[error("not a heatcorr shape file")]
    NotAShapeFile,
    #[error(
        "shape file version {0} is not supported (this build reads versions 1 to {SHAPE_FORMAT_VERSION})"
    )]
    UnsupportedVersion(u32),
    #[error("shape file is truncated or corrupt: {0}")]
    Corrupt(String),
}

#[derive(Serialize, Deserialize)]
struct Header {
    params: PreprocessParams,
    content_hash: String,
    upload_vertices: usize,
    upload_faces: usize,
    n_vertices: usize,
    n_faces: usize,
    k: usize,
    normalisation: Normalisation,
    warnings: Vec<Warning>,
    laplacian: LaplacianKind,
    /// Version 2: `[k, count]` of the orientation operators that follow the other arrays.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    orientation: Option<[usize; 2]>,
}

/// Bytes of the trailing checksum: SHA-256 in version 1, CRC-32C in version 2.
fn checksum_len(version: u32) -> usize {
    if version == 1 {
        32
    } else {
        4
    }
}

impl Shape {
    /// Number of processing vertices.
    pub fn n_vertices(&self) -> usize {
        self.mesh.positions.len()
    }

    /// Number of eigenpairs.
    pub fn k(&self) -> usize {
        self.eigenvalues.len()
    }

    /// Serialise to the versioned binary format.
    pub fn to_bytes(&self) -> Vec<u8> {
        let n = self.n_vertices();
        let k = self.k();
        let header = Header {
            params: self.params.clone(),
            content_hash: self.content_hash.clone(),
            upload_vertices: self.upload_vertices,
            upload_faces: self.upload_faces,
            n_vertices: n,
            n_faces: self.mesh.faces.len(),
            k,
            normalisation: self.normalisation,
            warnings: self.warnings.clone(),
            laplacian: self.laplacian,
            orientation: self.orientation.as_ref().map(|o| [o.k, o.ops.len()]),
        };
        let header = serde_json::to_vec(&header).expect("header serialises");
        let mut out = Vec::with_capacity(64 + header.len() + n * (24 + 8 * k + 4 * 352 + 16));
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&SHAPE_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        for p in &self.mesh.positions {
            p.iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        }
        for f in &self.mesh.faces {
            f.iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        }
        for l in &self.upload_lift {
            out.extend_from_slice(&l.triangle.to_le_bytes());
            l.bary
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
            out.extend_from_slice(&l.nearest.to_le_bytes());
        }
        self.processing_to_upload
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        self.mass
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        self.eigenvalues
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        for j in 0..k {
            for i in 0..n {
                out.extend_from_slice(&self.eigenvectors[(i, j)].to_le_bytes());
            }
        }
        self.shot
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
        out.extend(self.shot_invalid.iter().map(|&b| b as u8));
        for op in self.orientation.iter().flat_map(|o| &o.ops) {
            for j in 0..op.ncols() {
                op.col(j)
                    .iter()
                    .for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
            }
        }
        let crc = crc32c::crc32c(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Read a shape written by [`Shape::to_bytes`], verifying version, sizes and checksum.
    pub fn from_bytes(bytes: &[u8]) -> Result<Shape, ShapeFileError> {
        if bytes.len() < 20 || &bytes[..8] != MAGIC {
            return Err(ShapeFileError::NotAShapeFile);
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        if !(1..=SHAPE_FORMAT_VERSION).contains(&version) {
            return Err(ShapeFileError::UnsupportedVersion(version));
        }
        if bytes.len() < 20 + checksum_len(version) {
            return Err(ShapeFileError::Corrupt("too short".into()));
        }
        let (body, digest) = bytes.split_at(bytes.len() - checksum_len(version));
        // the checksum and the parse at once (the parse checks every size before it reads, so it
        // is safe on a corrupt file; its result is dropped unless the checksum matches)
        let (checksum_ok, parsed) = rayon::join(
            || match version {
                1 => <sha2::Sha256 as sha2::Digest>::digest(body).as_slice() == digest,
                _ => crc32c::crc32c(body).to_le_bytes() == digest,
            },
            || Self::parse_body(body),
        );
        if !checksum_ok {
            return Err(ShapeFileError::Corrupt("checksum mismatch".into()));
        }
        parsed
    }

    /// The header and arrays of a shape file without its trailing checksum.
    fn parse_body(body: &[u8]) -> Result<Shape, ShapeFileError> {
        if body.len() < 20 {
            return Err(ShapeFileError::Corrupt("too short".into()));
        }
        let hlen = u64::from_le_bytes(body[12..20].try_into().unwrap()) as usize;
        let hend = 20usize
            .checked_add(hlen)
            .filter(|&e| e <= body.len())
            .ok_or_else(|| ShapeFileError::Corrupt("header length".into()))?;
        let h: Header = serde_json::from_slice(&body[20..hend])
            .map_err(|e| ShapeFileError::Corrupt(format!("header: {e}")))?;
        let (n, nf, k, nu) = (h.n_vertices, h.n_faces, h.k, h.upload_vertices);
        let [ko, no] = h.orientation.unwrap_or([0, 0]);
        if h.orientation.is_some() && !(ko >= 1 && ko <= k && no >= 1) {
            return Err(ShapeFileError::Corrupt("orientation operators".into()));
        }
        // every size checked, so that a corrupt header cannot overflow one
        let bytes_of = |dims: &[usize]| dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let sizes = [
            bytes_of(&[n, 24]),
            bytes_of(&[nf, 12]),
            bytes_of(&[nu, 20]),
            bytes_of(&[n, 4]),
            bytes_of(&[n, 8]),
            bytes_of(&[k, 8]),
            bytes_of(&[n, k, 8]),
            bytes_of(&[n, 352, 4]),
            Some(n),
            bytes_of(&[ko, ko, no, 8]),
        ];
        let expected = sizes
            .iter()
            .try_fold(0usize, |acc, &x| x.and_then(|x| acc.checked_add(x)));
        if expected != Some(body.len() - hend) {
            return Err(ShapeFileError::Corrupt(
                "array sizes do not match the header".into(),
            ));
        }
        let mut r = Reader { b: &body[hend..] };
        let positions = (0..n).map(|_| [r.f64(), r.f64(), r.f64()]).collect();
        let faces: Vec<[u32; 3]> = (0..nf).map(|_| [r.u32(), r.u32(), r.u32()]).collect();
        let upload_lift = (0..nu)
            .map(|_| LiftPoint {
                triangle: r.u32(),
                bary: [r.f32(), r.f32(), r.f32()],
                nearest: r.u32(),
            })
            .collect();
        let processing_to_upload = (0..n).map(|_| r.u32()).collect();
        let mass = (0..n).map(|_| r.f64()).collect();
        let eigenvalues = (0..k).map(|_| r.f64()).collect();
        let mut eigenvectors = faer::Mat::<f64>::zeros(n, k);
        for j in 0..k {
            r.f64s_into(
                eigenvectors
                    .col_mut(j)
                    .try_as_col_major_mut()
                    .unwrap()
                    .as_slice_mut(),
            );
        }
        let shot = r.f32s(n * 352);
        let shot_invalid = (0..n).map(|_| r.u8() != 0).collect();
        let orientation = h.orientation.map(|_| OrientationOperators {
            k: ko,
            ops: (0..no)
                .map(|_| {
                    let mut op = faer::Mat::<f64>::zeros(ko, ko);
                    for j in 0..ko {
                        let col = op.col_mut(j).try_as_col_major_mut().unwrap();
                        r.f64s_into(col.as_slice_mut());
                    }
                    op
                })
                .collect(),
        });
        if faces.iter().flatten().any(|&v| v as usize >= n) {
            return Err(ShapeFileError::Corrupt("face index out of range".into()));
        }
        let finite =
            |m: &faer::Mat<f64>| (0..m.ncols()).all(|j| m.col(j).iter().all(|v| v.is_finite()));
        if orientation.iter().flat_map(|o| &o.ops).any(|m| !finite(m)) {
            return Err(ShapeFileError::Corrupt(
                "non-finite orientation operator".into(),
            ));
        }
        Ok(Shape {
            params: h.params,
            content_hash: h.content_hash,
            upload_vertices: nu,
            upload_faces: h.upload_faces,
            upload_lift,
            processing_to_upload,
            mesh: TriMesh::new(positions, faces),
            normalisation: h.normalisation,
            warnings: h.warnings,
            laplacian: h.laplacian,
            mass,
            eigenvalues,
            eigenvectors,
            shot,
            shot_invalid,
            orientation,
        })
    }
}

/// Sequential little-endian reads over a buffer whose length was checked up front.
struct Reader<'a> {
    b: &'a [u8],
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (h, t) = self.b.split_at(N);
        self.b = t;
        h.try_into().unwrap()
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
    /// The next `out.len()` f64 values, in bulk (the eigenvectors are most of a file).
    fn f64s_into(&mut self, out: &mut [f64]) {
        let (h, t) = self.b.split_at(out.len() * 8);
        self.b = t;
        for (o, c) in out.iter_mut().zip(h.chunks_exact(8)) {
            *o = f64::from_le_bytes(c.try_into().unwrap());
        }
    }
    fn f32s(&mut self, n: usize) -> Vec<f32> {
        let (h, t) = self.b.split_at(n * 4);
        self.b = t;
        h.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;

    pub(crate) fn sample_shape() -> Shape {
        let mesh = generate::icosphere(1);
        let n = mesh.positions.len();
        let k = 5;
        Shape {
            params: PreprocessParams::default(),
            content_hash: "ab".repeat(32),
            upload_vertices: n + 1,
            upload_faces: mesh.faces.len(),
            upload_lift: (0..n + 1)
                .map(|i| LiftPoint {
                    triangle: (i % 3) as u32,
                    bary: [0.25, 0.5, 0.25],
                    nearest: (i % n) as u32,
                })
                .collect(),
            processing_to_upload: (0..n as u32).collect(),
            normalisation: Normalisation {
                centre: [1.0, 2.0, 3.0],
                scale: 0.5,
            },
            warnings: vec![Warning::BoundaryEdges { count: 3 }],
            laplacian: LaplacianKind::Cotan,
            mass: (0..n).map(|i| i as f64 * 0.1).collect(),
            eigenvalues: (0..k).map(|i| i as f64).collect(),
            eigenvectors: faer::Mat::from_fn(n, k, |i, j| (i * 7 + j) as f64 / 3.0),
            shot: (0..n * 352).map(|i| (i % 11) as f32 / 7.0).collect(),
            shot_invalid: (0..n).map(|i| i % 5 == 0).collect(),
            orientation: None,
            mesh,
        }
    }

    #[test]
    fn round_trip_is_exact() {
        let s = sample_shape();
        let b = s.to_bytes();
        let r = Shape::from_bytes(&b).unwrap();
        assert_eq!(r.mesh, s.mesh);
        assert_eq!(r.params, s.params);
        assert_eq!(r.upload_lift, s.upload_lift);
        assert_eq!(r.processing_to_upload, s.processing_to_upload);
        assert_eq!(r.mass, s.mass);
        assert_eq!(r.eigenvalues, s.eigenvalues);
        assert_eq!(r.eigenvectors, s.eigenvectors);
        assert_eq!(r.shot, s.shot);
        assert_eq!(r.shot_invalid, s.shot_invalid);
        assert_eq!(r.warnings, s.warnings);
        assert_eq!(r.normalisation, s.normalisation);
    }

    #[test]
    fn torn_or_altered_files_are_refused() {
        let b = sample_shape().to_bytes();
        for cut in [0, 7, 19, 100, b.len() / 2, b.len() - 1] {
            assert!(Shape::from_bytes(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut flipped = b.clone();
        flipped[b.len() / 3] ^= 1;
        assert!(matches!(
            Shape::from_bytes(&flipped),
            Err(ShapeFileError::Corrupt(_))
        ));
        for version in [0u8, SHAPE_FORMAT_VERSION as u8 + 1] {
            let mut v = b.clone();
            v[8] = version;
            assert!(matches!(
                Shape::from_bytes(&v),
                Err(ShapeFileError::UnsupportedVersion(x)) if x == version as u32
            ));
        }
    }

    fn with_orientation(mut s: Shape) -> Shape {
        let k = 3;
        s.orientation = Some(OrientationOperators {
            k,
            ops: (0..2)
                .map(|o| faer::Mat::from_fn(k, k, |i, j| (o * 9 + i * 3 + j) as f64 - 0.5))
                .collect(),
        });
        s
    }

    #[test]
    fn orientation_operators_round_trip_and_are_checked() {
        let s = with_orientation(sample_shape());
        let b = s.to_bytes();
        let r = Shape::from_bytes(&b).unwrap();
        assert_eq!(r.orientation, s.orientation);
        assert_eq!(r.shot, s.shot);
        for cut in [b.len() - 5, b.len() - 4 - 8] {
            assert!(Shape::from_bytes(&b[..cut]).is_err(), "cut at {cut}");
        }
        let mut flipped = b.clone();
        flipped[b.len() - 4 - 3] ^= 1; // inside the last operator
        assert!(matches!(
            Shape::from_bytes(&flipped),
            Err(ShapeFileError::Corrupt(_))
        ));
        // a header that claims operators larger than the basis is refused, checksum or not
        let mut bad = with_orientation(sample_shape());
        bad.orientation.as_mut().unwrap().k = bad.k() + 1;
        bad.orientation.as_mut().unwrap().ops = vec![faer::Mat::zeros(bad.k() + 1, bad.k() + 1)];
        assert!(matches!(
            Shape::from_bytes(&bad.to_bytes()),
            Err(ShapeFileError::Corrupt(_))
        ));
    }

    /// Version 1 files (SHA-256 trailer, no operators: what the service stored before version 2)
    /// are still read, and a wrong digest is still refused.
    #[test]
    fn version_1_files_are_read() {
        let s = sample_shape();
        let b = s.to_bytes();
        let mut v1 = b[..b.len() - 4].to_vec();
        v1[8..12].copy_from_slice(&1u32.to_le_bytes());
        let digest = <sha2::Sha256 as sha2::Digest>::digest(&v1);
        v1.extend_from_slice(&digest);
        let r = Shape::from_bytes(&v1).unwrap();
        assert_eq!(r.eigenvectors, s.eigenvectors);
        assert_eq!(r.shot, s.shot);
        assert_eq!(r.upload_lift, s.upload_lift);
        assert!(r.orientation.is_none());
        let last = v1.len() - 1;
        v1[last] ^= 1;
        assert!(matches!(
            Shape::from_bytes(&v1),
            Err(ShapeFileError::Corrupt(_))
        ));
    }
}
