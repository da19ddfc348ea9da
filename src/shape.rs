//! The preprocessed shape and its versioned file format.
//!
//! File layout (little endian), version 1:
//! `b"HCSHAPE\0"`, `u32` version, `u64` header length, a JSON header (parameters, counts, normalisation,
//! warnings, Laplacian kind), then the arrays in a fixed order (positions f64, faces u32, upload lift,
//! processing-to-upload u32, mass f64, eigenvalues f64, eigenvectors f64 column-major, SHOT f32,
//! SHOT-invalid u8), and a SHA-256 of everything before it. The checksum turns a torn or altered file
//! into an error instead of a wrong shape.
//! Version 2: the orientation operators (f64, column-major) after the other arrays, and a CRC-32C
//! in place of the SHA-256. Version 3: then the network features of one model (f64, column-major;
//! [`NetworkFeatures`]). A file is written in the lowest version that holds what it carries, so a
//! shape without network features stays readable by builds that read version 2.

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
    /// `None`: cotangent, or robust when validation finds non-manifold elements or the cotangent
    /// eigenbasis is refused ([`crate::pipeline`]); the one used is [`Shape::laplacian`].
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
    /// The network's spectral features of the shape under one model, when `heatcorr preprocess
    /// --model` computed them: [`crate::correspond`] reads them instead of running the network
    /// when they were computed by the same model at the same precision, and ignores them otherwise.
    pub network_features: Option<NetworkFeatures>,
}

/// A shape's orientation-aware operators `D_i` (k x k each) in its first `k` eigenfunctions, as
/// `crate::fmnet::data::wks_orientation_operators` computes them: a function of the shape alone (its
/// mesh and eigenpairs), kept with it like its descriptors.
#[derive(Clone, Debug, PartialEq)]
pub struct OrientationOperators {
    pub k: usize,
    pub ops: Vec<faer::Mat<f64>>,
}

/// A shape's network features under one model: the spectral coefficients `A = Phi_k^T M F` (k x
/// width) of the per-vertex features `F = net(SHOT)` that the functional-map solve reads
/// ([`crate::correspond::SpectralFeatures`]). FM-Net is Siamese, so `F` is a function of the shape
/// and the model alone and may be kept with the shape like its descriptors.
#[derive(Clone, Debug, PartialEq)]
pub struct NetworkFeatures {
    /// Which model computed them: [`crate::fmnet::FmNetModel::feature_key`], a digest of the
    /// weights, every card field the network pass reads, and the inference precision.
    pub model_key: String,
    pub coefficients: faer::Mat<f64>,
}

const MAGIC: &[u8; 8] = b"HCSHAPE\0";
/// Version of the on-disk shape format; bump it when the layout or the meaning of a field changes.
/// Version 2 added the orientation operators and replaced the trailing SHA-256 of version 1 by a
/// CRC-32C; version 1 files (the service's stored shapes among them) are still read. Version 3
/// added the network features; shapes without them are still written as version 2.
pub const SHAPE_FORMAT_VERSION: u32 = 3;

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
    #[error("cannot read shape file: {0}")]
    Io(#[from] std::io::Error),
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
    /// Version 3: the network features that follow the orientation operators.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    network_features: Option<FeaturesHeader>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FeaturesHeader {
    model_key: String,
    k: usize,
    width: usize,
}

