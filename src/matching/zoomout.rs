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
    if !(slope > 0.0 && slope <= 1.0) {
        return Err(MatchingError::InvalidParameter {
            what: format!("ZoomOut's slope must lie in (0, 1] (got {slope})"),
        });
    }
    let kx = |k: usize| slanted_k(k, slope);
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
    if k_end > phi_x.ncols() || k_end > phi_y.ncols() {
        return Err(MatchingError::InvalidParameter {
            what: format!(
                "k_end = {k_end} but the bases have {} (X) and {} (Y) eigenvectors",
                phi_x.ncols(),
                phi_y.ncols()
            ),
        });
    }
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
            let m = point_map_from_fmap(phi_x, phi_y, first)?;
            if k_start == k_end {
                return Ok(ZoomOutResult {
                    map_xy: m,
                    c_xy: first.to_owned(),
                    ks: vec![k_start],
                });
            }
            k = (k_start + step).min(k_end);
            m
        }
        ZoomOutInit::PointMap(m) => m.to_vec(),
    };
    let mut ks = Vec::new();
    loop {
        cancel.check()?;
        let c = fmap_from_point_map(phi_x, phi_y, mass_x, &map, kx(k), k)?;
        map = point_map_from_fmap(phi_x, phi_y, c.as_ref())?;
        ks.push(k);
        if k == k_end {
            return Ok(ZoomOutResult {
                map_xy: map,
                c_xy: c,
                ks,
            });
        }
        k = (k + step).min(k_end);
    }
}
