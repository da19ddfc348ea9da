//! The differentiable functional-map layer (Litany et al. 2017, eq. for C; GeomFmaps' Laplacian
//! regulariser, Donati et al. 2020).
//!
//! BACKWARD PASS (a decision): burn 0.22.1 has no differentiable linear solve. The layer solves on the
//! host in f64 with faer and re-enters the autodiff graph through the identity
//! `X = X* + S^-1 (R - S X*) - stop_grad(...)`, where `S X* = R` is the solved system and `S^-1` a
//! constant. Its value is exactly `X*`; its derivative is `S^-1 (dR - dS X*)`, which is exactly the
//! derivative of `X = S^-1 R` (implicit differentiation). Built only from matmuls, it works on every
//! burn backend; the gradient is checked against central finite differences in the tests.

use super::FmNetError;
use crate::fmnet::data::{mat_to_tensor, tensor_to_mat};
use burn::tensor::{Tensor, TensorData};
use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, MatRef, Side};

/// Systems `A A^T` whose condition number is known to exceed this are refused as singular.
pub const MAX_CONDITION: f64 = 1e12;

/// Optional Laplacian-commutativity regulariser of the least-squares solve.
#[derive(Clone, Copy, Debug)]
pub struct LaplacianReg<'a> {
    /// Weight (GeomFmaps: about 1e-3 on normalised eigenvalues).
    pub lambda: f64,
    /// Eigenvalues of the source X (k).
    pub evals_x: &'a [f64],
    /// Eigenvalues of the target Y (k).
    pub evals_y: &'a [f64],
}

/// Eigenvalues of both shapes divided by the largest of all of them (so that `lambda` does not depend
/// on the shape's scale or on k): `mu = lambda / max(lambda_X, lambda_Y)`.
pub fn normalised_eigenvalues(evals_x: &[f64], evals_y: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let mx = evals_x
        .iter()
        .chain(evals_y)
        .fold(0f64, |a, &b| a.max(b.abs()));
    let s = if mx > 0.0 { 1.0 / mx } else { 1.0 };
    (
        evals_x.iter().map(|l| l * s).collect(),
        evals_y.iter().map(|l| l * s).collect(),
    )
}

/// Spectral coefficients of per-vertex features: `A = Phi^T M F` (k x d), with `phi_t_mass = Phi^T M`.
pub fn spectral_coefficients(phi_t_mass: Tensor<2>, features: Tensor<2>) -> Tensor<2> {
    phi_t_mass.matmul(features)
}

/// Relative Tikhonov ridge of the least-squares solve: `S = A A^T + eps I` with
/// `eps = RIDGE * tr(A A^T) / k`. Learned features of real shapes are often of numerical rank < k
/// (early in training, or on smooth shapes), which makes the plain normal equations singular; the
/// ridge bounds cond(S) by about k / RIDGE and shrinks only the directions the features barely
/// determine (1e-4 was measured to cost accuracy on small-k problems: 75% instead of 100% exact
/// matches in the service's train-then-match test).
pub const RIDGE: f64 = 1e-7;

/// The ridge `eps` added to the diagonal of `s = A A^T` (see [`RIDGE`]).
pub fn ridge(s: &Mat<f64>) -> f64 {
    let k = s.nrows().max(1);
    RIDGE * (0..s.nrows()).map(|i| s[(i, i)]).sum::<f64>() / k as f64
}

/// The solved system on the host: `C` (k x k) and the inverse(s) that carry the backward pass.
pub struct HostFmap {
    pub c: Mat<f64>,
    /// One inverse `(A A^T + eps I)^-1` without regulariser, else one per row of C.
    pub inverses: Vec<Mat<f64>>,
    /// The ridge `eps` that was added to the diagonal (see [`RIDGE`]).
    pub eps: f64,
}

