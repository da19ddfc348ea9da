//! The k smallest generalised eigenpairs W phi = lambda M phi of a Laplacian (W sparse positive
//! semi-definite, M diagonal positive), by shift-invert thick-restart Lanczos (METHOD.md section 2).
//!
//! With A = W - sigma M (sigma < 0, so A is positive definite) and B = M^{1/2} A^{-1} M^{1/2}, the
//! problem becomes the standard symmetric one B y = nu y with nu = 1 / (lambda - sigma) and
//! phi = M^{-1/2} y. The largest nu are the smallest lambda, found here by a block thick-restart
//! Lanczos iteration (`block_thick_restart_lanczos`, mathematically equivalent to block
//! Krylov-Schur for symmetric problems), [`EigenOptions::block`] vectors a step. Each application of B
//! is one pair of triangular solves with a simplicial sparse Cholesky factor of A. faer's own
//! `partial_self_adjoint_eigen` was used first and replaced: its reorthogonalisation loop never
//! terminated on a rigidly moved torus.
//!
//! Known traps of shift-invert Krylov solvers (ECOSYSTEM.md, measured on faer's) and how they are
//! handled here:
//! - with the default subspace (2 x nev) it can return a duplicated eigenpair and drop one: the
//!   subspace is `max_dim_factor` x nev (default 2.0), extra pairs are requested, and every result is
//!   checked for duplicates (M-inner products), M-orthonormality and residuals; on failure it retries
//!   with a bigger subspace, more restarts, another start vector and another shift
//!   ([`eigenbasis_attempts`] records each run).
//! - a shift very close to zero (scipy's -1e-8) leaves residuals ~1e-3: the default shift is -0.01,
//!   given for a unit-area shape and scaled by 1/area, so results do not depend on the shape's scale.
//!
//! The exact null space (one constant vector per connected component, W 1_c = 0) is put in by hand and
//! deflated from the Krylov iteration: a single-vector Krylov method cannot resolve an exactly
//! repeated eigenvalue reliably, and several components give exactly repeated zeros.

use super::SpectralError;
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::linalg::matmul::matmul;
use faer::matrix_free::LinOp;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::{SparseColMat, Triplet};
use faer::{Accum, Conj, Mat, MatMut, MatRef, Par, Side};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Options of the shift-invert eigensolver.
#[derive(Clone, Debug, PartialEq)]
pub struct EigenOptions {
    /// Number of eigenpairs returned (the smallest).
    pub k: usize,
    /// Extra pairs computed and discarded: the last Ritz pairs of a Krylov run converge last and
    /// sit next to the cut, so a margin makes the k kept ones reliable.
    pub extra: usize,
    /// Shift on a unit-area shape (scaled by 1/area for the actual shape); must be negative.
    pub sigma: f64,
    /// Krylov subspace size as a multiple of the number of computed pairs. 2.0 measured fastest on
    /// FAUST (0.52-0.57 s vs 0.67 s at 2.5, k = 150, release, 2 threads); results are checked (residual,
    /// M-orthonormality, which catches duplicated pairs) and retried with a larger subspace on failure.
    pub max_dim_factor: f64,
    /// Residual tolerance of the Ritz pairs of B, relative to B's largest eigenvalue 1/|sigma|
    /// (an absolute tolerance would be unreachable or meaningless depending on the shape's scale).
    pub tol: f64,
    /// Thick restarts per attempt (one sweep of the subspace usually suffices at k = 150).
    pub max_restarts: usize,
    /// Run the solves and products with rayon (`Par::rayon(0)`, all cores) instead of sequentially.
    pub parallel: bool,
    /// Vectors per Lanczos step (`block_thick_restart_lanczos`), at least 1.
    pub block: usize,
}

impl Default for EigenOptions {
    fn default() -> Self {
        EigenOptions {
            k: 150,
            extra: 10,
            sigma: -0.01,
            max_dim_factor: 2.0,
            tol: 1e-15,
            max_restarts: 60,
            parallel: false,
            block: LANCZOS_BLOCK,
        }
    }
}

/// k eigenpairs: `values` ascending, `vectors` n x k with Phi^T M Phi = I.
#[derive(Clone, Debug)]
pub struct Eigenbasis {
    pub values: Vec<f64>,
    pub vectors: Mat<f64>,
}

