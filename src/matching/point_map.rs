//! Spectral nearest neighbour (METHOD.md section 6) and the functional map induced by a point map.
//!
//! Direction, once and for all (see also the module docs of `matching`):
//! - C_XY (k_Y x k_X) carries X-coefficients to Y-coefficients.
//! - A map T: Y -> X has the pullback Pi (n_Y x n_X, Pi[y, T(y)] = 1), f -> f o T, and represents
//!   C_XY = Phi_Y^T M_Y Pi Phi_X (`fmap_from_pullback_map`). Conversely, for an orthogonal C,
//!   Phi_Y ~ Pi Phi_X C^T, so T(y) = argmin_x |Phi_Y[y] - (Phi_X C^T)[x]| (`pullback_map_from_fmap`).
//! - A map T: X -> Y (source vertex -> target vertex, what users want) has the pullback
//!   Pi' (n_X x n_Y) and represents C_YX = Phi_X^T M_X Pi' Phi_Y (k_X x k_Y). Its adjoint in the
//!   M-inner products is the area-weighted pushforward M_Y^-1 Pi'^T M_X, whose coefficient matrix is
//!   exactly C_YX^T: a k_Y x k_X matrix in the C_XY convention (`fmap_from_point_map` returns it).
//!   Going back: given C_XY we take C_YX = C_XY^T (the adjoint; exact when C_XY is orthogonal, i.e.
//!   for area-preserving isometries) and T(x) = argmin_y |Phi_X[x] - (Phi_Y C_XY)[y]|
//!   (`point_map_from_fmap`). This uses C_XY as given, needs no inversion, and is the same nearest
//!   neighbour that ZoomOut iterates for X -> Y.

use super::{check_finite, MatchingError};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

/// Query rows per block in `nearest_rows` (blocks run in parallel).
const QUERY_BLOCK: usize = 256;

/// Data rows per tile of a block's products: DATA_TILE x QUERY_BLOCK f32 = 1 MB, scanned while cached.
const DATA_TILE: usize = 1024;

