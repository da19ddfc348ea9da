//! Evaluation of a vertex map T: X -> Y against ground truth (METHOD.md section 7).
//!
//! - Geodesic error e(x) = d_Y(T(x), g(x)) / sqrt(area(Y)) (`geodesic_errors`), distances on the
//!   target from the ground-truth point g(x) (one geodesic source per distinct g(x), batched).
//! - The cumulative curve: percentage of x with e(x) <= threshold (`error_curve`, thresholds 0..0.25).
//! - The symmetric-flip rate (`flip_stats`), see its docs for the definition.
//! - `EvalReport`: the figures in one serialisable value; `plot`: the curves as SVG.
//! - `baseline`: the descriptor-only ZoomOut baseline; `partial`: ground truth and statistics for
//!   partial sources (`mesh::cut`); `degrade`: what scanners and remeshers do to a clean mesh
//!   (noise, holes, pose, topological noise, remeshing), with the ground truth carried through.

pub mod baseline;
pub mod degrade;
pub mod partial;
pub mod plot;

use crate::geodesic::{GeodesicError, SourceDistances};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Sources per batched distance computation (columns of one multi-right-hand-side solve).
const SOURCE_BATCH: usize = 64;

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum EvalError {
    #[error("{what} has {len} entries, expected {expected}")]
    LengthMismatch {
        what: &'static str,
        len: usize,
        expected: usize,
    },
    #[error("{what}: vertex {index} is out of range (the target has {len} vertices)")]
    IndexOutOfRange {
        what: &'static str,
        index: usize,
        len: usize,
    },
    #[error("invalid parameter: {what}")]
    InvalidParameter { what: String },
    #[error(transparent)]
    Geodesic(#[from] GeodesicError),
}

/// Geodesic distances d(source, target) on Y for a list of (source, target) vertex pairs, grouping the
/// pairs by source so that each distinct source costs one column of a batched solve.
pub fn pair_distances(
    dist: &dyn SourceDistances,
    pairs: &[(u32, u32)],
) -> Result<Vec<f64>, EvalError> {
    let n = dist.n_vertices();
    let mut by_source: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (p, &(s, t)) in pairs.iter().enumerate() {
        for (v, what) in [(s, "source"), (t, "target")] {
            if v as usize >= n {
                return Err(EvalError::IndexOutOfRange {
                    what,
                    index: v as usize,
                    len: n,
                });
            }
        }
        by_source.entry(s).or_default().push(p);
    }
    let sources: Vec<u32> = by_source.keys().copied().collect();
    let mut out = vec![0.0; pairs.len()];
    for chunk in sources.chunks(SOURCE_BATCH) {
        let src: Vec<usize> = chunk.iter().map(|&s| s as usize).collect();
        let d = dist.distances_from(&src)?;
        for (col, s) in chunk.iter().enumerate() {
            for &p in &by_source[s] {
                out[p] = d[(pairs[p].1 as usize, col)];
            }
        }
    }
    Ok(out)
}

fn check_map(map: &[u32], n_x: usize, n_y: usize, what: &'static str) -> Result<(), EvalError> {
    if map.len() != n_x {
        return Err(EvalError::LengthMismatch {
            what,
            len: map.len(),
            expected: n_x,
        });
    }
    if let Some(&bad) = map.iter().find(|&&y| y as usize >= n_y) {
        return Err(EvalError::IndexOutOfRange {
            what,
            index: bad as usize,
            len: n_y,
        });
    }
    Ok(())
}

fn check_area(area_y: f64) -> Result<f64, EvalError> {
    if !(area_y.is_finite() && area_y > 0.0) {
        return Err(EvalError::InvalidParameter {
            what: format!("target area must be positive, got {area_y}"),
        });
    }
    Ok(area_y.sqrt())
}

/// Geodesic error of a map T: X -> Y against ground truth g: X -> Y (METHOD.md 7):
/// e(x) = d_Y(T(x), g(x)) / sqrt(area(Y)). `map[x] = T(x)`, `gt[x] = g(x)`, distances from g(x).
/// Infinite where T(x) lies on another connected component than g(x).
pub fn geodesic_errors(
    dist: &dyn SourceDistances,
    map: &[u32],
    gt: &[u32],
    area_y: f64,
) -> Result<Vec<f64>, EvalError> {
    let sqrt_area = check_area(area_y)?;
    let n_y = dist.n_vertices();
    check_map(map, map.len(), n_y, "map")?;
    check_map(gt, map.len(), n_y, "ground truth")?;
    let pairs: Vec<(u32, u32)> = gt.iter().zip(map).map(|(&g, &t)| (g, t)).collect();
    Ok(pair_distances(dist, &pairs)?
        .into_iter()
        .map(|d| d / sqrt_area)
        .collect())
}

/// The `n` thresholds 0, 0.25/(n-1), ..., 0.25 of the standard cumulative error curve.
pub fn default_thresholds(n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => (0..n).map(|i| 0.25 * i as f64 / (n - 1) as f64).collect(),
    }
}

