//! The heat method for geodesic distance (Crane, Weischedel, Wardetzky, "Geodesics in heat: a new
//! approach to computing distance based on heat flow", ACM TOG 2013).
//!
//! Per source s (Algorithm 1 of the paper, with our PSD stiffness W = -L_C):
//!   I.   heat flow for time t:      (M + t W) u = delta_s                 (`heat_step`)
//!   II.  normalised field:          X = -grad u / |grad u| per face        (`normalised_gradient_field`)
//!   III. Poisson problem:           W phi = G^T A X   (= -div X)           (`poisson_step`)
//! then phi is shifted so that phi(s) = 0. t = m h^2 with h the mean edge length (m = 1, the
//! paper's choice, is the default `time_factor`). M is the barycentric lumped mass, W the cotangent
//! stiffness, G the per-face gradient (so W = G^T diag(A) G and step III is the least-squares fit of
//! grad phi to X); on intrinsic triangles each face is laid out in the plane from its edge lengths.
//!
//! Triangulation: by default all three steps run on the intrinsic Delaunay triangulation
//! (`geometry::intrinsic`; Sharp, Soliman & Crane 2019), where every interior cotangent weight is
//! non-negative, so step I keeps its maximum principle; on the mesh's own operators simplified meshes
//! give negative weights and collapsed distances (docs/RESULTS.md, "The heat method's
//! triangulation"). Where a boundary, non-manifold or mis-oriented edge keeps a negative weight,
//! step I uses the tufted cover's Laplacian (`spectral::robust_laplacian`, Sharp & Crane 2020).
//! `GeodesicSolver::with_heat_laplacian(.., LaplacianKind::Cotan)` keeps the paper's plain operators.
//!
//! Solves: (W + eps M) phi = G^T A X with eps = 1e-9 tr(W) / tr(M) makes step III SPD (the shift
//! removes the change). Both matrices are factorised once and reused for every source, in blocks of
//! right-hand sides. Boundaries (section 3.4 of the paper): `Boundary::Average` averages the Neumann
//! and Dirichlet heat steps, as the paper recommends; the Poisson step always uses Neumann. Vertices
//! on another connected component than the source get +infinity.

use super::{GeodesicError, SourceDistances};
use crate::geometry::intrinsic::{intrinsic_delaunay, IntrinsicTriangulation};
use crate::geometry::{cross, heron, norm, sub};
use crate::spectral::{cotan_stiffness, lumped_mass, robust_laplacian, LaplacianKind, MassKind};
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::matmul::sparse_dense_matmul;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Accum, Mat, Par, Side};

/// Boundary condition of the heat step on meshes with a boundary (ignored on closed meshes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Boundary {
    /// Natural boundary condition of the cotangent stiffness.
    Neumann,
    /// Mean of the Neumann and the zero-Dirichlet heat solutions (Crane et al. 2013, section 3.4).
    Average,
}

/// Parameters of the heat method.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeatMethodOptions {
    /// m in t = m h^2 (h the mean edge length); the paper recommends 1.
    pub time_factor: f64,
    pub boundary: Boundary,
}

impl Default for HeatMethodOptions {
    fn default() -> Self {
        HeatMethodOptions {
            time_factor: 1.0,
            boundary: Boundary::Average,
        }
    }
}

/// Factor of the heat system restricted to interior vertices (Dirichlet u = 0 on the boundary).
struct DirichletHeat {
    /// interior index of each vertex (usize::MAX on the boundary)
    interior_of: Vec<usize>,
    interior: Vec<usize>,
    llt: Llt<usize, f64>,
}