/// Exact nearest neighbour of each row of `query` among the rows of `data` (Euclidean distance).
/// Returns, for each query row, the index of the nearest data row (ties: smallest index) and the
/// squared distance to it.
///
/// Blocked matrix products: |q - d|^2 = |q|^2 + (|d|^2 - 2 q.d), with the bracket for a block of queries
/// against all data rows in one faer product of augmented rows [d, |d|^2] . [-2q, 1], blocks in parallel
/// with rayon. The product runs in f32 (twice the speed of f64); every data row whose f32 estimate is
/// within the rounding bound of the smallest estimate is then re-checked with the direct f64 formula,
/// so the answer is the f64 brute-force answer.
/// Rounding bound: with u = 2^-24, rounding the operands to f32 and the (k + 1)-term dot product give
/// |estimate - exact| <= e = (k + 3) u (2 |q| max|d| + max|d|^2) + u max|d|^2, so the true nearest row's
/// estimate is within 2e of the smallest estimate; every row within 4e (a factor-2 margin) is re-checked.
pub fn nearest_rows(
    query: MatRef<'_, f64>,
    data: MatRef<'_, f64>,
) -> Result<(Vec<u32>, Vec<f64>), MatchingError> {
    if query.ncols() != data.ncols() {
        return Err(MatchingError::DimensionMismatch {
            what: format!(
                "query has {} columns, data has {}",
                query.ncols(),
                data.ncols()
            ),
        });
    }
    if data.nrows() == 0 {
        return Err(MatchingError::Empty { what: "data" });
    }
    if data.nrows() > u32::MAX as usize {
        return Err(MatchingError::TooLarge {
            what: "data",
            len: data.nrows(),
        });
    }
    check_finite(query, "query")?;
    check_finite(data, "data")?;
    let nq = query.nrows();
    let nd = data.nrows();
    let k = data.ncols();
    let data_rows: Vec<f64> = (0..nd)
        .flat_map(|j| (0..k).map(move |c| data[(j, c)]))
        .collect();
    let dnorm: Vec<f64> = (0..nd)
        .map(|j| data_rows[j * k..(j + 1) * k].iter().map(|v| v * v).sum())
        .collect();
    let data_aug = Mat::<f32>::from_fn(nd, k + 1, |i, j| {
        if j < k {
            data[(i, j)] as f32
        } else {
            dnorm[i] as f32
        }
    });
    let dmax2 = dnorm.iter().cloned().fold(0.0f64, f64::max);
    let dmax = dmax2.sqrt();
    let u = f32::EPSILON as f64 / 2.0;

    let starts: Vec<usize> = (0..nq).step_by(QUERY_BLOCK).collect();
    let blocks: Vec<(Vec<u32>, Vec<f64>)> = starts
        .par_iter()
        .map(|&s| {
            let b = QUERY_BLOCK.min(nq - s);
            let qb = query.subrows(s, b);
            let q_aug =
                Mat::<f32>::from_fn(
                    b,
                    k + 1,
                    |i, j| if j < k { -2.0 * qb[(i, j)] as f32 } else { 1.0 },
                );
            // Rows of `data` in tiles: gt[j, i] ~ |d_j|^2 - 2 d_j . q_i for the tile's data rows j,
            // each column (one query) contiguous, so a tile (DATA_TILE x b floats, 1 MB) is scanned
            // while it is still in cache. Per query: the running smallest estimate and every row
            // within the rounding margin of it so far (a superset of the final candidates).
            let mut q = vec![0.0; k];
            let margin: Vec<f64> = (0..b)
                .map(|i| {
                    let qn: f64 = (0..k).map(|c| qb[(i, c)].powi(2)).sum::<f64>().sqrt();
                    let e = (k as f64 + 3.0) * u * (2.0 * qn * dmax + dmax2) + u * dmax2;
                    4.0 * e + f64::MIN_POSITIVE
                })
                .collect();
            let mut best_est = vec![f32::INFINITY; b];
            let mut cand: Vec<Vec<(u32, f32)>> = vec![Vec::new(); b];
            let mut gt = Mat::<f32>::zeros(DATA_TILE.min(nd), b);
            for t0 in (0..nd).step_by(DATA_TILE) {
                let tl = DATA_TILE.min(nd - t0);
                matmul(
                    gt.as_mut().subrows_mut(0, tl),
                    Accum::Replace,
                    data_aug.as_ref().subrows(t0, tl),
                    q_aug.transpose(),
                    1.0f32,
                    Par::Seq,
                );
                for i in 0..b {
                    let col = &gt.col_as_slice(i)[..tl];
                    // One pass: 16 rows at a time without branches against an f32 threshold rounded
                    // up (a superset; the final test below is in f64). Only a chunk with a row under
                    // the threshold can lower the smallest estimate (its rows are then >= it), so the
                    // minimum and the threshold are updated there, and its rows under it kept.
                    let threshold = |best: f32| ((best as f64 + margin[i]) as f32).next_up();
                    let mut best = best_est[i];
                    let mut th = threshold(best);
                    for (c, chunk) in col.chunks(16).enumerate() {
                        if chunk.iter().fold(false, |a, &v| a | (v <= th)) {
                            best = best.min(column_min(chunk));
                            th = threshold(best);
                            for (jj, &v) in chunk.iter().enumerate() {
                                if v <= th {
                                    cand[i].push(((t0 + c * 16 + jj) as u32, v));
                                }
                            }
                        }
                    }
                    best_est[i] = best;
                }
            }
            let mut idx = Vec::with_capacity(b);
            let mut dist = Vec::with_capacity(b);
            for i in 0..b {
                for (c, qc) in q.iter_mut().enumerate() {
                    *qc = qb[(i, c)];
                }
                // every row whose estimate is within the margin of the final smallest estimate
                // (candidates are in increasing row order: ties go to the smallest index)
                let thresh = best_est[i] as f64 + margin[i];
                let mut best_j = 0usize;
                let mut best_d = f64::INFINITY;
                for &(j, v) in &cand[i] {
                    if (v as f64) <= thresh {
                        let j = j as usize;
                        let row = &data_rows[j * k..(j + 1) * k];
                        let d: f64 = row.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum();
                        if d < best_d {
                            best_d = d;
                            best_j = j;
                        }
                    }
                }
                idx.push(best_j as u32);
                dist.push(best_d);
            }
            (idx, dist)
        })
        .collect();
    let mut idx = Vec::with_capacity(nq);
    let mut dist = Vec::with_capacity(nq);
    for (i, d) in blocks {
        idx.extend(i);
        dist.extend(d);
    }
    Ok((idx, dist))
}

