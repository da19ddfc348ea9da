//! ZoomOut (Melzi, Ren, Rodolà, Sharma, Wonka, Ovsjanikov, "ZoomOut: spectral upsampling for efficient
//! shape correspondence", SIGGRAPH Asia 2019).
//!
//! Starting from a small functional map (k0 x k0) or a point map, alternate
//!   point map  T_k  = spectral nearest neighbour of C_k                         (`point_map`)
//!   functional map C_{k+s} = Phi_Y[:, :k+s]^T M_Y Pi_T Phi_X[:, :k+s]           (`fmap_from_*`)
//! growing the basis by `step` each time up to k_max, then a last point map from C_{k_max}.
//! The paper uses step 1; a larger step costs proportionally fewer nearest-neighbour searches.
//!
//! Here the iterated map is X -> Y (for each source vertex a target vertex), so the map's own
//! pullback is C_YX; C_XY is carried as its adjoint C_YX^T (see `point_map` module docs), which is what
//! `point_map_from_fmap` consumes. For the map Y -> X, call with the shapes swapped.

use super::point_map::{fmap_from_point_map, point_map_from_fmap};
use super::MatchingError;
use crate::cancel::Cancel;
use faer::{Mat, MatRef};
use serde::{Deserialize, Serialize};

/// ZoomOut parameters: basis sizes k (number of eigenvectors used on both shapes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ZoomOutParams {
    /// First basis size (the initial C is cut to k_start x k_start). The paper: 20-30 or less.
    pub k_start: usize,
    /// Final basis size (at most the number of eigenvectors given).
    pub k_end: usize,
    /// Growth per iteration (the paper: 1).
    pub step: usize,
}

impl Default for ZoomOutParams {
    /// k 20 -> 150 in steps of 5: 27 nearest-neighbour searches instead of 131. In
    /// tests/matching.rs (sphere, graph Laplacian, noisy start) step 5 reached the same exact map as
    /// step 1; on real pairs compare both before relying on it.
    fn default() -> Self {
        ZoomOutParams {
            k_start: 20,
            k_end: 150,
            step: 5,
        }
    }
}

