//! Plain training data made from a preprocessed [`Shape`], and its restriction to a vertex subset as
//! tensors.

use super::tensor::mat_to_tensor;
use super::FmNetError;
use crate::shape::Shape;
use burn::tensor::{Device, Tensor, TensorData};
use faer::{Mat, MatRef};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// What FM-Net needs of one shape: the first k eigenpairs of `W phi = lambda M phi` (M-orthonormal),
/// the lumped mass and the n x 352 descriptors (row-major).
#[derive(Clone, Debug)]
pub struct TrainingShape {
    pub name: String,
    /// n x k, M-orthonormal.
    pub evecs: Mat<f64>,
    /// k ascending eigenvalues.
    pub evals: Vec<f64>,
    /// n lumped masses.
    pub mass: Vec<f64>,
    /// n x width descriptors, row-major.
    pub desc: Vec<f32>,
    pub width: usize,
    /// Geodesic distances among a fixed vertex pool, for the geodesic-matrix loss (None: not computed).
    pub geodesics: Option<Arc<GeodesicPool>>,
    /// The processed mesh (None when built from arrays alone), for operators that need faces.
    pub mesh: Option<Arc<crate::mesh::TriMesh>>,
    /// Orientation-aware operators (k x k each) for the orientation term (None: not computed).
    pub orientation_ops: Option<Arc<Vec<Mat<f64>>>>,
    /// The same surface discretised again, for the twin term (None: no twin).
    pub twin: Option<Arc<ConnectivityTwin>>,
}

/// A second discretisation of a training shape: the same surface with another connectivity (e.g.
/// simplified by quadric collapse), so the correspondence between the two is known without any
/// annotation: a point of one lies where the other's surface is, in one frame. The twin term of
/// training ([`crate::fmnet::train`]) supervises the map between a shape and its twin by it; what
/// it asks of the features is that they name the same point of a surface, left or right, whatever
/// its triangles.
#[derive(Clone, Debug)]
pub struct ConnectivityTwin {
    pub shape: TrainingShape,
    /// The twin's vertex positions in the frame of the shape it twins (that shape's processing
    /// mesh), one per twin vertex.
    pub positions: Vec<[f64; 3]>,
}

impl TrainingShape {
    /// Keeps the first `k` eigenpairs of a preprocessed shape.
    pub fn from_shape(name: &str, shape: &Shape, k: usize) -> Result<Self, FmNetError> {
        let n = shape.mass.len();
        let width = shape.shot.len().checked_div(n).unwrap_or(0);
        let mut t = Self::new(
            name,
            (shape.eigenvectors.as_ref(), &shape.eigenvalues),
            shape.mass.clone(),
            (shape.shot.clone(), width),
            k,
        )?;
        t.mesh = Some(Arc::new(shape.mesh.clone()));
        Ok(t)
    }

    /// [`Self::from_shape`] with `model`'s k and its network input: the descriptors diffused as
    /// the model's `input_diffusion` says (see [`Self::diffuse_input`]).
    pub fn for_model(
        name: &str,
        shape: &Shape,
        model: &super::model_file::FmNetModel,
    ) -> Result<Self, FmNetError> {
        Self::with_input(name, shape, model.k, model.input_diffusion)
    }

    /// [`Self::from_shape`] with the network input a training run or a model names: raw SHOT
    /// (`None`) or the descriptors diffused as [`Self::diffuse_input`] does.
    pub fn with_input(
        name: &str,
        shape: &Shape,
        k: usize,
        input_diffusion: Option<crate::descriptors::diffusion::DescriptorDiffusion>,
    ) -> Result<Self, FmNetError> {
        let mut t = Self::from_shape(name, shape, k)?;
        if let Some(d) = input_diffusion {
            t.diffuse_input(d);
        }
        Ok(t)
    }

    /// Replaces the descriptors by their heat-diffused blend in this shape's k eigenpairs
    /// (`descriptors::diffusion`), on the whole shape: training subsets then take rows of it,
    /// as inference sees them.
    pub fn diffuse_input(&mut self, d: crate::descriptors::diffusion::DescriptorDiffusion) {
        self.desc = crate::descriptors::diffusion::diffuse_descriptors(
            self.evecs.as_ref(),
            &self.evals,
            &self.mass,
            &self.desc,
            self.width,
            d,
        );
    }