/// Pre-factorised heat-method geodesic solver for one mesh.
pub struct GeodesicSolver {
    n: usize,
    /// G (dim F x n): row dim f + d holds component d of the gradient of each hat function on
    /// face f (`extrinsic_operators`, `intrinsic_operators`).
    grad: SparseColMat<usize, f64>,
    /// G^T diag(A) (n x dim F): minus the integrated divergence.
    grad_t_area: SparseColMat<usize, f64>,
    /// Factor of M + t W.
    heat: Llt<usize, f64>,
    /// Factor of W + eps M.
    poisson: Llt<usize, f64>,
    /// Present for `Boundary::Average` on a mesh with a boundary.
    dirichlet: Option<DirichletHeat>,
    boundary: Boundary,
    /// Connected component of each vertex.
    component: Vec<u32>,
    /// Which operators.
    operator: HeatOperator,
    /// Components per face of the gradient field (3 extrinsic, 2 intrinsic).
    dim: usize,
    t: f64,
    time_factor: f64,
    mean_edge: f64,
}

fn validate(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> Result<(), GeodesicError> {
    if faces.is_empty() {
        return Err(GeodesicError::InvalidMesh {
            what: "no triangles".into(),
        });
    }
    if let Some(v) = positions
        .iter()
        .position(|p| p.iter().any(|c| !c.is_finite()))
    {
        return Err(GeodesicError::InvalidMesh {
            what: format!("vertex {v} has a non-finite coordinate"),
        });
    }
    for (f, t) in faces.iter().enumerate() {
        if t.iter().any(|&i| i as usize >= positions.len()) {
            return Err(GeodesicError::InvalidMesh {
                what: format!("face {f} has an out-of-range vertex index"),
            });
        }
    }
    Ok(())
}

/// Mean length of the mesh's edges (each undirected edge once): the h of t = m h^2.
pub fn mean_edge_length(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> f64 {
    let mut edges: Vec<(u32, u32)> = faces
        .iter()
        .flat_map(|f| (0..3).map(move |e| (f[e].min(f[(e + 1) % 3]), f[e].max(f[(e + 1) % 3]))))
        .collect();
    edges.sort_unstable();
    edges.dedup();
    let s: f64 = edges
        .iter()
        .map(|&(a, b)| norm(sub(positions[a as usize], positions[b as usize])))
        .sum();
    s / edges.len().max(1) as f64
}

fn components(n: usize, faces: &[[u32; 3]]) -> Vec<u32> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    for f in faces {
        let a = find(&mut parent, f[0] as usize);
        for &v in &f[1..] {
            let b = find(&mut parent, v as usize);
            let a2 = find(&mut parent, a);
            if a2 != b {
                parent[b] = a2;
            }
        }
    }
    (0..n).map(|v| find(&mut parent, v) as u32).collect()
}

/// Vertices on boundary edges (edges with exactly one incident triangle).
fn boundary_vertices(n: usize, faces: &[[u32; 3]]) -> Vec<bool> {
    let mut edges: Vec<(u32, u32)> = faces
        .iter()
        .flat_map(|f| (0..3).map(move |e| (f[e].min(f[(e + 1) % 3]), f[e].max(f[(e + 1) % 3]))))
        .collect();
    edges.sort_unstable();
    let mut on = vec![false; n];
    let mut i = 0;
    while i < edges.len() {
        let mut j = i;
        while j < edges.len() && edges[j] == edges[i] {
            j += 1;
        }
        if j - i == 1 {
            on[edges[i].0 as usize] = true;
            on[edges[i].1 as usize] = true;
        }
        i = j;
    }
    on
}

/// The heat system's interior block (Dirichlet u = 0 on the boundary) factorised; None on closed meshes.
fn dirichlet_heat(
    heat_lower: &SparseColMat<usize, f64>,
    on_boundary: &[bool],
) -> Result<Option<DirichletHeat>, GeodesicError> {
    if !on_boundary.iter().any(|&b| b) {
        return Ok(None);
    }
    let n = on_boundary.len();
    let interior: Vec<usize> = (0..n).filter(|&v| !on_boundary[v]).collect();
    if interior.is_empty() {
        return Ok(None);
    }
    let mut interior_of = vec![usize::MAX; n];
    for (i, &v) in interior.iter().enumerate() {
        interior_of[v] = i;
    }
    let cp = heat_lower.symbolic().col_ptr();
    let ri = heat_lower.symbolic().row_idx();
    let val = heat_lower.val();
    let mut trip = Vec::new();
    for j in 0..n {
        if interior_of[j] == usize::MAX {
            continue;
        }
        for p in cp[j]..cp[j + 1] {
            if interior_of[ri[p]] != usize::MAX {
                trip.push(Triplet::new(interior_of[ri[p]], interior_of[j], val[p]));
            }
        }
    }
    let m = interior.len();
    let a = SparseColMat::try_new_from_triplets(m, m, &trip).map_err(|e| {
        GeodesicError::Factorisation {
            what: format!("assembly: {e:?}"),
        }
    })?;
    let fact = |e: String| GeodesicError::Factorisation { what: e };
    let sym =
        SymbolicLlt::try_new(a.symbolic(), Side::Lower).map_err(|e| fact(format!("{e:?}")))?;
    let llt = Llt::try_new_with_symbolic(sym, a.as_ref(), Side::Lower)
        .map_err(|e| fact(format!("Dirichlet heat system: {e:?}")))?;
    Ok(Some(DirichletHeat {
        interior_of,
        interior,
        llt,
    }))
}

/// Mollification of the intrinsic-Delaunay Laplacian, relative to the mean edge length (the
/// reference default of Sharp & Crane 2020).
const ROBUST_MOLLIFY_FACTOR: f64 = 1e-5;

/// Step I's matrix (Crane et al. 2013, eq. 1 discretised by backward Euler): M + t W, lower triangle.
fn heat_system(
    w: &SparseColMat<usize, f64>,
    mass: &[f64],
    t: f64,
) -> Result<SparseColMat<usize, f64>, GeodesicError> {
    shifted_lower(w, t, mass)
}

/// Lower triangle of alpha * W + diag(beta), for the Cholesky factorisation.
fn shifted_lower(
    w: &SparseColMat<usize, f64>,
    alpha: f64,
    diag: &[f64],
) -> Result<SparseColMat<usize, f64>, GeodesicError> {
    let n = w.nrows();
    let cp = w.symbolic().col_ptr();
    let ri = w.symbolic().row_idx();
    let val = w.val();
    let mut trip = Vec::with_capacity(val.len() / 2 + 2 * n);
    for j in 0..n {
        for p in cp[j]..cp[j + 1] {
            if ri[p] >= j {
                trip.push(Triplet::new(ri[p], j, alpha * val[p]));
            }
        }
        trip.push(Triplet::new(j, j, diag[j]));
    }
    SparseColMat::try_new_from_triplets(n, n, &trip).map_err(|e| GeodesicError::Factorisation {
        what: format!("assembly: {e:?}"),
    })
}

/// Which operators the solver uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum HeatOperator {
    /// The mesh's cotangent operators throughout (the paper's plain method).
    Cotan,
    /// Steps II-III (and step I unless `tufted_heat_step`) on the intrinsic Delaunay triangulation
    /// (`flips` edges flipped); `tufted_heat_step`: an edge that cannot be flipped (boundary,
    /// non-manifold, between faces of opposite orientation) has a negative weight, so step I uses
    /// the tufted cover's Laplacian.
    IntrinsicDelaunay {
        flips: usize,
        tufted_heat_step: bool,
    },
    /// No intrinsic triangulation (a face repeats a vertex): step I on the tufted cover's
    /// intrinsic Delaunay Laplacian (Sharp & Crane 2020), steps II-III on the mesh's triangles.
    TuftedCover,
}