/// Where ZoomOut starts.
#[derive(Clone, Copy, Debug)]
pub enum ZoomOutInit<'a> {
    /// A functional map C_XY (k_Y x k_X, at least k_start x k_start); its top-left k_start block is used.
    Fmap(MatRef<'a, f64>),
    /// A point map X -> Y (`map[x] = y`).
    PointMap(&'a [u32]),
}

/// ZoomOut output.
#[derive(Clone, Debug)]
pub struct ZoomOutResult {
    /// The final map X -> Y (`map_xy[x] = y`).
    pub map_xy: Vec<u32>,
    /// The final functional map, k_end x k_end (k_end x round(k_end slope) for
    /// [`zoomout_slanted`]), in the C_XY convention (adjoint of the pullback of the last map before
    /// the final nearest-neighbour step); `map_xy == point_map_from_fmap(.., c_xy)`.
    pub c_xy: Mat<f64>,
    /// Basis sizes visited (the target's), in order.
    pub ks: Vec<usize>,
}

/// ZoomOut refinement of a map X -> Y. `mass_x` is the lumped mass of X (the M_X of the pullback).
pub fn zoomout(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    mass_x: &[f64],
    init: ZoomOutInit<'_>,
    params: &ZoomOutParams,
) -> Result<ZoomOutResult, MatchingError> {
    zoomout_slanted(phi_x, phi_y, mass_x, init, params, 1.0)
}

/// The source basis size that goes with `k` target functions under `slope`: `round(k slope)`, at
/// least 1 (`slope = 1`: k).
pub fn slanted_k(k: usize, slope: f64) -> usize {
    if slope == 1.0 {
        return k;
    }
    ((k as f64 * slope).round() as usize).clamp(1, k)
}

/// ZoomOut with a slanted functional map: at each size k the target's basis has k functions and the
/// source's [`slanted_k`]`(k, slope)`, so the maps are k x round(k slope) (C_XY convention). For a
/// source that is a part of the target, `slope` = area(X) / area(Y) (at one scale) pairs
/// eigenfunctions of equal frequency (Weyl's law, lambda_i ~ 4 pi i / area; the slanted diagonal of
/// partial functional maps, Rodola et al. 2017). `slope` in (0, 1]; 1 is [`zoomout`].
pub fn zoomout_slanted(
    phi_x: MatRef<'_, f64>,
    phi_y: MatRef<'_, f64>,
    mass_x: &[f64],
    init: ZoomOutInit<'_>,
    params: &ZoomOutParams,
    slope: f64,
) -> Result<ZoomOutResult, MatchingError> {
    zoomout_slanted_cancellable(
        (phi_x, phi_y),
        mass_x,
        init,
        params,
        slope,
        &Cancel::never(),
    )
}

/// [`zoomout_slanted`] that stops before each round once `cancel` is set
/// ([`MatchingError::Cancelled`]); `(phi_x, phi_y)` are the two shapes' bases.
pub fn zoomout_slanted_cancellable(
    (phi_x, phi_y): (MatRef<'_, f64>, MatRef<'_, f64>),
    mass_x: &[f64],
    init: ZoomOutInit<'_>,
    params: &ZoomOutParams,
    slope: f64,
    cancel: &Cancel,
) -> Result<ZoomOutResult, MatchingError> {
    check_params(params, slope, (phi_x.ncols(), phi_y.ncols()))?;
    let (c_xy, ks) = rounds((phi_x, phi_y), mass_x, init, params, slope, cancel)?;
    let map_xy = point_map_from_fmap(phi_x, phi_y, c_xy.as_ref())?;
    Ok(ZoomOutResult { map_xy, c_xy, ks })
}

/// ZoomOut whose rounds run on [`ZoomOutSample`]'s vertices (the acceleration Melzi et al. 2019
/// describe: iterate on a few thousand samples of each shape, then map every vertex), each round's
/// search costing (samples / n)^2 of the full one. The samples' functional maps are estimated with
/// their Voronoi cells' mass as quadrature weights. The last [`FULL_ROUNDS`] rounds run on every
/// vertex, from the map of the last sampled C on, and the k_end functional map's nearest-neighbour
/// map is returned, as in [`zoomout_slanted_cancellable`]
/// (`map_xy == point_map_from_fmap(phi_x, phi_y, c_xy)`).
pub fn zoomout_sampled(
    sample: &ZoomOutSample,
    (phi_x, phi_y): (MatRef<'_, f64>, MatRef<'_, f64>),
    init: ZoomOutInit<'_>,
    params: &ZoomOutParams,
    slope: f64,
    cancel: &Cancel,
) -> Result<ZoomOutResult, MatchingError> {
    check_params(params, slope, (phi_x.ncols(), phi_y.ncols()))?;
    if sample.phi_x.ncols() != phi_x.ncols()
        || sample.phi_y.ncols() != phi_y.ncols()
        || sample.target_cell.len() != phi_y.nrows()
        || sample.source.iter().any(|&x| x as usize >= phi_x.nrows())
    {
        return Err(MatchingError::DimensionMismatch {
            what: "the ZoomOut sample was drawn for other bases".into(),
        });
    }
    let restricted: Vec<u32>;
    let init = match init {
        ZoomOutInit::Fmap(c) => ZoomOutInit::Fmap(c),
        ZoomOutInit::PointMap(m) => {
            if m.len() != phi_x.nrows() || m.iter().any(|&y| y as usize >= phi_y.nrows()) {
                return Err(MatchingError::DimensionMismatch {
                    what: format!(
                        "the initial map has {} entries for {} source vertices, or a target \
                         index beyond {}",
                        m.len(),
                        phi_x.nrows(),
                        phi_y.nrows()
                    ),
                });
            }
            restricted = sample
                .source
                .iter()
                .map(|&x| sample.target_cell[m[x as usize] as usize])
                .collect();
            ZoomOutInit::PointMap(&restricted)
        }
    };
    // the last FULL_ROUNDS rounds on every vertex: their functional maps come from the whole map,
    // not the samples' (docs/RESULTS.md "ZoomOut on a sample")
    let mut sizes = vec![params.k_start];
    while let Some(&k) = sizes.last().filter(|&&k| k < params.k_end) {
        sizes.push((k + params.step).min(params.k_end));
    }
    let split = sizes.len().saturating_sub(FULL_ROUNDS).max(1);
    let sampled_params = ZoomOutParams {
        k_end: sizes[split - 1],
        ..*params
    };
    let (mut c_xy, mut ks) = rounds(
        (sample.phi_x.as_ref(), sample.phi_y.as_ref()),
        &sample.mass_x,
        init,
        &sampled_params,
        slope,
        cancel,
    )?;
    if split < sizes.len() {
        // the same rounds on every vertex, from the last sampled C
        let full_params = ZoomOutParams {
            k_start: sizes[split - 1],
            ..*params
        };
        let (c_full, ks_full) = rounds(
            (phi_x, phi_y),
            &sample.full_mass_x,
            ZoomOutInit::Fmap(c_xy.as_ref()),
            &full_params,
            slope,
            cancel,
        )?;
        c_xy = c_full;
        ks.extend(ks_full);
    }
    let map_xy = point_map_from_fmap(phi_x, phi_y, c_xy.as_ref())?;
    Ok(ZoomOutResult { map_xy, c_xy, ks })
}

/// How many of [`zoomout_sampled`]'s last rounds run on every vertex: with one, a quarter of a
/// sphere's vertices as samples left 12 % of them a neighbour away from the exact map; with three,
/// none (tests/matching.rs `sampled_zoomout_recovers_a_correct_map_from_a_noisy_one`).
const FULL_ROUNDS: usize = 3;

/// The checks every ZoomOut entry makes of its parameters against bases with `(k_x, k_y)` columns.
fn check_params(
    params: &ZoomOutParams,
    slope: f64,
    (k_x, k_y): (usize, usize),
) -> Result<(), MatchingError> {
    if !(slope > 0.0 && slope <= 1.0) {
        return Err(MatchingError::InvalidParameter {
            what: format!("ZoomOut's slope must lie in (0, 1] (got {slope})"),
        });
    }
    let ZoomOutParams {
        k_start,
        k_end,
        step,
    } = *params;
    if step == 0 || k_start == 0 || k_start > k_end {
        return Err(MatchingError::InvalidParameter {
            what: format!(
                "ZoomOut needs 0 < k_start <= k_end and step > 0 (got {k_start}, {k_end}, {step})"
            ),
        });
    }
    if k_end > k_x || k_end > k_y {
        return Err(MatchingError::InvalidParameter {
            what: format!(
                "k_end = {k_end} but the bases have {k_x} (X) and {k_y} (Y) eigenvectors"
            ),
        });
    }
    Ok(())
}

/// ZoomOut's rounds up to the last functional map (k_end x round(k_end slope), C_XY convention)
/// and the basis sizes visited; its nearest-neighbour map is the caller's to take.
fn rounds(
    (phi_x, phi_y): (MatRef<'_, f64>, MatRef<'_, f64>),
    mass_x: &[f64],
    init: ZoomOutInit<'_>,
    params: &ZoomOutParams,
    slope: f64,
    cancel: &Cancel,
) -> Result<(Mat<f64>, Vec<usize>), MatchingError> {
    let kx = |k: usize| slanted_k(k, slope);
    let ZoomOutParams {
        k_start,
        k_end,
        step,
    } = *params;
    // With an initial C of size k_start the first map comes from it and the first C built is the next
    // size; with an initial point map the first C built has size k_start.
    let mut k = k_start;
    let mut map = match init {
        ZoomOutInit::Fmap(c) => {
            if c.nrows() < k_start || c.ncols() < k_start {
                return Err(MatchingError::DimensionMismatch {
                    what: format!(
                        "initial C is {} x {}, smaller than k_start = {k_start}",
                        c.nrows(),
                        c.ncols()
                    ),
                });
            }
            let first = c.submatrix(0, 0, k_start, kx(k_start));
            if k_start == k_end {
                return Ok((first.to_owned(), vec![k_start]));
            }
            k = (k_start + step).min(k_end);
            point_map_from_fmap(phi_x, phi_y, first)?
        }
        ZoomOutInit::PointMap(m) => m.to_vec(),
    };
    let mut ks = Vec::new();
    loop {
        cancel.check()?;
        let c = fmap_from_point_map(phi_x, phi_y, mass_x, &map, kx(k), k)?;
        ks.push(k);
        if k == k_end {
            return Ok((c, ks));
        }
        map = point_map_from_fmap(phi_x, phi_y, c.as_ref())?;
        k = (k + step).min(k_end);
    }
}

/// The vertices [`zoomout_sampled`] iterates on: a farthest-point sample of each shape (Euclidean,
/// [`farthest_point_sample`]), the bases' rows at those vertices, the source samples' Voronoi-cell
/// mass, and for each target vertex its nearest target sample (to carry a whole map onto the
/// samples).
#[derive(Clone, Debug)]
pub struct ZoomOutSample {
    source: Vec<u32>,
    target_cell: Vec<u32>,
    phi_x: Mat<f64>,
    phi_y: Mat<f64>,
    mass_x: Vec<f64>,
    full_mass_x: Vec<f64>,
}

impl ZoomOutSample {
    /// Samples `count` vertices of each shape (all of a shape with fewer). `positions_*` are the
    /// shapes' vertex positions, in the bases' row order.
    pub fn new(
        (phi_x, phi_y): (MatRef<'_, f64>, MatRef<'_, f64>),
        mass_x: &[f64],
        (positions_x, positions_y): (&[[f64; 3]], &[[f64; 3]]),
        count: usize,
    ) -> Result<Self, MatchingError> {
        if positions_x.len() != phi_x.nrows() || positions_y.len() != phi_y.nrows() {
            return Err(MatchingError::DimensionMismatch {
                what: format!(
                    "{} and {} positions for bases of {} and {} rows",
                    positions_x.len(),
                    positions_y.len(),
                    phi_x.nrows(),
                    phi_y.nrows()
                ),
            });
        }
        if mass_x.len() != phi_x.nrows() {
            return Err(MatchingError::DimensionMismatch {
                what: format!(
                    "{} masses for {} source vertices",
                    mass_x.len(),
                    phi_x.nrows()
                ),
            });
        }
        if count == 0 || positions_x.is_empty() || positions_y.is_empty() {
            return Err(MatchingError::Empty {
                what: "ZoomOut sample",
            });
        }
        let (source, source_cell) = farthest_point_sample(positions_x, count);
        let (target, target_cell) = farthest_point_sample(positions_y, count);
        let mut cell_mass = vec![0.0; source.len()];
        for (v, &c) in source_cell.iter().enumerate() {
            cell_mass[c as usize] += mass_x[v];
        }
        let rows = |phi: MatRef<'_, f64>, at: &[u32]| {
            Mat::from_fn(at.len(), phi.ncols(), |i, j| phi[(at[i] as usize, j)])
        };
        Ok(ZoomOutSample {
            phi_x: rows(phi_x, &source),
            phi_y: rows(phi_y, &target),
            source,
            target_cell,
            mass_x: cell_mass,
            full_mass_x: mass_x.to_vec(),
        })
    }

    /// How many vertices of (source, target) the rounds run on.
    pub fn sizes(&self) -> (usize, usize) {
        (self.phi_x.nrows(), self.phi_y.nrows())
    }
}

