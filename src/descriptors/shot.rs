//! SHOT, the Signature of Histograms of OrienTations (Tombari, Salti, Di Stefano, "Unique Signatures of
//! Histograms for Local Surface Description", ECCV 2010), on the vertices of a triangle mesh: the
//! network's per-vertex input (METHOD.md section 4).
//!
//! For each vertex p with the neighbours p_i within the support radius R:
//! 1. a local reference frame from the weighted covariance of the offsets p_i - p ([`local_reference_frame`]);
//! 2. a spherical grid of 32 volumes around p in that frame (8 azimuth sectors x 2 elevation halves x
//!    2 radial shells split at R/2), each holding a histogram of 11 entries over cos(theta) = n_i . z
//!    ([`vote_neighbour`], with the interpolation of the reference implementations);
//! 3. the 352 values normalised to unit L2 norm ([`normalise_descriptor`]).
//!
//! Two switches select between the paper and the quirks of the original C++ code of Tombari and Salti,
//! whose output is the reference this module is tested against (`data/README.md`):
//! [`FrameWeighting`] (frame weights R - d or R - d^2) and [`HistogramBinning`] (two index wrap-arounds
//! and a scale-dependent "zero distance" test of that code). Everything else is shared by both modes.

use super::normals::{vertex_normals, NormalWeighting};
use crate::geometry::{cross, dot};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Length of a SHOT descriptor: 32 volumes x (10 cosine intervals + 1) histogram entries.
pub const SHOT_DIM: usize = VOLUMES * HIST_LEN;
/// Number of cosine intervals; the histogram of each volume has `COSINE_BINS + 1` entries whose centres
/// are cos(theta) = -1, -0.8, ..., 1 (the original code's `m_bins = 10`).
pub const COSINE_BINS: usize = 10;
const HIST_LEN: usize = COSINE_BINS + 1;
const VOLUMES: usize = 32;
/// Minimum neighbour count of the default parameters (the original code refuses a frame from fewer).
pub const DEFAULT_MIN_NEIGHBOURS: usize = 5;

/// Weights of the neighbours in the covariance of the local reference frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum FrameWeighting {
    /// w_i = R - |p_i - p|: the paper (eq. 5) and PCL; tied sign votes are broken as PCL does.
    #[default]
    Paper,
    /// w_i = R - |p_i - p|^2: the original C++ code, whose neighbour search returns squared distances
    /// (not scale invariant; every weight stays positive only while R < 1). Like that code it also
    /// keeps the eigen solver's sign where the majority rule for the axis signs is tied.
    ReferenceCode,
}

/// Details of the histogram indexing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum HistogramBinning {
    /// Interpolation stays within the histogram: the cosine entry next to entry 9 is entry 10, and the
    /// azimuth sector next to sector 7 is sector 0. Neighbours closer than 1e-15 are skipped.
    #[default]
    Corrected,
    /// The original C++ code: the neighbouring cosine entry is taken modulo 10 (so entry 9 spills
    /// into entry 0 instead of entry 10; PCL's shot.hpp does the same), azimuth sectors wrap modulo 28
    /// volumes instead of 32 (sectors 6, 7 and 0 interpolate into the wrong neighbour; PCL had the same
    /// constant up to 1.8.0), and neighbours with a squared distance below 1e-6 (in the units of the
    /// positions) are skipped as "the key point itself".
    ReferenceCode,
}

/// Parameters of [`shot`]. Changing any of them changes the descriptors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShotParams {
    /// Support radius R, absolute, in the units of the positions as given (the pipeline passes
    /// fraction x sqrt(area)).
    pub radius: f64,
    pub frame_weighting: FrameWeighting,
    /// A vertex with fewer neighbours than this within R (itself excluded) is flagged invalid.
    pub min_neighbours: usize,
    pub normals: NormalWeighting,
    pub binning: HistogramBinning,
}

impl ShotParams {
    /// The paper's descriptor: frame weights R - d, corrected binning, area-weighted normals.
    pub fn paper(radius: f64) -> Self {
        ShotParams {
            radius,
            frame_weighting: FrameWeighting::Paper,
            min_neighbours: DEFAULT_MIN_NEIGHBOURS,
            normals: NormalWeighting::Area,
            binning: HistogramBinning::Corrected,
        }
    }

    /// What the original Tombari-Salti C++ code computes (the reference descriptors): frame weights
    /// R - d^2, its binning, and normals as the normalised sum of unit face normals.
    pub fn reference_code(radius: f64) -> Self {
        ShotParams {
            radius,
            frame_weighting: FrameWeighting::ReferenceCode,
            min_neighbours: DEFAULT_MIN_NEIGHBOURS,
            normals: NormalWeighting::UnitFaceSum,
            binning: HistogramBinning::ReferenceCode,
        }
    }
}

/// SHOT descriptors of every vertex.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ShotDescriptors {
    /// n x [`SHOT_DIM`], row-major; each valid row has unit L2 norm, each invalid row is zero.
    pub values: Vec<f32>,
    /// Vertices whose descriptor could not be computed (too few neighbours, a degenerate frame, or a
    /// non-finite position).
    pub invalid: Vec<bool>,
}

impl ShotDescriptors {
    /// The descriptor of vertex `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.values[i * SHOT_DIM..(i + 1) * SHOT_DIM]
    }
    pub fn n_vertices(&self) -> usize {
        self.invalid.len()
    }
}

/// SHOT of every vertex of a triangle mesh, vertex normals computed with `params.normals`.
pub fn shot(positions: &[[f64; 3]], faces: &[[u32; 3]], params: &ShotParams) -> ShotDescriptors {
    let normals = vertex_normals(positions, faces, params.normals);
    shot_with_normals(positions, &normals, params)
}