/// y = W x for a sparse W and dense x (n x m), the columns in parallel (each one is computed in
/// the same order as sequentially, so the result does not depend on the thread count).
pub(crate) fn sparse_times_dense(w: &SparseColMat<usize, f64>, x: MatRef<'_, f64>) -> Mat<f64> {
    use rayon::prelude::*;
    let n = w.nrows();
    let col_ptr = w.symbolic().col_ptr();
    let row_idx = w.symbolic().row_idx();
    let val = w.val();
    let mut y = Mat::<f64>::zeros(n, x.ncols());
    y.par_col_iter_mut().enumerate().for_each(|(c, mut yc)| {
        for j in 0..w.ncols() {
            let xj = x[(j, c)];
            if xj == 0.0 {
                continue;
            }
            for p in col_ptr[j]..col_ptr[j + 1] {
                yc[row_idx[p]] += val[p] * xj;
            }
        }
    });
    y
}

/// Largest relative residual max_i ||W phi_i - lambda_i M phi_i|| / ||M phi_i|| / max(1, lambda_i).
pub fn residual_max(stiffness: &SparseColMat<usize, f64>, mass: &[f64], basis: &Eigenbasis) -> f64 {
    let wx = sparse_times_dense(stiffness, basis.vectors.as_ref());
    let mut worst = 0.0f64;
    for (c, &lam) in basis.values.iter().enumerate() {
        let (mut r2, mut m2) = (0.0, 0.0);
        for i in 0..mass.len() {
            let mx = mass[i] * basis.vectors[(i, c)];
            let r = wx[(i, c)] - lam * mx;
            r2 += r * r;
            m2 += mx * mx;
        }
        let rel = r2.sqrt() / m2.sqrt().max(f64::MIN_POSITIVE) / lam.abs().max(1.0);
        worst = worst.max(if rel.is_finite() { rel } else { f64::INFINITY });
    }
    worst
}

/// max |Phi^T M Phi - I| over all entries.
pub fn orthonormality_max(mass: &[f64], basis: &Eigenbasis) -> f64 {
    let g = mass_gram(mass, basis.vectors.as_ref());
    let mut worst = 0.0f64;
    for i in 0..g.nrows() {
        for j in 0..g.ncols() {
            let target = if i == j { 1.0 } else { 0.0 };
            worst = worst.max((g[(i, j)] - target).abs());
        }
    }
    worst
}

/// G = X^T M X.
fn mass_gram(mass: &[f64], x: MatRef<'_, f64>) -> Mat<f64> {
    let mut mx = x.to_owned();
    for j in 0..mx.ncols() {
        for i in 0..mx.nrows() {
            mx[(i, j)] *= mass[i];
        }
    }
    x.transpose() * &mx
}

/// Connected components of the vertex graph of a sparse matrix (vertices joined by a nonzero).
pub(crate) fn components(w: &SparseColMat<usize, f64>) -> Vec<usize> {
    let n = w.nrows();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    let col_ptr = w.symbolic().col_ptr();
    let row_idx = w.symbolic().row_idx();
    let val = w.val();
    for j in 0..n {
        for p in col_ptr[j]..col_ptr[j + 1] {
            if val[p] != 0.0 {
                let (a, b) = (find(&mut parent, row_idx[p]), find(&mut parent, j));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
    }
    let mut label = vec![usize::MAX; n];
    let mut next = 0;
    let mut out = vec![0; n];
    for v in 0..n {
        let r = find(&mut parent, v);
        if label[r] == usize::MAX {
            label[r] = next;
            next += 1;
        }
        out[v] = label[r];
    }
    out
}

/// The shift-inverted operator B = P M^{1/2} (W - sigma M)^{-1} M^{1/2} P, with P the projector onto
/// the complement of the (Euclidean-orthonormal) null directions `null`.
struct ShiftInvert<'a> {
    symbolic: &'a SymbolicCholesky<usize>,
    l_values: &'a [f64],
    sqrt_m: &'a [f64],
    null: &'a Mat<f64>,
}

impl std::fmt::Debug for ShiftInvert<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ShiftInvert(n = {})", self.sqrt_m.len())
    }
}