/// Functional map by least squares, on the host in f64 (Litany et al. 2017):
/// `C A ~= B`, i.e. `C^T = (A A^T + eps I)^-1 A B^T` (a tiny ridge, see [`RIDGE`]); with the regulariser, row i of C solves
/// `(A A^T + lam diag_j((mu_Y,i - mu_X,j)^2)) c_i = A b_i` (Donati et al. 2020, eq. 2-3 in row form).
pub fn functional_map_host(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    reg: Option<LaplacianReg<'_>>,
) -> Result<HostFmap, FmNetError> {
    let k = a.nrows();
    if b.nrows() != k || a.ncols() != b.ncols() {
        return Err(FmNetError::Dimension(format!(
            "A is {}x{}, B is {}x{}",
            a.nrows(),
            a.ncols(),
            b.nrows(),
            b.ncols()
        )));
    }
    let bad =
        |m: MatRef<'_, f64>| (0..m.ncols()).any(|j| (0..m.nrows()).any(|i| !m[(i, j)].is_finite()));
    if bad(a) || bad(b) {
        return Err(FmNetError::Config(
            "the network produced non-finite features (training diverged)".into(),
        ));
    }
    let mut s = a * a.transpose();
    let eps = ridge(&s);
    for i in 0..k {
        s[(i, i)] += eps;
    }
    let r = a * b.transpose(); // column i = A b_i
    let inv = |m: &Mat<f64>| -> Result<Mat<f64>, FmNetError> {
        let llt = m.llt(Side::Lower).map_err(|_| FmNetError::SingularFmap)?;
        // (max L_ii / min L_ii)^2 is a lower bound of cond(S); beyond 1e12 the f32 gradient through
        // S^-1 is noise, and the map is determined by rounding, so refuse.
        let l = llt.L();
        let (lo, hi) = (0..l.nrows()).fold((f64::INFINITY, 0f64), |(lo, hi), i| {
            let d = l[(i, i)].abs();
            (lo.min(d), hi.max(d))
        });
        if !(lo > 0.0) || (hi / lo).powi(2) > MAX_CONDITION {
            return Err(FmNetError::SingularFmap);
        }
        Ok(llt.inverse())
    };
    match reg {
        None => {
            let si = inv(&s)?;
            let x = &si * &r; // X = C^T
            let c = x.transpose().to_owned();
            Ok(HostFmap {
                c,
                inverses: vec![si],
                eps,
            })
        }
        Some(reg) => {
            if reg.evals_x.len() != k || reg.evals_y.len() != k {
                return Err(FmNetError::Dimension(format!(
                    "regulariser needs {k} eigenvalues per shape"
                )));
            }
            let (mx, my) = normalised_eigenvalues(reg.evals_x, reg.evals_y);
            let mut c = Mat::zeros(k, k);
            let mut inverses = Vec::with_capacity(k);
            for i in 0..k {
                let mut si = s.clone();
                for j in 0..k {
                    si[(j, j)] += reg.lambda * (my[i] - mx[j]).powi(2);
                }
                let si_inv = inv(&si)?;
                let ci = &si_inv * r.col(i);
                for j in 0..k {
                    c[(i, j)] = ci[j];
                }
                inverses.push(si_inv);
            }
            Ok(HostFmap { c, inverses, eps })
        }
    }
}

/// Differentiable functional map C (k x k) from `A` (X, k x d) and `B` (Y, k x d): see the module
/// doc for the backward pass and [`functional_map_host`] for the equations.
pub fn functional_map(
    a: Tensor<2>,
    b: Tensor<2>,
    reg: Option<LaplacianReg<'_>>,
) -> Result<Tensor<2>, FmNetError> {
    let device = a.device();
    let host = functional_map_host(tensor_to_mat(&a).as_ref(), tensor_to_mat(&b).as_ref(), reg)?;
    let k = host.c.nrows();
    let eps = host.eps;
    let c_star = mat_to_tensor(host.c.as_ref(), &device);
    if !a.is_require_grad() && !b.is_require_grad() && !a.is_tracked() && !b.is_tracked() {
        return Ok(c_star);
    }
    // R - S X*, with X* = C*^T (tracked through A and B).
    let x_star = c_star.clone().transpose();
    let s = a.clone().matmul(a.clone().transpose());
    let r = a.matmul(b.transpose());
    let mut resid = r - s.matmul(x_star.clone()) - x_star * eps;
    let corr_c = match reg {
        None => {
            let si = mat_to_tensor(host.inverses[0].as_ref(), &device);
            si.matmul(resid).transpose()
        }
        Some(reg) => {
            // The regulariser's diagonal term is constant: subtract lam * (mu_Y,i - mu_X,j)^2 X*_ji.
            let (mx, my) = normalised_eigenvalues(reg.evals_x, reg.evals_y);
            let mut d = Vec::with_capacity(k * k);
            for j in 0..k {
                for i in 0..k {
                    d.push((reg.lambda * (my[i] - mx[j]).powi(2) * host.c[(i, j)]) as f32);
                }
            }
            resid = resid - Tensor::<2>::from_data(TensorData::new(d, [k, k]), &device);
            let mut inv = Vec::with_capacity(k * k * k);
            for m in &host.inverses {
                for p in 0..k {
                    for q in 0..k {
                        inv.push(m[(p, q)] as f32);
                    }
                }
            }
            let inv = Tensor::<3>::from_data(TensorData::new(inv, [k, k, k]), &device);
            // Batch i: S_i^-1 e_i, e_i = column i of the residual; the result's row i is row i of C.
            inv.matmul(resid.transpose().reshape([k, k, 1]))
                .reshape([k, k])
        }
    };
    Ok(c_star + corr_c.clone() - corr_c.detach())
}