/// Cumulative error curve: for each threshold, the percentage (0..100) of errors e(x) <= threshold.
pub fn error_curve(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    if errors.is_empty() {
        return vec![0.0; thresholds.len()];
    }
    let mut sorted: Vec<f64> = errors.to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    thresholds
        .iter()
        .map(|&t| 100.0 * sorted.partition_point(|&e| e <= t) as f64 / sorted.len() as f64)
        .collect()
}

/// Symmetric-flip statistics of a map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlipStats {
    /// Vertices counted: those whose ground-truth point is at least `min_separation` (in units of
    /// sqrt(area(Y))) from its mirror image; points near the symmetry plane cannot be flipped.
    pub eligible: usize,
    /// Eligible vertices mapped closer to the mirror image than to the true point.
    pub flipped: usize,
    /// flipped / eligible (0 when none is eligible).
    pub rate: f64,
    pub min_separation: f64,
}

/// Symmetric-flip rate. With the ground truth g(x) and its mirror image s(x) on Y (the `.sym.vts`
/// correspondence), x is *flipped* when T(x) is geodesically closer to s(x) than to g(x):
/// d_Y(T(x), s(x)) < d_Y(T(x), g(x)). Vertices with d_Y(g(x), s(x)) < min_separation * sqrt(area(Y))
/// lie near the symmetry plane, where "left" and "right" are the same point within the map's accuracy;
/// they are excluded. A typical `min_separation` is 0.05.
pub fn flip_stats(
    dist: &dyn SourceDistances,
    map: &[u32],
    gt: &[u32],
    gt_sym: &[u32],
    area_y: f64,
    min_separation: f64,
) -> Result<FlipStats, EvalError> {
    let sqrt_area = check_area(area_y)?;
    if !(min_separation.is_finite() && min_separation >= 0.0) {
        return Err(EvalError::InvalidParameter {
            what: format!("min_separation must be >= 0, got {min_separation}"),
        });
    }
    let n_y = dist.n_vertices();
    let n = map.len();
    check_map(map, n, n_y, "map")?;
    check_map(gt, n, n_y, "ground truth")?;
    check_map(gt_sym, n, n_y, "symmetric ground truth")?;
    let mut pairs = Vec::with_capacity(3 * n);
    for x in 0..n {
        pairs.push((gt[x], map[x]));
        pairs.push((gt_sym[x], map[x]));
        pairs.push((gt[x], gt_sym[x]));
    }
    let d = pair_distances(dist, &pairs)?;
    let (mut eligible, mut flipped) = (0, 0);
    for x in 0..n {
        let (d_true, d_sym, sep) = (d[3 * x], d[3 * x + 1], d[3 * x + 2]);
        if sep >= min_separation * sqrt_area {
            eligible += 1;
            if d_sym < d_true {
                flipped += 1;
            }
        }
    }
    let rate = if eligible > 0 {
        flipped as f64 / eligible as f64
    } else {
        0.0
    };
    Ok(FlipStats {
        eligible,
        flipped,
        rate,
        min_separation,
    })
}

/// The figures of one evaluation, serialisable to JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Free text naming the pair or dataset and its version (e.g. "FAUST remeshed 5k, 080 -> 081").
    pub name: String,
    /// How geodesics were computed (from `SourceDistances::method`).
    pub geodesic_method: String,
    pub n_vertices: usize,
    /// mean e(x) (in units of sqrt(area(Y))) and the same x 100 as tables quote it.
    pub mean_error: f64,
    pub mean_error_x100: f64,
    pub median_error: f64,
    pub max_error: f64,
    /// The cumulative curve: `curve_percent[i]` percent of vertices have e(x) <= `thresholds[i]`.
    pub thresholds: Vec<f64>,
    pub curve_percent: Vec<f64>,
    pub flip: Option<FlipStats>,
}

