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
use crate::fmnet::tensor::{mat_to_tensor, tensor_to_mat};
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

/// Relative residual at which the inference solve stops: on FAUST 080 -> 090 with the shipped
/// model, 1e-7 gave the same vertex map as 1e-9 in 115 iterations instead of 162 (1e-6: 89
/// iterations, one vertex different), with f64 conjugate gradients; the mixed-precision solve
/// meets it in 128 f32 iterations, with the same map.
pub const INFERENCE_TOL: f64 = 1e-7;
/// Relative residual at which the training solves (forward and adjoint) stop: the gradient is f32,
/// so a tighter solve buys nothing.
pub const TRAINING_TOL: f64 = 1e-6;
/// `||D + D^T||_F <= SKEW_TOL ||D||_F` for every operator: the solve takes the skew form of its
/// operator. On closed meshes the operators are skew to rounding (1.6e-14 on FAUST, k = 120); one
/// hole makes them far from it.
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
/// Expanded, `N(X) = X P + Q X - sum_i (D^Y_i X D^X_i^T + D^Y_i^T X D^X_i)`: besides the two
/// Sylvester terms, cross terms `sum_j A_j X B_j` over 2 d stacked blocks, two products with an
/// inner dimension of 2 d k. On a closed surface every operator is skew (`D^T = -D`: the rotated
/// gradient is divergence-free, [`crate::spectral::orientation_operators`]), and the two halves
/// coincide: `N(X) = X P + Q X + 2 sum_i D^Y_i X D^X_i`, d blocks, about half the cost of an
/// iteration. The system checks for it and takes that short form when every operator is skew to
/// [`SKEW_TOL`]; otherwise (a surface with boundary: a cut or holey scan) the 2 d blocks. Both
/// forms run the same solver ([`Parts`], [`Rotated`], [`OrientedSystem::solve`]).
pub struct OrientedSystem<'o> {
    k: usize,
    ops_x: &'o [Mat<f64>],
    ops_y: &'o [Mat<f64>],
    /// `P = sum_i D^X_i D^X_i^T`.
    p: Mat<f64>,
    /// Every operator skew: `N` by the short form.
    skew: bool,
    parts: Parts<f64>,
    /// The operator in f32 and in the preconditioner's eigenbases, for the inner solves of
    /// [`Self::solve`].
    low: Rotated<f32>,
}

/// The two float types the solve runs in (f64 for residuals, f32 for the inner solves).
trait Real:
    faer::traits::RealField
    + Copy
    + std::ops::Mul<Output = Self>
    + std::ops::Add<Output = Self>
    + std::ops::AddAssign
    + std::ops::MulAssign
    + Into<f64>
    + Send
    + Sync
{
    fn of(x: f64) -> Self;
}
impl Real for f64 {
    fn of(x: f64) -> Self {
        x
    }
}
impl Real for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
}

/// What `L` and the preconditioner need, in one precision: `S + w P`, `Q`, the cross terms' blocks
/// stacked (`[A_1; ..; A_d]` and `[B_1; ..; B_d]`, d of them, with their weight: `L(X) = X (S + w P)
/// + w Q X + cross sum_j A_j X B_j`; see [`cross_blocks`]), the eigenvectors U (of `w Q`) and V (of
/// `S + w P`), and `1 / (su_i + sv_j)`.
struct Parts<T> {
    k: usize,
    /// Cross-term blocks.
    d: usize,
    w: T,
    /// `2 w` in the short (skew) form, `-w` in the general one.
    cross: T,
    right: Mat<T>,
    q: Mat<T>,
    dy_col: Mat<T>,
    dx_col: Mat<T>,
    u: Mat<T>,
    v: Mat<T>,
    inv_den: Mat<T>,
}