    /// Validating constructor; keeps the first `k` eigenpairs of `(evecs, evals)`. `(desc, width)`:
    /// the per-vertex descriptors, row-major, `width` a vertex.
    pub fn new(
        name: &str,
        (evecs, evals): (MatRef<'_, f64>, &[f64]),
        mass: Vec<f64>,
        (desc, width): (Vec<f32>, usize),
        k: usize,
    ) -> Result<Self, FmNetError> {
        let n = mass.len();
        let bad = |m: String| Err(FmNetError::InvalidShape(format!("{name}: {m}")));
        if n == 0 {
            return bad("no vertices".into());
        }
        if evecs.nrows() != n {
            return bad(format!(
                "{} eigenvector rows for {n} vertices",
                evecs.nrows()
            ));
        }
        if k == 0 || evecs.ncols() < k || evals.len() < k {
            return bad(format!(
                "k = {k} eigenpairs asked, {} / {} present",
                evecs.ncols(),
                evals.len()
            ));
        }
        if width == 0 || desc.len() != n * width {
            return bad(format!(
                "descriptor length {} is not {n} x {width}",
                desc.len()
            ));
        }
        if mass.iter().any(|m| !(m.is_finite() && *m > 0.0)) {
            return bad("mass must be positive and finite".into());
        }
        if evals[..k].iter().any(|l| !l.is_finite()) || desc.iter().any(|d| !d.is_finite()) {
            return bad("non-finite eigenvalue or descriptor".into());
        }
        let evecs = evecs.subcols(0, k).to_owned();
        if (0..k).any(|j| (0..n).any(|i| !evecs[(i, j)].is_finite())) {
            return bad("non-finite eigenvector entry".into());
        }
        Ok(Self {
            name: name.to_string(),
            evecs,
            evals: evals[..k].to_vec(),
            mass,
            desc,
            width,
            geodesics: None,
            mesh: None,
            orientation_ops: None,
            twin: None,
        })
    }

    /// The same shape with a connectivity twin: `twin` (no twin of its own) and its vertex
    /// positions in this shape's frame. Both need their meshes (the term measures distances
    /// between their vertices).
    pub fn with_twin(
        mut self,
        twin: TrainingShape,
        positions: Vec<[f64; 3]>,
    ) -> Result<Self, FmNetError> {
        let bad = |m: &str| Err(FmNetError::InvalidShape(format!("{}: {m}", self.name)));
        if self.mesh.is_none() || twin.mesh.is_none() {
            return bad("a connectivity twin needs the meshes of both shapes");
        }
        if positions.len() != twin.n() {
            return bad("the twin's positions do not match its vertex count");
        }
        if twin.twin.is_some() {
            return bad("a twin cannot have a twin of its own");
        }
        if twin.width != self.width {
            return bad("the twin's descriptors have another width");
        }
        self.twin = Some(Arc::new(ConnectivityTwin {
            shape: twin,
            positions,
        }));
        Ok(self)
    }

    /// Vertex positions of the processing mesh (None without a mesh).
    pub fn positions(&self) -> Option<&[[f64; 3]]> {
        self.mesh.as_deref().map(|m| m.positions.as_slice())
    }

    /// The same shape with its orientation-aware operators: one per wave kernel signature at
    /// `descriptors` energies (intrinsic, so they correspond between shapes without any map), in the
    /// shape's k-dimensional basis, each scaled to unit Frobenius norm (so that the term's weight
    /// does not depend on the descriptors' scale). Needs the mesh.
    pub fn with_orientation_operators(mut self, descriptors: usize) -> Result<Self, FmNetError> {
        let mesh = self.mesh.clone().ok_or_else(|| {
            FmNetError::InvalidShape(format!(
                "{}: the orientation term needs the shape's mesh",
                self.name
            ))
        })?;
        let ops = wks_orientation_operators(&mesh, &self.evals, self.evecs.as_ref(), descriptors)
            .map_err(|e| FmNetError::InvalidShape(format!("{}: {e}", self.name)))?;
        self.orientation_ops = Some(Arc::new(ops));
        // the twin enters the same objective, so it needs the same operators
        if let Some(t) = self.twin.take() {
            let t = Arc::unwrap_or_clone(t);
            self.twin = Some(Arc::new(ConnectivityTwin {
                shape: t.shape.with_orientation_operators(descriptors)?,
                positions: t.positions,
            }));
        }
        Ok(self)
    }

    /// The same shape with a geodesic pool (for the geodesic-matrix loss).
    pub fn with_geodesics(mut self, pool: GeodesicPool) -> Result<Self, FmNetError> {
        if pool.vertices.iter().any(|&v| v >= self.n()) {
            return Err(FmNetError::InvalidShape(format!(
                "{}: geodesic pool vertex out of range",
                self.name
            )));
        }
        self.geodesics = Some(Arc::new(pool));
        Ok(self)
    }

    pub fn n(&self) -> usize {
        self.mass.len()
    }

    pub fn k(&self) -> usize {
        self.evals.len()
    }
}

/// The orientation-aware operators of a shape in its basis (`evals`, `evecs`: k pairs), one per wave
/// kernel signature at `descriptors` energies, each scaled to unit Frobenius norm: the operators of
/// [`crate::fmnet::loss::orientation_penalty`] (training) and of
/// [`crate::fmnet::fmap_layer::functional_map_oriented`] (inference).
pub fn wks_orientation_operators(
    mesh: &crate::mesh::TriMesh,
    evals: &[f64],
    evecs: faer::MatRef<'_, f64>,
    descriptors: usize,
) -> Result<Vec<Mat<f64>>, crate::spectral::SpectralError> {
    let wks = crate::descriptors::wks::wave_kernel_signature(evals, evecs, descriptors);
    let mut ops =
        crate::spectral::orientation_op::orientation_operators(mesh, evecs, wks.as_ref())?;
    for o in &mut ops {
        let norm = o.norm_l2();
        if norm > 0.0 && norm.is_finite() {
            *o = &*o * faer::Scale(1.0 / norm);
        }
    }
    Ok(ops)
}

/// One shape restricted to the vertices used in a step, as tensors on a device.
///
/// SUBSET PROJECTION (a decision): the spectral coefficients of a function f on the subset S of m of
/// the n vertices are the Monte-Carlo estimate of the integral `Phi^T M f`:
/// `A = sum_{i in S} (n/m) M_ii Phi_i^T f_i`, i.e. the rows of Phi and the masses of the subset, the
/// masses rescaled by n/m so that they still sum to about the total area. For a uniformly random
/// subset this is unbiased, costs O(m k) and keeps the least-squares C on the same scale as at full
/// resolution (where m = n and the rescale is 1). The alternative, a pseudo-inverse of the restricted
/// Phi, is an m x k least-squares problem per step and ill-conditioned for small m, so it is not used.
#[derive(Clone, Debug)]
pub struct SpectralSlice {
    /// m x k rows of Phi.
    pub phi: Tensor<2>,
    /// k x m: `Phi_S^T diag((n/m) M_S)`.
    pub phi_t_mass: Tensor<2>,
    /// m x width descriptors.
    pub desc: Tensor<2>,
    /// The same descriptors on the host, row-major (the input of the faer network passes).
    pub desc_rows: Vec<f32>,
    pub evals: Vec<f64>,
    /// Host copy of `phi` (f64) for constants built from it.
    pub phi_host: Mat<f64>,
    /// The shape's orientation-aware operators as constants (empty when not computed).
    pub orientation_ops: Vec<Tensor<2>>,
    /// The same operators on the host (for the orientation-aware solve).
    pub orientation_ops_host: Option<Arc<Vec<Mat<f64>>>>,
}

impl SpectralSlice {
    /// The subset `idx` (distinct vertex indices) of `shape`.
    pub fn subset(
        shape: &TrainingShape,
        idx: &[usize],
        device: &Device,
    ) -> Result<Self, FmNetError> {
        let n = shape.n();
        let m = idx.len();
        if m == 0 || idx.iter().any(|&i| i >= n) {
            return Err(FmNetError::InvalidShape(format!(
                "{}: bad vertex subset",
                shape.name
            )));
        }
        let k = shape.k();
        let w = shape.width;
        let scale = n as f64 / m as f64;
        let phi_host = Mat::from_fn(m, k, |r, c| shape.evecs[(idx[r], c)]);
        let mut phi = Vec::with_capacity(m * k);
        let mut phit = vec![0f32; k * m];
        for (r, &i) in idx.iter().enumerate() {
            let wm = shape.mass[i] * scale;
            for c in 0..k {
                let v = shape.evecs[(i, c)];
                phi.push(v as f32);
                phit[c * m + r] = (v * wm) as f32;
            }
        }
        let mut desc = Vec::with_capacity(m * w);
        for &i in idx {
            desc.extend_from_slice(&shape.desc[i * w..(i + 1) * w]);
        }
        Ok(Self {
            phi: Tensor::from_data(TensorData::new(phi, [m, k]), device),
            phi_t_mass: Tensor::from_data(TensorData::new(phit, [k, m]), device),
            desc: Tensor::from_data(TensorData::new(desc.clone(), [m, w]), device),
            desc_rows: desc,
            evals: shape.evals.clone(),
            phi_host,
            orientation_ops: shape
                .orientation_ops
                .iter()
                .flat_map(|ops| ops.iter())
                .map(|o| mat_to_tensor(o.as_ref(), device))
                .collect(),
            orientation_ops_host: shape.orientation_ops.clone(),
        })
    }