impl ShiftInvert<'_> {
    fn project(&self, mut x: MatMut<'_, f64>) {
        for c in 0..self.null.ncols() {
            let z = self.null.col(c);
            for j in 0..x.ncols() {
                let mut d = 0.0;
                for i in 0..x.nrows() {
                    d += z[i] * x[(i, j)];
                }
                for i in 0..x.nrows() {
                    x[(i, j)] -= d * z[i];
                }
            }
        }
    }
}

impl LinOp<f64> for ShiftInvert<'_> {
    fn apply_scratch(&self, rhs_ncols: usize, par: Par) -> StackReq {
        self.symbolic.solve_in_place_scratch::<f64>(rhs_ncols, par)
    }
    fn nrows(&self) -> usize {
        self.sqrt_m.len()
    }
    fn ncols(&self) -> usize {
        self.sqrt_m.len()
    }
    fn apply(
        &self,
        mut out: MatMut<'_, f64>,
        rhs: MatRef<'_, f64>,
        par: Par,
        stack: &mut MemStack,
    ) {
        for j in 0..rhs.ncols() {
            for i in 0..rhs.nrows() {
                out[(i, j)] = self.sqrt_m[i] * rhs[(i, j)];
            }
        }
        LltRef::new(self.symbolic, self.l_values).solve_in_place_with_conj(
            Conj::No,
            out.rb_mut(),
            par,
            stack,
        );
        for j in 0..rhs.ncols() {
            for i in 0..rhs.nrows() {
                out[(i, j)] *= self.sqrt_m[i];
            }
        }
        self.project(out);
    }
    fn conj_apply(
        &self,
        out: MatMut<'_, f64>,
        rhs: MatRef<'_, f64>,
        par: Par,
        stack: &mut MemStack,
    ) {
        self.apply(out, rhs, par, stack)
    }
}

/// Below this many degrees of freedom (or when the Krylov subspace would not be smaller than the
/// problem) the eigenproblem is solved densely.
const DENSE_LIMIT: usize = 400;

/// [`EigenOptions::block`]'s default (docs/RESULTS.md "The eigensolver in blocks").
pub const LANCZOS_BLOCK: usize = 4;

/// Largest accepted relative residual ([`residual_max`]) of a returned eigenbasis.
pub const RESIDUAL_TOL: f64 = 1e-8;

/// One run of the eigensolver: its settings and how it ended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EigenAttempt {
    /// Krylov subspace size (vectors); for the dense solver, the problem's dimension.
    pub subspace: usize,
    /// The shift on a unit-area shape (0 for the dense solver).
    pub shift: f64,
    /// Seed of the start vector.
    pub seed: u64,
    /// Thick restarts allowed.
    pub max_restarts: usize,
    /// Largest relative residual of the result, when the run returned one.
    pub residual: Option<f64>,
    /// Why the run was refused, when it was.
    pub error: Option<String>,
    pub ms: f64,
}

/// How many solver runs [`eigenbasis_attempts`] makes at most, in the order of [`RETRIES`].
pub const MAX_ATTEMPTS: usize = RETRIES.len();

/// The retry schedule after a refused run: (subspace factor multiplier, shift multiplier, restart
/// multiplier, seed). The first entry is the plain run.
const RETRIES: [(f64, f64, usize, u64); 4] = [
    (1.0, 1.0, 1, 0),
    (1.4, 2.0, 2, 1),
    (2.0, 0.5, 2, 2),
    (2.5, 4.0, 4, 3),
];

/// The k smallest eigenpairs of W phi = lambda M phi (see the module documentation for the method).
/// Deterministic: the Krylov start vector comes from a fixed seed.
pub fn eigenbasis(
    stiffness: &SparseColMat<usize, f64>,
    mass: &[f64],
    opts: &EigenOptions,
) -> Result<Eigenbasis, SpectralError> {
    eigenbasis_attempts(stiffness, mass, opts, MAX_ATTEMPTS).0
}