/// SHOT of every point of a point set with the given unit normals (`normals.len() == positions.len()`;
/// missing normals count as zero vectors). Never panics and never produces NaN: a vertex whose
/// descriptor is undefined gets a zero row and its `invalid` flag.
pub fn shot_with_normals(
    positions: &[[f64; 3]],
    normals: &[[f64; 3]],
    params: &ShotParams,
) -> ShotDescriptors {
    let n = positions.len();
    let mut values = vec![0f32; n * SHOT_DIM];
    let mut invalid = vec![true; n];
    let radius = params.radius;
    if n == 0 || !(radius.is_finite() && radius > 0.0) {
        return ShotDescriptors { values, invalid };
    }
    // The tree holds the finite points only; `ids[k]` is the vertex of tree item k.
    let ids: Vec<u32> = (0..n as u32)
        .filter(|&i| is_finite3(positions[i as usize]))
        .collect();
    if ids.is_empty() {
        return ShotDescriptors { values, invalid };
    }
    let points: Vec<[f64; 3]> = ids.iter().map(|&i| positions[i as usize]).collect();
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(&points) else {
        return ShotDescriptors { values, invalid };
    };
    let identity = ids.len() == n;
    let radius_sq = radius * radius;
    let zero = [0.0; 3];

    values
        .par_chunks_mut(SHOT_DIM)
        .zip(invalid.par_iter_mut())
        .enumerate()
        .for_each_init(Scratch::for_this_worker, |scratch, (i, (row, bad))| {
            let centre = positions[i];
            if !is_finite3(centre) {
                return;
            }
            scratch.neighbours.clear();
            let neighbours = &mut scratch.neighbours;
            tree.query(&centre)
                .within::<SquaredEuclidean<f64>>(radius_sq)
                .unsorted()
                .visit(|r| {
                    let v = if identity {
                        r.item
                    } else {
                        ids[r.item as usize]
                    };
                    if v as usize != i {
                        let p = positions[v as usize];
                        let q = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
                        neighbours.push(Neighbour {
                            q,
                            d2: r.distance,
                            distance: r.distance.sqrt(),
                            vertex: v,
                        });
                    }
                });
            if neighbours.len() < params.min_neighbours.max(1) {
                return;
            }
            let Some(frame) = local_reference_frame(
                neighbours,
                radius,
                params.frame_weighting,
                &mut scratch.order,
            ) else {
                return;
            };
            let mut hist = [0f64; SHOT_DIM];
            let skip_d2 = match params.binning {
                HistogramBinning::Corrected => 1e-30,
                HistogramBinning::ReferenceCode => 1e-6,
            };
            let at = VoteFrame {
                frame: &frame,
                radius,
                binning: params.binning,
            };
            for nb in neighbours.iter() {
                if nb.d2 < skip_d2 {
                    continue;
                }
                let normal = normals.get(nb.vertex as usize).unwrap_or(&zero);
                vote_neighbour(&mut hist, nb.q, nb.distance, *normal, &at);
            }
            if normalise_descriptor(&mut hist) {
                for (o, h) in row.iter_mut().zip(hist.iter()) {
                    *o = *h as f32;
                }
                *bad = false;
            }
        });
    ShotDescriptors { values, invalid }
}

/// A neighbour of the key point: offset q = p_i - p, squared distance, distance, vertex index.
#[derive(Clone, Copy, Debug)]
struct Neighbour {
    q: [f64; 3],
    d2: f64,
    /// sqrt(d2), taken once for the frame weight and the vote.
    distance: f64,
    vertex: u32,
}

/// Per-thread buffers, reused from vertex to vertex.
#[derive(Default)]
struct Scratch {
    neighbours: Vec<Neighbour>,
    order: Vec<u32>,
}

impl Scratch {
    /// Empty buffers for a worker's share of the vertices, with the worker's vector registers
    /// cleaned first: a rayon worker that last ran a faer product runs this loop about 4.6 times
    /// slower until then ([`crate::simd_state`]).
    fn for_this_worker() -> Scratch {
        crate::simd_state::clear_upper();
        Scratch::default()
    }
}

/// Orthonormal right-handed local reference frame (rows x, y, z).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Frame {
    x: [f64; 3],
    y: [f64; 3],
    z: [f64; 3],
}

/// The SHOT local reference frame (Tombari et al. 2010, section 4, eq. 5): the eigenvectors of the
/// weighted covariance M = sum_i w_i (p_i - p)(p_i - p)^T / sum_i w_i of the neighbours about the key
/// point p itself (not their centroid, which makes the frame repeatable under noise), with
/// w_i = R - d_i (paper) or R - d_i^2 (original code). x is the eigenvector of the largest eigenvalue,
/// z of the smallest; the signs of x and z point to where the majority of the offsets lie (the paper's
/// sign disambiguation, after Bro et al.), y = z cross x; exact ties as in [`majority_sign`]. None when the frame is undefined: non-positive weight
/// sum, non-finite values, or neighbours on a line (two vanishing eigenvalues).
fn local_reference_frame(
    neighbours: &[Neighbour],
    radius: f64,
    weighting: FrameWeighting,
    order: &mut Vec<u32>,
) -> Option<Frame> {
    let mut m = [[0f64; 3]; 3];
    let mut sum_w = 0.0;
    for nb in neighbours {
        let w = match weighting {
            FrameWeighting::Paper => radius - nb.distance,
            FrameWeighting::ReferenceCode => radius - nb.d2,
        };
        let q = nb.q;
        for r in 0..3 {
            for c in r..3 {
                m[r][c] += w * q[r] * q[c];
            }
        }
        sum_w += w;
    }
    if !(sum_w > 0.0 && sum_w.is_finite()) {
        return None;
    }
    for r in 0..3 {
        for c in r..3 {
            m[r][c] /= sum_w;
            m[c][r] = m[r][c];
        }
    }
    let (vals, vecs) = symmetric_eigen3(m);
    if vals.iter().any(|v| !v.is_finite()) || vals[0] <= 0.0 || vals[1] <= 1e-12 * vals[0] {
        return None;
    }
    let column = |k: usize| [vecs[0][k], vecs[1][k], vecs[2][k]];
    let mut x = column(0);
    let mut z = column(2);
    if majority_sign(neighbours, x, weighting, order) < 0.0 {
        x = neg(x);
    }
    if majority_sign(neighbours, z, weighting, order) < 0.0 {
        z = neg(z);
    }
    let y = cross(z, x);
    let frame = Frame { x, y, z };
    if [x, y, z].iter().all(|v| is_finite3(*v)) {
        Some(frame)
    } else {
        None
    }
}