    /// All vertices (m = n, no rescale).
    pub fn full(shape: &TrainingShape, device: &Device) -> Result<Self, FmNetError> {
        let idx: Vec<usize> = (0..shape.n()).collect();
        Self::subset(shape, &idx, device)
    }

    pub fn m(&self) -> usize {
        self.phi_host.nrows()
    }
}

/// The twin term's distance matrix for a pair (X, Y) of a shape and its twin (either order):
/// entry (b, a), row-major m_Y x m_X, is `scale * |y_b - x_a|` for the positions of Y's subset
/// vertex b and X's subset vertex a in one frame. It stands for `d_Y(y, gt(x))` of the soft-error
/// loss (Litany et al. 2017): on two discretisations of one surface in one pose, x's true image is
/// the point of Y at x's position, and the Euclidean distance to it is the geodesic one up to
/// second order where it matters (near the truth) and still large across a swapped limb.
pub fn twin_distances(
    x: &[[f64; 3]],
    x_idx: &[usize],
    y: &[[f64; 3]],
    y_idx: &[usize],
    scale: f64,
    device: &Device,
) -> Tensor<2> {
    let mut d = Vec::with_capacity(x_idx.len() * y_idx.len());
    for &b in y_idx {
        let q = y[b];
        for &a in x_idx {
            let p = x[a];
            let s = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            d.push((scale * s.sqrt()) as f32);
        }
    }
    Tensor::from_data(TensorData::new(d, [y_idx.len(), x_idx.len()]), device)
}

/// Geodesic distances among a fixed random pool of vertices of one shape, for the geodesic-matrix loss
/// (Halimi et al. 2019). The loss needs D restricted to the step's vertex subset; geodesics from 1500
/// fresh sources every step would cost more than the step itself, so each shape gets a pool of p
/// vertices drawn once (from a seed), their p x p distances are computed once by the heat method, and
/// every step draws its subset from the pool. The price: the geodesic loss sees p vertices per shape,
/// the heat-kernel loss all n (its kernel rows are free from the eigenbasis at any vertex).
#[derive(Clone, Debug)]
pub struct GeodesicPool {
    /// Pool vertex indices into the shape.
    pub vertices: Vec<usize>,
    /// p x p row-major, symmetrised `(D + D^T) / 2` (the heat method is not exactly symmetric).
    pub dist: Vec<f32>,
}

impl GeodesicPool {
    /// Draws `size` vertices of `mesh` (all of them if it has fewer) from `seed` and computes their
    /// pairwise geodesic distances by the heat method (Crane et al. 2013), in blocks of sources.
    pub fn compute(
        mesh: &crate::mesh::TriMesh,
        size: usize,
        seed: u64,
    ) -> Result<Self, FmNetError> {
        let n = mesh.positions.len();
        if size == 0 || n == 0 {
            return Err(FmNetError::Config("empty geodesic pool".into()));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let vertices = sample(&mut rng, n, size.min(n)).into_vec();
        Self::at(mesh, vertices)
    }

    /// Training shape `index`'s drawn pool (the heat and geodesic losses): each shape of a run draws
    /// from the run's `seed` mixed with its index, so the pools differ and a resumed run draws the
    /// same ones. The CLI and the service both draw here.
    pub fn drawn(
        mesh: &crate::mesh::TriMesh,
        size: usize,
        seed: u64,
        index: usize,
    ) -> Result<Self, FmNetError> {
        Self::compute(mesh, size, seed ^ index as u64)
    }

    /// The supervised loss's ground truth: `size` of `count` body points (all if fewer), drawn once
    /// from a run's `seed`; body point k is vertex k of every mesh (identity ground truth) or line
    /// k of every correspondence file. Each shape's pool is then built [`at`](Self::at) its vertices
    /// of these points. The CLI and the service both draw here, so one seed picks the same points.
    pub fn supervised_body_points(count: usize, size: usize, seed: u64) -> Vec<usize> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5355_5045_5256);
        sample(&mut rng, count, size.min(count)).into_vec()
    }