/// Functional map with the orientation-aware term in the solve itself (Ren et al. 2018, eq. 9; the
/// layer of DUO-FMNet, Donati et al. 2022, in real form): the minimiser of
/// `||C A - B||_F^2 + w sum_i ||C D^X_i - D^Y_i C||_F^2 / d`, `w = weight * tr(A A^T) / k` (so the
/// weight does not depend on the features' scale), over the d operator pairs of
/// [`crate::fmnet::loss::orientation_penalty`]. Host form, to [`INFERENCE_TOL`]; the
/// differentiable form is [`functional_map_oriented_diff`].
///
/// The term couples the rows of C, so there is no closed form: the normal equations
/// `C S + (w/d) sum_i (E_i D^X_i^T - D^Y_i^T E_i) = B A^T`, `E_i = C D^X_i - D^Y_i C`,
/// `S = A A^T + eps I` (the ridge of [`functional_map_host`]), are solved by conjugate gradients
/// from the least-squares C (see [`OrientedSystem`]). Returns C and the iterations.
pub fn functional_map_oriented(
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    ops_x: &[Mat<f64>],
    ops_y: &[Mat<f64>],
    weight: f64,
) -> Result<(Mat<f64>, usize), FmNetError> {
    let plain = functional_map_host(a, b, None)?;
    match OrientedSystem::new(a, ops_x, ops_y, weight, plain.eps)? {
        None => Ok((plain.c, 0)),
        Some(sys) => sys.solve(&(b * a.transpose()), plain.c, INFERENCE_TOL),
    }
}

/// `y += alpha x`, in place.
fn axpy(y: &mut Mat<f64>, alpha: f64, x: &Mat<f64>) {
    for j in 0..y.ncols() {
        for (yi, xi) in y.col_as_slice_mut(j).iter_mut().zip(x.col_as_slice(j)) {
            *yi += alpha * xi;
        }
    }
}

/// `<U, V>_F = sum_ij U_ij V_ij`, the inner product in which the solve's operator is self-adjoint.
fn frobenius_inner(u: &Mat<f64>, v: &Mat<f64>) -> f64 {
    (0..u.ncols())
        .map(|j| (0..u.nrows()).map(|i| u[(i, j)] * v[(i, j)]).sum::<f64>())
        .sum()
}

/// Relative residual at which the inference solve stops: on FAUST 080 -> 090 with the shipped
/// model, 1e-7 gave the same vertex map as 1e-9 in 115 iterations instead of 162 (1e-6: 89
/// iterations, one vertex different).
pub const INFERENCE_TOL: f64 = 1e-7;
/// Relative residual at which the training solves (forward and adjoint) stop: the gradient is f32,
/// so a tighter solve buys nothing.
pub const TRAINING_TOL: f64 = 1e-6;
/// `||D + D^T||_F <= SKEW_TOL ||D||_F` for every operator: the solve takes the skew form of its
/// operator. On closed meshes the operators are skew to rounding (1.6e-14 on FAUST, k = 120); one hole makes
/// them far from it.
pub const SKEW_TOL: f64 = 1e-10;