/// Gradient, divergence, stiffness and mass on one triangulation.
struct Operators {
    /// Components of a face vector: 3 (extrinsic, in R^3) or 2 (each intrinsic face in its own
    /// planar layout).
    dim: usize,
    grad: SparseColMat<usize, f64>,
    grad_t_area: SparseColMat<usize, f64>,
    stiffness: SparseColMat<usize, f64>,
    mass: Vec<f64>,
}

/// Whether a stiffness matrix has an edge of negative weight (a positive off-diagonal entry; the
/// weights are cotangents, scale-free, so the tolerance is absolute).
fn has_negative_weight(w: &SparseColMat<usize, f64>) -> bool {
    let (cp, ri, val) = (w.symbolic().col_ptr(), w.symbolic().row_idx(), w.val());
    (0..w.ncols()).any(|j| (cp[j]..cp[j + 1]).any(|p| ri[p] != j && val[p] > 1e-6))
}

fn assembled(
    rows: usize,
    cols: usize,
    trip: &[Triplet<usize, usize, f64>],
) -> Result<SparseColMat<usize, f64>, GeodesicError> {
    SparseColMat::try_new_from_triplets(rows, cols, trip).map_err(|e| {
        GeodesicError::Factorisation {
            what: format!("assembly: {e:?}"),
        }
    })
}

