//! Training losses: the heat-kernel loss (Aygün et al. 2020), the geodesic-matrix loss (Halimi et al.
//! 2019), a supervised soft-error loss (Litany et al. 2017) and SURFMNet's penalties on C (Roufosse et
//! al. 2019). Each returns a scalar tensor (shape [1]).

use burn::tensor::{Tensor, TensorData};
use faer::MatRef;
use serde::{Deserialize, Serialize};

/// Heat kernel restricted to a vertex subset: `H_t = Phi_S exp(-Lambda t) Phi_S^T` (m x m), with the
/// rows `phi` (m x k) of an M-orthonormal basis. Heat kernel values do not depend on vertex density,
/// so the kernel on a subset is the slice of rows and columns (METHOD sec. 3).
pub fn heat_kernel_restricted(phi: Tensor<2>, evals: &[f64], t: f64) -> Tensor<2> {
    let w = heat_weights(phi.clone(), evals, t);
    w.clone().matmul(w.transpose())
}

/// `Phi diag(exp(-lambda t / 2))`: the factor U D^{1/2} of the low-rank heat kernel `U D U^T`.
pub fn heat_weights(phi: Tensor<2>, evals: &[f64], t: f64) -> Tensor<2> {
    let device = phi.device();
    let k = evals.len();
    let d: Vec<f32> = evals.iter().map(|l| (-l * t * 0.5).exp() as f32).collect();
    phi * Tensor::<1>::from_data(TensorData::new(d, [k]), &device).unsqueeze_dim(0)
}

/// Unsupervised heat-kernel loss (Aygün, Lähner, Cremers 2020, eq. 4):
/// `L = || H_X - Q^T H_Y Q ||_F^2 / n_X^2`, with `H_Y = U D U^T` used in the low-rank form
/// `Q^T H_Y Q = (Q^T U D^{1/2}) (Q^T U D^{1/2})^T`, so nothing larger than n_X x max(n_X, n_Y) is formed.
/// `h_x`: m_X x m_X heat kernel of X on the subset; `q`: m_Y x m_X; `u_y_sqrt_d`: m_Y x k
/// (see [`heat_weights`]).
pub fn heat_kernel_loss(q: Tensor<2>, h_x: Tensor<2>, u_y_sqrt_d: Tensor<2>) -> Tensor<1> {
    let m_x = h_x.dims()[0] as f64;
    let v = q.transpose().matmul(u_y_sqrt_d);
    let pulled = v.clone().matmul(v.transpose());
    (h_x - pulled).square().sum().div_scalar(m_x * m_x)
}