/// The normal-equation operator of the orientation-aware solve,
/// `L(X) = X S + w N(X)`, `N(X) = sum_i (E_i D^X_i^T - D^Y_i^T E_i)`, `E_i = X D^X_i - D^Y_i X`
/// (`w` already divided by d), with its preconditioner. L is self-adjoint and positive definite in
/// the Frobenius inner product (`N = E^* E`), so one conjugate-gradient solver serves the forward
/// solve and the adjoint solve of the backward pass.
///
/// The preconditioner is L without its cross terms, `X -> X (S + w P) + w Q X` with
/// `P = sum_i D^X_i D^X_i^T`, `Q = sum_i D^Y_i^T D^Y_i`: a Sylvester equation solved exactly through
/// the eigenvectors of both sides (`G -> G S^-1` alone needed about 200 iterations at weight 100 on
/// FAUST, k = 120; this one 122).
///
/// On a closed surface every operator is skew (`D^T = -D`: the rotated gradient is divergence-free,
/// [`crate::spectral::orientation_operators`]), and then `N(X) = X P + Q X + 2 sum_i D^Y_i X D^X_i`:
/// two products with an inner dimension of d k instead of four, about half the cost of an
/// iteration. The system checks for it and takes that form when every operator is skew to
/// [`SKEW_TOL`]; otherwise (a surface with boundary) the general one.
pub struct OrientedSystem<'o> {
    k: usize,
    s: Mat<f64>,
    w: f64,
    ops_x: &'o [Mat<f64>],
    ops_y: &'o [Mat<f64>],
    /// The operators side by side or stacked, so that `N` is four products with an inner
    /// dimension of d k instead of 4 d products of k x k (the same flops, fewer and larger calls):
    /// `[D^X_1 .. D^X_d]`, `[D^Y_1; ..; D^Y_d]`, `[D^X_1^T; ..; D^X_d^T]`, `[D^Y_1^T .. D^Y_d^T]`.
    dx_row: Mat<f64>,
    dy_col: Mat<f64>,
    dxt_col: Mat<f64>,
    dyt_row: Mat<f64>,
    /// Every operator skew: `N` by the short form, from `dy_col` and `dx_col = [D^X_1; ..; D^X_d]`.
    skew: bool,
    dx_col: Mat<f64>,
    /// `S + w P` and `Q`.
    right: Mat<f64>,
    q: Mat<f64>,
    u: Mat<f64>,
    v: Mat<f64>,
    /// `1 / (su_i + sv_j)`, the preconditioner in the two eigenbases.
    inv_den: Mat<f64>,
}

/// The buffers of one solve, so that an iteration allocates nothing (allocations of a megabyte
/// each call cost a quarter of an iteration in page faults).
struct Workspace {
    /// `[D^Y_1 X; ..; D^Y_d X]` and the same blocks side by side.
    dyx: Mat<f64>,
    dyx_row: Mat<f64>,
    /// k x k scratch of the preconditioner.
    t1: Mat<f64>,
    t2: Mat<f64>,
}

/// `out = alpha * a * b (+ out when accumulating)`, on one thread: at these sizes (k = 120,
/// inner dimension up to d k = 960) faer's two-thread products and an explicit split of the output
/// over two threads were no faster than one thread on the 2-core machine (a solve of 115
/// iterations: 180-225 ms and 184-193 ms against 162-180 ms), and one thread leaves the other core
/// to a concurrent request.
fn gemm(
    out: faer::MatMut<'_, f64>,
    accumulate: bool,
    a: MatRef<'_, f64>,
    b: MatRef<'_, f64>,
    alpha: f64,
) {
    let accum = if accumulate {
        faer::Accum::Add
    } else {
        faer::Accum::Replace
    };
    faer::linalg::matmul::matmul(out, accum, a, b, alpha, faer::Par::Seq);
}