/// The mesh's own operators: per face, grad phi_i = (N x e_i) / (2A) with e_i the edge opposite
/// vertex i (counter-clockwise about the unit normal N); the cotangent stiffness (= G^T A G) and the
/// barycentric mass.
fn extrinsic_operators(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
) -> Result<Operators, GeodesicError> {
    let n = positions.len();
    let spec = |e: crate::spectral::SpectralError| GeodesicError::InvalidMesh {
        what: e.to_string(),
    };
    let stiffness = cotan_stiffness(positions, faces).map_err(spec)?;
    let mass = lumped_mass(positions, faces, MassKind::Barycentric).map_err(spec)?;
    let mut g_trip = Vec::with_capacity(9 * faces.len());
    let mut gta_trip = Vec::with_capacity(9 * faces.len());
    for (fi, f) in faces.iter().enumerate() {
        let p = f.map(|i| positions[i as usize]);
        let nrm = cross(sub(p[1], p[0]), sub(p[2], p[0]));
        let a2 = norm(nrm);
        if !(a2 > 0.0) {
            return Err(GeodesicError::InvalidMesh {
                what: format!("face {fi} has zero area"),
            });
        }
        let nu = [nrm[0] / a2, nrm[1] / a2, nrm[2] / a2];
        for i in 0..3 {
            let e = sub(p[(i + 2) % 3], p[(i + 1) % 3]); // edge opposite vertex i, counter-clockwise
            let c = cross(nu, e);
            for (d, &cd) in c.iter().enumerate() {
                let gid = cd / a2;
                g_trip.push(Triplet::new(3 * fi + d, f[i] as usize, gid));
                gta_trip.push(Triplet::new(f[i] as usize, 3 * fi + d, 0.5 * a2 * gid));
            }
        }
    }
    Ok(Operators {
        dim: 3,
        grad: assembled(3 * faces.len(), n, &g_trip)?,
        grad_t_area: assembled(n, 3 * faces.len(), &gta_trip)?,
        stiffness,
        mass,
    })
}

