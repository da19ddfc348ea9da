//! Heat kernels from an eigenbasis (METHOD.md section 3): H_t = Phi exp(-Lambda t) Phi^T with an
//! M-orthonormal Phi. H_t(i, j) is the heat at i after time t from a unit of heat at j, per unit area,
//! so its values do not depend on the vertex density and a vertex subset is a slice of rows/columns.

use super::{Eigenbasis, SpectralError};
use faer::Mat;

fn check_time(t: f64) -> Result<(), SpectralError> {
    if t > 0.0 && t.is_finite() {
        Ok(())
    } else {
        Err(SpectralError::InvalidTime(t))
    }
}

fn check_indices(idx: &[usize], n: usize) -> Result<(), SpectralError> {
    match idx.iter().find(|&&i| i >= n) {
        Some(&i) => Err(SpectralError::VertexOutOfRange { index: i, n }),
        None => Ok(()),
    }
}

/// Effective number of modes of the heat kernel at time t (METHOD sec. 3): the eigenpairs with
/// lambda t < 1; those with lambda t >> 1 are damped to nothing. This count is what the schedule logs
/// at every switch of t. If it equals the number of eigenpairs, t is too small for the basis.
pub fn k_eff(eigenvalues: &[f64], t: f64) -> usize {
    eigenvalues.iter().filter(|&&l| l * t < 1.0).count()
}

/// The heat trace of the truncated basis, Z(t) = sum_i exp(-lambda_i t) (the trace of H_t times
/// area): a smooth version of [`k_eff`] (modes with lambda t << 1 count one each), to compare with
/// Weyl's [`k_eff_weyl`].
pub fn heat_trace(eigenvalues: &[f64], t: f64) -> f64 {
    eigenvalues.iter().map(|&l| (-l.max(0.0) * t).exp()).sum()
}

/// Weyl's approximation of the heat trace of a surface of area `area`: Z(t) ~ area / (4 pi t)
/// (leading term of the small-t expansion; Weyl 1911, McKean-Singer 1967). On a unit-area shape
/// t = 0.01 gives about 8 modes.
pub fn k_eff_weyl(area: f64, t: f64) -> f64 {
    area / (4.0 * std::f64::consts::PI * t)
}

/// A block of the heat kernel: H_t(rows, cols) = Phi_rows exp(-Lambda t) Phi_cols^T
/// (|rows| x |cols|), without forming the n x n kernel.
pub fn heat_kernel_block(
    basis: &Eigenbasis,
    t: f64,
    rows: &[usize],
    cols: &[usize],
) -> Result<Mat<f64>, SpectralError> {
    check_time(t)?;
    let n = basis.vectors.nrows();
    check_indices(rows, n)?;
    check_indices(cols, n)?;
    let k = basis.values.len();
    let d: Vec<f64> = basis.values.iter().map(|&l| (-l * t).exp()).collect();
    let a = Mat::<f64>::from_fn(rows.len(), k, |i, j| basis.vectors[(rows[i], j)] * d[j]);
    let b = Mat::<f64>::from_fn(cols.len(), k, |i, j| basis.vectors[(cols[i], j)]);
    Ok(&a * b.transpose())
}

/// Heat kernel signature (Sun, Ovsjanikov and Guibas 2009): HKS(x, t) = H_t(x, x)
/// = sum_i exp(-lambda_i t) phi_i(x)^2, for every vertex.
pub fn heat_kernel_signature(basis: &Eigenbasis, t: f64) -> Result<Vec<f64>, SpectralError> {
    check_time(t)?;
    let n = basis.vectors.nrows();
    let d: Vec<f64> = basis.values.iter().map(|&l| (-l * t).exp()).collect();
    Ok((0..n)
        .map(|i| {
            d.iter()
                .enumerate()
                .map(|(j, &dj)| dj * basis.vectors[(i, j)].powi(2))
                .sum()
        })
        .collect())
}