impl EvalReport {
    /// Summarise per-vertex errors (finite or infinite) with the curve at `thresholds`.
    pub fn from_errors(
        name: &str,
        geodesic_method: &str,
        errors: &[f64],
        thresholds: &[f64],
        flip: Option<FlipStats>,
    ) -> Self {
        let n = errors.len();
        let mut sorted = errors.to_vec();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let mean = if n > 0 {
            errors.iter().sum::<f64>() / n as f64
        } else {
            0.0
        };
        let median = match n {
            0 => 0.0,
            _ if n % 2 == 1 => sorted[n / 2],
            _ => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
        };
        EvalReport {
            name: name.to_string(),
            geodesic_method: geodesic_method.to_string(),
            n_vertices: n,
            mean_error: mean,
            mean_error_x100: 100.0 * mean,
            median_error: median,
            max_error: sorted.last().copied().unwrap_or(0.0),
            thresholds: thresholds.to_vec(),
            curve_percent: error_curve(errors, thresholds),
            flip,
        }
    }
}

/// The whole evaluation of a map X -> Y: geodesic errors, the 101-point curve over 0..0.25 and, when the
/// symmetric ground truth is given, the flip rate (min_separation 0.05).
pub fn evaluate(
    name: &str,
    dist: &dyn SourceDistances,
    map: &[u32],
    gt: &[u32],
    gt_sym: Option<&[u32]>,
    area_y: f64,
) -> Result<EvalReport, EvalError> {
    let errors = geodesic_errors(dist, map, gt, area_y)?;
    let flip = match gt_sym {
        Some(s) => Some(flip_stats(dist, map, gt, s, area_y, 0.05)?),
        None => None,
    };
    Ok(EvalReport::from_errors(
        name,
        &dist.method(),
        &errors,
        &default_thresholds(101),
        flip,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;

    /// Points on a line 0, 1, 2, ... with d(i, j) = |i - j|: an exact oracle.
    struct Line(usize);
    impl SourceDistances for Line {
        fn n_vertices(&self) -> usize {
            self.0
        }
        fn distances_from(&self, sources: &[usize]) -> Result<Mat<f64>, GeodesicError> {
            Ok(Mat::from_fn(self.0, sources.len(), |i, j| {
                (i as f64 - sources[j] as f64).abs()
            }))
        }
        fn method(&self) -> String {
            "exact (line)".into()
        }
    }

    #[test]
    fn errors_curve_and_flips_on_a_line() {
        let d = Line(200);
        let gt: Vec<u32> = (0..200).collect();
        // perfect map: zero error, curve at 100% from threshold 0
        let e = geodesic_errors(&d, &gt, &gt, 4.0).unwrap();
        assert!(e.iter().all(|&v| v == 0.0));
        let r = EvalReport::from_errors("perfect", &d.method(), &e, &default_thresholds(101), None);
        assert_eq!(r.curve_percent[0], 100.0);
        assert_eq!(r.mean_error_x100, 0.0);
        // map shifted by 3 (clamped): error 3 / sqrt(4) = 1.5 except near the end
        let map: Vec<u32> = (0..200u32).map(|i| (i + 3).min(199)).collect();
        let e = geodesic_errors(&d, &map, &gt, 4.0).unwrap();
        assert_eq!(e[10], 1.5);
        assert_eq!(e[199], 0.0);
        let c = error_curve(&e, &[0.0, 1.0, 1.5]);
        assert_eq!(c, vec![0.5, 1.5, 100.0]);
        // mirror symmetry i <-> 199 - i; the map sends everything to the mirror point
        let sym: Vec<u32> = (0..200u32).map(|i| 199 - i).collect();
        let f = flip_stats(&d, &sym, &gt, &sym, 1.0, 10.0).unwrap();
        // |g - s| = |2i - 199| >= 10 excludes i in 95..=104
        assert_eq!(f.eligible, 190);
        assert_eq!(f.flipped, 190);
        let f0 = flip_stats(&d, &gt, &gt, &sym, 1.0, 10.0).unwrap();
        assert_eq!(f0.flipped, 0);
        let json =
            serde_json::to_string(&EvalReport::from_errors("x", "y", &e, &[0.1], Some(f))).unwrap();
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back.flip.unwrap().flipped, 190);
    }

    #[test]
    fn bad_input_is_an_error() {
        let d = Line(10);
        let gt: Vec<u32> = (0..10).collect();
        assert!(geodesic_errors(&d, &gt[..9], &gt, 1.0).is_err());
        assert!(geodesic_errors(&d, &[10; 10], &gt, 1.0).is_err());
        assert!(geodesic_errors(&d, &gt, &gt, 0.0).is_err());
        assert!(geodesic_errors(&d, &gt, &gt, f64::NAN).is_err());
        assert!(flip_stats(&d, &gt, &gt, &gt, 1.0, -1.0).is_err());
    }
}