    /// The pool of the given vertices (distinct, in range). With pools built at corresponding
    /// vertices of several shapes (pool member i the same body point on each), the pools carry the
    /// ground truth the supervised loss needs.
    pub fn at(mesh: &crate::mesh::TriMesh, vertices: Vec<usize>) -> Result<Self, FmNetError> {
        let n = mesh.positions.len();
        if vertices.is_empty() || vertices.iter().any(|&v| v >= n) {
            return Err(FmNetError::Config(
                "geodesic pool vertices empty or out of range".into(),
            ));
        }
        let mut seen = vec![false; n];
        for &v in &vertices {
            if std::mem::replace(&mut seen[v], true) {
                return Err(FmNetError::Config(format!(
                    "geodesic pool vertex {v} given twice"
                )));
            }
        }
        let solver = crate::geodesic::GeodesicSolver::new(&mesh.positions, &mesh.faces, 1.0)
            .map_err(|e| FmNetError::InvalidShape(format!("geodesics: {e}")))?;
        let p = vertices.len();
        let mut d = vec![0f32; p * p];
        const BLOCK: usize = 128;
        for (b, chunk) in vertices.chunks(BLOCK).enumerate() {
            let dm = solver
                .distances_from(chunk)
                .map_err(|e| FmNetError::InvalidShape(format!("geodesics: {e}")))?;
            for (jj, _) in chunk.iter().enumerate() {
                let src = b * BLOCK + jj;
                for (r, &v) in vertices.iter().enumerate() {
                    d[src * p + r] = dm[(v, jj)] as f32;
                }
            }
        }
        for i in 0..p {
            for j in i + 1..p {
                let m = 0.5 * (d[i * p + j] + d[j * p + i]);
                d[i * p + j] = m;
                d[j * p + i] = m;
            }
        }
        if d.iter().any(|x| !x.is_finite()) {
            return Err(FmNetError::InvalidShape(
                "geodesic pool spans several connected components (infinite distances)".into(),
            ));
        }
        Ok(Self { vertices, dist: d })
    }