/// The buffers of the operator and of the preconditioner, so that an iteration allocates nothing
/// (allocations of a megabyte each call cost a quarter of an iteration in page faults).
struct ApplyBuffers<T> {
    /// `[D^Y_1 X; ..; D^Y_d X]` and the same blocks side by side.
    dyx: Mat<T>,
    dyx_row: Mat<T>,
    /// The second thread's share of the cross terms.
    out_b: Mat<T>,
}
struct PreconditionBuffers<T> {
    t1: Mat<T>,
    t2: Mat<T>,
}

/// `out = alpha * a * b (+ out when accumulating)`, on one thread: at these sizes (k = 120,
/// inner dimension up to d k = 960) faer's two-thread products and an explicit split of each
/// product's output over two threads were no faster than one thread on the 2-core machine (a solve
/// of 115 iterations: 180-225 ms and 184-193 ms against 162-180 ms); the operator's terms are split
/// between two threads instead ([`Parts::apply_into`]).
fn gemm<T: Real>(
    out: faer::MatMut<'_, T>,
    accumulate: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    alpha: T,
) {
    let accum = if accumulate {
        faer::Accum::Add
    } else {
        faer::Accum::Replace
    };
    faer::linalg::matmul::matmul(out, accum, a, b, alpha, faer::Par::Seq);
}