/// Bytes of the trailing checksum: SHA-256 in version 1, CRC-32C from version 2.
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

    /// The SHOT descriptors heat-diffused in the first `k` eigenpairs
    /// ([`crate::descriptors::diffusion::diffuse_descriptors`]); `None` when the shape has fewer
    /// than `k` eigenpairs or its descriptor rows do not divide into its vertices.
    pub fn diffused_shot(
        &self,
        k: usize,
        d: crate::descriptors::diffusion::DescriptorDiffusion,
    ) -> Option<Vec<f32>> {
        let n = self.mass.len();
        if self.eigenvalues.len() < k
            || self.eigenvectors.ncols() < k
            || self.eigenvectors.nrows() != n
            || n == 0
            || !self.shot.len().is_multiple_of(n)
        {
            return None;
        }
        Some(crate::descriptors::diffusion::diffuse_descriptors(
            self.eigenvectors.as_ref().subcols(0, k),
            &self.eigenvalues[..k],
            &self.mass,
            &self.shot,
            self.shot.len() / n,
            d,
        ))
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
            network_features: self.network_features.as_ref().map(|f| FeaturesHeader {
                model_key: f.model_key.clone(),
                k: f.coefficients.nrows(),
                width: f.coefficients.ncols(),
            }),
        };
        let version = if self.network_features.is_some() {
            3
        } else {
            2
        };
        let header = serde_json::to_vec(&header).expect("header serialises");
        let mut out = Vec::with_capacity(64 + header.len() + n * (24 + 8 * k + 4 * 352 + 16));
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&u32::to_le_bytes(version));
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
        let features = self.network_features.iter().map(|f| &f.coefficients);
        for op in self.orientation.iter().flat_map(|o| &o.ops).chain(features) {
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
        let version = check_prefix(bytes)?;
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
            || Self::parse_body(&mut MemorySource { b: body }),
        );
        if !checksum_ok {
            return Err(ShapeFileError::Corrupt("checksum mismatch".into()));
        }
        parsed
    }

    /// Read a shape file from disk: [`Shape::from_bytes`] of its contents, but a version-2 or -3 file is
    /// decoded as it is read, in pieces of at most [`READ_PIECE`] bytes, its CRC-32C taken on the
    /// way. WHY: the whole file in memory first (18.5 MB for a FAUST shape) is a second copy of
    /// every array in fresh memory, and fresh pages cost more than the decoding here. Version-1
    /// files (SHA-256) are read whole and checked beside the parse, as before.
    pub fn read_file(path: &std::path::Path) -> Result<Shape, ShapeFileError> {
        use std::io::{Read, Seek, SeekFrom};
        let mut file = std::fs::File::open(path)?;
        let total = file.metadata()?.len();
        let mut prefix = [0u8; 20];
        let got = read_up_to(&mut file, &mut prefix)?;
        let version = check_prefix(&prefix[..got])?;
        let total = usize::try_from(total).map_err(|_| ShapeFileError::Corrupt("size".into()))?;
        if version == 1 || total < 20 + checksum_len(version) {
            let mut bytes = prefix[..got].to_vec();
            file.read_to_end(&mut bytes)?;
            return Self::from_bytes(&bytes);
        }
        file.seek(SeekFrom::Start(0))?;
        let mut src = FileSource {
            file,
            piece: Vec::new(),
            left: total - 4,
            crc: 0,
        };
        let shape = Self::parse_body(&mut src)?;
        if src.left != 0 {
            return Err(ShapeFileError::Corrupt(
                "array sizes do not match the header".into(),
            ));
        }
        let mut trailer = [0u8; 5];
        let got = read_up_to(&mut src.file, &mut trailer)?;
        if got != 4 {
            // the file changed size while it was read
            return Err(ShapeFileError::Corrupt("file length".into()));
        }
        if trailer[..4] != src.crc.to_le_bytes() {
            return Err(ShapeFileError::Corrupt("checksum mismatch".into()));
        }
        Ok(shape)
    }

    /// The header and arrays of a shape file without its trailing checksum, from `src`.
    fn parse_body(src: &mut impl Source) -> Result<Shape, ShapeFileError> {
        let body_len = src.len();
        if body_len < 20 {
            return Err(ShapeFileError::Corrupt("too short".into()));
        }
        let hlen = u64::from_le_bytes(src.take(20)?[12..20].try_into().unwrap());
        let hlen = usize::try_from(hlen)
            .ok()
            .filter(|&l| l <= body_len - 20)
            .ok_or_else(|| ShapeFileError::Corrupt("header length".into()))?;
        let hend = 20 + hlen;
        let h: Header = serde_json::from_slice(src.take(hlen)?)
            .map_err(|e| ShapeFileError::Corrupt(format!("header: {e}")))?;
        let (n, nf, k, nu) = (h.n_vertices, h.n_faces, h.k, h.upload_vertices);
        let [ko, no] = h.orientation.unwrap_or([0, 0]);
        if h.orientation.is_some() && !(ko >= 1 && ko <= k && no >= 1) {
            return Err(ShapeFileError::Corrupt("orientation operators".into()));
        }
        let (kf, wf) = h
            .network_features
            .as_ref()
            .map_or((0, 0), |f| (f.k, f.width));
        if h.network_features.is_some() && !(kf >= 1 && kf <= k && wf >= 1) {
            return Err(ShapeFileError::Corrupt("network features".into()));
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
            bytes_of(&[kf, wf, 8]),
        ];
        let expected = sizes
            .iter()
            .try_fold(0usize, |acc, &x| x.and_then(|x| acc.checked_add(x)));
        if expected != Some(body_len - hend) {
            return Err(ShapeFileError::Corrupt(
                "array sizes do not match the header".into(),
            ));
        }
        // from here on every array fits in what the source holds (its length was checked)
        let mut positions = Vec::with_capacity(n);
        records(src, n, 24, |b| {
            positions.extend(
                b.chunks_exact(24)
                    .map(|c| [f64_at(c, 0), f64_at(c, 8), f64_at(c, 16)]),
            )
        })?;
        let mut faces: Vec<[u32; 3]> = Vec::with_capacity(nf);
        records(src, nf, 12, |b| {
            faces.extend(
                b.chunks_exact(12)
                    .map(|c| [u32_at(c, 0), u32_at(c, 4), u32_at(c, 8)]),
            )
        })?;
        let mut upload_lift = Vec::with_capacity(nu);
        records(src, nu, 20, |b| {
            upload_lift.extend(b.chunks_exact(20).map(|c| LiftPoint {
                triangle: u32_at(c, 0),
                bary: [f32_at(c, 4), f32_at(c, 8), f32_at(c, 12)],
                nearest: u32_at(c, 16),
            }))
        })?;
        let mut processing_to_upload = Vec::with_capacity(n);
        records(src, n, 4, |b| {
            processing_to_upload.extend(b.chunks_exact(4).map(|c| u32_at(c, 0)))
        })?;
        let mut mass = Vec::with_capacity(n);
        records(src, n, 8, |b| {
            mass.extend(b.chunks_exact(8).map(|c| f64_at(c, 0)))
        })?;
        let mut eigenvalues = Vec::with_capacity(k);
        records(src, k, 8, |b| {
            eigenvalues.extend(b.chunks_exact(8).map(|c| f64_at(c, 0)))
        })?;
        let eigenvectors = matrix_from(src, n, k)?;
        let mut shot = Vec::with_capacity(n * 352);
        records(src, n * 352, 4, |b| {
            shot.extend(b.chunks_exact(4).map(|c| f32_at(c, 0)))
        })?;
        let mut shot_invalid = Vec::with_capacity(n);
        records(src, n, 1, |b| {
            shot_invalid.extend(b.iter().map(|&v| v != 0))
        })?;
        let orientation = match h.orientation {
            None => None,
            Some(_) => {
                let ops = (0..no)
                    .map(|_| matrix_from(src, ko, ko))
                    .collect::<Result<_, _>>()?;
                Some(OrientationOperators { k: ko, ops })
            }
        };
        let network_features = match h.network_features {
            None => None,
            Some(f) => Some(NetworkFeatures {
                model_key: f.model_key,
                coefficients: matrix_from(src, kf, wf)?,
            }),
        };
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
        if network_features.iter().any(|f| !finite(&f.coefficients)) {
            return Err(ShapeFileError::Corrupt("non-finite network feature".into()));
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
            network_features,
        })
    }
}