/// The same operators on an intrinsic triangulation, from edge lengths only: each face is laid out
/// in the plane (corner 0 at the origin, corner 1 on the x axis, corner 2 above it), where
/// grad phi_i = J e_i / (2A) with J the rotation by +90 degrees; the stiffness is the cotangent
/// formula with cot = (l_j^2 + l_k^2 - l_i^2) / (4A) (again exactly G^T A G), the mass barycentric.
fn intrinsic_operators(n: usize, it: &IntrinsicTriangulation) -> Result<Operators, GeodesicError> {
    let nf = it.faces.len();
    let mut g_trip = Vec::with_capacity(6 * nf);
    let mut gta_trip = Vec::with_capacity(6 * nf);
    let mut mass = vec![0.0; n];
    let mut weights = Vec::with_capacity(3 * nf);
    for (fi, (f, l)) in it.faces.iter().zip(&it.lengths).enumerate() {
        let area = heron(l[0], l[1], l[2]);
        if !(area > 0.0) {
            return Err(GeodesicError::InvalidMesh {
                what: format!("intrinsic face {fi} has zero area"),
            });
        }
        let x = (l[2] * l[2] + l[1] * l[1] - l[0] * l[0]) / (2.0 * l[2]);
        let p = [[0.0, 0.0], [l[2], 0.0], [x, 2.0 * area / l[2]]];
        for i in 0..3 {
            let (j, k) = ((i + 1) % 3, (i + 2) % 3);
            let e = [p[k][0] - p[j][0], p[k][1] - p[j][1]];
            let g = [-e[1] / (2.0 * area), e[0] / (2.0 * area)];
            for (d, &gid) in g.iter().enumerate() {
                g_trip.push(Triplet::new(2 * fi + d, f[i] as usize, gid));
                gta_trip.push(Triplet::new(f[i] as usize, 2 * fi + d, area * gid));
            }
            mass[f[i] as usize] += area / 3.0;
            let cot = (l[j] * l[j] + l[k] * l[k] - l[i] * l[i]) / (4.0 * area);
            weights.push((f[j] as usize, f[k] as usize, 0.5 * cot));
        }
    }
    let stiffness = crate::spectral::laplacian::assemble_from_edge_weights(n, weights.into_iter())
        .map_err(|e| GeodesicError::Factorisation {
            what: e.to_string(),
        })?;
    Ok(Operators {
        dim: 2,
        grad: assembled(2 * nf, n, &g_trip)?,
        grad_t_area: assembled(n, 2 * nf, &gta_trip)?,
        stiffness,
        mass,
    })
}

impl GeodesicSolver {
    /// Build the solver: the intrinsic Delaunay triangulation, its cotangent stiffness, barycentric
    /// mass and gradient, t = time_factor * h^2, and the Cholesky factorisations. `time_factor` is
    /// the paper's m (1 is its recommended value); the heat step on open meshes uses
    /// `Boundary::Average`.
    pub fn new(
        positions: &[[f64; 3]],
        faces: &[[u32; 3]],
        time_factor: f64,
    ) -> Result<Self, GeodesicError> {
        Self::with_options(
            positions,
            faces,
            &HeatMethodOptions {
                time_factor,
                ..Default::default()
            },
        )
    }

    /// Build the solver with explicit options, on the intrinsic Delaunay triangulation
    /// (`LaplacianKind::Robust`; the module docs say why and what happens on non-manifold meshes).
    pub fn with_options(
        positions: &[[f64; 3]],
        faces: &[[u32; 3]],
        opts: &HeatMethodOptions,
    ) -> Result<Self, GeodesicError> {
        Self::with_heat_laplacian(positions, faces, opts, LaplacianKind::Robust)
    }