impl<'o> OrientedSystem<'o> {
    /// The system of features `a` (k x d) with ridge `eps`; `None` when the term is off (weight 0
    /// or no operators), where the solve is plain least squares.
    pub fn new(
        a: MatRef<'_, f64>,
        ops_x: &'o [Mat<f64>],
        ops_y: &'o [Mat<f64>],
        weight: f64,
        eps: f64,
    ) -> Result<Option<Self>, FmNetError> {
        let k = a.nrows();
        if !(weight >= 0.0 && weight.is_finite()) {
            return Err(FmNetError::Config(format!(
                "orientation weight {weight} must be finite and >= 0"
            )));
        }
        if ops_x.len() != ops_y.len()
            || ops_x
                .iter()
                .chain(ops_y)
                .any(|o| o.nrows() != k || o.ncols() != k)
        {
            return Err(FmNetError::Dimension(format!(
                "orientation operators must come in pairs of {k} x {k}"
            )));
        }
        if weight == 0.0 || ops_x.is_empty() {
            return Ok(None);
        }
        let mut s = a * a.transpose();
        let trace: f64 = (0..k).map(|i| s[(i, i)]).sum();
        for i in 0..k {
            s[(i, i)] += eps;
        }
        let w = weight * trace / k as f64 / ops_x.len() as f64;
        // preconditioner: right side S + w P = V diag(sv) V^T, left side w Q = U diag(su) U^T
        let mut right = s.clone();
        let mut left = Mat::<f64>::zeros(k, k);
        for (dx, dy) in ops_x.iter().zip(ops_y) {
            right += faer::Scale(w) * (dx * dx.transpose());
            left += faer::Scale(w) * (dy.transpose() * dy);
        }
        let eig = |m: &Mat<f64>| -> Result<(Mat<f64>, Vec<f64>), FmNetError> {
            let sym = Mat::from_fn(k, k, |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
            let e = sym
                .self_adjoint_eigen(Side::Lower)
                .map_err(|_| FmNetError::SingularFmap)?;
            Ok((e.U().to_owned(), (0..k).map(|i| e.S()[i]).collect()))
        };
        let ((v, sv), (u, su)) = (eig(&right)?, eig(&left)?);
        let d = ops_x.len();
        let skew = ops_x
            .iter()
            .chain(ops_y)
            .all(|o| (o + o.transpose()).norm_l2() <= SKEW_TOL * o.norm_l2());
        let dx_row = Mat::from_fn(k, d * k, |i, j| ops_x[j / k][(i, j % k)]);
        let dy_col = Mat::from_fn(d * k, k, |i, j| ops_y[i / k][(i % k, j)]);
        let dxt_col = Mat::from_fn(d * k, k, |i, j| ops_x[i / k][(j, i % k)]);
        let dyt_row = Mat::from_fn(k, d * k, |i, j| ops_y[j / k][(j % k, i)]);
        let dx_col = Mat::from_fn(d * k, k, |i, j| ops_x[i / k][(i % k, j)]);
        let q = faer::Scale(1.0 / w) * &left;
        // both sides are positive (semi-)definite and S > 0: the sum is positive
        let inv_den = Mat::from_fn(k, k, |i, j| {
            1.0 / (su[i].max(0.0) + sv[j]).max(f64::MIN_POSITIVE)
        });
        Ok(Some(Self {
            k,
            s,
            w,
            ops_x,
            ops_y,
            dx_row,
            dy_col,
            dxt_col,
            dyt_row,
            skew,
            dx_col,
            right,
            q,
            u,
            v,
            inv_den,
        }))
    }

    /// Whether every operator is skew, so that `N` takes the short form.
    pub fn is_skew(&self) -> bool {
        self.skew
    }

    fn workspace(&self) -> Workspace {
        let (k, dk) = (self.k, self.dy_col.nrows());
        Workspace {
            dyx: Mat::zeros(dk, k),
            dyx_row: Mat::zeros(k, dk),
            t1: Mat::zeros(k, k),
            t2: Mat::zeros(k, k),
        }
    }

    /// `out (+)= alpha sum_i D^Y_i X D^X_i` (skew operators only).
    fn skew_cross_into(
        &self,
        x: MatRef<'_, f64>,
        out: faer::MatMut<'_, f64>,
        accumulate: bool,
        alpha: f64,
        ws: &mut Workspace,
    ) {
        let k = self.k;
        gemm(ws.dyx.as_mut(), false, self.dy_col.as_ref(), x, 1.0); // block i: D^Y_i X
        for b in 0..self.ops_y.len() {
            ws.dyx_row
                .as_mut()
                .subcols_mut(b * k, k)
                .copy_from(ws.dyx.as_ref().subrows(b * k, k));
        }
        gemm(
            out,
            accumulate,
            ws.dyx_row.as_ref(),
            self.dx_col.as_ref(),
            alpha,
        );
    }

    /// `N(X)`, the cross terms without their weight.
    pub fn commutator_normal(&self, x: &Mat<f64>) -> Mat<f64> {
        if self.skew {
            let p = &self.right - &self.s; // w P
            let mut out = faer::Scale(1.0 / self.w) * (x * p) + &self.q * x;
            self.skew_cross_into(x.as_ref(), out.as_mut(), true, 2.0, &mut self.workspace());
            return out;
        }
        let k = self.k;
        let xdx = x * &self.dx_row; // block i: X D^X_i
        let dyx = &self.dy_col * x; // block i: D^Y_i X
                                    // E_i = X D^X_i - D^Y_i X, side by side and stacked
        let e_row = Mat::from_fn(k, self.dx_row.ncols(), |i, j| {
            xdx[(i, j)] - dyx[((j / k) * k + i, j % k)]
        });
        let e_col = Mat::from_fn(self.dy_col.nrows(), k, |i, j| {
            xdx[(i % k, (i / k) * k + j)] - dyx[(i, j)]
        });
        &e_row * &self.dxt_col - &self.dyt_row * &e_col
    }

    /// `N(X)` term by term (the specification of [`Self::commutator_normal`]).
    pub fn commutator_normal_direct(&self, x: &Mat<f64>) -> Mat<f64> {
        let mut out = Mat::<f64>::zeros(self.k, self.k);
        for (dx, dy) in self.ops_x.iter().zip(self.ops_y) {
            let e = x * dx - dy * x;
            out += &e * dx.transpose() - dy.transpose() * &e;
        }
        out
    }

    /// `L(X) = X S + w N(X)`.
    pub fn apply(&self, x: &Mat<f64>) -> Mat<f64> {
        let mut out = Mat::zeros(self.k, self.k);
        self.apply_into(x.as_ref(), out.as_mut(), &mut self.workspace());
        out
    }

    /// `out = L(X)`; in the skew form `X (S + w P) + w (Q X + 2 sum_i D^Y_i X D^X_i)` without
    /// allocating.
    fn apply_into(&self, x: MatRef<'_, f64>, mut out: faer::MatMut<'_, f64>, ws: &mut Workspace) {
        if self.skew {
            gemm(out.as_mut(), false, x, self.right.as_ref(), 1.0);
            gemm(out.as_mut(), true, self.q.as_ref(), x, self.w);
            self.skew_cross_into(x, out, true, 2.0 * self.w, ws);
        } else {
            let x = x.to_owned();
            out.copy_from(&x * &self.s + faer::Scale(self.w) * self.commutator_normal(&x));
        }
    }

    /// The preconditioner `G -> U ((U^T G V) / (su_i + sv_j)) V^T`, into `out`.
    fn precondition_into(
        &self,
        g: MatRef<'_, f64>,
        out: faer::MatMut<'_, f64>,
        ws: &mut Workspace,
    ) {
        let k = self.k;
        gemm(ws.t1.as_mut(), false, self.u.transpose(), g, 1.0);
        gemm(ws.t2.as_mut(), false, ws.t1.as_ref(), self.v.as_ref(), 1.0);
        for j in 0..k {
            for (h, d) in ws
                .t2
                .col_as_slice_mut(j)
                .iter_mut()
                .zip(self.inv_den.col_as_slice(j))
            {
                *h *= d;
            }
        }
        gemm(ws.t1.as_mut(), false, self.u.as_ref(), ws.t2.as_ref(), 1.0);
        gemm(out, false, ws.t1.as_ref(), self.v.transpose(), 1.0);
    }

    fn precondition(&self, g: &Mat<f64>) -> Mat<f64> {
        let mut out = Mat::zeros(self.k, self.k);
        self.precondition_into(g.as_ref(), out.as_mut(), &mut self.workspace());
        out
    }

    /// Solves `L(X) = rhs` by preconditioned conjugate gradients from `x0`, to a relative residual
    /// `tol`. Returns X and the iterations.
    pub fn solve(
        &self,
        rhs: &Mat<f64>,
        x0: Mat<f64>,
        tol: f64,
    ) -> Result<(Mat<f64>, usize), FmNetError> {
        let k = self.k;
        let rhs_norm = rhs.norm_l2();
        if rhs_norm == 0.0 {
            return Ok((Mat::zeros(k, k), 0));
        }
        let mut ws = self.workspace();
        let mut x = x0;
        let mut q = Mat::zeros(k, k);
        self.apply_into(x.as_ref(), q.as_mut(), &mut ws);
        let mut r = rhs - &q;
        let mut z = Mat::zeros(k, k);
        self.precondition_into(r.as_ref(), z.as_mut(), &mut ws);
        let mut p = z.clone();
        let mut rz = frobenius_inner(&r, &z);
        const MAX_ITERATIONS: usize = 1000;
        for it in 0..MAX_ITERATIONS {
            if r.norm_l2() <= tol * rhs_norm {
                return Ok((x, it));
            }
            self.apply_into(p.as_ref(), q.as_mut(), &mut ws);
            let pq = frobenius_inner(&p, &q);
            if !(pq > 0.0) {
                break;
            }
            let alpha = rz / pq;
            axpy(&mut x, alpha, &p);
            axpy(&mut r, -alpha, &q);
            self.precondition_into(r.as_ref(), z.as_mut(), &mut ws);
            let rz_next = frobenius_inner(&r, &z);
            // p = z + beta p
            let beta = rz_next / rz;
            for j in 0..k {
                for (pi, zi) in p.col_as_slice_mut(j).iter_mut().zip(z.col_as_slice(j)) {
                    *pi = zi + beta * *pi;
                }
            }
            rz = rz_next;
        }
        if r.norm_l2() <= (1e3 * tol).max(1e-6) * rhs_norm {
            Ok((x, MAX_ITERATIONS))
        } else {
            Err(FmNetError::Config(format!(
                "the orientation-aware functional map did not converge (relative residual {:.1e})",
                r.norm_l2() / rhs_norm
            )))
        }
    }
}

/// The orientation-aware functional map of [`functional_map_oriented`] for training, where the
/// features are tracked tensors: the value C* (a constant tensor, [`OrientedFmap::c`]) and what
/// its backward pass needs ([`OrientedFmap::pullback`]).
///
/// BACKWARD PASS (a decision): the solve is an operator on k x k matrices (k^2 unknowns), so its
/// inverse cannot enter the graph as a constant matrix like the plain layer's `S^-1`. Instead the
/// caller differentiates the rest of the objective with C as a leaf, getting `G = dL/dC`, and
/// [`OrientedFmap::pullback`] solves the adjoint system `L(Lambda) = G` (L is self-adjoint) and
/// returns the scalar `<Lambda, B A^T - L_A(C*)>`, with Lambda and C* constant: its value is the
/// solve's residual (about zero) and its derivative in A and B is exactly `<G, dC>` by implicit
/// differentiation of `L_A(C) = B A^T` — including the ridge eps and the weight w, which depend on
/// `tr(A A^T)`. Checked against central finite differences (tests/fmnet.rs).
pub struct OrientedFmap {
    c: Mat<f64>,
    a: Mat<f64>,
    ops_x: Vec<Mat<f64>>,
    ops_y: Vec<Mat<f64>>,
    weight: f64,
    eps: f64,
    /// Conjugate-gradient iterations of the forward solve.
    pub iterations: usize,
}

/// See [`OrientedFmap`]. `ops_x`, `ops_y`: the shapes' operator pairs (k x k); weight > 0.
pub fn functional_map_oriented_diff(
    a: &Tensor<2>,
    b: &Tensor<2>,
    ops_x: &[Mat<f64>],
    ops_y: &[Mat<f64>],
    weight: f64,
) -> Result<OrientedFmap, FmNetError> {
    let (ah, bh) = (tensor_to_mat(a), tensor_to_mat(b));
    let plain = functional_map_host(ah.as_ref(), bh.as_ref(), None)?;
    let (c, iterations) = match OrientedSystem::new(ah.as_ref(), ops_x, ops_y, weight, plain.eps)? {
        None => (plain.c, 0),
        Some(sys) => sys.solve(&(&bh * ah.transpose()), plain.c, TRAINING_TOL)?,
    };
    Ok(OrientedFmap {
        c,
        a: ah,
        ops_x: ops_x.to_vec(),
        ops_y: ops_y.to_vec(),
        weight,
        eps: plain.eps,
        iterations,
    })
}

impl OrientedFmap {
    /// C* as a constant tensor on `device`.
    pub fn c(&self, device: &burn::tensor::Device) -> Tensor<2> {
        mat_to_tensor(self.c.as_ref(), device)
    }