/// `out (+)= alpha sum_{i in blocks} D^Y_i X D^X_i` for stacked operators
/// `ops = ([D^Y_1; ..; D^Y_d], [D^X_1; ..; D^X_d])`, with `dyx` (blocks x k rows) and `dyx_row`
/// (blocks x k columns) as scratch: two products with an inner dimension of (blocks) k. `out` is
/// added to when `accumulate`, replaced otherwise.
fn cross_part<T: Real>(
    (dy_col, dx_col): (MatRef<'_, T>, MatRef<'_, T>),
    blocks: std::ops::Range<usize>,
    x: MatRef<'_, T>,
    (mut dyx, mut dyx_row): (faer::MatMut<'_, T>, faer::MatMut<'_, T>),
    (out, accumulate): (faer::MatMut<'_, T>, bool),
    alpha: T,
) {
    let k = x.nrows();
    let (b0, nb) = (blocks.start, blocks.len());
    if nb == 0 {
        return;
    }
    let dy = dy_col.subrows(b0 * k, nb * k);
    gemm(dyx.as_mut(), false, dy, x, T::of(1.0)); // block i: D^Y_i X
    for b in 0..nb {
        dyx_row
            .as_mut()
            .subcols_mut(b * k, k)
            .copy_from(dyx.as_ref().subrows(b * k, k));
    }
    let dx = dx_col.subrows(b0 * k, nb * k);
    gemm(out, accumulate, dyx_row.as_ref(), dx, alpha);
}

/// `out = first + alpha sum_i D^Y_i X D^X_i`, where `first` writes the operator's other terms into
/// `out` (every element).
///
/// TWO THREADS (a decision): the terms in two shares of about equal cost, `first` with the first
/// half of the cross terms, and the second half of the cross terms, the shares under `rayon::join`
/// and added in that order: the same values on one thread or two. Where no second thread is free,
/// `join` runs both shares on this one. On FAUST (k = 120, 8 operators, f32) this took the
/// inference solve from 113 ms to 94 ms (medians of 12) before the inner solves were rotated
/// ([`Rotated`]), less than half the products' share: the second thread is woken for each of the
/// 128 iterations.
fn cross_terms_on_two_threads<T: Real>(
    ops: (MatRef<'_, T>, MatRef<'_, T>),
    x: MatRef<'_, T>,
    mut out: faer::MatMut<'_, T>,
    buf: &mut ApplyBuffers<T>,
    alpha: T,
    first: impl FnOnce(faer::MatMut<'_, T>) + Send,
) {
    let k = x.nrows();
    let d = ops.0.nrows() / k.max(1);
    let h = d / 2;
    let (dyx_a, dyx_b) = buf.dyx.as_mut().split_at_row_mut(h * k);
    let (row_a, row_b) = buf.dyx_row.as_mut().split_at_col_mut(h * k);
    let out_b = buf.out_b.as_mut();
    rayon::join(
        || {
            let mut out = out.as_mut();
            first(out.as_mut());
            cross_part(ops, 0..h, x, (dyx_a, row_a), (out, true), alpha);
        },
        || cross_part(ops, h..d, x, (dyx_b, row_b), (out_b, false), alpha),
    );
    for j in 0..k {
        let share = buf.out_b.col_as_slice(j);
        for (o, &b) in out.as_mut().col_mut(j).iter_mut().zip(share) {
            *o += b;
        }
    }
}

/// Buffers for [`cross_terms_on_two_threads`] with `d` operators of size k.
fn apply_buffers<T: Real>(k: usize, d: usize) -> ApplyBuffers<T> {
    ApplyBuffers {
        dyx: Mat::zeros(d * k, k),
        dyx_row: Mat::zeros(k, d * k),
        out_b: Mat::zeros(k, k),
    }
}

/// `L` in the preconditioner's eigenbases, for the f32 inner solves of
/// [`OrientedSystem::solve`]: with `X = U Y V^T`,
/// `U^T L(X) V = (su_i + sv_j) Y_ij + cross sum_j (U^T A_j U) Y (V^T B_j V)`,
/// and the preconditioner is `G -> G_ij / (su_i + sv_j)`.
///
/// ROTATED INNER SOLVES (a decision): U and V are orthogonal, so the change of variables keeps the
/// Frobenius inner product, and conjugate gradients take the same steps (in exact arithmetic) as on
/// `L` with its Sylvester preconditioner; but the Sylvester part of `L` and the whole
/// preconditioner become element-wise, leaving 16 of the 22 k x k products of an iteration (the
/// cross terms, split over two threads). The rotations cost four products per refinement step; the
/// residual of every step is still taken in f64 on `L` itself.
struct Rotated<T> {
    k: usize,
    /// The cross terms' weight ([`Parts::cross`]).
    alpha: T,
    /// `su_i + sv_j` (the eigenvalues as computed) and the preconditioner's `1 / (su_i + sv_j)`.
    den: Mat<T>,
    inv_den: Mat<T>,
    /// `[U^T A_1 U; ..]` and `[V^T B_1 V; ..]`.
    dy_col: Mat<T>,
    dx_col: Mat<T>,
}

impl<T: Real> Rotated<T> {
    /// `out = U^T L(U Y V^T) V`.
    fn apply_into(&self, y: MatRef<'_, T>, out: faer::MatMut<'_, T>, buf: &mut ApplyBuffers<T>) {
        let ops = (self.dy_col.as_ref(), self.dx_col.as_ref());
        cross_terms_on_two_threads(ops, y, out, buf, self.alpha, |mut out| {
            for j in 0..self.k {
                let (col, den) = (y.col(j), self.den.col_as_slice(j));
                for ((o, &v), &d) in out.as_mut().col_mut(j).iter_mut().zip(col.iter()).zip(den) {
                    *o = d * v;
                }
            }
        });
    }

    /// `out = G / (su_i + sv_j)`, element-wise.
    fn precondition_into(&self, g: MatRef<'_, T>, mut out: faer::MatMut<'_, T>) {
        for j in 0..self.k {
            let (col, inv) = (g.col(j), self.inv_den.col_as_slice(j));
            for ((o, &v), &d) in out.as_mut().col_mut(j).iter_mut().zip(col.iter()).zip(inv) {
                *o = d * v;
            }
        }
    }
}

/// `<U, V>_F = sum_ij U_ij V_ij` (accumulated in f64), the inner product in which the solve's
/// operator is self-adjoint.
fn inner<T: Real>(u: &Mat<T>, v: &Mat<T>) -> f64 {
    (0..u.ncols())
        .map(|j| {
            u.col_as_slice(j)
                .iter()
                .zip(v.col_as_slice(j))
                .map(|(&a, &b)| Into::<f64>::into(a) * Into::<f64>::into(b))
                .sum::<f64>()
        })
        .sum()
}

/// `y = x + beta y` (`xpby`) or `y += alpha x` (`axpy`), in place.
fn xpby<T: Real>(y: &mut Mat<T>, x: &Mat<T>, beta: T) {
    for j in 0..y.ncols() {
        for (yi, &xi) in y.col_as_slice_mut(j).iter_mut().zip(x.col_as_slice(j)) {
            *yi = xi + beta * *yi;
        }
    }
}
fn axpy<T: Real>(y: &mut Mat<T>, alpha: T, x: &Mat<T>) {
    for j in 0..y.ncols() {
        for (yi, &xi) in y.col_as_slice_mut(j).iter_mut().zip(x.col_as_slice(j)) {
            *yi += alpha * xi;
        }
    }
}

impl<T: Real> Parts<T> {
    fn apply_buffers(&self) -> ApplyBuffers<T> {
        apply_buffers(self.k, self.d)
    }

    fn precondition_buffers(&self) -> PreconditionBuffers<T> {
        PreconditionBuffers {
            t1: Mat::zeros(self.k, self.k),
            t2: Mat::zeros(self.k, self.k),
        }
    }

    /// `out (+)= alpha sum_j A_j X B_j`.
    fn cross_into(
        &self,
        x: MatRef<'_, T>,
        out: faer::MatMut<'_, T>,
        accumulate: bool,
        alpha: T,
        buf: &mut ApplyBuffers<T>,
    ) {
        let scratch = (buf.dyx.as_mut(), buf.dyx_row.as_mut());
        let ops = (self.dy_col.as_ref(), self.dx_col.as_ref());
        cross_part(ops, 0..self.d, x, scratch, (out, accumulate), alpha);
    }

    /// `out = L(X) = X (S + w P) + w Q X + cross sum_j A_j X B_j`.
    fn apply_into(&self, x: MatRef<'_, T>, out: faer::MatMut<'_, T>, buf: &mut ApplyBuffers<T>) {
        let ops = (self.dy_col.as_ref(), self.dx_col.as_ref());
        cross_terms_on_two_threads(ops, x, out, buf, self.cross, |mut out| {
            gemm(out.as_mut(), false, x, self.right.as_ref(), T::of(1.0));
            gemm(out.as_mut(), true, self.q.as_ref(), x, self.w);
        });
    }

    /// The preconditioner `G -> U ((U^T G V) / (su_i + sv_j)) V^T`, into `out`.
    fn precondition_into(
        &self,
        g: MatRef<'_, T>,
        out: faer::MatMut<'_, T>,
        buf: &mut PreconditionBuffers<T>,
    ) {
        let one = T::of(1.0);
        gemm(buf.t1.as_mut(), false, self.u.transpose(), g, one);
        gemm(
            buf.t2.as_mut(),
            false,
            buf.t1.as_ref(),
            self.v.as_ref(),
            one,
        );
        for j in 0..self.k {
            for (h, &d) in buf
                .t2
                .col_as_slice_mut(j)
                .iter_mut()
                .zip(self.inv_den.col_as_slice(j))
            {
                *h *= d;
            }
        }
        gemm(
            buf.t1.as_mut(),
            false,
            self.u.as_ref(),
            buf.t2.as_ref(),
            one,
        );
        gemm(out, false, buf.t1.as_ref(), self.v.transpose(), one);
    }
}

/// Preconditioned conjugate gradients on `apply(X) = rhs` from `x`, until the (recurrence)
/// residual is at most `tol ||rhs||` or `max_iterations`. Returns the iterations and the last
/// relative residual.
fn pcg<T: Real>(
    mut apply: impl FnMut(MatRef<'_, T>, faer::MatMut<'_, T>),
    mut precondition: impl FnMut(MatRef<'_, T>, faer::MatMut<'_, T>),
    rhs: &Mat<T>,
    x: &mut Mat<T>,
    tol: f64,
    max_iterations: usize,
) -> (usize, f64) {
    let k = rhs.nrows();
    let rhs_norm = inner(rhs, rhs).sqrt();
    let mut q = Mat::zeros(k, k);
    apply(x.as_ref(), q.as_mut());
    let mut r = rhs.clone();
    axpy(&mut r, T::of(-1.0), &q);
    let mut z = Mat::zeros(k, k);
    precondition(r.as_ref(), z.as_mut());
    let mut p = z.clone();
    let mut rz = inner(&r, &z);
    for it in 0..max_iterations {
        let rel = inner(&r, &r).sqrt() / rhs_norm;
        if rel <= tol {
            return (it, rel);
        }
        apply(p.as_ref(), q.as_mut());
        let pq = inner(&p, &q);
        if !(pq > 0.0) {
            return (it, rel);
        }
        let alpha = rz / pq;
        axpy(x, T::of(alpha), &p);
        axpy(&mut r, T::of(-alpha), &q);
        precondition(r.as_ref(), z.as_mut());
        let rz_next = inner(&r, &z);
        xpby(&mut p, &z, T::of(rz_next / rz));
        rz = rz_next;
    }
    (max_iterations, inner(&r, &r).sqrt() / rhs_norm)
}

/// Relative residual each f32 inner solve of [`OrientedSystem::solve`] aims at. On FAUST 080 -> 090
/// and 085 -> 095 (k = 120, weight 100), two refinement steps of about 60 inner iterations each
/// reached the f64 tolerance 1e-7 (C within 2e-6 of a 1e-10 solve, against 8e-6 for the f64 solve
/// at 1e-7, the same maps); 1e-4 and tighter took more iterations in all.
const INNER_TOL: f64 = 3e-4;

/// The cross terms of `w N(X)` as stacked blocks `(A_j, B_j)` and their weight (see
/// [`OrientedSystem`]): the short form `2 w sum_i D^Y_i X D^X_i` when every operator is skew, else
/// `-w sum_i (D^Y_i X D^X_i^T + D^Y_i^T X D^X_i)`.
fn cross_blocks(
    ops_x: &[Mat<f64>],
    ops_y: &[Mat<f64>],
    skew: bool,
    w: f64,
) -> (Vec<Mat<f64>>, Vec<Mat<f64>>, f64) {
    if skew {
        return (ops_y.to_vec(), ops_x.to_vec(), 2.0 * w);
    }
    let t = |m: &Mat<f64>| m.transpose().to_owned();
    let ys = ops_y.iter().cloned().chain(ops_y.iter().map(t)).collect();
    let xs = ops_x.iter().map(t).chain(ops_x.iter().cloned()).collect();
    (ys, xs, -w)
}

fn to_f32(m: &Mat<f64>) -> Mat<f32> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] as f32)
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
        let (mut p, mut q) = (Mat::<f64>::zeros(k, k), Mat::<f64>::zeros(k, k));
        for (dx, dy) in ops_x.iter().zip(ops_y) {
            p += dx * dx.transpose();
            q += dy.transpose() * dy;
        }
        right += faer::Scale(w) * &p;
        let left = faer::Scale(w) * &q;
        let eig = |m: &Mat<f64>| -> Result<(Mat<f64>, Vec<f64>), FmNetError> {
            let sym = Mat::from_fn(k, k, |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
            let e = sym
                .self_adjoint_eigen(Side::Lower)
                .map_err(|_| FmNetError::SingularFmap)?;
            Ok((e.U().to_owned(), (0..k).map(|i| e.S()[i]).collect()))
        };
        let ((v, sv), (u, su)) = (eig(&right)?, eig(&left)?);
        let skew = ops_x
            .iter()
            .chain(ops_y)
            .all(|o| (o + o.transpose()).norm_l2() <= SKEW_TOL * o.norm_l2());
        let (blocks_y, blocks_x, cross) = cross_blocks(ops_x, ops_y, skew, w);
        let d = blocks_x.len();
        // both sides are positive (semi-)definite and S > 0: the sum is positive
        let inv_den = Mat::from_fn(k, k, |i, j| {
            1.0 / (su[i].max(0.0) + sv[j]).max(f64::MIN_POSITIVE)
        });
        // the inner solves' system, before `u`, `v` and `inv_den` move into parts
        let stack = |blocks: &[Mat<f64>], b: Option<&Mat<f64>>| {
            let r: Vec<Mat<f64>> = match b {
                Some(b) => blocks.iter().map(|o| b.transpose() * o * b).collect(),
                None => blocks.to_vec(),
            };
            Mat::<f64>::from_fn(d * k, k, |i, j| r[i / k][(i % k, j)])
        };
        let low = Rotated {
            k,
            alpha: cross as f32,
            den: Mat::from_fn(k, k, |i, j| (su[i] + sv[j]) as f32),
            inv_den: Mat::from_fn(k, k, |i, j| inv_den[(i, j)] as f32),
            dy_col: to_f32(&stack(&blocks_y, Some(&u))),
            dx_col: to_f32(&stack(&blocks_x, Some(&v))),
        };
        let parts = Parts {
            k,
            d,
            w,
            cross,
            right,
            q,
            dy_col: stack(&blocks_y, None),
            dx_col: stack(&blocks_x, None),
            u,
            v,
            inv_den,
        };
        Ok(Some(Self {
            k,
            ops_x,
            ops_y,
            p,
            skew,
            low,
            parts,
        }))
    }

    /// Whether every operator is skew, so that `N` takes the short form.
    pub fn is_skew(&self) -> bool {
        self.skew
    }

    /// `N(X)`, the cross terms without their weight: `X P + Q X + (cross / w) sum_j A_j X B_j`.
    pub fn commutator_normal(&self, x: &Mat<f64>) -> Mat<f64> {
        let mut out = x * &self.p + &self.parts.q * x;
        let mut buf = self.parts.apply_buffers();
        let alpha = if self.skew { 2.0 } else { -1.0 };
        self.parts
            .cross_into(x.as_ref(), out.as_mut(), true, alpha, &mut buf);
        out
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
        self.apply_into(x.as_ref(), out.as_mut(), &mut self.parts.apply_buffers());
        out
    }

    /// `out = L(X)`, without allocating.
    fn apply_into(
        &self,
        x: MatRef<'_, f64>,
        out: faer::MatMut<'_, f64>,
        buf: &mut ApplyBuffers<f64>,
    ) {
        self.parts.apply_into(x, out, buf);
    }

    fn precondition(&self, g: &Mat<f64>) -> Mat<f64> {
        let mut out = Mat::zeros(self.k, self.k);
        let mut buf = self.parts.precondition_buffers();
        self.parts
            .precondition_into(g.as_ref(), out.as_mut(), &mut buf);
        out
    }

    /// Solves `L(X) = rhs` from `x0` to a relative residual `tol`. Returns X and the conjugate-
    /// gradient iterations.
    ///
    /// MIXED PRECISION (a decision): iterative refinement — the residual
    /// `rhs - L(X)` in f64, the correction by preconditioned conjugate gradients in f32 to
    /// [`INNER_TOL`] (products in f32 run at about twice the rate of f64 ones here), until the f64
    /// residual meets `tol`. The f32 rounding limits each correction, not the answer, which is
    /// checked in f64. A refinement step that does not cut the residual tenfold hands over to
    /// conjugate gradients in f64 from where it is. The general form (operators of a surface with
    /// boundary) once ran f64 conjugate gradients throughout; this is faster with the same map
    /// (docs/RESULTS.md "Partial sources in the service").
    pub fn solve(
        &self,
        rhs: &Mat<f64>,
        x0: Mat<f64>,
        tol: f64,
    ) -> Result<(Mat<f64>, usize), FmNetError> {
        // on a thread of rayon's pool, so that each iteration's `join` is a local one (from
        // outside the pool every `join` is queued for the pool and waited for: a request's solve
        // on the service's blocking threads then waits behind other requests' work 128 times)
        if rayon::current_thread_index().is_none() {
            return rayon::scope(|_| self.solve_in_pool(rhs, x0, tol));
        }
        self.solve_in_pool(rhs, x0, tol)
    }

    /// [`Self::solve`] on the current thread.
    fn solve_in_pool(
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
        const MAX_ITERATIONS: usize = 1000;
        let mut x = x0;
        let mut iterations = 0;
        let mut buf = self.parts.apply_buffers();
        {
            let low = &self.low;
            let mut buf32 = apply_buffers::<f32>(k, self.parts.d);
            let (u, v) = (self.parts.u.as_ref(), self.parts.v.as_ref());
            let mut lx = Mat::zeros(k, k);
            let mut last = f64::INFINITY;
            let mut before: Option<Mat<f64>> = None;
            while iterations < MAX_ITERATIONS {
                self.apply_into(x.as_ref(), lx.as_mut(), &mut buf);
                let r = rhs - &lx;
                let r_norm = r.norm_l2();
                if r_norm <= tol * rhs_norm {
                    return Ok((x, iterations));
                }
                if !(r_norm < 0.1 * last) {
                    // not converging in f32: f64 from here, from the better of the last two
                    if !(r_norm <= last) {
                        if let Some(b) = before.take() {
                            x = b;
                        }
                    }
                    break;
                }
                last = r_norm;
                // the residual rotated (U^T r V) and scaled to unit norm, so that f32 sees the
                // same range every step
                let rt = u.transpose() * &r * v;
                let r32 = Mat::<f32>::from_fn(k, k, |i, j| (rt[(i, j)] / r_norm) as f32);
                let mut dy = Mat::<f32>::zeros(k, k);
                let (its, _) = pcg(
                    |y, out| low.apply_into(y, out, &mut buf32),
                    |g, out| low.precondition_into(g, out),
                    &r32,
                    &mut dy,
                    INNER_TOL,
                    MAX_ITERATIONS - iterations,
                );
                iterations += its.max(1);
                before = Some(x.clone());
                let dx = u * Mat::<f64>::from_fn(k, k, |i, j| dy[(i, j)] as f64) * v.transpose();
                x += faer::Scale(r_norm) * &dx;
            }
        }
        let mut pbuf = self.parts.precondition_buffers();
        let (its, rel) = pcg(
            |v, out| self.apply_into(v, out, &mut buf),
            |g, out| self.parts.precondition_into(g, out, &mut pbuf),
            rhs,
            &mut x,
            tol,
            MAX_ITERATIONS.saturating_sub(iterations),
        );
        iterations += its;
        if rel <= tol || rel <= (1e3 * tol).max(1e-6) {
            Ok((x, iterations))
        } else {
            Err(FmNetError::Config(format!(
                "the orientation-aware functional map did not converge (relative residual {rel:.1e})"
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
        let trace_coef = RIDGE / k as f64 * inner(&lambda, &self.c)
            + if sys.is_some() {
                self.weight / (k as f64 * d) * inner(&lambda, &n_c)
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
    #[allow(clippy::type_complexity, reason = "a test fixture's four parts")]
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

    /// The solve (mixed precision, in the skew form and the general one) against a dense direct solve of `L` assembled column by column from unit matrices.
    #[test]
    fn solve_matches_a_dense_direct_solve() {
        use faer::linalg::solvers::Solve;
        for skew in [false, true] {
            let (a, ox, oy, rhs) = random_system_parts(skew);
            let k = a.nrows();
            let sys = OrientedSystem::new(a.as_ref(), &ox, &oy, 3.0, 1e-6)
                .unwrap()
                .unwrap();
            let dense = Mat::<f64>::from_fn(k * k, k * k, |row, col| {
                let unit = Mat::<f64>::from_fn(k, k, |i, j| (i + j * k == col) as u8 as f64);
                sys.apply(&unit)[(row % k, row / k)]
            });
            let b = Mat::<f64>::from_fn(k * k, 1, |row, _| rhs[(row % k, row / k)]);
            let want = dense.partial_piv_lu().solve(&b);
            // 1e-17 is below what rounding lets the residual reach (about 2e-16 here): the
            // refinement stalls and hands over to f64, which stops at its floor with the answer
            // still right
            for tol in [1e-12, 1e-17] {
                let (x, iterations) = sys.solve(&rhs, Mat::zeros(k, k), tol).unwrap();
                assert!(iterations > 0);
                let got = Mat::<f64>::from_fn(k * k, 1, |row, _| x[(row % k, row / k)]);
                let err = (&got - &want).norm_l2() / want.norm_l2();
                assert!(err < 1e-9, "skew {skew}, tol {tol}: {err}");
            }
        }
    }

    /// The inner solves' system is the operator and the preconditioner seen in the preconditioner's
    /// eigenbases: `U^T L(U Y V^T) V` and `U^T P(U G V^T) V`, to f32 rounding. (A wrong rotation
    /// would not fail the solve, which would hand over to f64 and still converge, only slowly.)
    #[test]
    fn rotated_inner_system_is_the_operator_in_the_preconditioners_eigenbases() {
        for skew in [true, false] {
            rotated_inner_system_in(skew);
        }
    }

    fn rotated_inner_system_in(skew: bool) {
        let (a, ox, oy, _) = random_system_parts(skew);
        let k = a.nrows();
        let sys = OrientedSystem::new(a.as_ref(), &ox, &oy, 3.0, 1e-6)
            .unwrap()
            .unwrap();
        assert_eq!(sys.is_skew(), skew);
        let low = &sys.low;
        let (u, v) = (&sys.parts.u, &sys.parts.v);
        let y = Mat::<f64>::from_fn(k, k, |i, j| ((i * 7 + j * 3) % 5) as f64 - 2.0);
        let y32 = Mat::<f32>::from_fn(k, k, |i, j| y[(i, j)] as f32);
        let rel = |got: &Mat<f32>, want: &Mat<f64>| {
            let got = Mat::<f64>::from_fn(k, k, |i, j| got[(i, j)] as f64);
            (&got - want).norm_l2() / want.norm_l2()
        };
        let want = u.transpose() * sys.apply(&(u * &y * v.transpose())) * v;
        let mut got = Mat::<f32>::zeros(k, k);
        low.apply_into(
            y32.as_ref(),
            got.as_mut(),
            &mut apply_buffers(k, sys.parts.d),
        );
        assert!(
            rel(&got, &want) < 1e-5,
            "skew {skew}: operator: {}",
            rel(&got, &want)
        );
        let want = u.transpose() * sys.precondition(&(u * &y * v.transpose())) * v;
        low.precondition_into(y32.as_ref(), got.as_mut());
        assert!(
            rel(&got, &want) < 1e-5,
            "skew {skew}: preconditioner: {}",
            rel(&got, &want)
        );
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
            // S = A A^T + eps I and w = weight tr(A A^T) / (k d)
            let (k, d) = (a.nrows(), ox.len());
            let mut s = &a * a.transpose();
            let w = 2.0 * (0..k).map(|i| s[(i, i)]).sum::<f64>() / (k * d) as f64;
            for i in 0..k {
                s[(i, i)] += 1e-9;
            }
            let applied = &x * &s + faer::Scale(w) * &direct;
            let err = (&sys.apply(&x) - &applied).norm_max() / applied.norm_max();
            assert!(err < 1e-13, "skew {skew}: L(X) {err}");
        }
    }
}