/// Smallest value of a slice, with eight independent accumulators (instruction-level parallelism).
fn column_min(col: &[f32]) -> f32 {
    let mut acc = [f32::INFINITY; 8];
    let chunks = col.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] = acc[l].min(c[l]);
        }
    }
    let mut m = rest.iter().cloned().fold(f32::INFINITY, f32::min);
    for a in acc {
        m = m.min(a);
    }
    m
}

fn check_basis_and_fmap(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    c_xy: MatRef<'_, f64>,
) -> Result<(), MatchingError> {
    if c_xy.ncols() == 0 || c_xy.nrows() == 0 {
        return Err(MatchingError::Empty {
            what: "functional map",
        });
    }
    if phi_x.nrows() == 0 {
        return Err(MatchingError::Empty {
            what: "source basis",
        });
    }
    if phi_y.nrows() == 0 {
        return Err(MatchingError::Empty {
            what: "target basis",
        });
    }
    if c_xy.ncols() > phi_x.ncols() || c_xy.nrows() > phi_y.ncols() {
        return Err(MatchingError::DimensionMismatch {
            what: format!(
                "C_XY is {} x {} (k_Y x k_X) but the bases have k_Y = {} and k_X = {} columns",
                c_xy.nrows(),
                c_xy.ncols(),
                phi_y.ncols(),
                phi_x.ncols()
            ),
        });
    }
    check_finite(c_xy, "functional map")
}

/// The map X -> Y by nearest neighbour in descriptor space: T(x) = argmin_y |D_X(x) - D_Y(y)|, exact
/// (`nearest_rows`). `desc_x` and `desc_y` are row-major with `dim` values per vertex (SHOT: 352).
/// The initial map of ZoomOut without a network (pyFM's examples).
pub fn descriptor_point_map(
    desc_x: &[f32],
    desc_y: &[f32],
    dim: usize,
) -> Result<Vec<u32>, MatchingError> {
    let matrix = |d: &[f32], what: &'static str| {
        if dim == 0 || d.is_empty() || !d.len().is_multiple_of(dim) {
            return Err(MatchingError::DimensionMismatch {
                what: format!(
                    "{what}: {} descriptor values are not whole rows of {dim}",
                    d.len()
                ),
            });
        }
        if d.iter().any(|v| !v.is_finite()) {
            return Err(MatchingError::NonFinite { what });
        }
        Ok(Mat::from_fn(d.len() / dim, dim, |i, j| {
            d[i * dim + j] as f64
        }))
    };
    let q = matrix(desc_x, "source descriptors")?;
    let data = matrix(desc_y, "target descriptors")?;
    Ok(nearest_rows(q.as_ref(), data.as_ref())?.0)
}

/// The map X -> Y (for each source vertex x the target vertex y) from C_XY by spectral nearest
/// neighbour with the adjoint C_YX = C_XY^T: T(x) = argmin_y |Phi_X[x, :k_X] - (Phi_Y[:, :k_Y] C_XY)[y]|.
/// Uses the first k_X = c_xy.ncols() columns of `phi_x` and the first k_Y = c_xy.nrows() of `phi_y`.
pub fn point_map_from_fmap(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    c_xy: MatRef<'_, f64>,
) -> Result<Vec<u32>, MatchingError> {
    Ok(point_map_from_fmap_with_residuals(phi_x, phi_y, c_xy)?.0)
}

/// As `point_map_from_fmap`, also returning the squared spectral residual
/// |Phi_X[x] - (Phi_Y C_XY)[T(x)]|^2 of each source vertex (the input of `confidence`).
pub fn point_map_from_fmap_with_residuals(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    c_xy: MatRef<'_, f64>,
) -> Result<(Vec<u32>, Vec<f64>), MatchingError> {
    check_basis_and_fmap(phi_x, phi_y, c_xy)?;
    let kx = c_xy.ncols();
    let data = target_embedding(phi_y, c_xy);
    nearest_rows(phi_x.subcols(0, kx), data.as_ref())
}

/// Rows of Phi_Y[:, :k_Y] C_XY (n_Y x k_X): the target vertices expressed in source coefficients.
pub(crate) fn target_embedding(phi_y: MatRef<'_, f64>, c_xy: MatRef<'_, f64>) -> Mat<f64> {
    let (ky, kx) = (c_xy.nrows(), c_xy.ncols());
    let mut data = Mat::<f64>::zeros(phi_y.nrows(), kx);
    matmul(
        data.as_mut(),
        Accum::Replace,
        phi_y.subcols(0, ky),
        c_xy,
        1.0,
        Par::rayon(0),
    );
    data
}

