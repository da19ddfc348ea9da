//! The preprocessing pipeline: uploaded bytes -> [`Shape`] (METHOD.md sections 1, 2 and 4).
//!
//! read (format by content) -> repair (weld, clean) -> simplify above the vertex budget (lift map)
//! -> normalise to unit area -> Laplacian (cotangent, or robust for non-manifold input) -> eigenbasis
//! (by default falling back to the robust Laplacian when the cotangent one's is refused) -> SHOT.
//! Each phase is timed; the report carries the figures that prove the eigenbasis right and the
//! solver runs that led to it.

use crate::descriptors::shot::{self, ShotParams};
use crate::mesh::io::{self, Format, ReadOptions};
use crate::mesh::repair::{self, Warning};
use crate::mesh::{simplify, MeshError};
use crate::shape::{LiftPoint, PreprocessParams, Shape};
use crate::spectral::eigen::{self, EigenAttempt, EigenOptions, Eigenbasis};
use crate::spectral::{
    laplacian, triangle_quality, tufted, LaplacianKind, MassKind, TriangleQuality,
};
use faer::sparse::SparseColMat;
use serde::Serialize;
use std::time::Instant;

/// Why preprocessing failed.
#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    /// The upload is not a usable mesh (the user's to fix: HTTP 422).
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// The numerics failed on a valid mesh (ours to fix, or a pathological shape).
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// The parameters are out of range.
    #[error("invalid preprocessing parameters: {0}")]
    Params(String),
}

/// Wall-clock milliseconds per phase. `eigen` and `shot` run at the same time (their sum exceeds the
/// time they took together; `total` is the whole wall clock).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Timings {
    pub load: f64,
    pub repair: f64,
    pub simplify: f64,
    pub laplacian: f64,
    pub eigen: f64,
    pub shot: f64,
    pub total: f64,
}

/// What preprocessing measured: counts, warnings, and the accuracy of the eigenbasis.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub input_vertices: usize,
    pub input_faces: usize,
    pub processing_vertices: usize,
    pub processing_faces: usize,
    pub warnings: Vec<Warning>,
    /// Factor applied to the (repaired, simplified) input to reach unit area.
    pub scale: f64,
    /// The Laplacian the eigenbasis was computed with.
    pub laplacian: LaplacianKind,
    /// Why `laplacian` is not the one tried first (the robust fallback of the default), if it is not.
    pub laplacian_fallback: Option<String>,
    /// Every eigensolver run, in order; the last one gave the eigenbasis.
    pub eigen_attempts: Vec<SolveAttempt>,
    /// Shape figures of the processing mesh's triangles.
    pub triangle_quality: TriangleQuality,
    /// [`residual_floor_estimate`] of the first Laplacian tried.
    pub residual_floor_estimate: f64,
    pub eigenvalues: Vec<f64>,
    /// max over pairs of ||W phi - lambda M phi|| / ||M phi||, relative to max(1, lambda).
    pub eigen_residual_max: f64,
    /// max |Phi^T M Phi - I|.
    pub orthonormality_max: f64,
    pub shot_invalid: usize,
    pub timings_ms: Timings,
}

/// One eigensolver run and the Laplacian it solved.
#[derive(Clone, Debug, Serialize)]
pub struct SolveAttempt {
    pub laplacian: LaplacianKind,
    #[serde(flatten)]
    pub run: EigenAttempt,
}

/// The relative residual the cotangent eigenbasis cannot get below, estimated from the operator's
/// scales: FLOOR_CONSTANT x max |W_ij| x sqrt(max M_ii / min M_ii). The constant is the median
/// ratio measured on badly resampled FAUST scans (docs/RESULTS.md, "Badly shaped meshes").
pub const FLOOR_CONSTANT: f64 = 1.1e-15;

/// [`FLOOR_CONSTANT`]'s estimate for a stiffness matrix and lumped mass.
pub fn residual_floor_estimate(stiffness: &SparseColMat<usize, f64>, mass: &[f64]) -> f64 {
    let w = stiffness.val().iter().fold(0.0f64, |a, x| a.max(x.abs()));
    let (lo, hi) = mass.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &m| {
        (lo.min(m), hi.max(m))
    });
    FLOOR_CONSTANT * w * (hi / lo).sqrt()
}

type Operator = (SparseColMat<usize, f64>, Vec<f64>);