/// Wave kernel signature (Aubry, Schlickewei and Cremers 2011) at log-energy e with band width
/// `sigma`: WKS(x, e) = sum_i phi_i(x)^2 f_e(lambda_i)^2 / sum_i f_e(lambda_i)^2 with
/// f_e(lambda) = exp(-(e - log lambda)^2 / (2 sigma^2)); the zero modes are skipped (log 0).
pub fn wave_kernel_signature(
    basis: &Eigenbasis,
    log_energy: f64,
    sigma: f64,
) -> Result<Vec<f64>, SpectralError> {
    if !(sigma > 0.0 && sigma.is_finite() && log_energy.is_finite()) {
        return Err(SpectralError::InvalidOption(format!(
            "WKS needs sigma > 0, got {sigma}"
        )));
    }
    let f2: Vec<f64> = basis
        .values
        .iter()
        .map(|&l| {
            if l > 1e-10 {
                (-(log_energy - l.ln()).powi(2) / (sigma * sigma)).exp()
            } else {
                0.0
            }
        })
        .collect();
    let norm: f64 = f2.iter().sum();
    let n = basis.vectors.nrows();
    Ok((0..n)
        .map(|i| {
            let s: f64 = f2
                .iter()
                .enumerate()
                .map(|(j, &w)| w * basis.vectors[(i, j)].powi(2))
                .sum();
            if norm > 0.0 {
                s / norm
            } else {
                0.0
            }
        })
        .collect())
}

/// A heat kernel in low-rank form H = U diag(d) U^T (U = Phi or a row subset of it,
/// d = exp(-lambda t)), so that products such as Q^T H Q never form an n x n matrix.
#[derive(Clone, Debug)]
pub struct LowRankHeatKernel {
    pub u: Mat<f64>,
    pub d: Vec<f64>,
}

impl LowRankHeatKernel {
    /// From an eigenbasis at time t, on all vertices (`rows = None`) or on the given vertex subset.
    pub fn new(basis: &Eigenbasis, t: f64, rows: Option<&[usize]>) -> Result<Self, SpectralError> {
        check_time(t)?;
        let n = basis.vectors.nrows();
        let d: Vec<f64> = basis.values.iter().map(|&l| (-l * t).exp()).collect();
        let u = match rows {
            Some(r) => {
                check_indices(r, n)?;
                Mat::<f64>::from_fn(r.len(), d.len(), |i, j| basis.vectors[(r[i], j)])
            }
            None => basis.vectors.clone(),
        };
        Ok(LowRankHeatKernel { u, d })
    }

    /// The dense kernel U diag(d) U^T (only for small subsets and tests).
    pub fn to_dense(&self) -> Mat<f64> {
        let ud = Mat::<f64>::from_fn(self.u.nrows(), self.u.ncols(), |i, j| {
            self.u[(i, j)] * self.d[j]
        });
        &ud * self.u.transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn k_eff_counts_modes() {
        let vals = [0.0, 1.0, 1.0, 1000.0];
        assert!((heat_trace(&vals, 1e-9) - 4.0).abs() < 1e-5);
        assert!((heat_trace(&vals, 1.0) - (1.0 + 2.0 * (-1.0f64).exp())).abs() < 1e-12);
        assert_eq!(k_eff(&vals, 1e-9), 4);
        assert!((k_eff_weyl(1.0, 0.01) - 7.957747154594767).abs() < 1e-12);
    }

    #[test]
    fn kernel_block_matches_dense_low_rank() {
        let vectors = Mat::<f64>::from_fn(5, 3, |i, j| ((i * 3 + j) as f64 * 0.7).sin());
        let basis = Eigenbasis {
            values: vec![0.0, 2.0, 5.0],
            vectors,
        };
        let t = 0.3;
        let full = LowRankHeatKernel::new(&basis, t, None).unwrap().to_dense();
        let block = heat_kernel_block(&basis, t, &[4, 1], &[0, 2, 3]).unwrap();
        for (a, &r) in [4usize, 1].iter().enumerate() {
            for (b, &c) in [0usize, 2, 3].iter().enumerate() {
                assert!((block[(a, b)] - full[(r, c)]).abs() < 1e-14);
            }
        }
        let hks = heat_kernel_signature(&basis, t).unwrap();
        for i in 0..5 {
            assert!((hks[i] - full[(i, i)]).abs() < 1e-14);
        }
        let sub = LowRankHeatKernel::new(&basis, t, Some(&[3, 0]))
            .unwrap()
            .to_dense();
        assert!((sub[(0, 1)] - full[(3, 0)]).abs() < 1e-14);
        assert!(heat_kernel_block(&basis, -1.0, &[0], &[0]).is_err());
        assert!(heat_kernel_block(&basis, 1.0, &[9], &[0]).is_err());
    }
}
