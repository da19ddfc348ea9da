//! Per-vertex confidence of a map X -> Y.
//!
//! Definition. The residual of source vertex x under a map T and a functional map C_XY is the squared
//! distance in the spectral embedding r(x) = |Phi_X[x] - (Phi_Y C_XY)[T(x)]|^2: how well the target
//! point explains the source point's spectral signature (zero for a perfect isometric match). The
//! confidence is
//!
//!   c(x) = exp(-ln 2 * r(x) / median_x r(x))   in (0, 1],
//!
//! so a vertex with the median residual gets 0.5, an exact match 1, and a vertex whose best match is far
//! in the embedding (no counterpart on Y: a missing part, a hole, a topological change) tends to 0.
//! Dividing by the median makes it independent of the basis scale (rows of an M-orthonormal basis scale
//! with 1/sqrt(area)) and of k. The ratio test of nearest to second-nearest distance was rejected: on a
//! fine mesh the second nearest is a neighbour of the nearest, with almost the same distance, so the
//! ratio is near 1 everywhere and carries no information.
//!
//! Degenerate cases: if the median residual is zero (more than half the vertices match exactly) the
//! scale is the mean of the non-zero residuals; if all residuals are zero, every confidence is 1.

use super::point_map::target_embedding;
use super::{check_finite, MatchingError};
use faer::MatRef;

/// Confidence c(x) = exp(-ln 2 * r(x) / median(r)) from squared spectral residuals r (see module docs).
pub fn confidence_from_residuals(residuals: &[f64]) -> Result<Vec<f64>, MatchingError> {
    if residuals.iter().any(|r| !r.is_finite() || *r < 0.0) {
        return Err(MatchingError::NonFinite {
            what: "residuals (must be finite and non-negative)",
        });
    }
    if residuals.is_empty() {
        return Ok(Vec::new());
    }
    let mut sorted = residuals.to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let n = sorted.len();
    let median = if n % 2 == 1 {
        sorted[n / 2]
    } else {
        0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
    };
    let scale = if median > 0.0 {
        median
    } else {
        let nz: Vec<f64> = sorted.iter().copied().filter(|&r| r > 0.0).collect();
        if nz.is_empty() {
            return Ok(vec![1.0; n]);
        }
        nz.iter().sum::<f64>() / nz.len() as f64
    };
    Ok(residuals
        .iter()
        .map(|&r| (-std::f64::consts::LN_2 * r / scale).exp())
        .collect())
}

/// Confidence of a given map X -> Y (`map_xy[x] = y`) under C_XY (k_Y x k_X): the residuals
/// |Phi_X[x, :k_X] - (Phi_Y[:, :k_Y] C_XY)[map_xy[x]]|^2 turned into c(x) by `confidence_from_residuals`.
/// For the map that `point_map_from_fmap` returns, the residuals are its nearest-neighbour distances.
pub fn map_confidence(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    c_xy: MatRef<'_, f64>,
    map_xy: &[u32],
) -> Result<Vec<f64>, MatchingError> {
    let (ky, kx) = (c_xy.nrows(), c_xy.ncols());
    if kx == 0 || ky == 0 || kx > phi_x.ncols() || ky > phi_y.ncols() {
        return Err(MatchingError::DimensionMismatch {
            what: format!(
                "C_XY is {ky} x {kx}, bases have {} (Y) and {} (X) columns",
                phi_y.ncols(),
                phi_x.ncols()
            ),
        });
    }
    if map_xy.len() != phi_x.nrows() {
        return Err(MatchingError::DimensionMismatch {
            what: format!(
                "map has {} entries for {} source vertices",
                map_xy.len(),
                phi_x.nrows()
            ),
        });
    }
    if let Some(&bad) = map_xy.iter().find(|&&y| y as usize >= phi_y.nrows()) {
        return Err(MatchingError::IndexOutOfRange {
            what: "map X -> Y",
            index: bad as usize,
            len: phi_y.nrows(),
        });
    }
    check_finite(c_xy, "functional map")?;
    let emb = target_embedding(phi_y, c_xy);
    let residuals: Vec<f64> = map_xy
        .iter()
        .enumerate()
        .map(|(x, &y)| {
            (0..kx)
                .map(|j| (phi_x[(x, j)] - emb[(y as usize, j)]).powi(2))
                .sum()
        })
        .collect();
    confidence_from_residuals(&residuals)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_in_unit_interval_and_monotone() {
        let r = [0.0, 0.1, 0.2, 0.3, 5.0, 100.0];
        let c = confidence_from_residuals(&r).unwrap();
        assert!(c.iter().all(|&v| (0.0..=1.0).contains(&v)));
        assert_eq!(c[0], 1.0);
        for w in c.windows(2) {
            assert!(w[1] < w[0]);
        }
        // the median of these five is 0.25, so a residual of 0.25 gets exactly 0.5
        let c2 = confidence_from_residuals(&[0.25, 0.1, 0.4, 0.25, 0.25]).unwrap();
        assert!((c2[0] - 0.5).abs() < 1e-15);
        assert!(c[5] < 1e-100);
    }

    #[test]
    fn confidence_degenerate_and_bad_input() {
        assert_eq!(confidence_from_residuals(&[0.0; 4]).unwrap(), vec![1.0; 4]);
        let c = confidence_from_residuals(&[0.0, 0.0, 0.0, 2.0]).unwrap();
        assert_eq!(&c[..3], &[1.0, 1.0, 1.0]);
        assert!((c[3] - 0.5).abs() < 1e-15);
        assert!(confidence_from_residuals(&[f64::NAN]).is_err());
        assert!(confidence_from_residuals(&[-1.0]).is_err());
    }
}