/// The pullback map T: Y -> X (for each target vertex y a source vertex x) that C_XY represents
/// directly (METHOD.md section 6): T(y) = argmin_x |Phi_Y[y, :k_Y] - (Phi_X[:, :k_X] C_XY^T)[x]|.
pub fn pullback_map_from_fmap(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    c_xy: MatRef<'_, f64>,
) -> Result<Vec<u32>, MatchingError> {
    check_basis_and_fmap(phi_x, phi_y, c_xy)?;
    let (ky, kx) = (c_xy.nrows(), c_xy.ncols());
    let mut data = Mat::<f64>::zeros(phi_x.nrows(), ky);
    matmul(
        data.as_mut(),
        Accum::Replace,
        phi_x.subcols(0, kx),
        c_xy.transpose(),
        1.0,
        Par::rayon(0),
    );
    Ok(nearest_rows(phi_y.subcols(0, ky), data.as_ref())?.0)
}

fn check_map(
    map: &[u32],
    n_from: usize,
    n_to: usize,
    what: &'static str,
) -> Result<(), MatchingError> {
    if map.len() != n_from {
        return Err(MatchingError::DimensionMismatch {
            what: format!(
                "{what} has {} entries, the shape it starts from has {n_from} vertices",
                map.len()
            ),
        });
    }
    if let Some(&bad) = map.iter().find(|&&v| v as usize >= n_to) {
        return Err(MatchingError::IndexOutOfRange {
            what,
            index: bad as usize,
            len: n_to,
        });
    }
    Ok(())
}

fn check_mass(mass: &[f64], n: usize, what: &'static str) -> Result<(), MatchingError> {
    if mass.len() != n {
        return Err(MatchingError::DimensionMismatch {
            what: format!("{what} has {} entries for {n} vertices", mass.len()),
        });
    }
    if mass.iter().any(|m| !m.is_finite() || *m < 0.0) {
        return Err(MatchingError::NonFinite { what });
    }
    Ok(())
}

/// The weighted gather product sum_v w_v Phi_a[v, :k_a]^T Phi_b[map[v], :k_b],
/// the k_a x k_b matrix G^T W with W = diag(w) Phi_a and G the gathered rows of Phi_b.
fn weighted_gather_product(
    phi_a: MatRef<'_, f64>,
    w: &[f64],
    phi_b: MatRef<'_, f64>,
    map: &[u32],
    ka: usize,
    kb: usize,
) -> Mat<f64> {
    let n = phi_a.nrows();
    let wa = Mat::<f64>::from_fn(n, ka, |i, j| w[i] * phi_a[(i, j)]);
    let gb = Mat::<f64>::from_fn(n, kb, |i, j| phi_b[(map[i] as usize, j)]);
    let mut c = Mat::<f64>::zeros(ka, kb);
    matmul(
        c.as_mut(),
        Accum::Replace,
        wa.transpose(),
        gb.as_ref(),
        1.0,
        Par::rayon(0),
    );
    c
}

/// The functional map (C_XY convention, k_Y x k_X) of a map T: X -> Y: the coefficient matrix of the
/// area-weighted pushforward, i.e. the adjoint of the pullback C_YX = Phi_X^T M_X Pi Phi_Y:
/// C_XY[a, b] = sum_x m_x Phi_Y[T(x), a] Phi_X[x, b]. For a bijective isometry this is the ground-truth
/// C_XY; `point_map_from_fmap` inverts it.
pub fn fmap_from_point_map(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    mass_x: &[f64],
    map_xy: &[u32],
    k_x: usize,
    k_y: usize,
) -> Result<Mat<f64>, MatchingError> {
    check_k(k_x, phi_x.ncols(), "k_x")?;
    check_k(k_y, phi_y.ncols(), "k_y")?;
    check_mass(mass_x, phi_x.nrows(), "source mass")?;
    check_map(map_xy, phi_x.nrows(), phi_y.nrows(), "map X -> Y")?;
    // C_YX = Phi_X^T M_X Pi Phi_Y (k_X x k_Y), returned transposed
    Ok(
        weighted_gather_product(phi_x, mass_x, phi_y, map_xy, k_x, k_y)
            .transpose()
            .to_owned(),
    )
}

fn check_k(k: usize, avail: usize, what: &str) -> Result<(), MatchingError> {
    if k == 0 || k > avail {
        return Err(MatchingError::InvalidParameter {
            what: format!("{what} = {k}, the basis has {avail} columns"),
        });
    }
    Ok(())
}