/// [`eigenbasis`] with at most `max_attempts` runs of the retry schedule (a bigger subspace, more
/// restarts, another shift and start vector after each refused run), and the record of each run.
pub fn eigenbasis_attempts(
    stiffness: &SparseColMat<usize, f64>,
    mass: &[f64],
    opts: &EigenOptions,
    max_attempts: usize,
) -> (Result<Eigenbasis, SpectralError>, Vec<EigenAttempt>) {
    let mut record = Vec::new();
    let r = eigenbasis_recorded(stiffness, mass, opts, max_attempts.max(1), &mut record);
    (r, record)
}

fn eigenbasis_recorded(
    stiffness: &SparseColMat<usize, f64>,
    mass: &[f64],
    opts: &EigenOptions,
    max_attempts: usize,
    record: &mut Vec<EigenAttempt>,
) -> Result<Eigenbasis, SpectralError> {
    let n = stiffness.nrows();
    if stiffness.ncols() != n || mass.len() != n {
        return Err(SpectralError::DimensionMismatch {
            rows: n,
            cols: stiffness.ncols(),
            mass: mass.len(),
        });
    }
    for (v, &m) in mass.iter().enumerate() {
        if !(m > 0.0 && m.is_finite()) {
            return Err(SpectralError::NonPositiveMass { vertex: v, mass: m });
        }
    }
    if stiffness.val().iter().any(|x| !x.is_finite()) {
        return Err(SpectralError::InvalidOption(
            "the stiffness matrix has non-finite entries".into(),
        ));
    }
    if opts.k == 0 || opts.k > n {
        return Err(SpectralError::TooManyEigenpairs { k: opts.k, n });
    }
    if !(opts.sigma < 0.0 && opts.sigma.is_finite()) {
        return Err(SpectralError::InvalidOption(format!(
            "sigma must be negative, got {}",
            opts.sigma
        )));
    }
    if !(opts.max_dim_factor >= 1.5) || !(opts.tol > 0.0) {
        return Err(SpectralError::InvalidOption(
            "max_dim_factor must be >= 1.5 and tol > 0".into(),
        ));
    }
    let comp = components(stiffness);
    let n_comp = comp.iter().copied().max().map_or(0, |c| c + 1);
    let nev = (opts.k + opts.extra).min(n) - n_comp.min(opts.k);
    let max_dim = (opts.max_dim_factor * nev as f64).ceil() as usize;
    if n <= DENSE_LIMIT || max_dim + n_comp + 2 >= n {
        let t = std::time::Instant::now();
        let r = dense_eigenbasis(stiffness, mass, opts.k);
        record.push(EigenAttempt {
            subspace: n,
            shift: 0.0,
            seed: 0,
            max_restarts: 0,
            residual: r.as_ref().ok().map(|b| residual_max(stiffness, mass, b)),
            error: r.as_ref().err().map(|e| e.to_string()),
            ms: t.elapsed().as_secs_f64() * 1e3,
        });
        return r;
    }
    let area: f64 = mass.iter().sum();
    let mut last_err = String::new();
    for &(dim_mul, sigma_mul, restart_mul, seed) in RETRIES.iter().take(max_attempts) {
        let t = std::time::Instant::now();
        let sigma = opts.sigma * sigma_mul / area;
        let max_dim =
            ((opts.max_dim_factor * dim_mul * nev as f64).ceil() as usize).min(n - n_comp - 1);
        let attempt = Attempt {
            nev,
            max_dim,
            sigma,
            max_restarts: opts.max_restarts * restart_mul,
            seed,
        };
        let r = shift_invert_attempt(stiffness, mass, (&comp, n_comp), opts, &attempt);
        let (residual, error) = match &r {
            Ok((_, res)) => (Some(*res), None),
            Err((e, res)) => (*res, Some(e.clone())),
        };
        record.push(EigenAttempt {
            subspace: max_dim,
            shift: opts.sigma * sigma_mul,
            seed,
            max_restarts: attempt.max_restarts,
            residual,
            error,
            ms: t.elapsed().as_secs_f64() * 1e3,
        });
        match r {
            Ok((b, _)) => return Ok(b),
            Err((e, _)) => last_err = e,
        }
    }
    Err(SpectralError::NoConvergence(last_err))
}