/// [`heat_kernel_loss`] on the host, from the soft map Q (m_Y x m_X, [`SoftMapHost`]): the value of
/// eq. 4 and, with `with_grad`, dL/dQ (m_Y x m_X column-major, for [`SoftMapHost::pullback`]).
///
/// With W = Phi_X exp(-Lambda_X t / 2) (so H_X = W W^T), U = Phi_Y exp(-Lambda_Y t / 2) and
/// V = Q^T U (m_X x k): `||H_X - V V^T||^2 = ||W^T W||^2 - 2 ||W^T V||^2 + ||V^T V||^2`, k x k Gram
/// matrices in f64, so no m_X x m_X matrix is formed; and `dL/dQ = U dV^T` with
/// `dV = -(4 / m_X^2) (W (W^T V) - V (V^T V))`.
///
/// [`SoftMapHost`]: super::soft_map::SoftMapHost
/// [`SoftMapHost::pullback`]: super::soft_map::SoftMapHost::pullback
pub fn heat_kernel_loss_host(
    q: MatRef<'_, f32>,
    (phi_x, evals_x): (MatRef<'_, f64>, &[f64]),
    (phi_y, evals_y): (MatRef<'_, f64>, &[f64]),
    t: f64,
    with_grad: bool,
) -> (f64, Option<Vec<f32>>) {
    use faer::linalg::matmul::matmul;
    use faer::{Accum, Mat, MatMut, Par};
    let (m_y, m_x) = (q.nrows(), q.ncols());
    let k = phi_y.ncols();
    let decay = |evals: &[f64], j: usize| (-evals[j] * t * 0.5).exp();
    let w = Mat::<f64>::from_fn(m_x, phi_x.ncols(), |i, j| phi_x[(i, j)] * decay(evals_x, j));
    let u = Mat::<f32>::from_fn(m_y, k, |i, j| (phi_y[(i, j)] * decay(evals_y, j)) as f32);
    let mut v32 = Mat::<f32>::zeros(m_x, k);
    matmul(
        v32.as_mut(),
        Accum::Replace,
        q.transpose(),
        u.as_ref(),
        1.0f32,
        Par::rayon(0),
    );
    let v = Mat::<f64>::from_fn(m_x, k, |i, j| v32[(i, j)] as f64);
    let (wtw, wtv, vtv) = (w.transpose() * &w, w.transpose() * &v, v.transpose() * &v);
    let sq = |m: &Mat<f64>| m.squared_norm_l2();
    let norm2 = (sq(&wtw) - 2.0 * sq(&wtv) + sq(&vtv)).max(0.0);
    let scale = 1.0 / (m_x as f64 * m_x as f64);
    if !with_grad {
        return (norm2 * scale, None);
    }
    let dv = (&w * &wtv - &v * &vtv) * faer::Scale(-4.0 * scale);
    let dv = Mat::<f32>::from_fn(m_x, k, |i, j| dv[(i, j)] as f32);
    let mut dq = vec![0f32; m_y * m_x];
    matmul(
        MatMut::from_column_major_slice_mut(&mut dq, m_y, m_x),
        Accum::Replace,
        u.as_ref(),
        dv.transpose(),
        1.0f32,
        Par::rayon(0),
    );
    (norm2 * scale, Some(dq))
}

/// Geodesic-matrix loss (Halimi et al. 2019): `L = || D_X - Q^T D_Y Q ||_F^2 / n_X^2`, with the
/// geodesic distance matrices of the subsets (m_X x m_X, m_Y x m_Y) given by the caller.
pub fn geodesic_matrix_loss(q: Tensor<2>, d_x: Tensor<2>, d_y: Tensor<2>) -> Tensor<1> {
    let m_x = d_x.dims()[0] as f64;
    let pulled = q.clone().transpose().matmul(d_y.matmul(q));
    (d_x - pulled).square().sum().div_scalar(m_x * m_x)
}

/// Supervised soft-error loss (Litany et al. 2017, eq. 5): the expected geodesic distance on Y between
/// the soft image of x and its ground-truth image, averaged over source vertices:
/// `L = (1/n_X) sum_x sum_y Q(y, x) d_Y(y, gt(x))`. `d_y_to_gt` is m_Y x m_X with entry (y, x) =
/// `d_Y(y, gt(x))` (the caller takes the ground truth and distances it has). A cross-entropy on Q
/// would need the ground-truth vertex inside Y's subset, which random subsets do not guarantee.
pub fn supervised_soft_error_loss(q: Tensor<2>, d_y_to_gt: Tensor<2>) -> Tensor<1> {
    let m_x = q.dims()[1] as f64;
    (q * d_y_to_gt).sum().div_scalar(m_x)
}

fn identity(k: usize, device: &burn::tensor::Device) -> Tensor<2> {
    let mut v = vec![0f32; k * k];
    for i in 0..k {
        v[i * k + i] = 1.0;
    }
    Tensor::from_data(TensorData::new(v, [k, k]), device)
}

/// [`supervised_soft_error_loss`] on the host, from the soft map Q (m_Y x m_X,
/// [`SoftMapHost`](super::soft_map::SoftMapHost)) and `d_y_to_gt` as m_Y x m_X column-major
/// values: the value and, with `with_grad`, dL/dQ = D / m_X (column-major).
pub fn supervised_soft_error_loss_host(
    q: MatRef<'_, f32>,
    d_y_to_gt: &[f32],
    with_grad: bool,
) -> (f64, Option<Vec<f32>>) {
    let (m_y, m_x) = (q.nrows(), q.ncols());
    assert_eq!(d_y_to_gt.len(), m_y * m_x, "D has the shape of Q");
    let total: f64 = (0..m_x)
        .map(|x| {
            let dc = &d_y_to_gt[x * m_y..(x + 1) * m_y];
            q.col(x)
                .iter()
                .zip(dc)
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum::<f64>()
        })
        .sum();
    let inv = 1.0 / m_x as f64;
    let grad = with_grad.then(|| d_y_to_gt.iter().map(|&v| (v as f64 * inv) as f32).collect());
    (total * inv, grad)
}

/// SURFMNet bijectivity penalty (Roufosse et al. 2019): `|| C_XY C_YX - I ||_F^2`.
pub fn bijectivity_penalty(c_xy: Tensor<2>, c_yx: Tensor<2>) -> Tensor<1> {
    let k = c_xy.dims()[0];
    let device = c_xy.device();
    (c_xy.matmul(c_yx) - identity(k, &device)).square().sum()
}

/// SURFMNet orthogonality penalty (area preservation): `|| C^T C - I ||_F^2`.
pub fn orthogonality_penalty(c: Tensor<2>) -> Tensor<1> {
    let k = c.dims()[0];
    let device = c.device();
    (c.clone().transpose().matmul(c) - identity(k, &device))
        .square()
        .sum()
}

/// SURFMNet Laplacian-commutativity penalty (isometry): `|| C Lambda_X - Lambda_Y C ||_F^2
/// = sum_ij C_ij^2 (mu_X,j - mu_Y,i)^2`, on eigenvalues normalised by
/// [`crate::fmnet::fmap_layer::normalised_eigenvalues`] so that the weight does not depend on scale.
pub fn laplacian_commutativity_penalty(
    c: Tensor<2>,
    evals_x: &[f64],
    evals_y: &[f64],
) -> Tensor<1> {
    let k = c.dims()[0];
    let device = c.device();
    let (mx, my) = crate::fmnet::fmap_layer::normalised_eigenvalues(evals_x, evals_y);
    let mut w = Vec::with_capacity(k * k);
    for i in 0..k {
        for j in 0..k {
            w.push((mx[j] - my[i]).powi(2) as f32);
        }
    }
    (c.square() * Tensor::<2>::from_data(TensorData::new(w, [k, k]), &device)).sum()
}

/// Orientation-aware commutativity (Ren et al. 2018, section 4.2; a deep-functional-map loss in
/// Donati et al. 2022): `sum_i || C D^X_i - D^Y_i C ||_F^2 / d` over the d operator pairs of
/// [`crate::spectral::orientation_op`] (each built from the same wave-kernel energy on both shapes,
/// so corresponding). A map that keeps orientation commutes with them; a left/right swap
/// anticommutes, which the intrinsic terms cannot see.
pub fn orientation_penalty(c: Tensor<2>, ops_x: &[Tensor<2>], ops_y: &[Tensor<2>]) -> Tensor<1> {
    let d = ops_x.len().min(ops_y.len()).max(1);
    let mut total: Option<Tensor<1>> = None;
    for (ox, oy) in ops_x.iter().zip(ops_y) {
        let r = (c.clone().matmul(ox.clone()) - oy.clone().matmul(c.clone()))
            .square()
            .sum();
        total = Some(match total {
            Some(t) => t + r,
            None => r,
        });
    }
    match total {
        Some(t) => t.div_scalar(d as f64),
        None => c.sum().mul_scalar(0.0),
    }
}

/// Operator pairs per shape for [`orientation_penalty`]: wave kernel signatures at this many
/// energies (Ren et al. use a handful of descriptors; each adds two k x k products per step).
pub const ORIENTATION_DESCRIPTORS: usize = 8;

/// Weights of the terms of the training objective.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Heat-kernel loss (the paper: the only term).
    pub heat: f64,
    /// SURFMNet bijectivity, both orders.
    pub bijectivity: f64,
    /// SURFMNet orthogonality of C_XY (and C_YX when bijectivity is on).
    pub orthogonality: f64,
    /// SURFMNet Laplacian commutativity.
    pub laplacian: f64,
    /// Laplacian regulariser inside the least-squares solve (0 = plain least squares, the paper).
    pub fmap_lambda: f64,
    /// Orientation-aware commutativity ([`orientation_penalty`]; not in the paper: 0 = off).
    #[serde(default)]
    pub orientation: f64,
    /// Orientation-aware term inside the functional-map solve
    /// ([`crate::fmnet::fmap_layer::functional_map_oriented_diff`]; not in the paper: 0 = plain
    /// least squares). A model trained with it is meant to be used with the same solve.
    #[serde(default)]
    pub fmap_orientation: f64,
    /// The twin term: a second pair each step, a training shape and its connectivity twin
    /// ([`crate::fmnet::data::ConnectivityTwin`]), under the soft-error loss with Euclidean
    /// distances scaled by this weight ([`crate::fmnet::data::twin_distances`]; not in the paper:
    /// 0 = off). At 100 the term reads as the soft error x 100, the unit of the evaluation.
    #[serde(default)]
    pub twin: f64,
}

/// One term of a training run's objective, as a model card states it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectiveTerm {
    /// The term's name, as in [`LossWeights`].
    pub term: String,
    pub weight: f64,
    /// What it is and where it is computed.
    pub what: String,
}