    /// Build the solver with explicit operators: `Robust` as `with_options`; `Cotan` the mesh's own
    /// cotangent operators in all steps (the paper's plain method), kept for comparison: on meshes
    /// with non-Delaunay edges it breaks the heat step's maximum principle and gives wrong
    /// distances (module docs).
    pub fn with_heat_laplacian(
        positions: &[[f64; 3]],
        faces: &[[u32; 3]],
        opts: &HeatMethodOptions,
        heat_laplacian: LaplacianKind,
    ) -> Result<Self, GeodesicError> {
        let time_factor = opts.time_factor;
        validate(positions, faces)?;
        if !(time_factor.is_finite() && time_factor > 0.0) {
            return Err(GeodesicError::InvalidParameter {
                what: format!("time_factor must be positive, got {time_factor}"),
            });
        }
        let n = positions.len();
        let spec = |e: crate::spectral::SpectralError| GeodesicError::InvalidMesh {
            what: e.to_string(),
        };
        let extrinsic = extrinsic_operators(positions, faces)?;
        let intrinsic = match heat_laplacian {
            LaplacianKind::Robust => intrinsic_delaunay(positions, faces),
            LaplacianKind::Cotan => None,
        };
        // steps I-III on one triangulation where possible; the tufted cover for step I otherwise
        let (ops, heat_ops, operator) = match (heat_laplacian, intrinsic) {
            (LaplacianKind::Cotan, _) => (extrinsic, None, HeatOperator::Cotan),
            (LaplacianKind::Robust, Some(it)) => {
                let ops = intrinsic_operators(n, &it)?;
                // interior edges are Delaunay now, but a boundary edge keeps its one opposite
                // angle (and non-manifold or misoriented edges stay): if such a weight is negative,
                // step I takes the tufted cover, where every edge is interior and flippable
                if has_negative_weight(&ops.stiffness) {
                    let (w, m) =
                        robust_laplacian(positions, faces, ROBUST_MOLLIFY_FACTOR).map_err(spec)?;
                    (
                        ops,
                        Some((w, m)),
                        HeatOperator::IntrinsicDelaunay {
                            flips: it.flips,
                            tufted_heat_step: true,
                        },
                    )
                } else {
                    (
                        ops,
                        None,
                        HeatOperator::IntrinsicDelaunay {
                            flips: it.flips,
                            tufted_heat_step: false,
                        },
                    )
                }
            }
            (LaplacianKind::Robust, None) => {
                let (w, m) =
                    robust_laplacian(positions, faces, ROBUST_MOLLIFY_FACTOR).map_err(spec)?;
                (extrinsic, Some((w, m)), HeatOperator::TuftedCover)
            }
        };
        let Operators {
            dim,
            grad,
            grad_t_area,
            stiffness: w,
            mass,
        } = ops;
        if let Some(v) = mass.iter().position(|&m| !(m > 0.0)) {
            return Err(GeodesicError::InvalidMesh {
                what: format!("vertex {v} is in no triangle of positive area"),
            });
        }
        let mean_edge = mean_edge_length(positions, faces);
        let t = time_factor * mean_edge * mean_edge;
        let heat_m = match &heat_ops {
            None => heat_system(&w, &mass, t)?,
            Some((wh, mh)) => {
                if let Some(v) = mh.iter().position(|&m| !(m > 0.0)) {
                    return Err(GeodesicError::InvalidMesh {
                        what: format!("vertex {v} has no area in the tufted cover"),
                    });
                }
                heat_system(wh, mh, t)?
            }
        };
        let tr_w: f64 = (0..n)
            .map(|j| {
                let cp = w.symbolic().col_ptr();
                let ri = w.symbolic().row_idx();
                (cp[j]..cp[j + 1])
                    .filter(|&p| ri[p] == j)
                    .map(|p| w.val()[p])
                    .sum::<f64>()
            })
            .sum();
        let tr_m: f64 = mass.iter().sum();
        let eps = 1e-9 * tr_w / tr_m;
        let poisson_m = shifted_lower(&w, 1.0, &mass.iter().map(|m| eps * m).collect::<Vec<_>>())?;
        let fact = |e: String| GeodesicError::Factorisation { what: e };
        let symbolic = SymbolicLlt::try_new(poisson_m.symbolic(), Side::Lower)
            .map_err(|e| fact(format!("{e:?}")))?;
        // the tufted cover's stiffness has its own (flipped) pattern: its own analysis then
        let heat_symbolic = if heat_ops.is_none() {
            symbolic.clone()
        } else {
            SymbolicLlt::try_new(heat_m.symbolic(), Side::Lower)
                .map_err(|e| fact(format!("{e:?}")))?
        };
        let heat = Llt::try_new_with_symbolic(heat_symbolic, heat_m.as_ref(), Side::Lower)
            .map_err(|e| fact(format!("heat system: {e:?}")))?;
        let poisson = Llt::try_new_with_symbolic(symbolic, poisson_m.as_ref(), Side::Lower)
            .map_err(|e| fact(format!("Poisson system: {e:?}")))?;
        let dirichlet = match opts.boundary {
            Boundary::Neumann => None,
            // interior flips keep the boundary edges: the boundary vertices are those of the input
            Boundary::Average => dirichlet_heat(&heat_m, &boundary_vertices(n, faces))?,
        };
        Ok(GeodesicSolver {
            n,
            dim,
            grad,
            grad_t_area,
            heat,
            poisson,
            dirichlet,
            boundary: opts.boundary,
            component: components(n, faces),
            operator,
            t,
            time_factor,
            mean_edge,
        })
    }