/// +1 when more than half of the offsets have a non-negative projection on `axis`, -1 when fewer than
/// half do. An exact tie (an even neighbour count split in half: about 1% of the vertex-axis pairs on
/// FAUST) is resolved by `weighting`: [`FrameWeighting::Paper`] follows PCL, +1 when at least three of
/// the five neighbours around the median distance (equal distances ordered by vertex index) project
/// strictly positively, which is independent of the solver's sign and so of a rotation of the input;
/// [`FrameWeighting::ReferenceCode`] keeps the eigen solver's sign, as the original code does (not
/// rotation invariant, but it reproduces the reference).
fn majority_sign(
    neighbours: &[Neighbour],
    axis: [f64; 3],
    weighting: FrameWeighting,
    order: &mut Vec<u32>,
) -> f64 {
    let n = neighbours.len();
    let positive = neighbours
        .iter()
        .filter(|nb| dot(nb.q, axis) >= 0.0)
        .count();
    if 2 * positive > n {
        return 1.0;
    }
    if 2 * positive < n {
        return -1.0;
    }
    if weighting == FrameWeighting::ReferenceCode {
        return 1.0;
    }
    order.clear();
    order.extend(0..n as u32);
    order.sort_unstable_by(|&a, &b| {
        let (na, nb) = (&neighbours[a as usize], &neighbours[b as usize]);
        na.d2.total_cmp(&nb.d2).then(na.vertex.cmp(&nb.vertex))
    });
    let window = n.min(5);
    let median = n / 2;
    let start = (median + 1)
        .saturating_sub(window.div_ceil(2))
        .min(n - window);
    let votes = order[start..start + window]
        .iter()
        .filter(|&&k| dot(neighbours[k as usize].q, axis) > 0.0)
        .count();
    if 2 * votes > window {
        1.0
    } else {
        -1.0
    }
}

/// Where a vote lands: the centre's local reference frame, the support radius and the binning.
#[derive(Clone, Copy)]
struct VoteFrame<'a> {
    frame: &'a Frame,
    radius: f64,
    binning: HistogramBinning,
}

/// Add one neighbour's vote to the histograms (Tombari et al. 2010, section 4: "quadrilinear
/// interpolation" of the vote over the cosine entries and the radial, elevation and azimuth volumes).
/// As in both reference implementations the four interpolations are not a tensor product: the vote's
/// own entry receives the sum over the four dimensions of (1 - normalised distance to that
/// dimension's bin centre), and in each dimension the adjacent entry (same cosine step, adjacent volume;
/// or adjacent cosine entry, same volume) receives the normalised distance. Bin centres: cosine entries
/// at cos = -1 + 0.2 k, shells at R/4 and 3R/4, elevations at 45 and 135 degrees from z, azimuth
/// sectors every 45 degrees centred at -157.5 + 45 s degrees. Beyond the outermost centres the weight
/// decays without spilling (to 1/2 at d = 0 and d = R, at the poles).
#[inline(always)]
fn vote_neighbour(
    hist: &mut [f64; SHOT_DIM],
    q: [f64; 3],
    distance: f64,
    normal: [f64; 3],
    at: &VoteFrame,
) {
    let VoteFrame {
        frame,
        radius,
        binning,
    } = *at;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    // Written without data-dependent branches where the reference implementations have them (about
    // half of them mispredict): in each dimension the own entry gets 1 - |t| and the adjacent one
    // |t|, or 0 where the vote does not spill. That is the same arithmetic, bit for bit: 1 + t with
    // t <= 0 is 1 - |t| in IEEE arithmetic, h - t is h + |t|, and adding +0 to an entry (every entry
    // is >= +0) leaves it unchanged. The test `batched_votes_equal_the_per_branch_specification`
    // compares this function with the branching form bit for bit.
    let cosine = dot(normal, frame.z).clamp(-1.0, 1.0);
    let tiny = |v: f64| if v.abs() < 1e-30 { 0.0 } else { v };
    let (x, y, z) = (
        tiny(dot(q, frame.x)),
        tiny(dot(q, frame.y)),
        tiny(dot(q, frame.z)),
    );

    let has_azimuth = x != 0.0 || y != 0.0;
    let azimuth = if has_azimuth { y.atan2(x) } else { 0.0 };
    let sector = if has_azimuth {
        azimuth_sector(azimuth)
    } else {
        0
    };
    let outer = distance > radius / 2.0;
    let upper = z > 0.0;
    let volume = sector * 4 + 2 * outer as usize + upper as usize;

    // cosine entry: round((1 + cos) * 10 / 2), residual in [-1/2, 1/2]; position >= 0, so the
    // truncating cast is the floor
    let position = (1.0 + cosine) * COSINE_BINS as f64 / 2.0;
    let step = ((position + 0.5) as usize).min(COSINE_BINS);
    let residual = position - step as f64;
    let base = volume * HIST_LEN;
    let mut own = 1.0 - residual.abs();
    let (adjacent_entry, adjacent_weight) = match binning {
        HistogramBinning::Corrected => {
            if residual > 0.0 {
                (step + 1, residual.abs())
            } else if residual < 0.0 && step > 0 {
                (step - 1, residual.abs())
            } else {
                (step, 0.0) // no adjacent entry
            }
        }
        HistogramBinning::ReferenceCode => {
            if residual > 0.0 {
                ((step + 1) % COSINE_BINS, residual.abs())
            } else {
                ((step + COSINE_BINS - 1) % COSINE_BINS, residual.abs())
            }
        }
    };
    hist[base + adjacent_entry] += adjacent_weight;

    // radial shells, centres at R/4 and 3R/4
    let half = radius / 2.0;
    let (centre, spill_volume, spills) = if outer {
        (0.75 * radius, volume - 2, !(distance > 0.75 * radius))
    } else {
        (0.25 * radius, volume + 2, !(distance < 0.25 * radius))
    };
    let t = ((distance - centre) / half).abs();
    own += 1.0 - t;
    hist[spill_volume * HIST_LEN + step] += if spills { t } else { 0.0 };

    // elevation halves (inclination from +z), centres at 45 and 135 degrees
    let inclination = (z / distance).clamp(-1.0, 1.0).acos();
    let (centre, spill_volume, spills) = if upper {
        (FRAC_PI_4, volume - 1, !(inclination < FRAC_PI_4))
    } else {
        (
            3.0 * FRAC_PI_4,
            volume + 1,
            !(inclination > 3.0 * FRAC_PI_4),
        )
    };
    let t = ((inclination - centre) / FRAC_PI_2).abs();
    own += 1.0 - t;
    hist[spill_volume * HIST_LEN + step] += if spills { t } else { 0.0 };

    // azimuth sectors (undefined on the z axis: no vote there)
    if has_azimuth {
        let wrap = match binning {
            HistogramBinning::Corrected => VOLUMES,
            HistogramBinning::ReferenceCode => VOLUMES - 4,
        };
        let centre = -PI + FRAC_PI_4 * (sector as f64 + 0.5);
        let t = ((azimuth - centre) / FRAC_PI_4).clamp(-0.5, 0.5);
        let spill_volume = if t > 0.0 {
            (volume + 4) % wrap
        } else {
            (volume + wrap - 4) % wrap
        };
        own += 1.0 - t.abs();
        hist[spill_volume * HIST_LEN + step] += t.abs();
    }

    hist[base + step] += own;
}