/// An `rows` x `cols` f64 matrix stored column by column, from `src`.
fn matrix_from(
    src: &mut impl Source,
    rows: usize,
    cols: usize,
) -> Result<faer::Mat<f64>, ShapeFileError> {
    let mut m = faer::Mat::<f64>::zeros(rows, cols);
    for j in 0..cols {
        f64s_into(
            src,
            m.col_mut(j).try_as_col_major_mut().unwrap().as_slice_mut(),
        )?;
    }
    Ok(m)
}

/// Whether `prefix` (a file's first bytes, at least 8) starts like a shape file: its magic,
/// whatever the file is called.
pub fn is_shape_prefix(prefix: &[u8]) -> bool {
    prefix.starts_with(MAGIC)
}

/// The magic and version at the start of a shape file (`bytes` may be the file's first bytes only).
fn check_prefix(bytes: &[u8]) -> Result<u32, ShapeFileError> {
    if bytes.len() < 20 || &bytes[..8] != MAGIC {
        return Err(ShapeFileError::NotAShapeFile);
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
    if !(1..=SHAPE_FORMAT_VERSION).contains(&version) {
        return Err(ShapeFileError::UnsupportedVersion(version));
    }
    Ok(version)
}

/// Fills `buf` from `r` as far as the data goes; the number of bytes read.
fn read_up_to(r: &mut impl std::io::Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(m) => got += m,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Largest piece a [`FileSource`] reads at once (whole records of every array fit in it).
pub const READ_PIECE: usize = 1 << 18;

/// The bytes of a shape file's body (everything before the checksum), in order.
trait Source {
    /// Bytes of the body not yet taken.
    fn len(&self) -> usize;
    /// The next `n` bytes of the body; an error if fewer are left.
    fn take(&mut self, n: usize) -> Result<&[u8], ShapeFileError>;
}

/// A body held in memory.
struct MemorySource<'a> {
    b: &'a [u8],
}

impl Source for MemorySource<'_> {
    fn len(&self) -> usize {
        self.b.len()
    }
    fn take(&mut self, n: usize) -> Result<&[u8], ShapeFileError> {
        if n > self.b.len() {
            return Err(ShapeFileError::Corrupt("too short".into()));
        }
        let (h, t) = self.b.split_at(n);
        self.b = t;
        Ok(h)
    }
}