/// One try of the shift-invert solve: what the escalation ([`RETRIES`]) varies between tries.
#[derive(Debug, Clone, Copy)]
struct Attempt {
    /// Ritz pairs wanted (the non-null eigenpairs asked for, and a few extra).
    nev: usize,
    /// Lanczos subspace size.
    max_dim: usize,
    /// The shift (negative, in the mesh's units: already divided by the area).
    sigma: f64,
    max_restarts: usize,
    /// Seeds the start vector and any restart direction.
    seed: u64,
}

/// The eigenpairs of `W phi = lambda M phi` by Lanczos on the shift-inverted operator, once with
/// `attempt`'s plan. `components`: each vertex's connected component and their count (each
/// component's constant is an exact null pair). Errors carry the residual when one was measured.
fn shift_invert_attempt(
    stiffness: &SparseColMat<usize, f64>,
    mass: &[f64],
    (comp, n_comp): (&[usize], usize),
    opts: &EigenOptions,
    attempt: &Attempt,
) -> Result<(Eigenbasis, f64), (String, Option<f64>)> {
    let Attempt {
        nev,
        max_dim,
        sigma,
        seed,
        ..
    } = *attempt;
    let n = mass.len();
    let par = if opts.parallel {
        Par::rayon(0)
    } else {
        Par::Seq
    };
    // A = W - sigma M, lower triangle
    let mut trip = Vec::with_capacity(stiffness.compute_nnz() / 2 + n);
    {
        let col_ptr = stiffness.symbolic().col_ptr();
        let row_idx = stiffness.symbolic().row_idx();
        let val = stiffness.val();
        for j in 0..n {
            for p in col_ptr[j]..col_ptr[j + 1] {
                if row_idx[p] >= j {
                    trip.push(Triplet::new(row_idx[p], j, val[p]));
                }
            }
            trip.push(Triplet::new(j, j, -sigma * mass[j]));
        }
    }
    let a = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &trip)
        .map_err(|e| (format!("{e:?}"), None))?;
    let symbolic = factorize_symbolic_cholesky(
        a.symbolic(),
        Side::Lower,
        SymmetricOrdering::Amd,
        CholeskySymbolicParams {
            supernodal_flop_ratio_threshold: SupernodalThreshold::FORCE_SIMPLICIAL,
            ..Default::default()
        },
    )
    .map_err(|e| (format!("symbolic Cholesky: {e:?}"), None))?;
    let mut l_values = vec![0.0f64; symbolic.len_val()];
    {
        let req = symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default());
        let mut mem = MemBuffer::try_new(req).map_err(|_| ("out of memory".to_string(), None))?;
        symbolic
            .factorize_numeric_llt(
                &mut l_values,
                a.as_ref(),
                Side::Lower,
                LltRegularization::default(),
                par,
                MemStack::new(&mut mem),
                Default::default(),
            )
            .map_err(|e| {
                (
                    format!(
                        "W - sigma M is not positive definite (is W positive semi-definite?): {e:?}"
                    ),
                    None,
                )
            })?;
    }
    let sqrt_m: Vec<f64> = mass.iter().map(|m| m.sqrt()).collect();
    // null directions y_c = M^{1/2} 1_c / |.|
    let mut null = Mat::<f64>::zeros(n, n_comp);
    for i in 0..n {
        null[(i, comp[i])] = sqrt_m[i];
    }
    for c in 0..n_comp {
        let nrm = null.col(c).norm_l2();
        for i in 0..n {
            null[(i, c)] /= nrm;
        }
    }
    let op = ShiftInvert {
        symbolic: &symbolic,
        l_values: &l_values,
        sqrt_m: &sqrt_m,
        null: &null,
    };
    // deterministic start vector, projected off the null space
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed_0000 + seed);
    // whole blocks must fit after the nev kept Ritz vectors
    let block = opts
        .block
        .clamp(1, (max_dim.saturating_sub(nev) / 2).max(1));
    let mut v0 = Mat::<f64>::from_fn(n, block, |_, _| rng.random::<f64>() - 0.5);
    op.project(v0.as_mut());
    let (ys, nus, got) = block_thick_restart_lanczos(&op, v0, attempt, opts.tol / sigma.abs(), par);
    if got < opts.k.saturating_sub(n_comp) {
        return Err((
            format!("{got} of {nev} Ritz pairs converged (subspace {max_dim}, shift {sigma:e})"),
            None,
        ));
    }
    // assemble: exact null pairs, then lambda = sigma + 1/nu, phi = M^{-1/2} y
    let mut pairs: Vec<(f64, Vec<f64>)> = Vec::with_capacity(n_comp + got);
    for c in 0..n_comp {
        pairs.push((0.0, (0..n).map(|i| null[(i, c)] / sqrt_m[i]).collect()));
    }
    for j in 0..got {
        let nu = nus[j];
        if !(nu > 0.0) {
            return Err((
                format!("non-positive Ritz value {nu:e}: W is not positive semi-definite"),
                None,
            ));
        }
        pairs.push((
            sigma + 1.0 / nu,
            (0..n).map(|i| ys[(i, j)] / sqrt_m[i]).collect(),
        ));
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    pairs.truncate(opts.k);
    let k = pairs.len();
    let values: Vec<f64> = pairs.iter().map(|p| p.0).collect();
    let vectors = Mat::<f64>::from_fn(n, k, |i, j| pairs[j].1[i]);
    let basis = Eigenbasis { values, vectors };
    // checks: duplicates / orthonormality, then residuals
    let ortho = orthonormality_max(mass, &basis);
    let res = residual_max(stiffness, mass, &basis);
    if ortho > 1e-8 {
        return Err((
            format!(
                "eigenvectors are not M-orthonormal (max |Phi^T M Phi - I| = {ortho:e}): duplicated eigenpair"
            ),
            Some(res),
        ));
    }
    if res > RESIDUAL_TOL {
        return Err((
            format!("relative residual {res:e} above {RESIDUAL_TOL:e}"),
            Some(res),
        ));
    }
    Ok((basis, res))
}

