//! The wave kernel signature (Aubry, Schlickewei, Cremers 2011): per vertex, the probability of a
//! quantum particle with energy distribution around `e` to be measured there,
//! `WKS(x, e) = sum_k phi_k(x)^2 exp(-(e - log lambda_k)^2 / (2 sigma^2)) / sum_k exp(...)`.
//! Intrinsic, so it cannot tell a body's left from its right; `spectral::orientation_op` makes
//! orientation-aware operators out of it.

use faer::{Mat, MatRef};

/// Ratio of the Gaussian's width to the spacing of the energies (Aubry et al. use 7).
pub const WKS_SIGMA_PER_STEP: f64 = 7.0;

/// `d` wave kernel signatures (n x d) at energies evenly spaced between the log of the first
/// positive eigenvalue and the log of the last, from an M-orthonormal eigenbasis (`evecs` n x k,
/// `evals` ascending). Eigenvalues <= 0 (the constant mode) are skipped.
pub fn wave_kernel_signature(evals: &[f64], evecs: MatRef<'_, f64>, d: usize) -> Mat<f64> {
    let n = evecs.nrows();
    let modes: Vec<(usize, f64)> = evals
        .iter()
        .take(evecs.ncols())
        .enumerate()
        .filter(|(_, &l)| l > 1e-12 && l.is_finite())
        .map(|(i, &l)| (i, l.ln()))
        .collect();
    let mut out = Mat::zeros(n, d);
    if modes.is_empty() || d == 0 {
        return out;
    }
    let (lo, hi) = (modes[0].1, modes[modes.len() - 1].1);
    let step = if d > 1 {
        (hi - lo) / (d - 1) as f64
    } else {
        0.0
    };
    let sigma = (WKS_SIGMA_PER_STEP * step).max(1e-3);
    for j in 0..d {
        let e = lo + step * j as f64;
        let w: Vec<f64> = modes
            .iter()
            .map(|&(_, le)| (-(e - le).powi(2) / (2.0 * sigma * sigma)).exp())
            .collect();
        let total: f64 = w.iter().sum();
        for (&(k, _), &wk) in modes.iter().zip(&w) {
            let c = wk / total;
            for i in 0..n {
                let p = evecs[(i, k)];
                out[(i, j)] += c * p * p;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;
    use crate::spectral::{cotan_stiffness, eigenbasis, lumped_mass, EigenOptions, MassKind};

    /// On a round sphere every vertex is alike: with whole eigenspaces (bands l = 0..5, 36 modes;
    /// the sum of phi^2 over a band is constant) the signature is the same everywhere, up to the
    /// mesh's irregularity.
    #[test]
    fn sphere_signature_is_uniform() {
        let m = generate::icosphere(3);
        let stiff = cotan_stiffness(&m.positions, &m.faces).unwrap();
        let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
        let opts = EigenOptions {
            k: 36,
            ..Default::default()
        };
        let eig = eigenbasis(&stiff, &mass, &opts).unwrap();
        let w = wave_kernel_signature(&eig.values, eig.vectors.as_ref(), 6);
        for j in 0..6 {
            let col: Vec<f64> = (0..m.n_vertices()).map(|i| w[(i, j)]).collect();
            let mean = col.iter().sum::<f64>() / col.len() as f64;
            let spread = col.iter().fold(0f64, |a, &v| a.max((v - mean).abs()));
            assert!(
                mean > 0.0 && spread < 0.15 * mean,
                "energy {j}: mean {mean}, spread {spread}"
            );
        }
    }
}