/// `count` vertices by Euclidean farthest-point sampling (all of them when there are fewer), and
/// each vertex's nearest sample (an index into the samples; ties to the earlier sample). The first
/// sample is the vertex farthest from the centroid and each next one the vertex farthest from the
/// samples so far (ties to the smaller index), so the sample does not depend on the vertex order
/// beyond ties, nor on rotation, translation or scale.
pub fn farthest_point_sample(positions: &[[f64; 3]], count: usize) -> (Vec<u32>, Vec<u32>) {
    let n = positions.len();
    let count = count.min(n);
    if count == 0 {
        return (Vec::new(), vec![0; n]);
    }
    let d2 = |a: &[f64; 3], b: &[f64; 3]| {
        (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
    };
    let mut centroid = [0.0; 3];
    for p in positions {
        for c in 0..3 {
            centroid[c] += p[c] / n as f64;
        }
    }
    let farthest = |dist: &[f64]| {
        let mut best = 0;
        for (i, &d) in dist.iter().enumerate() {
            if d > dist[best] {
                best = i;
            }
        }
        best
    };
    let from_centroid: Vec<f64> = positions.iter().map(|p| d2(p, &centroid)).collect();
    let mut samples = vec![farthest(&from_centroid) as u32];
    let mut dist = vec![f64::INFINITY; n];
    let mut cell = vec![0u32; n];
    loop {
        let s = *samples.last().expect("one sample at least");
        let at = positions[s as usize];
        let index = (samples.len() - 1) as u32;
        for (v, p) in positions.iter().enumerate() {
            let d = d2(p, &at);
            if d < dist[v] {
                dist[v] = d;
                cell[v] = index;
            }
        }
        if samples.len() == count {
            return (samples, cell);
        }
        samples.push(farthest(&dist) as u32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize) -> Vec<[f64; 3]> {
        // a deterministic scatter on a twisted ribbon
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.618_033_988_75 % 1.0 * 6.0;
                let s = (i as f64 * 0.414_213_562_37) % 1.0;
                [t.cos() * (1.0 + s), t.sin() * (1.0 + s), 0.3 * t + s * s]
            })
            .collect()
    }

    #[test]
    fn farthest_point_sample_covers_the_cloud_with_distinct_samples() {
        let p = cloud(500);
        let (samples, cell) = farthest_point_sample(&p, 60);
        assert_eq!(samples.len(), 60);
        let mut sorted = samples.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 60, "samples repeat");
        for (i, &s) in samples.iter().enumerate() {
            assert_eq!(cell[s as usize] as usize, i, "a sample's cell is its own");
        }
        // each vertex's cell is its nearest sample
        let d2 = |a: [f64; 3], b: [f64; 3]| (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>();
        for (v, &c) in cell.iter().enumerate() {
            let own = d2(p[v], p[samples[c as usize] as usize]);
            let best = samples
                .iter()
                .map(|&s| d2(p[v], p[s as usize]))
                .fold(f64::MAX, f64::min);
            assert_eq!(own, best);
        }
        // asking for more than there are gives every vertex once
        let (every, _) = farthest_point_sample(&p[..20], 50);
        assert_eq!(every.len(), 20);
    }

    #[test]
    fn farthest_point_sample_does_not_depend_on_vertex_order_or_pose() {
        let p = cloud(400);
        let (samples, _) = farthest_point_sample(&p, 40);
        let reversed: Vec<[f64; 3]> = p.iter().rev().copied().collect();
        let (from_reversed, _) = farthest_point_sample(&reversed, 40);
        let back: Vec<u32> = from_reversed.iter().map(|&s| 399 - s).collect();
        assert_eq!(back, samples);
        // rotated about z by 90 degrees, scaled by 3 and moved
        let moved: Vec<[f64; 3]> = p
            .iter()
            .map(|q| [-3.0 * q[1] + 5.0, 3.0 * q[0], 3.0 * q[2] - 1.0])
            .collect();
        assert_eq!(farthest_point_sample(&moved, 40).0, samples);
    }

    #[test]
    fn a_sample_refuses_mismatched_inputs() {
        let phi = Mat::<f64>::identity(4, 2);
        let p = cloud(4);
        let mass = [0.25; 4];
        let ok = ZoomOutSample::new((phi.as_ref(), phi.as_ref()), &mass, (&p, &p), 2).unwrap();
        assert_eq!(ok.sizes(), (2, 2));
        let short = ZoomOutSample::new((phi.as_ref(), phi.as_ref()), &mass, (&p[..3], &p), 2);
        assert!(matches!(
            short,
            Err(MatchingError::DimensionMismatch { .. })
        ));
        let light = ZoomOutSample::new((phi.as_ref(), phi.as_ref()), &mass[..3], (&p, &p), 2);
        assert!(matches!(
            light,
            Err(MatchingError::DimensionMismatch { .. })
        ));
        let none = ZoomOutSample::new((phi.as_ref(), phi.as_ref()), &mass, (&p, &p), 0);
        assert!(matches!(none, Err(MatchingError::Empty { .. })));
    }
}