/// The functional map C_XY = Phi_Y^T M_Y Pi Phi_X (k_Y x k_X) represented by the pullback of a map
/// T: Y -> X (Pi[y, T(y)] = 1): the least-squares coefficients of f o T in the M_Y-orthonormal basis.
pub fn fmap_from_pullback_map(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    mass_y: &[f64],
    map_yx: &[u32],
    k_x: usize,
    k_y: usize,
) -> Result<Mat<f64>, MatchingError> {
    check_k(k_x, phi_x.ncols(), "k_x")?;
    check_k(k_y, phi_y.ncols(), "k_y")?;
    check_mass(mass_y, phi_y.nrows(), "target mass")?;
    check_map(map_yx, phi_y.nrows(), phi_x.nrows(), "map Y -> X")?;
    Ok(weighted_gather_product(
        phi_y, mass_y, phi_x, map_yx, k_y, k_x,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute_force(q: MatRef<'_, f64>, d: MatRef<'_, f64>) -> (Vec<u32>, Vec<f64>) {
        let mut idx = Vec::new();
        let mut dist = Vec::new();
        for i in 0..q.nrows() {
            let mut best = (0u32, f64::INFINITY);
            for j in 0..d.nrows() {
                let s: f64 = (0..q.ncols())
                    .map(|c| (q[(i, c)] - d[(j, c)]).powi(2))
                    .sum();
                if s < best.1 {
                    best = (j as u32, s);
                }
            }
            idx.push(best.0);
            dist.push(best.1);
        }
        (idx, dist)
    }

    #[test]
    fn nearest_rows_equals_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // several blocks, a partial last block, duplicate data rows (ties -> smallest index)
        for &(nq, nd, k) in &[(700usize, 900usize, 17usize), (5, 3, 1), (300, 1000, 60)] {
            let q = Mat::<f64>::from_fn(nq, k, |_, _| rng.random_range(-1.0..1.0));
            let mut d = Mat::<f64>::from_fn(nd, k, |_, _| rng.random_range(-1.0..1.0));
            if nd > 10 {
                for c in 0..k {
                    d[(nd - 1, c)] = d[(3, c)];
                }
            }
            let (i1, d1) = nearest_rows(q.as_ref(), d.as_ref()).unwrap();
            let (i2, d2) = brute_force(q.as_ref(), d.as_ref());
            assert_eq!(i1, i2);
            for (a, b) in d1.iter().zip(&d2) {
                assert!((a - b).abs() <= 1e-12 * (1.0 + b));
            }
        }
        // a query equal to a data row: index of that row, distance exactly 0
        let d = Mat::<f64>::from_fn(50, 4, |i, j| (i * 7 + j) as f64 * 0.1);
        let q = d.subrows(20, 3).to_owned();
        let (i, dist) = nearest_rows(q.as_ref(), d.as_ref()).unwrap();
        assert_eq!(i, vec![20, 21, 22]);
        assert_eq!(dist, vec![0.0; 3]);
    }

    #[test]
    fn nearest_rows_rejects_bad_input() {
        let a = Mat::<f64>::zeros(3, 2);
        let b = Mat::<f64>::zeros(3, 3);
        assert!(matches!(
            nearest_rows(a.as_ref(), b.as_ref()),
            Err(MatchingError::DimensionMismatch { .. })
        ));
        let e = Mat::<f64>::zeros(0, 2);
        assert!(matches!(
            nearest_rows(a.as_ref(), e.as_ref()),
            Err(MatchingError::Empty { .. })
        ));
        let mut n = Mat::<f64>::zeros(3, 2);
        n[(1, 1)] = f64::NAN;
        assert!(matches!(
            nearest_rows(a.as_ref(), n.as_ref()),
            Err(MatchingError::NonFinite { .. })
        ));
        let phi = Mat::<f64>::identity(3, 3);
        let c = Mat::<f64>::identity(4, 4);
        assert!(point_map_from_fmap(phi.as_ref(), phi.as_ref(), c.as_ref()).is_err());
        assert!(
            fmap_from_point_map(phi.as_ref(), phi.as_ref(), &[1.0; 3], &[0, 1, 3], 2, 2).is_err()
        );
        assert!(fmap_from_point_map(phi.as_ref(), phi.as_ref(), &[1.0; 3], &[0, 1], 2, 2).is_err());
    }
}