/// Dense fallback for small problems: the symmetric matrix M^{-1/2} W M^{-1/2}, fully diagonalised.
fn dense_eigenbasis(
    stiffness: &SparseColMat<usize, f64>,
    mass: &[f64],
    k: usize,
) -> Result<Eigenbasis, SpectralError> {
    let n = mass.len();
    let w = stiffness.to_dense();
    let isq: Vec<f64> = mass.iter().map(|m| 1.0 / m.sqrt()).collect();
    let c = Mat::<f64>::from_fn(n, n, |i, j| 0.5 * (w[(i, j)] + w[(j, i)]) * isq[i] * isq[j]);
    let evd = c
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| SpectralError::NoConvergence(format!("dense eigensolver: {e:?}")))?;
    let s = evd.S();
    let u = evd.U();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| s[a].total_cmp(&s[b]));
    let values: Vec<f64> = order[..k].iter().map(|&j| s[j]).collect();
    let vectors = Mat::<f64>::from_fn(n, k, |i, j| u[(i, order[j])] * isq[i]);
    Ok(Eigenbasis { values, vectors })
}

/// The columns of `w` (n x b) made orthonormal, each against `basis` (n x j, orthonormal) and the
/// columns before it (modified Gram-Schmidt within the block, classical against `basis`, each
/// twice), and the b x b upper-triangular R with w = Q R + (its part in `basis`). A column that
/// vanishes (below 1e-12 of its norm before) is replaced by a random direction orthogonal to both,
/// with a zero on R's diagonal: the Krylov space was invariant there.
fn orthonormal_block(
    op: &ShiftInvert<'_>,
    mut w: MatMut<'_, f64>,
    basis: MatRef<'_, f64>,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Mat<f64> {
    let (n, b) = (w.nrows(), w.ncols());
    let mut r = Mat::<f64>::zeros(b, b);
    let mut coeff = vec![0.0; b];
    for c in 0..b {
        let before = w.rb().col(c).norm_l2();
        coeff.fill(0.0);
        for _pass in 0..2 {
            previous_out(w.rb_mut(), c, &mut coeff);
        }
        for p in 0..c {
            r[(p, c)] = coeff[p];
        }
        let mut nrm = w.rb().col(c).norm_l2();
        if !(nrm > 1e-12 * before) || before == 0.0 {
            nrm = 0.0;
            for i in 0..n {
                w[(i, c)] = rng.random::<f64>() - 0.5;
            }
            op.project(w.rb_mut().subcols_mut(c, 1));
            for _pass in 0..2 {
                let coeff: Mat<f64> = basis.transpose() * w.rb().subcols(c, 1);
                let corr: Mat<f64> = basis * &coeff;
                for i in 0..n {
                    w[(i, c)] -= corr[(i, 0)];
                }
                previous_out(w.rb_mut(), c, &mut vec![0.0; b]);
            }
            let fresh = w.rb().col(c).norm_l2();
            divide_column(w.rb_mut(), c, fresh);
        } else {
            divide_column(w.rb_mut(), c, nrm);
        }
        r[(c, c)] = nrm;
    }
    r
}