/// A body read from a file piece by piece into one reused buffer, its CRC-32C taken as it passes.
struct FileSource {
    file: std::fs::File,
    piece: Vec<u8>,
    /// Bytes of the body not yet taken.
    left: usize,
    crc: u32,
}

impl Source for FileSource {
    fn len(&self) -> usize {
        self.left
    }
    fn take(&mut self, n: usize) -> Result<&[u8], ShapeFileError> {
        if n > self.left {
            return Err(ShapeFileError::Corrupt("too short".into()));
        }
        if self.piece.len() < n {
            self.piece.resize(n, 0);
        }
        let got = read_up_to(&mut self.file, &mut self.piece[..n])?;
        if got < n {
            return Err(ShapeFileError::Corrupt("truncated".into()));
        }
        self.left -= n;
        self.crc = crc32c::crc32c_append(self.crc, &self.piece[..n]);
        Ok(&self.piece[..n])
    }
}

/// Calls `f` with the next `count` records of `size` bytes, whole records a piece, at most
/// [`READ_PIECE`] bytes a piece.
fn records(
    src: &mut impl Source,
    count: usize,
    size: usize,
    mut f: impl FnMut(&[u8]),
) -> Result<(), ShapeFileError> {
    let per = (READ_PIECE / size).max(1);
    let mut left = count;
    while left > 0 {
        let m = left.min(per);
        f(src.take(m * size)?);
        left -= m;
    }
    Ok(())
}

/// The next `out.len()` f64 values, in bulk (the eigenvectors are most of a file).
fn f64s_into(src: &mut impl Source, out: &mut [f64]) -> Result<(), ShapeFileError> {
    let mut at = 0;
    records(src, out.len(), 8, |b| {
        for (o, c) in out[at..].iter_mut().zip(b.chunks_exact(8)) {
            *o = f64_at(c, 0);
        }
        at += b.len() / 8;
    })
}

#[inline(always)]
fn f64_at(b: &[u8], i: usize) -> f64 {
    f64::from_le_bytes(b[i..i + 8].try_into().unwrap())
}

#[inline(always)]
fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_le_bytes(b[i..i + 4].try_into().unwrap())
}