/// Azimuth sector s in 0..8 covering [-180 + 45 s, -135 + 45 s) degrees of the azimuth atan2(y, x)
/// (a point on the z axis, with no azimuth, belongs to sector 0, as in the original code). The
/// saturating cast is floor(max(0, .)) without a call to libm's floor (x86-64 has no SSE4.1
/// rounding by default): it truncates towards zero, which is the floor for non-negative values,
/// sends negative values to 0, and NaN to 0 as floor(NaN).max(0.0) does.
#[inline(always)]
fn azimuth_sector(azimuth: f64) -> usize {
    (((azimuth + std::f64::consts::PI) / std::f64::consts::FRAC_PI_4) as usize).min(7)
}

/// Normalise the descriptor to unit L2 norm (the authors' revision of the paper's sum normalisation,
/// adopted by PCL and the original code for robustness to density changes). False when the histogram
/// is empty or not finite: the descriptor is then invalid.
fn normalise_descriptor(hist: &mut [f64; SHOT_DIM]) -> bool {
    let norm = hist.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm > 0.0 && norm.is_finite()) {
        return false;
    }
    for v in hist.iter_mut() {
        *v /= norm;
    }
    true
}

/// Eigen-decomposition of a symmetric 3x3 matrix: eigenvalues in decreasing order and the matching unit
/// eigenvectors as the columns of the returned matrix.
///
/// The textbook route for a small symmetric matrix (Golub and Van Loan, sections 8.3.1 and 8.3.5):
/// scale by the largest entry, reduce to tridiagonal form with one Householder reflection, then
/// implicit symmetric QR steps with a Wilkinson shift and Givens rotations, accumulated into Q. The
/// conventions (reflection acting on rows and columns 1 and 2, rotation signs, ascending selection
/// sort) are those of the Eigen library's self-adjoint solver that the original SHOT code calls, so
/// that the arbitrary sign of each eigenvector is the same as there: it decides the frame where the
/// majority rule is tied and [`FrameWeighting::ReferenceCode`] keeps the solver's sign.
fn symmetric_eigen3(m: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let scale = m.iter().flatten().fold(0f64, |acc, v| acc.max(v.abs()));
    let scale = if scale > 0.0 && scale.is_finite() {
        scale
    } else {
        1.0
    };
    let a = m.map(|row| row.map(|v| v / scale));
    // Householder tridiagonalisation: T = Q^T A Q with Q = diag(1, H), H = [[c, s], [s, -c]]
    let mut diag = [a[0][0], a[1][1], a[2][2]];
    let mut sub = [a[1][0], a[2][1]];
    let mut q = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let a20_sq = a[2][0] * a[2][0];
    if a20_sq > f64::MIN_POSITIVE {
        let beta = (a[1][0] * a[1][0] + a20_sq).sqrt();
        let (c, s) = (a[1][0] / beta, a[2][0] / beta);
        let t = 2.0 * c * a[2][1] + s * (a[2][2] - a[1][1]);
        diag[1] = a[1][1] + s * t;
        diag[2] = a[2][2] - s * t;
        sub = [beta, a[2][1] - c * t];
        q = [[1.0, 0.0, 0.0], [0.0, c, s], [0.0, s, -c]];
    }
    // implicit QR iterations on the unreduced trailing block
    let mut end = 2usize;
    let mut iterations = 0;
    while end > 0 && iterations < 30 * 3 {
        for i in 0..end {
            if sub[i].abs() < f64::MIN_POSITIVE {
                sub[i] = 0.0;
            } else {
                let scaled = sub[i] / f64::EPSILON;
                if scaled * scaled <= diag[i].abs() + diag[i + 1].abs() {
                    sub[i] = 0.0;
                }
            }
        }
        while end > 0 && sub[end - 1] == 0.0 {
            end -= 1;
        }
        if end == 0 {
            break;
        }
        iterations += 1;
        let mut start = end - 1;
        while start > 0 && sub[start - 1] != 0.0 {
            start -= 1;
        }
        qr_step(&mut diag, &mut sub, start, end, &mut q);
    }
    // ascending selection sort (first minimum wins), then reverse to decreasing order
    for i in 0..2 {
        let mut k = i;
        for j in i + 1..3 {
            if diag[j] < diag[k] {
                k = j;
            }
        }
        if k != i {
            diag.swap(i, k);
            for row in q.iter_mut() {
                row.swap(i, k);
            }
        }
    }
    let vals = [diag[2] * scale, diag[1] * scale, diag[0] * scale];
    let vecs = q.map(|row| [row[2], row[1], row[0]]);
    (vals, vecs)
}