fn build_operator(
    kind: LaplacianKind,
    mesh: &crate::mesh::TriMesh,
    mass: MassKind,
) -> Result<Operator, PreprocessError> {
    let num = |e: crate::spectral::SpectralError| PreprocessError::Numerical(e.to_string());
    match kind {
        LaplacianKind::Cotan => Ok((
            laplacian::cotan_stiffness(&mesh.positions, &mesh.faces).map_err(num)?,
            laplacian::lumped_mass(&mesh.positions, &mesh.faces, mass).map_err(num)?,
        )),
        LaplacianKind::Robust => {
            tufted::robust_laplacian(&mesh.positions, &mesh.faces, 1e-5).map_err(num)
        }
    }
}

/// What the escalation ended with: the Laplacian used, its operator and eigenbasis, why it is not the
/// first one tried (if it is not), and every run.
struct Solved {
    kind: LaplacianKind,
    operator: Operator,
    basis: Eigenbasis,
    fallback: Option<String>,
    attempts: Vec<SolveAttempt>,
}

/// The eigenbasis with escalation: the first Laplacian through the solver's retry schedule (a
/// bigger subspace, more restarts, other shifts). When `auto` (no Laplacian asked for) and the first
/// is the cotangent one, a refused run falls back to the robust Laplacian: at once when the
/// [`residual_floor_estimate`] is above the tolerance, after the retries otherwise. An explicitly asked-for
/// Laplacian gets the retries only, then an error that names the other way.
fn solve_escalating(
    first: (LaplacianKind, Operator),
    auto: bool,
    mesh: &crate::mesh::TriMesh,
    quality: &TriangleQuality,
    opts: &EigenOptions,
) -> Result<Solved, PreprocessError> {
    let (kind, operator) = first;
    let mut attempts = Vec::new();
    let escalate = auto && kind == LaplacianKind::Cotan;
    let floor = residual_floor_estimate(&operator.0, &operator.1);
    // retries cannot beat a floor above the tolerance: go to the robust Laplacian at once
    let poor = floor > eigen::RESIDUAL_TOL;
    let budget = if escalate && poor {
        1
    } else {
        eigen::MAX_ATTEMPTS
    };
    let (r, runs) = eigen::eigenbasis_attempts(&operator.0, &operator.1, opts, budget);
    attempts.extend(runs.into_iter().map(|run| SolveAttempt {
        laplacian: kind,
        run,
    }));
    let err = match r {
        Ok(basis) => {
            return Ok(Solved {
                kind,
                operator,
                basis,
                fallback: None,
                attempts,
            })
        }
        Err(e) => e,
    };
    let shape_note = format!(
        "largest triangle angle {:.1} degrees, triangle areas {:.1e} apart, residual floor estimated at {floor:.1e}",
        quality.max_angle_deg, quality.face_area_ratio
    );
    if !escalate {
        let hint = match kind {
            LaplacianKind::Cotan => {
                "; --laplacian robust (or the default, auto, which falls back to it) preprocesses such meshes"
            }
            LaplacianKind::Robust => "",
        };
        return Err(PreprocessError::Numerical(format!(
            "{err} ({} runs of the {} Laplacian; {shape_note}){hint}",
            attempts.len(),
            kind_name(kind)
        )));
    }
    let why = if poor {
        format!("cotangent eigensolve refused ({err}) on poorly shaped triangles, retries skipped ({shape_note})")
    } else {
        format!(
            "cotangent eigensolve refused after {} runs ({err}; {shape_note})",
            attempts.len()
        )
    };
    let robust_op = build_operator(LaplacianKind::Robust, mesh, MassKind::Barycentric)?;
    let (r, runs) =
        eigen::eigenbasis_attempts(&robust_op.0, &robust_op.1, opts, eigen::MAX_ATTEMPTS);
    attempts.extend(runs.into_iter().map(|run| SolveAttempt {
        laplacian: LaplacianKind::Robust,
        run,
    }));
    match r {
        Ok(basis) => Ok(Solved {
            kind: LaplacianKind::Robust,
            operator: robust_op,
            basis,
            fallback: Some(why),
            attempts,
        }),
        Err(e) => Err(PreprocessError::Numerical(format!(
            "{why}; the robust Laplacian's too: {e} ({} runs in all)",
            attempts.len()
        ))),
    }
}