    pub fn len(&self) -> usize {
        self.vertices.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vertices.is_empty()
    }

    /// Distances among the pool members `idx` (pool indices) as an m x m tensor.
    pub fn submatrix(&self, idx: &[usize], device: &Device) -> Tensor<2> {
        self.block(idx, idx, device)
    }

    /// Distances from the pool members `rows` to the pool members `cols` (|rows| x |cols|).
    pub fn block(&self, rows: &[usize], cols: &[usize], device: &Device) -> Tensor<2> {
        let p = self.len();
        let mut v = Vec::with_capacity(rows.len() * cols.len());
        for &a in rows {
            for &b in cols {
                v.push(self.dist[a * p + b]);
            }
        }
        Tensor::from_data(TensorData::new(v, [rows.len(), cols.len()]), device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn supervised_body_points_are_distinct_in_range_and_fixed_by_the_seed() {
        let p = GeodesicPool::supervised_body_points(500, 200, 7);
        assert_eq!(p.len(), 200);
        assert!(p.iter().all(|&v| v < 500));
        assert_eq!(
            p.iter().collect::<std::collections::BTreeSet<_>>().len(),
            200
        );
        assert_eq!(
            p,
            GeodesicPool::supervised_body_points(500, 200, 7),
            "a resumed job draws the same"
        );
        assert_ne!(p, GeodesicPool::supervised_body_points(500, 200, 8));
        let all = GeodesicPool::supervised_body_points(50, 2000, 7);
        assert_eq!(all.len(), 50, "the pool is capped at n");
    }
}