/// One implicit symmetric QR step with Wilkinson shift on the tridiagonal block start..=end
/// (Golub and Van Loan, algorithm 8.3.2), rotations accumulated into the columns of `q`.
fn qr_step(
    diag: &mut [f64; 3],
    sub: &mut [f64; 2],
    start: usize,
    end: usize,
    q: &mut [[f64; 3]; 3],
) {
    let td = 0.5 * (diag[end - 1] - diag[end]);
    let e = sub[end - 1];
    let mut mu = diag[end];
    if td == 0.0 {
        mu -= e.abs();
    } else if e != 0.0 {
        let e2 = e * e;
        let h = td.hypot(e);
        let denom = td + if td > 0.0 { h } else { -h };
        mu -= if e2 == 0.0 {
            e / (denom / e)
        } else {
            e2 / denom
        };
    }
    let mut x = diag[start] - mu;
    let mut z = sub[start];
    let mut k = start;
    while k < end && z != 0.0 {
        let (c, s) = givens(x, z);
        let sdk = s * diag[k] + c * sub[k];
        let dkp1 = s * sub[k] + c * diag[k + 1];
        diag[k] = c * (c * diag[k] - s * sub[k]) - s * (c * sub[k] - s * diag[k + 1]);
        diag[k + 1] = s * sdk + c * dkp1;
        sub[k] = c * sdk - s * dkp1;
        if k > start {
            sub[k - 1] = c * sub[k - 1] - s * z;
        }
        x = sub[k];
        if k < end - 1 {
            z = -s * sub[k + 1];
            sub[k + 1] *= c;
        }
        for row in q.iter_mut() {
            let (a, b) = (row[k], row[k + 1]);
            row[k] = c * a - s * b;
            row[k + 1] = s * a + c * b;
        }
        k += 1;
    }
}

/// Givens rotation (c, s) with c p - s q = r and s p + c q = 0, in the sign convention that keeps
/// c >= 0 when |p| > |q| and p > 0.
fn givens(p: f64, q: f64) -> (f64, f64) {
    if q == 0.0 {
        (if p < 0.0 { -1.0 } else { 1.0 }, 0.0)
    } else if p == 0.0 {
        (0.0, if q < 0.0 { 1.0 } else { -1.0 })
    } else if p.abs() > q.abs() {
        let t = q / p;
        let u = (1.0 + t * t).sqrt().copysign(p);
        let c = 1.0 / u;
        (c, -t * c)
    } else {
        let t = p / q;
        let u = (1.0 + t * t).sqrt().copysign(q);
        let s = -1.0 / u;
        (-t * s, s)
    }
}

#[inline(always)]
fn neg(a: [f64; 3]) -> [f64; 3] {
    [-a[0], -a[1], -a[2]]
}