impl LossWeights {
    /// Every term the run's objective sums with a nonzero weight, with `data` its data term (the
    /// `heat` weight multiplies whichever data term the run uses), and the functional-map solve's
    /// own terms (`fmap_lambda`, `fmap_orientation`), which change the map the loss sees. A card
    /// lists these so that the whole objective is stated, not only the data term's name.
    pub fn objective(&self, data: &str) -> Vec<ObjectiveTerm> {
        let data_what = match data {
            "heat" => "heat-kernel loss at the schedule's t (Aygün et al. 2020; heat_kernel_loss)",
            "geodesic" => "geodesic-matrix soft-error loss (Halimi et al. 2019; soft_map)",
            "supervised" => "supervised soft-error loss on ground-truth pools (Litany et al. 2017)",
            _ => "the data term",
        };
        let terms: [(&str, f64, &str); 8] = [
            ("heat", self.heat, data_what),
            ("bijectivity", self.bijectivity, "SURFMNet bijectivity ||C_XY C_YX - I||^2, both orders (bijectivity_penalty)"),
            ("orthogonality", self.orthogonality, "SURFMNet orthogonality ||C^T C - I||^2 (orthogonality_penalty)"),
            ("laplacian", self.laplacian, "SURFMNet Laplacian commutativity (laplacian_commutativity_penalty)"),
            ("orientation", self.orientation, "orientation-aware commutativity with WKS operators (orientation_penalty; not in the paper)"),
            ("twin", self.twin, "soft error on a shape and its connectivity twin, Euclidean distances scaled by the weight (data::twin_distances; not in the paper)"),
            ("fmap_lambda", self.fmap_lambda, "in the solve: Laplacian regulariser of the least-squares functional map"),
            ("fmap_orientation", self.fmap_orientation, "in the solve: orientation-aware term of the functional map (fmap_layer::functional_map_oriented_diff; not in the paper)"),
        ];
        terms
            .into_iter()
            .filter(|(_, w, _)| *w != 0.0)
            .map(|(term, weight, what)| ObjectiveTerm {
                term: term.into(),
                weight,
                what: what.into(),
            })
            .collect()
    }
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            heat: 1.0,
            bijectivity: 0.0,
            orthogonality: 0.0,
            laplacian: 0.0,
            fmap_lambda: 0.0,
            orientation: 0.0,
            fmap_orientation: 0.0,
            twin: 0.0,
        }
    }
}

/// A host matrix as an f32 constant tensor (for distance matrices given as faer matrices).
pub fn constant(m: MatRef<'_, f64>, device: &burn::tensor::Device) -> Tensor<2> {
    crate::fmnet::tensor::mat_to_tensor(m, device)
}