    /// C* on the host.
    pub fn c_host(&self) -> &Mat<f64> {
        &self.c
    }

    /// The scalar whose gradient in `a` and `b` (the tracked features this map was solved from) is
    /// the gradient of the objective, given `grad_c = dL/dC` at C* (see [`OrientedFmap`]).
    pub fn pullback(
        &self,
        a: Tensor<2>,
        b: Tensor<2>,
        grad_c: &Mat<f64>,
    ) -> Result<Tensor<1>, FmNetError> {
        let k = self.c.nrows();
        let device = a.device();
        let sys = OrientedSystem::new(
            self.a.as_ref(),
            &self.ops_x,
            &self.ops_y,
            self.weight,
            self.eps,
        )?;
        // the plain layer when the term is off: L(X) = X S, N = 0
        let (lambda, n_c) = match &sys {
            Some(sys) => {
                let x0 = sys.precondition(grad_c);
                (
                    sys.solve(grad_c, x0, TRAINING_TOL)?.0,
                    sys.commutator_normal(&self.c),
                )
            }
            None => {
                let mut s = self.a.as_ref() * self.a.transpose();
                for i in 0..k {
                    s[(i, i)] += self.eps;
                }
                let inv = s
                    .llt(Side::Lower)
                    .map_err(|_| FmNetError::SingularFmap)?
                    .inverse();
                (grad_c * inv, Mat::zeros(k, k))
            }
        };
        // d eps / d tr(AA^T) = RIDGE / k, d w / d tr(AA^T) = weight / (k d)
        let d = self.ops_x.len().max(1) as f64;
        let trace_coef = RIDGE / k as f64 * frobenius_inner(&lambda, &self.c)
            + if sys.is_some() {
                self.weight / (k as f64 * d) * frobenius_inner(&lambda, &n_c)
            } else {
                0.0
            };
        let lam = mat_to_tensor(lambda.as_ref(), &device);
        let c_star = mat_to_tensor(self.c.as_ref(), &device);
        let rhs = b.matmul(a.clone().transpose());
        let lhs = c_star.matmul(a.clone()).matmul(a.clone().transpose());
        let first = ((rhs - lhs) * lam).sum();
        Ok(first - a.square().sum().mul_scalar(trace_coef))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Operators of `k x k`, skew (`M - M^T`) or not, from a fixed generator.
    fn random_system_parts(skew: bool) -> (Mat<f64>, Vec<Mat<f64>>, Vec<Mat<f64>>, Mat<f64>) {
        let (k, d, width) = (7, 3, 11);
        let mut seed = 1u64;
        let mut next = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let a = Mat::from_fn(k, width, |_, _| next());
        let mut op = || {
            let m = Mat::from_fn(k, k, |_, _| next());
            if skew {
                &m - m.transpose()
            } else {
                m
            }
        };
        let ox: Vec<Mat<f64>> = (0..d).map(|_| op()).collect();
        let oy: Vec<Mat<f64>> = (0..d).map(|_| op()).collect();
        let x = Mat::from_fn(k, k, |_, _| next());
        (a, ox, oy, x)
    }

    /// The stacked products give the term-by-term `N(X)`, for non-symmetric operators and for
    /// skew ones (the short form), and `L(X) = X S + w N(X)` in both forms.
    #[test]
    fn stacked_commutator_equals_the_term_by_term_sum() {
        for skew in [false, true] {
            let (a, ox, oy, x) = random_system_parts(skew);
            let sys = OrientedSystem::new(a.as_ref(), &ox, &oy, 2.0, 1e-9)
                .unwrap()
                .unwrap();
            assert_eq!(sys.is_skew(), skew);
            let (fast, direct) = (sys.commutator_normal(&x), sys.commutator_normal_direct(&x));
            let err = (&fast - &direct).norm_max() / direct.norm_max();
            assert!(err < 1e-13, "skew {skew}: {err}");
            let applied = &x * &sys.s + faer::Scale(sys.w) * &direct;
            let err = (&sys.apply(&x) - &applied).norm_max() / applied.norm_max();
            assert!(err < 1e-13, "skew {skew}: L(X) {err}");
        }
    }
}