#[inline(always)]
fn is_finite3(a: [f64; 3]) -> bool {
    a.iter().all(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The vote as first written, with the branches of the reference implementations: the
    /// specification that [`vote_neighbour`] must reproduce bit for bit.
    fn vote_neighbour_per_branch(
        hist: &mut [f64; SHOT_DIM],
        q: [f64; 3],
        distance: f64,
        normal: [f64; 3],
        at: &VoteFrame,
    ) {
        let VoteFrame {
            frame,
            radius,
            binning,
        } = *at;
        use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
        let cosine = dot(normal, frame.z).clamp(-1.0, 1.0);
        let tiny = |v: f64| if v.abs() < 1e-30 { 0.0 } else { v };
        let (x, y, z) = (
            tiny(dot(q, frame.x)),
            tiny(dot(q, frame.y)),
            tiny(dot(q, frame.z)),
        );
        let azimuth = (x != 0.0 || y != 0.0).then(|| y.atan2(x));
        let sector = match azimuth {
            Some(a) => (((a + PI) / FRAC_PI_4).floor().max(0.0) as usize).min(7),
            None => 0,
        };
        let outer = distance > radius / 2.0;
        let upper = z > 0.0;
        let volume = sector * 4 + 2 * outer as usize + upper as usize;
        let position = (1.0 + cosine) * COSINE_BINS as f64 / 2.0;
        let step = ((position + 0.5).floor() as usize).min(COSINE_BINS);
        let residual = position - step as f64;
        let base = volume * HIST_LEN;
        let mut own = 1.0 - residual.abs();
        let adjacent_entry = match binning {
            HistogramBinning::Corrected => {
                if residual > 0.0 {
                    Some(step + 1)
                } else if residual < 0.0 {
                    step.checked_sub(1)
                } else {
                    None
                }
            }
            HistogramBinning::ReferenceCode => Some(if residual > 0.0 {
                (step + 1) % COSINE_BINS
            } else {
                (step + COSINE_BINS - 1) % COSINE_BINS
            }),
        };
        if let Some(e) = adjacent_entry {
            hist[base + e] += residual.abs();
        }
        let half = radius / 2.0;
        if outer {
            let t = (distance - 0.75 * radius) / half;
            if distance > 0.75 * radius {
                own += 1.0 - t;
            } else {
                own += 1.0 + t;
                hist[(volume - 2) * HIST_LEN + step] -= t;
            }
        } else {
            let t = (distance - 0.25 * radius) / half;
            if distance < 0.25 * radius {
                own += 1.0 + t;
            } else {
                own += 1.0 - t;
                hist[(volume + 2) * HIST_LEN + step] += t;
            }
        }
        let inclination = (z / distance).clamp(-1.0, 1.0).acos();
        if upper {
            let t = (inclination - FRAC_PI_4) / FRAC_PI_2;
            if inclination < FRAC_PI_4 {
                own += 1.0 + t;
            } else {
                own += 1.0 - t;
                hist[(volume - 1) * HIST_LEN + step] += t;
            }
        } else {
            let t = (inclination - 3.0 * FRAC_PI_4) / FRAC_PI_2;
            if inclination > 3.0 * FRAC_PI_4 {
                own += 1.0 - t;
            } else {
                own += 1.0 + t;
                hist[(volume + 1) * HIST_LEN + step] -= t;
            }
        }
        if let Some(azimuth) = azimuth {
            let wrap = match binning {
                HistogramBinning::Corrected => VOLUMES,
                HistogramBinning::ReferenceCode => VOLUMES - 4,
            };
            let centre = -PI + FRAC_PI_4 * (sector as f64 + 0.5);
            let t = ((azimuth - centre) / FRAC_PI_4).clamp(-0.5, 0.5);
            if t > 0.0 {
                own += 1.0 - t;
                hist[((volume + 4) % wrap) * HIST_LEN + step] += t;
            } else {
                own += 1.0 + t;
                hist[((volume + wrap - 4) % wrap) * HIST_LEN + step] -= t;
            }
        }
        hist[base + step] += own;
    }

    /// SHOT as first written: one vertex after the other, one radius query each, the frame from
    /// the queried neighbours, then [`vote_neighbour_per_branch`] for each neighbour in query order.
    fn shot_per_vertex_specification(
        positions: &[[f64; 3]],
        normals: &[[f64; 3]],
        params: &ShotParams,
    ) -> ShotDescriptors {
        let n = positions.len();
        let mut values = vec![0f32; n * SHOT_DIM];
        let mut invalid = vec![true; n];
        let radius = params.radius;
        let tree = ImmutableKdTree::<f64, 3>::new_from_slice(positions).unwrap();
        for i in 0..n {
            let centre = positions[i];
            let mut neighbours = Vec::new();
            tree.query(&centre)
                .within::<SquaredEuclidean<f64>>(radius * radius)
                .unsorted()
                .visit(|r| {
                    if r.item as usize != i {
                        let p = positions[r.item as usize];
                        neighbours.push(Neighbour {
                            q: [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]],
                            d2: r.distance,
                            distance: r.distance.sqrt(),
                            vertex: r.item,
                        });
                    }
                });
            if neighbours.len() < params.min_neighbours.max(1) {
                continue;
            }
            let Some(frame) =
                local_reference_frame(&neighbours, radius, params.frame_weighting, &mut Vec::new())
            else {
                continue;
            };
            let skip_d2 = match params.binning {
                HistogramBinning::Corrected => 1e-30,
                HistogramBinning::ReferenceCode => 1e-6,
            };
            let mut hist = [0f64; SHOT_DIM];
            for nb in &neighbours {
                if nb.d2 >= skip_d2 {
                    let normal = normals.get(nb.vertex as usize).copied().unwrap_or([0.0; 3]);
                    vote_neighbour_per_branch(
                        &mut hist,
                        nb.q,
                        nb.d2.sqrt(),
                        normal,
                        &VoteFrame {
                            frame: &frame,
                            radius,
                            binning: params.binning,
                        },
                    );
                }
            }
            if normalise_descriptor(&mut hist) {
                for (o, h) in values[i * SHOT_DIM..(i + 1) * SHOT_DIM]
                    .iter_mut()
                    .zip(&hist)
                {
                    *o = *h as f32;
                }
                invalid[i] = false;
            }
        }
        ShotDescriptors { values, invalid }
    }

    fn all_params(radius: f64) -> Vec<ShotParams> {
        let mut out = Vec::new();
        for frame_weighting in [FrameWeighting::Paper, FrameWeighting::ReferenceCode] {
            for binning in [HistogramBinning::Corrected, HistogramBinning::ReferenceCode] {
                out.push(ShotParams {
                    frame_weighting,
                    binning,
                    ..ShotParams::paper(radius)
                });
            }
        }
        out
    }

    fn assert_bitwise_equal(a: &ShotDescriptors, b: &ShotDescriptors, label: &str) {
        assert_eq!(a.invalid, b.invalid, "{label}: invalid flags");
        assert_eq!(a.values.len(), b.values.len());
        let differing = a
            .values
            .iter()
            .zip(&b.values)
            .filter(|(x, y)| x.to_bits() != y.to_bits())
            .count();
        assert_eq!(differing, 0, "{label}: {differing} values differ");
    }

    #[test]
    fn batched_votes_equal_the_per_branch_specification() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (fx, fy, fz) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
        let axes = Frame {
            x: fx,
            y: fy,
            z: fz,
        };
        // a tilted frame too (from the eigen solver of a random symmetric matrix)
        let m = [[2.0, 0.3, -0.4], [0.3, 1.0, 0.2], [-0.4, 0.2, 0.5]];
        let (_, v) = symmetric_eigen3(m);
        let x = [v[0][0], v[1][0], v[2][0]];
        let z = [v[0][2], v[1][2], v[2][2]];
        let tilted = Frame {
            x,
            y: cross(z, x),
            z,
        };
        let radius = 0.37;
        let mut votes = 0usize;
        for frame in [axes, tilted] {
            for binning in [HistogramBinning::Corrected, HistogramBinning::ReferenceCode] {
                let mut a = [0f64; SHOT_DIM];
                let mut b = [0f64; SHOT_DIM];
                for k in 0..200_000 {
                    // random offsets, with the boundary cases forced often: distances at 0, R/4,
                    // R/2, 3R/4, R, points on the z axis and in the xy plane, azimuths on sector
                    // boundaries and centres, cosines at the bin centres and boundaries
                    let mut d = match k % 7 {
                        0 => [0.0, 0.25, 0.5, 0.75, 1.0][rng.random_range(0..5)] * radius,
                        _ => rng.random_range(0.0..radius),
                    };
                    if d == 0.0 {
                        d = 1e-9;
                    }
                    let incl = match k % 5 {
                        0 => {
                            [0.0, 0.25, 0.5, 0.75, 1.0][rng.random_range(0..5)]
                                * std::f64::consts::PI
                        }
                        _ => rng.random_range(0.0..std::f64::consts::PI),
                    };
                    let az = match k % 3 {
                        0 => rng.random_range(-8i32..=8) as f64 * std::f64::consts::PI / 8.0,
                        _ => rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
                    };
                    let local = [
                        d * incl.sin() * az.cos(),
                        d * incl.sin() * az.sin(),
                        d * incl.cos(),
                    ];
                    let q = [0, 1, 2].map(|r| {
                        local[0] * frame.x[r] + local[1] * frame.y[r] + local[2] * frame.z[r]
                    });
                    let c: f64 = match k % 4 {
                        0 => rng.random_range(-10i32..=10) as f64 / 10.0,
                        _ => rng.random_range(-1.0..1.0),
                    };
                    let s = (1.0 - c * c).max(0.0).sqrt();
                    let normal = [0, 1, 2].map(|r| s * frame.x[r] + c * frame.z[r]);
                    let dist = dot(q, q).sqrt();
                    vote_neighbour(
                        &mut a,
                        q,
                        dist,
                        normal,
                        &VoteFrame {
                            frame: &frame,
                            radius,
                            binning,
                        },
                    );
                    vote_neighbour_per_branch(
                        &mut b,
                        q,
                        dist,
                        normal,
                        &VoteFrame {
                            frame: &frame,
                            radius,
                            binning,
                        },
                    );
                    votes += 1;
                    if k % 1000 == 999 {
                        for (e, (u, w)) in a.iter().zip(&b).enumerate() {
                            assert_eq!(
                                u.to_bits(),
                                w.to_bits(),
                                "{binning:?}, vote {k}, entry {e}"
                            );
                        }
                    }
                }
            }
        }
        assert_eq!(votes, 800_000);
    }

    #[test]
    fn optimised_shot_equals_the_per_vertex_specification() {
        // a jittered icosphere and a jittered torus at a radius that gives ~100-300 neighbours
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut meshes = [
            crate::mesh::generate::icosphere(4),
            crate::mesh::generate::torus(1.0, 0.35, 60, 24),
        ];
        for m in meshes.iter_mut() {
            for p in m.positions.iter_mut() {
                for c in p.iter_mut() {
                    *c += rng.random_range(-0.005..0.005);
                }
            }
        }
        for (mesh, radius) in meshes.iter().zip([0.3, 0.35]) {
            for params in all_params(radius) {
                let normals = vertex_normals(&mesh.positions, &mesh.faces, params.normals);
                let fast = shot_with_normals(&mesh.positions, &normals, &params);
                let spec = shot_per_vertex_specification(&mesh.positions, &normals, &params);
                assert!(fast.invalid.iter().filter(|&&b| !b).count() > mesh.positions.len() / 2);
                assert_bitwise_equal(&fast, &spec, &format!("{params:?}"));
            }
        }
    }

    #[test]
    fn shot_after_a_dense_product_on_the_same_thread_is_the_same() {
        // faer's product leaves the vector registers dirty; Scratch::for_this_worker cleans them,
        // which must change the speed only, never a value
        let mesh = crate::mesh::generate::torus(1.0, 0.35, 40, 16);
        let params = ShotParams::paper(0.35);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let (alone, after) = pool.install(|| {
            let alone = shot(&mesh.positions, &mesh.faces, &params);
            std::hint::black_box(crate::simd_state::run_a_faer_product());
            (alone, shot(&mesh.positions, &mesh.faces, &params))
        });
        assert!(alone.invalid.iter().filter(|&&b| !b).count() > mesh.positions.len() / 2);
        assert_bitwise_equal(&alone, &after, "after a faer product");
    }

    #[test]
    fn jacobi_eigen_reconstructs() {
        let m = [[4.0, 1.0, -2.0], [1.0, 3.0, 0.5], [-2.0, 0.5, 1.0]];
        let (vals, vecs) = symmetric_eigen3(m);
        assert!(vals[0] >= vals[1] && vals[1] >= vals[2]);
        for k in 0..3 {
            let v = [vecs[0][k], vecs[1][k], vecs[2][k]];
            assert!((dot(v, v) - 1.0).abs() < 1e-14);
            for r in 0..3 {
                let mv = dot(m[r], v);
                assert!(
                    (mv - vals[k] * v[r]).abs() < 1e-13,
                    "eigen pair {k} row {r}"
                );
            }
        }
        // trace and a known spectrum
        assert!((vals.iter().sum::<f64>() - 8.0).abs() < 1e-13);
        let (d, _) = symmetric_eigen3([[2.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, -1.0]]);
        assert_eq!(d, [5.0, 2.0, -1.0]);
    }

    fn neighbours_of(points: &[[f64; 3]]) -> Vec<Neighbour> {
        points
            .iter()
            .enumerate()
            .map(|(k, &q)| Neighbour {
                q,
                d2: dot(q, q),
                distance: dot(q, q).sqrt(),
                vertex: k as u32,
            })
            .collect()
    }

    #[test]
    fn frame_is_orthonormal_right_handed_and_follows_the_majority() {
        // a patch of the tilted paraboloid around the key point: long along u, short along v, curving
        // towards the normal n, so z = n (the majority of offsets lies on the +n side)
        let u = [0.6, 0.8, 0.0];
        let v = [0.0, 0.0, 1.0];
        let n = cross(u, v);
        let mut pts = Vec::new();
        for i in -6i32..=6 {
            for j in -3i32..=3 {
                let (a, b) = (0.1 * i as f64 + 0.013, 0.05 * j as f64 - 0.007);
                let h = 0.3 * (a * a + b * b);
                if (i, j) != (0, 0) {
                    pts.push([0, 1, 2].map(|k| a * u[k] + b * v[k] + h * n[k]));
                }
            }
        }
        let nb = neighbours_of(&pts);
        for w in [FrameWeighting::Paper, FrameWeighting::ReferenceCode] {
            let f = local_reference_frame(&nb, 1.0, w, &mut Vec::new()).unwrap();
            for (a, b) in [(f.x, f.x), (f.y, f.y), (f.z, f.z)] {
                assert!((dot(a, b) - 1.0).abs() < 1e-12);
            }
            assert!(
                dot(f.x, f.y).abs() < 1e-12
                    && dot(f.x, f.z).abs() < 1e-12
                    && dot(f.y, f.z).abs() < 1e-12
            );
            let c = cross(f.x, f.y);
            assert!((dot(c, f.z) - 1.0).abs() < 1e-12, "right-handed");
            assert!(
                dot(f.z, n) > 0.99,
                "{w:?}: z {:?} should be the normal {n:?}",
                f.z
            );
            assert!(dot(f.x, u).abs() > 0.99, "x along the long direction");
            // sign of x: the majority of offsets (shifted by +0.013 along u) lies on +u
            assert!(dot(f.x, u) > 0.0);
        }
        // collinear neighbours: no frame
        let line = neighbours_of(
            &(1..8)
                .map(|k| [0.1 * k as f64, 0.0, 0.0])
                .collect::<Vec<_>>(),
        );
        assert!(
            local_reference_frame(&line, 1.0, FrameWeighting::Paper, &mut Vec::new()).is_none()
        );
    }

    #[test]
    fn paper_tie_break_is_antisymmetric() {
        // six offsets, three on each side of the plane x = 0: a tie for the axis +x and for -x
        let pts = [
            [0.3, 0.1, 0.0],
            [0.1, -0.2, 0.1],
            [0.05, 0.3, 0.2],
            [-0.2, 0.1, 0.0],
            [-0.25, -0.1, 0.1],
            [-0.4, 0.0, -0.1],
        ];
        let nb = neighbours_of(&pts);
        let axis = [1.0, 0.0, 0.0];
        let mut order = Vec::new();
        let plus = majority_sign(&nb, axis, FrameWeighting::Paper, &mut order);
        let minus = majority_sign(&nb, neg(axis), FrameWeighting::Paper, &mut order);
        assert_eq!(
            plus, -minus,
            "the tie-broken frame must not depend on the solver's sign"
        );
        // the reference code keeps whatever sign it was given
        assert_eq!(
            majority_sign(&nb, axis, FrameWeighting::ReferenceCode, &mut order),
            1.0
        );
        assert_eq!(
            majority_sign(&nb, neg(axis), FrameWeighting::ReferenceCode, &mut order),
            1.0
        );
    }

    #[test]
    fn votes_sum_to_four_per_neighbour_in_corrected_mode() {
        // Every neighbour off the z axis distributes a total weight of 4 minus what decays beyond the
        // outermost bin centres; one placed between all centres distributes exactly 4.
        let frame = Frame {
            x: [1.0, 0.0, 0.0],
            y: [0.0, 1.0, 0.0],
            z: [0.0, 0.0, 1.0],
        };
        let r = 1.0;
        // distance 0.5 (between shell centres), inclination 60 deg, azimuth 10 deg, cosine 0.33
        let (inc, az) = (60f64.to_radians(), 10f64.to_radians());
        let q = [
            0.5 * inc.sin() * az.cos(),
            0.5 * inc.sin() * az.sin(),
            0.5 * inc.cos(),
        ];
        let c: f64 = 0.33;
        let normal = [(1.0 - c * c).sqrt(), 0.0, c];
        let mut h = [0.0; SHOT_DIM];
        vote_neighbour(
            &mut h,
            q,
            0.5,
            normal,
            &VoteFrame {
                frame: &frame,
                radius: r,
                binning: HistogramBinning::Corrected,
            },
        );
        assert!((h.iter().sum::<f64>() - 4.0).abs() < 1e-12);
        // own volume: sector 4 (0..45 deg), shell boundary d = R/2 belongs to the inner shell, upper half
        let own = (4 * 4 + 1) * HIST_LEN;
        let step = 7; // (1 + 0.33) * 5 = 6.65 -> 7
        let res: f64 = 6.65 - 7.0;
        let expect_own = (1.0 - res.abs())
            + 0.5
            + (1.0 - (inc - std::f64::consts::FRAC_PI_4) / std::f64::consts::FRAC_PI_2)
            + (1.0 - ((az - std::f64::consts::PI / 8.0) / std::f64::consts::FRAC_PI_4).abs());
        assert!(
            (h[own + step] - expect_own).abs() < 1e-12,
            "{} vs {expect_own}",
            h[own + step]
        );
        assert!((h[own + 6] - res.abs()).abs() < 1e-12);
    }

    #[test]
    fn reference_binning_reproduces_the_wraparounds() {
        let frame = Frame {
            x: [1.0, 0.0, 0.0],
            y: [0.0, 1.0, 0.0],
            z: [0.0, 0.0, 1.0],
        };
        // azimuth 170 deg (sector 7, right of its centre 157.5): corrected spills into sector 0,
        // the original code into sector 1; cosine 0.85 -> position 9.25: corrected spills into entry 10,
        // the original code into entry 0.
        let az = 170f64.to_radians();
        let q = [0.1 * az.cos(), 0.1 * az.sin(), 0.0001];
        let c: f64 = 0.85;
        let normal = [(1.0 - c * c).sqrt(), 0.0, c];
        let d = dot(q, q).sqrt();
        let mut fixed = [0.0; SHOT_DIM];
        let mut quirk = [0.0; SHOT_DIM];
        vote_neighbour(
            &mut fixed,
            q,
            d,
            normal,
            &VoteFrame {
                frame: &frame,
                radius: 1.0,
                binning: HistogramBinning::Corrected,
            },
        );
        vote_neighbour(
            &mut quirk,
            q,
            d,
            normal,
            &VoteFrame {
                frame: &frame,
                radius: 1.0,
                binning: HistogramBinning::ReferenceCode,
            },
        );
        let own = 7 * 4 + 1; // sector 7, inner shell, upper
        assert!(fixed[own * HIST_LEN + 10] > 0.2 && quirk[own * HIST_LEN + 10] == 0.0);
        assert!(quirk[own * HIST_LEN] > 0.2 && fixed[own * HIST_LEN] == 0.0);
        assert!(fixed[HIST_LEN + 9] > 0.2 && quirk[HIST_LEN + 9] == 0.0); // sector 0 = volumes 0..4
        assert!(quirk[5 * HIST_LEN + 9] > 0.2 && fixed[5 * HIST_LEN + 9] == 0.0);
        // sector 1
    }
}