    /// The heat time t = time_factor * h^2 in use.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Mean edge length h.
    pub fn mean_edge_length(&self) -> f64 {
        self.mean_edge
    }

    /// Step I: u = (M + t W)^-1 delta_s for each source (one column each).
    fn heat_step(&self, sources: &[usize]) -> Mat<f64> {
        let mut u = Mat::<f64>::zeros(self.n, sources.len());
        for (j, &s) in sources.iter().enumerate() {
            u[(s, j)] = 1.0;
        }
        self.heat.solve_in_place(u.as_mut());
        if let Some(d) = &self.dirichlet {
            let mut ud = Mat::<f64>::zeros(d.interior.len(), sources.len());
            for (j, &s) in sources.iter().enumerate() {
                if d.interior_of[s] != usize::MAX {
                    ud[(d.interior_of[s], j)] = 1.0;
                }
            }
            d.llt.solve_in_place(ud.as_mut());
            for j in 0..sources.len() {
                for v in 0..self.n {
                    u[(v, j)] *= 0.5;
                }
                for (i, &v) in d.interior.iter().enumerate() {
                    u[(v, j)] += 0.5 * ud[(i, j)];
                }
            }
        }
        u
    }

    /// Step II: X_f = -grad u / |grad u| on every face, for each column of u (`dim` rows per face).
    /// Faces where the gradient vanishes exactly (no heat reached them) get X = 0.
    fn normalised_gradient_field(&self, u: &Mat<f64>) -> Mat<f64> {
        let mut x = Mat::<f64>::zeros(self.grad.nrows(), u.ncols());
        sparse_dense_matmul(
            x.as_mut(),
            Accum::Replace,
            self.grad.as_ref(),
            u.as_ref(),
            1.0,
            Par::Seq,
        );
        for c in 0..x.ncols() {
            for g in x.col_as_slice_mut(c).chunks_exact_mut(self.dim) {
                let len = g.iter().map(|v| v * v).sum::<f64>().sqrt();
                if len > 0.0 && len.is_finite() {
                    let s = -1.0 / len;
                    g.iter_mut().for_each(|v| *v *= s);
                } else {
                    g.fill(0.0);
                }
            }
        }
        x
    }

    /// Step III: solve (W + eps M) phi = G^T A X (= minus the integrated divergence of X).
    fn poisson_step(&self, x: &Mat<f64>) -> Mat<f64> {
        let mut b = Mat::<f64>::zeros(self.n, x.ncols());
        sparse_dense_matmul(
            b.as_mut(),
            Accum::Replace,
            self.grad_t_area.as_ref(),
            x.as_ref(),
            1.0,
            Par::Seq,
        );
        self.poisson.solve_in_place(b.as_mut());
        b
    }

    /// Geodesic distances from each source to every vertex (n x sources.len()), batched.
    pub fn distances_from(&self, sources: &[usize]) -> Result<Mat<f64>, GeodesicError> {
        if let Some(&s) = sources.iter().find(|&&s| s >= self.n) {
            return Err(GeodesicError::SourceOutOfRange {
                index: s,
                len: self.n,
            });
        }
        let u = self.heat_step(sources);
        let x = self.normalised_gradient_field(&u);
        let mut phi = self.poisson_step(&x);
        for (j, &s) in sources.iter().enumerate() {
            let p0 = phi[(s, j)];
            let cs = self.component[s];
            for v in 0..self.n {
                phi[(v, j)] = if self.component[v] == cs {
                    (phi[(v, j)] - p0).max(0.0)
                } else {
                    f64::INFINITY
                };
            }
        }
        Ok(phi)
    }

