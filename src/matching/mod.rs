//! From a functional map to a vertex-to-vertex map (METHOD.md section 6).
//!
//! Conventions used throughout (X = source shape, Y = target shape):
//! - `phi_x` (n_X x k_X) and `phi_y` (n_Y x k_Y) are M-orthonormal eigenbases (Phi^T M Phi = I).
//! - `c_xy` (k_Y x k_X) maps X-coefficients to Y-coefficients: a function f = Phi_X a on X corresponds
//!   to Phi_Y (C_XY a) on Y (the convention of FM-Net and of METHOD.md section 5).
//! - A *point map* is a `Vec<u32>`; `map_xy[x] = y` sends source vertex x to target vertex y. This is
//!   the answer users want. A map Y -> X (`map_yx`) is called a *pullback map* here, because it is the
//!   map whose pullback f -> f o T carries functions on X to functions on Y, i.e. the map that C_XY
//!   represents directly.
//!
//! - `point_map`: spectral nearest neighbour in both directions, and the functional map induced by a
//!   point map; `nearest_rows` (exact, blocked matrix products).
//! - `zoomout`: ZoomOut refinement (Melzi et al. 2019).
//! - `confidence`: a per-vertex confidence for a map.
//! - `orientation`: whether a map keeps left and right (intrinsic maps cannot tell).

pub mod confidence;
pub mod orientation;
pub mod point_map;
pub mod zoomout;

pub use confidence::{confidence_from_residuals, map_confidence};
pub use orientation::{local_orientation, orientation_score, OrientationScore};
pub use point_map::{
    descriptor_point_map, fmap_from_point_map, fmap_from_pullback_map, nearest_rows,
    point_map_from_fmap, point_map_from_fmap_with_residuals, pullback_map_from_fmap,
};
pub use zoomout::{
    farthest_point_sample, slanted_k, zoomout, zoomout_sampled, zoomout_slanted,
    zoomout_slanted_cancellable, ZoomOutInit, ZoomOutParams, ZoomOutResult, ZoomOutSample,
};

/// Everything that can be wrong with the inputs of the matching functions.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum MatchingError {
    #[error("dimension mismatch: {what}")]
    DimensionMismatch { what: String },
    #[error("{what} is empty")]
    Empty { what: &'static str },
    #[error("{what} contains a NaN or infinite value")]
    NonFinite { what: &'static str },
    #[error("{what}: index {index} is out of range (must be below {len})")]
    IndexOutOfRange {
        what: &'static str,
        index: usize,
        len: usize,
    },
    #[error("invalid parameter: {what}")]
    InvalidParameter { what: String },
    #[error("{what} has {len} rows, more than the u32 index range")]
    TooLarge { what: &'static str, len: usize },
    #[error(transparent)]
    Cancelled(#[from] crate::cancel::Cancelled),
}

pub(crate) fn check_finite(
    m: faer::MatRef<'_, f64>,
    what: &'static str,
) -> Result<(), MatchingError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(MatchingError::NonFinite { what });
            }
        }
    }
    Ok(())
}