fn kind_name(k: LaplacianKind) -> &'static str {
    match k {
        LaplacianKind::Cotan => "cotangent",
        LaplacianKind::Robust => "robust",
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Hex SHA-256 of some bytes (the content part of cache keys and mesh ids).
pub fn content_hash(bytes: &[u8]) -> String {
    let d = <sha2::Sha256 as sha2::Digest>::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// Preprocess an uploaded mesh file.
pub fn preprocess(
    bytes: &[u8],
    hint: Option<Format>,
    params: &PreprocessParams,
    limits: &ReadOptions,
) -> Result<(Shape, Report), PreprocessError> {
    preprocess_at_area(bytes, hint, params, limits, None)
}

/// [`preprocess`] with the mesh scaled by a reference area instead of its own
/// ([`repair::normalise_by_area`]): for a part of a shape, scaled as the whole it is matched into
/// (the whole's area in the same units), so that its SHOT radius and eigenvalues are on the whole's
/// scale. `None`: unit area, as [`preprocess`].
/// The parameters a preprocessing can run with.
fn check_params(params: &PreprocessParams) -> Result<(), PreprocessError> {
    if params.k < 1 || params.k > 500 {
        return Err(PreprocessError::Params(format!(
            "k = {} is outside 1..=500",
            params.k
        )));
    }
    if !(params.shot_radius > 0.0 && params.shot_radius < 1.0) {
        return Err(PreprocessError::Params(format!(
            "shot_radius = {} must lie in (0, 1) (a fraction of sqrt(area))",
            params.shot_radius
        )));
    }
    if params.vertex_budget < 100 {
        return Err(PreprocessError::Params(format!(
            "vertex_budget = {} is below 100",
            params.vertex_budget
        )));
    }
    Ok(())
}

/// The index maps between the uploaded mesh and the processing mesh: each uploaded vertex's point
/// on the processing mesh (through the repair and the simplification), and each processing vertex's
/// uploaded vertex (the first uploaded vertex repair merged into it).
fn upload_maps(
    repaired: &repair::Repaired,
    simplified: &simplify::Simplified,
) -> (Vec<LiftPoint>, Vec<u32>) {
    let upload_lift: Vec<LiftPoint> = repaired
        .input_to_repaired
        .iter()
        .map(|&r| {
            let l = simplified.lift[r as usize];
            LiftPoint {
                triangle: l.triangle,
                bary: [l.bary[0] as f32, l.bary[1] as f32, l.bary[2] as f32],
                nearest: l.nearest,
            }
        })
        .collect();
    let mut repaired_to_upload = vec![u32::MAX; repaired.mesh.positions.len()];
    for (i, &r) in repaired.input_to_repaired.iter().enumerate() {
        if repaired_to_upload[r as usize] == u32::MAX {
            repaired_to_upload[r as usize] = i as u32;
        }
    }
    let processing_to_upload: Vec<u32> = simplified
        .kept
        .iter()
        .map(|&r| repaired_to_upload[r as usize])
        .collect();
    (upload_lift, processing_to_upload)
}

pub fn preprocess_at_area(
    bytes: &[u8],
    hint: Option<Format>,
    params: &PreprocessParams,
    limits: &ReadOptions,
    reference_area: Option<f64>,
) -> Result<(Shape, Report), PreprocessError> {
    check_params(params)?;
    let t_total = Instant::now();
    let mut timings = Timings::default();

    let t = Instant::now();
    let uploaded = io::read_mesh(bytes, hint, limits)?;
    timings.load = ms(t);

    let t = Instant::now();
    let repaired = repair::repair(&uploaded)?;
    timings.repair = ms(t);

    let t = Instant::now();
    let simplified = simplify::simplify(&repaired.mesh, params.vertex_budget);
    timings.simplify = ms(t);
    let (mesh, normalisation) = repair::normalise_by_area(&simplified.mesh, reference_area)?;
    let n = mesh.positions.len();
    if n <= params.k {
        return Err(PreprocessError::Params(format!(
            "the mesh has {n} vertices after repair; k = {} eigenpairs need more",
            params.k
        )));
    }

    let t = Instant::now();
    let kind = params
        .laplacian
        .unwrap_or(if repair::is_non_manifold(&repaired.warnings) {
            LaplacianKind::Robust
        } else {
            LaplacianKind::Cotan
        });
    let operator = build_operator(kind, &mesh, params.mass)?;
    let quality = triangle_quality(&mesh.positions, &mesh.faces);
    let floor = residual_floor_estimate(&operator.0, &operator.1);
    timings.laplacian = ms(t);

    // The eigenbasis and SHOT are independent. The eigensolver's sparse solves run on one thread,
    // so SHOT (parallel over vertices) runs beside it and takes the other core.
    let opts = EigenOptions {
        k: params.k,
        ..EigenOptions::default()
    };
    // the shape has unit area: a fraction of sqrt(area) is the radius itself
    let shot_params = ShotParams::paper(params.shot_radius);
    let auto = params.laplacian.is_none();
    let ((solved, eigen_ms), (descriptors, shot_ms)) = rayon::join(
        || {
            let t = Instant::now();
            (
                solve_escalating((kind, operator), auto, &mesh, &quality, &opts),
                ms(t),
            )
        },
        || {
            let t = Instant::now();
            (
                shot::shot(&mesh.positions, &mesh.faces, &shot_params),
                ms(t),
            )
        },
    );
    let Solved {
        kind,
        operator: (stiffness, mass),
        basis,
        fallback,
        attempts,
    } = solved?;
    (timings.eigen, timings.shot) = (eigen_ms, shot_ms);
    let eigen_residual_max = eigen::residual_max(&stiffness, &mass, &basis);
    let orthonormality_max = eigen::orthonormality_max(&mass, &basis);

    let (upload_lift, processing_to_upload) = upload_maps(&repaired, &simplified);
    timings.total = ms(t_total);

    let shot_invalid = descriptors.invalid.iter().filter(|&&b| b).count();
    let report = Report {
        input_vertices: uploaded.positions.len(),
        input_faces: uploaded.faces.len(),
        processing_vertices: n,
        processing_faces: mesh.faces.len(),
        warnings: repaired.warnings.clone(),
        scale: normalisation.scale,
        laplacian: kind,
        laplacian_fallback: fallback,
        eigen_attempts: attempts,
        triangle_quality: quality,
        residual_floor_estimate: floor,
        eigenvalues: basis.values.clone(),
        eigen_residual_max,
        orthonormality_max,
        shot_invalid,
        timings_ms: timings,
    };
    let shape = Shape {
        params: params.clone(),
        content_hash: content_hash(bytes),
        upload_vertices: uploaded.positions.len(),
        upload_faces: uploaded.faces.len(),
        upload_lift,
        processing_to_upload,
        mesh,
        normalisation,
        warnings: repaired.warnings,
        laplacian: kind,
        mass,
        eigenvalues: basis.values,
        eigenvectors: basis.vectors,
        shot: descriptors.values,
        shot_invalid: descriptors.invalid,
        orientation: None,
        network_features: None,
    };
    Ok((shape, report))
}

/// A connectivity twin of a preprocessed shape (`fmnet::data::ConnectivityTwin`): its processing
/// mesh preprocessed again with the same parameters under `vertex_budget` (quadric simplification
/// to about that many vertices; a budget at least its vertex count keeps the mesh), and the twin's
/// vertex positions mapped back into `shape`'s frame (the twin is normalised to unit area again,
/// so its own frame differs from `shape`'s by a similarity close to the identity).
pub fn connectivity_twin(
    shape: &Shape,
    vertex_budget: usize,
) -> Result<(Shape, Vec<[f64; 3]>), PreprocessError> {
    let bytes = io::write_mesh(&shape.mesh, Format::Ply);
    let params = PreprocessParams {
        vertex_budget,
        ..shape.params.clone()
    };
    let (twin, _) = preprocess(&bytes, Some(Format::Ply), &params, &ReadOptions::default())?;
    let positions = twin_positions(&twin);
    Ok((twin, positions))
}

/// A twin's vertex positions in the frame of the shape it was made from ([`connectivity_twin`]):
/// its own normalisation undone.
pub fn twin_positions(twin: &Shape) -> Vec<[f64; 3]> {
    let repair::Normalisation { centre, scale } = twin.normalisation;
    twin.mesh
        .positions
        .iter()
        .map(|p| std::array::from_fn(|k| p[k] / scale + centre[k]))
        .collect()
}