    /// Geodesic distances from one source to every vertex.
    pub fn distances_from_one(&self, source: usize) -> Result<Vec<f64>, GeodesicError> {
        let d = self.distances_from(&[source])?;
        Ok((0..self.n).map(|v| d[(v, 0)]).collect())
    }
}

impl SourceDistances for GeodesicSolver {
    fn n_vertices(&self) -> usize {
        self.n
    }
    fn distances_from(&self, sources: &[usize]) -> Result<Mat<f64>, GeodesicError> {
        GeodesicSolver::distances_from(self, sources)
    }
    fn method(&self) -> String {
        let b = match (self.boundary, self.dirichlet.is_some()) {
            (_, false) => "no boundary or Neumann",
            (Boundary::Average, true) => "Neumann/Dirichlet average",
            (Boundary::Neumann, true) => "Neumann",
        };
        let l = match self.operator {
            HeatOperator::Cotan => "cotangent operators of the mesh".to_string(),
            HeatOperator::IntrinsicDelaunay {
                flips,
                tufted_heat_step,
            } => format!(
                "intrinsic Delaunay triangulation ({flips} flips{})",
                if tufted_heat_step {
                    "; heat step on the tufted cover"
                } else {
                    ""
                }
            ),
            HeatOperator::TuftedCover => {
                "heat step on the tufted cover's intrinsic Delaunay Laplacian".to_string()
            }
        };
        format!(
            "heat method (Crane et al. 2013), t = {} h^2, h = {:.4e}, {l}, boundary: {b}",
            self.time_factor, self.mean_edge
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{simplify, TriMesh};

    /// The unit square as an nx x nx grid, simplified by quadric collapse: flat regions are where
    /// the collapses leave long slivers and non-Delaunay edges.
    fn simplified_square(nx: usize, target: usize) -> TriMesh {
        simplify::simplify(&crate::mesh::generate::unit_square_grid(nx), target).mesh
    }

    /// Most negative u / max u over a set of sources (0 when u >= 0 everywhere).
    fn worst_negative_heat(s: &GeodesicSolver, sources: &[usize]) -> f64 {
        let u = s.heat_step(sources);
        (0..u.ncols())
            .map(|j| {
                let col = u.col_as_slice(j);
                let max = col.iter().cloned().fold(0.0, f64::max);
                col.iter().cloned().fold(0.0, f64::min) / max
            })
            .fold(0.0, f64::min)
    }

    #[test]
    fn heat_step_keeps_the_maximum_principle_on_a_simplified_square() {
        let m = simplified_square(100, 1000);
        let n = m.positions.len();
        let sources: Vec<usize> = (0..32).map(|i| i * n / 32).collect();
        let opts = HeatMethodOptions {
            time_factor: 1.0,
            boundary: Boundary::Neumann,
        };
        let robust = GeodesicSolver::with_heat_laplacian(
            &m.positions,
            &m.faces,
            &opts,
            LaplacianKind::Robust,
        )
        .unwrap();
        let cotan = GeodesicSolver::with_heat_laplacian(
            &m.positions,
            &m.faces,
            &opts,
            LaplacianKind::Cotan,
        )
        .unwrap();
        let (r, c) = (
            worst_negative_heat(&robust, &sources),
            worst_negative_heat(&cotan, &sources),
        );
        eprintln!("min u / max u: intrinsic Delaunay {r:.3e}, cotan {c:.3e}");
        // (M + t W)^-1 is entrywise positive when W has non-negative edge weights (an M-matrix)
        assert!(r >= -1e-12, "{r}");
        // the cotangent weights of the non-Delaunay edges make heat negative: the defect fixed here
        assert!(c < -1e-6, "{c}");
    }
}