#[inline(always)]
fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(b[i..i + 4].try_into().unwrap())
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
            network_features: None,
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

    fn with_features(mut s: Shape, k: usize, width: usize) -> Shape {
        s.network_features = Some(NetworkFeatures {
            model_key: "key of a model".into(),
            coefficients: faer::Mat::from_fn(k, width, |i, j| (i * width + j) as f64 / 7.0 - 1.0),
        });
        s
    }

    /// Network features round trip after the orientation operators, in a version-3 file; a shape
    /// without them is still written as version 2 (readable by builds before version 3).
    #[test]
    fn network_features_round_trip_in_version_3_only_when_present() {
        let plain = with_orientation(sample_shape());
        assert_eq!(plain.to_bytes()[8], 2);
        let s = with_features(with_orientation(sample_shape()), 3, 5);
        let b = s.to_bytes();
        assert_eq!(b[8], 3);
        let r = Shape::from_bytes(&b).unwrap();
        assert_eq!(r.network_features, s.network_features);
        assert_eq!(r.orientation, s.orientation);
        assert_eq!(r.shot, s.shot);
        let dir = std::env::temp_dir().join(format!("heatcorr-features-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.hcs");
        std::fs::write(&path, &b).unwrap();
        let f = Shape::read_file(&path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(f.network_features, s.network_features);
        // the version-3 file without its last feature value, or with one altered: refused
        assert!(Shape::from_bytes(&b[..b.len() - 4 - 8]).is_err());
        let mut flipped = b.clone();
        flipped[b.len() - 4 - 3] ^= 1; // inside the last coefficient
        assert!(matches!(
            Shape::from_bytes(&flipped),
            Err(ShapeFileError::Corrupt(_))
        ));
        // features in more eigenfunctions than the shape has, or non-finite ones: refused
        let k = sample_shape().k();
        let bad = with_features(sample_shape(), k + 1, 2);
        assert!(matches!(
            Shape::from_bytes(&bad.to_bytes()),
            Err(ShapeFileError::Corrupt(_))
        ));
        let mut nan = with_features(sample_shape(), 2, 2);
        nan.network_features.as_mut().unwrap().coefficients[(1, 1)] = f64::NAN;
        assert!(matches!(
            Shape::from_bytes(&nan.to_bytes()),
            Err(ShapeFileError::Corrupt(_))
        ));
    }

    /// A shape file read from disk piece by piece is the shape [`Shape::from_bytes`] reads, with
    /// pieces smaller than the arrays (a 300-vertex shape's SHOT is 0.4 MB, the piece 0.25 MB); a
    /// torn, altered, extended or version-1 file gives what `from_bytes` gives.
    #[test]
    fn files_read_in_pieces_are_the_shape() {
        let dir = std::env::temp_dir().join(format!("heatcorr-shape-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.hcs");
        let mut s = with_orientation(sample_shape());
        s.mesh = generate::icosphere(3);
        let n = s.mesh.positions.len();
        s.processing_to_upload = (0..n as u32).collect();
        s.mass = (0..n).map(|i| i as f64 * 0.01).collect();
        s.eigenvectors = faer::Mat::from_fn(n, s.k(), |i, j| (i * 5 + j) as f64 / 7.0);
        s.shot = (0..n * 352).map(|i| (i % 13) as f32 / 3.0).collect();
        s.shot_invalid = (0..n).map(|i| i % 4 == 0).collect();
        assert!(n * 352 * 4 > READ_PIECE);
        let b = s.to_bytes();
        std::fs::write(&path, &b).unwrap();
        let r = Shape::read_file(&path).unwrap();
        let m = Shape::from_bytes(&b).unwrap();
        for x in [&r, &m] {
            assert_eq!(x.mesh, s.mesh);
            assert_eq!(x.upload_lift, s.upload_lift);
            assert_eq!(x.processing_to_upload, s.processing_to_upload);
            assert_eq!(x.mass, s.mass);
            assert_eq!(x.eigenvalues, s.eigenvalues);
            assert_eq!(x.eigenvectors, s.eigenvectors);
            assert_eq!(x.shot, s.shot);
            assert_eq!(x.shot_invalid, s.shot_invalid);
            assert_eq!(x.orientation, s.orientation);
            assert_eq!(x.warnings, s.warnings);
        }
        let refused = |bytes: &[u8]| {
            std::fs::write(&path, bytes).unwrap();
            Shape::read_file(&path).is_err() && Shape::from_bytes(bytes).is_err()
        };
        for cut in [0, 7, 19, 20, 100, b.len() / 2, b.len() - 5, b.len() - 1] {
            assert!(refused(&b[..cut]), "cut at {cut}");
        }
        for at in [30, b.len() / 3, b.len() - 2] {
            let mut flipped = b.clone();
            flipped[at] ^= 1;
            assert!(refused(&flipped), "flipped at {at}");
        }
        let mut longer = b.clone();
        longer.push(0);
        assert!(refused(&longer));
        // version 1: read whole, SHA-256 checked
        let mut v1 = sample_shape().to_bytes();
        v1.truncate(v1.len() - 4);
        v1[8..12].copy_from_slice(&1u32.to_le_bytes());
        let digest = <sha2::Sha256 as sha2::Digest>::digest(&v1);
        v1.extend_from_slice(&digest);
        std::fs::write(&path, &v1).unwrap();
        assert_eq!(Shape::read_file(&path).unwrap().shot, sample_shape().shot);
        assert!(matches!(
            Shape::read_file(&dir.join("missing.hcs")),
            Err(ShapeFileError::Io(_))
        ));
        std::fs::remove_dir_all(&dir).ok();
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