/// Column `c` of `w` divided by `norm`.
fn divide_column(mut w: MatMut<'_, f64>, c: usize, norm: f64) {
    for i in 0..w.nrows() {
        w[(i, c)] /= norm;
    }
}

/// Column c of `w` minus its projections on the columns before it, one after the other (a modified
/// Gram-Schmidt sweep), each coefficient added to `r[p]`.
fn previous_out(mut w: MatMut<'_, f64>, c: usize, r: &mut [f64]) {
    for (p, rp) in r.iter_mut().enumerate().take(c) {
        let d: f64 = w.rb().col(p).transpose() * w.rb().col(c);
        *rp += d;
        for i in 0..w.nrows() {
            let q = w[(i, p)];
            w[(i, c)] -= d * q;
        }
    }
}

/// Block thick-restart Lanczos (Golub and Underwood 1977; thick restarts as in Wu and Simon 2000,
/// "Thick-restart Lanczos method for large symmetric eigenvalue problems", and their block form in
/// Zhou and Saad 2008, "Block Krylov-Schur method for large symmetric eigenvalue problems") for
/// the `nev` largest eigenpairs of the symmetric operator `op`, starting from the b columns of
/// `v0`. Each step applies `op` to a block of b vectors, removes the three-term couplings, then
/// orthogonalises against all of V by classical Gram-Schmidt, repeated when it cancelled much (at
/// most three passes). That reorthogonalisation is most of the solver's time on large meshes, and
/// a block reads V once per b vectors; the triangular solves too read the Cholesky factor once per
/// block. The projected matrix is the sum of every projection coefficient (T = V^T B V); a Ritz
/// pair's residual is |R q|, with R the last block's coupling and q the Ritz vector's last b
/// coordinates. Restarts keep the best (nev + max_dim)/2 Ritz vectors, and each sweep fills whole
/// blocks after them up to at most max_dim vectors. `nev`, `max_dim`, `max_restarts` and `seed`
/// come from `attempt`; max_dim >= nev + 2 b.
/// Returns (Ritz vectors, Ritz values descending, number converged to `tol`, counted from the top).
fn block_thick_restart_lanczos(
    op: &ShiftInvert<'_>,
    mut v0: Mat<f64>,
    attempt: &Attempt,
    tol: f64,
    par: Par,
) -> (Mat<f64>, Vec<f64>, usize) {
    let Attempt {
        nev,
        max_dim,
        max_restarts,
        seed,
        ..
    } = *attempt;
    let (n, b) = (op.nrows(), v0.ncols());
    // the caller keeps max_dim >= nev + 2 b, so whole blocks after the kept Ritz vectors fit
    let m = max_dim;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xb1ea_0000 + seed);
    let mut mem = MemBuffer::new(op.apply_scratch(b, par));
    let mut v = Mat::<f64>::zeros(n, m + b);
    let mut t = Mat::<f64>::zeros(m, m);
    orthonormal_block(op, v0.as_mut(), Mat::<f64>::zeros(n, 0).as_ref(), &mut rng);
    v.as_mut().subcols_mut(0, b).copy_from(&v0);
    let mut w = Mat::<f64>::zeros(n, b);
    let mut start = 0usize;
    let mut passes = 0usize;
    let gs_par = faer::get_global_parallelism();
    for restart in 0..=max_restarts {
        let mut r_last = Mat::<f64>::zeros(b, b);
        // this sweep's subspace: whole blocks after the kept vectors, at most m
        let end = start + (m - start) / b * b;
        let mut j = start;
        while j < end {
            op.apply(
                w.as_mut(),
                v.as_ref().subcols(j, b),
                par,
                MemStack::new(&mut mem),
            );
            let mut h = Mat::<f64>::zeros(j + b, b);
            // the three-term step on the block before and this one (not right after a restart,
            // where the block couples to every kept Ritz vector)
            if !(restart > 0 && j == start) {
                let from = j.saturating_sub(b);
                let near = v.as_ref().subcols(from, j + b - from);
                let d: Mat<f64> = near.transpose() * &w;
                matmul(w.as_mut(), Accum::Add, near, d.as_ref(), -1.0, gs_par);
                h.as_mut().subrows_mut(from, j + b - from).copy_from(&d);
            }
            // full classical Gram-Schmidt against all of V, repeated when it cancelled much
            let mut norm_prev = w.norm_l2();
            for _pass in 0..3 {
                let vj = v.as_ref().subcols(0, j + b);
                // C = V^T W as (W^T V)^T: the product then reads V in place (V^T would be packed)
                let mut ct = Mat::<f64>::zeros(b, j + b);
                matmul(ct.as_mut(), Accum::Replace, w.transpose(), vj, 1.0, gs_par);
                let c = ct.transpose().to_owned();
                matmul(w.as_mut(), Accum::Add, vj, c.as_ref(), -1.0, gs_par);
                h += &c;
                passes += 1;
                let norm_now = w.norm_l2();
                if norm_now > std::f64::consts::FRAC_1_SQRT_2 * norm_prev {
                    break;
                }
                norm_prev = norm_now;
            }
            for c in 0..b {
                for i in 0..j {
                    t[(i, j + c)] = h[(i, c)];
                    t[(j + c, i)] = h[(i, c)];
                }
                for a in 0..b {
                    // the diagonal block, symmetrised
                    t[(j + a, j + c)] = 0.5 * (h[(j + a, c)] + h[(j + c, a)]);
                }
            }
            let r = orthonormal_block(op, w.as_mut(), v.as_ref().subcols(0, j + b), &mut rng);
            v.as_mut().subcols_mut(j + b, b).copy_from(&w);
            if j + b == end {
                r_last = r;
            }
            j += b;
        }
        // Rayleigh-Ritz on the projected matrix
        let evd = match t
            .as_ref()
            .submatrix(0, 0, end, end)
            .self_adjoint_eigen(Side::Lower)
        {
            Ok(e) => e,
            Err(_) => return (Mat::zeros(n, 0), Vec::new(), 0),
        };
        let s = evd.S();
        let q = evd.U();
        let mut order: Vec<usize> = (0..end).collect();
        order.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
        let resid: Vec<f64> = order
            .iter()
            .map(|&c| {
                let last = Mat::<f64>::from_fn(b, 1, |i, _| q[(end - b + i, c)]);
                (&r_last * &last).norm_l2()
            })
            .collect();
        let converged = resid.iter().take(nev).take_while(|&&r| r <= tol).count();
        let done = converged >= nev || restart == max_restarts;
        let keep = if done {
            nev
        } else {
            ((nev + m) / 2).clamp(nev, m - b)
        };
        let qk = Mat::<f64>::from_fn(end, keep, |i, c| q[(i, order[c])]);
        let y: Mat<f64> = v.as_ref().subcols(0, end) * &qk;
        let theta: Vec<f64> = order[..keep].iter().map(|&c| s[c]).collect();
        if done {
            if std::env::var_os("HEATCORR_EIGEN_TRACE").is_some() {
                eprintln!(
                    "block thick-restart Lanczos: n = {n}, nev = {nev}, block {b}, subspace {m}, \
                     restarts {restart}, full Gram-Schmidt passes {passes}"
                );
            }
            return (y, theta, converged);
        }
        // thick restart: V = [Y, V_m], T = diag(theta); couplings come from the next projections
        let vm: Mat<f64> = v.as_ref().subcols(end, b).to_owned();
        v.as_mut().subcols_mut(0, keep).copy_from(&y);
        v.as_mut().subcols_mut(keep, b).copy_from(&vm);
        t.fill(0.0);
        for (c, &th) in theta.iter().enumerate() {
            t[(c, c)] = th;
        }
        start = keep;
    }
    (Mat::zeros(n, 0), Vec::new(), 0)
}
