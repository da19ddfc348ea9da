//! What scanners and remeshers do to a clean mesh, as seeded and parameterised degradations for
//! evaluation, each with the ground truth carried through ([`Degraded`]):
//!
//! - `noise:P`: every vertex moved along its (area-weighted) normal by a Gaussian of standard
//!   deviation P % of sqrt(area) (the levels: 0.25, 0.5, 1);
//! - `holes:P`: three geodesic disks removed at vertices drawn apart from each other, P % of the
//!   area in all (`mesh::cut::cut_disks`; levels 5, 10, 20);
//! - `pose`: a uniformly random rotation, a scale drawn log-uniformly in [1/4, 4] and a translation
//!   of up to 10 sqrt(area) along each axis: every pipeline step must be blind to it;
//! - `topology:P`: surfaces within P % of sqrt(area) of each other in space but more than 0.15
//!   sqrt(area) apart along the surface (other body parts) welded together (`mesh::glue`; 1, 2, 4);
//! - `resolution:N`: remeshed isotropically to N vertices (`mesh::remesh`; levels 2k, 5k, 15k,
//!   50k, `5k` read as 5000);
//! - `uneven:N`: remeshed to N vertices, the vertex density 10 times higher at one end of the body
//!   than at the other, log-linear along a random direction between the 5 % and 95 % area
//!   quantiles along it (a scanner nearer one side; the same levels);
//! - `caps:P`: `resolution:5000`, then P % of its vertices moved within the surface to make caps
//!   (179-degree corners) and needles (an edge cut to 1 % of its length), half each (1, 5, 10).
//!
//! The first four keep every vertex an original one ([`Degraded::Cut`]); a remesh makes new
//! vertices, each given the ground truth of the nearest corner of its closest point's original
//! triangle ([`Degraded::Remeshed`]).
//! Every draw comes from a ChaCha8 stream seeded by the pair's name, so a run is reproducible and
//! pairs differ (gluing and `resolution` draw nothing).

use crate::descriptors::normals::{vertex_normals, NormalWeighting};
use crate::geometry::dot;
use crate::mesh::cut::{self, Cut, CutError};
use crate::mesh::remesh::{caps_and_needles, lift_onto, remesh, RemeshError, Remeshed};
use crate::mesh::repair::total_area;
use crate::mesh::simplify::Projector;
use crate::mesh::TriMesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One degradation and its level.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Degradation {
    /// Normal displacement, standard deviation in percent of sqrt(area).
    Noise(f64),
    /// Three holes, percent of the area removed in all.
    Holes(f64),
    /// A random rigid motion and scale.
    Pose,
    /// Surfaces closer than this percent of sqrt(area) glued (when [`GLUE_APART`] apart along the
    /// surface).
    Topology(f64),
    /// Remeshed isotropically to this many vertices.
    Resolution(usize),
    /// Remeshed to this many vertices, the density [`UNEVEN_RATIO`] times higher at one end.
    Uneven(usize),
    /// `Resolution(CAPS_VERTICES)`, then this percent of the vertices made caps and needles.
    Caps(f64),
}

/// A degraded mesh and its ground truth.
#[derive(Clone, Debug)]
pub enum Degraded {
    /// Every vertex an original vertex, moved or where it was (`Cut::to_original`).
    Cut(Cut),
    /// New vertices on the original surface, each with its closest point and original vertex.
    Remeshed(Remeshed),
}

impl Degraded {
    pub fn mesh(&self) -> &TriMesh {
        match self {
            Degraded::Cut(c) => &c.mesh,
            Degraded::Remeshed(r) => &r.mesh,
        }
    }

    /// The injective map onto the original's vertices that evaluation composes with the ground
    /// truth (`u32::MAX`: no original vertex): a cut's `to_original`; for a remesh, each original
    /// vertex that some vertices take their truth from gets the closest of them
    /// ([`Remeshed::representatives`]), so that the ground truth is charged for as little snap as
    /// the remesh allows.
    pub fn scored_to_original(&self, original: &TriMesh) -> Vec<u32> {
        match self {
            Degraded::Cut(c) => c.to_original.clone(),
            Degraded::Remeshed(r) => r.representatives(original),
        }
    }
}

/// Why a degradation could not be made.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum DegradeError {
    #[error(transparent)]
    Cut(#[from] CutError),
    #[error(transparent)]
    Remesh(#[from] RemeshError),
}

/// How many times denser `uneven` makes one end of the body than the other.
pub const UNEVEN_RATIO: f64 = 10.0;

/// The vertex count `caps` remeshes to before it spoils the triangles.
pub const CAPS_VERTICES: usize = 5000;

/// The vertex counts `resolution` and `uneven` accept.
pub const REMESH_VERTICES: std::ops::RangeInclusive<usize> = 500..=500_000;

/// `caps` moves less than this percent: each moved vertex keeps its neighbours still, and random
/// picks of vertices none next to another run out at about a fifth of a mesh.
pub const CAPS_MAX_PERCENT: f64 = 15.0;

/// How far apart along the surface, in sqrt(area), two vertices must be for gluing: on a human body,
/// about 20 cm, so a hand on a hip or two thighs, never two points of one limb.
pub const GLUE_APART: f64 = 0.15;

/// How many disks `Holes` removes.
pub const HOLES: usize = 3;

impl std::str::FromStr for Degradation {
    type Err = String;
    fn from_str(s: &str) -> Result<Degradation, String> {
        let (kind, level) = match s.split_once(':') {
            Some((k, l)) => (k, Some(l)),
            None => (s, None),
        };
        let (has_level, level_text) = (level.is_some(), level);
        let level = |range: std::ops::Range<f64>| -> Result<f64, String> {
            let l = level.ok_or_else(|| format!("{kind} needs a level: {kind}:LEVEL"))?;
            match l.parse::<f64>() {
                Ok(v) if range.contains(&v) => Ok(v),
                _ => Err(format!(
                    "{kind}:{l}: the level must be a number in [{}, {})",
                    range.start, range.end
                )),
            }
        };
        let count = || -> Result<usize, String> {
            let l = level_text.ok_or_else(|| format!("{kind} needs a vertex count: {kind}:N"))?;
            let n = match l.strip_suffix('k') {
                Some(t) => t.parse::<usize>().ok().and_then(|x| x.checked_mul(1000)),
                None => l.parse::<usize>().ok(),
            };
            match n {
                Some(n) if REMESH_VERTICES.contains(&n) => Ok(n),
                _ => Err(format!(
                    "{kind}:{l}: the level must be a vertex count in [{}, {}] (e.g. 5000 or 5k)",
                    REMESH_VERTICES.start(),
                    REMESH_VERTICES.end()
                )),
            }
        };
        match kind {
            "noise" => Ok(Degradation::Noise(level(0.0..10.0)?)),
            "holes" => Ok(Degradation::Holes(level(0.0..60.0)?)),
            "topology" => Ok(Degradation::Topology(level(0.0..10.0)?)),
            "pose" if !has_level => Ok(Degradation::Pose),
            "pose" => Err("pose takes no level".into()),
            "resolution" => Ok(Degradation::Resolution(count()?)),
            "uneven" => Ok(Degradation::Uneven(count()?)),
            "caps" => {
                let p = level(0.0..CAPS_MAX_PERCENT)?;
                if p > 0.0 {
                    Ok(Degradation::Caps(p))
                } else {
                    Err(format!(
                        "caps:{p} moves nothing: the level must be in (0, {CAPS_MAX_PERCENT})"
                    ))
                }
            }
            other => Err(format!(
                "unknown degradation '{other}': noise:PERCENT, holes:PERCENT, topology:PERCENT, \
                 pose, resolution:N, uneven:N or caps:PERCENT"
            )),
        }
    }
}

impl std::fmt::Display for Degradation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Degradation::Noise(p) => write!(f, "noise:{p}"),
            Degradation::Holes(p) => write!(f, "holes:{p}"),
            Degradation::Pose => write!(f, "pose"),
            Degradation::Topology(p) => write!(f, "topology:{p}"),
            Degradation::Resolution(n) => write!(f, "resolution:{n}"),
            Degradation::Uneven(n) => write!(f, "uneven:{n}"),
            Degradation::Caps(p) => write!(f, "caps:{p}"),
        }
    }
}

/// The random stream of the pair `name`.
fn stream(name: &str) -> ChaCha8Rng {
    let d = <sha2::Sha256 as sha2::Digest>::digest(name.as_bytes());
    let mut seed = [0u8; 32];
    seed.copy_from_slice(&d);
    ChaCha8Rng::from_seed(seed)
}

/// A standard normal draw (Box-Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `mesh` degraded by `d`, drawn from the stream of `name`.
pub fn degrade(mesh: &TriMesh, d: Degradation, name: &str) -> Result<Degraded, DegradeError> {
    let mut rng = stream(&format!("{name} {d}"));
    let area = total_area(&mesh.positions, &mesh.faces);
    if !(area > 0.0) || !area.is_finite() {
        return Err(CutError::InvalidMesh("zero or non-finite total area".into()).into());
    }
    let unit = area.sqrt();
    let moved = |positions: Vec<[f64; 3]>| Cut {
        mesh: TriMesh {
            positions,
            ..mesh.clone()
        },
        to_original: (0..mesh.n_vertices() as u32).collect(),
        removed_area_fraction: 0.0,
        cut_boundary: Vec::new(),
    };
    let cut = match d {
        Degradation::Noise(percent) => {
            let sigma = percent / 100.0 * unit;
            let normals = vertex_normals(&mesh.positions, &mesh.faces, NormalWeighting::Area);
            let positions = mesh
                .positions
                .iter()
                .zip(&normals)
                .map(|(p, n)| {
                    let h = sigma * gaussian(&mut rng);
                    [p[0] + h * n[0], p[1] + h * n[1], p[2] + h * n[2]]
                })
                .collect();
            moved(positions)
        }
        Degradation::Pose => {
            let r = random_rotation(&mut rng);
            let scale = 4f64.powf(2.0 * rng.random::<f64>() - 1.0);
            let t: [f64; 3] =
                std::array::from_fn(|_| (2.0 * rng.random::<f64>() - 1.0) * 10.0 * unit);
            let positions = mesh
                .positions
                .iter()
                .map(|p| {
                    std::array::from_fn(|i| {
                        scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + t[i]
                    })
                })
                .collect();
            moved(positions)
        }
        Degradation::Topology(percent) if percent > 0.0 => {
            let contact = percent / 100.0 * unit;
            crate::mesh::glue::glue_close_surfaces(mesh, contact, GLUE_APART * unit)?
        }
        Degradation::Topology(_) => moved(mesh.positions.clone()),
        Degradation::Holes(percent) => {
            let fraction = percent / 100.0;
            let seeds = hole_centres(mesh, fraction * area, &mut rng)?;
            cut::cut_disks(mesh, &seeds, fraction)?
        }
        Degradation::Resolution(n) => {
            return Ok(Degraded::Remeshed(remesh(mesh, n, &|_| 1.0)?));
        }
        Degradation::Uneven(n) => return Ok(Degraded::Remeshed(uneven(mesh, n, &mut rng)?)),
        Degradation::Caps(percent) => {
            return Ok(Degraded::Remeshed(caps(mesh, percent, &mut rng)?));
        }
    };
    Ok(Degraded::Cut(cut))
}

/// `uneven:n`: the density field along a random direction.
fn uneven(mesh: &TriMesh, n: usize, rng: &mut ChaCha8Rng) -> Result<Remeshed, RemeshError> {
    let direction = loop {
        let v: [f64; 3] = std::array::from_fn(|_| gaussian(rng));
        let l = dot(v, v).sqrt();
        if l > 1e-6 {
            break v.map(|x| x / l);
        }
    };
    remesh(mesh, n, &density_gradient(mesh, direction, UNEVEN_RATIO))
}

/// `caps:percent`: an isotropic remesh, spoiled, and lifted onto the original again.
fn caps(mesh: &TriMesh, percent: f64, rng: &mut ChaCha8Rng) -> Result<Remeshed, RemeshError> {
    let mut r = remesh(mesh, CAPS_VERTICES, &|_| 1.0)?;
    let count = (percent / 100.0 * r.mesh.n_vertices() as f64).round() as usize;
    caps_and_needles(&mut r.mesh, count, rng);
    r.on_original = lift_onto(&Projector::new(mesh), &r.mesh.positions);
    Ok(r)
}

/// Vertex density 1 at the low end of `direction` and `ratio` at the high end, log-linear between
/// the 5 % and 95 % area quantiles of the surface along it, constant beyond.
fn density_gradient(mesh: &TriMesh, direction: [f64; 3], ratio: f64) -> impl Fn([f64; 3]) -> f64 {
    let mut along: Vec<(f64, f64)> = mesh
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| mesh.positions[i as usize]);
            let centroid = std::array::from_fn(|k| (a[k] + b[k] + c[k]) / 3.0);
            (dot(centroid, direction), total_area(&mesh.positions, &[*f]))
        })
        .collect();
    along.sort_by(|x, y| x.0.total_cmp(&y.0));
    let total: f64 = along.iter().map(|x| x.1).sum();
    let quantile = |q: f64| {
        let mut acc = 0.0;
        for &(x, a) in &along {
            acc += a;
            if acc >= q * total {
                return x;
            }
        }
        along.last().map_or(0.0, |x| x.0)
    };
    let (lo, hi) = (quantile(0.05), quantile(0.95));
    let span = (hi - lo).max(f64::MIN_POSITIVE);
    move |x| ratio.powf(((dot(x, direction) - lo) / span).clamp(0.0, 1.0))
}

/// A rotation drawn uniformly from SO(3): Shoemake's unit quaternion from three uniform draws.
fn random_rotation(rng: &mut ChaCha8Rng) -> [[f64; 3]; 3] {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let tau = std::f64::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (x, y, z, w) = (
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    );
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// [`HOLES`] vertices drawn at random, each at least three disk radii (along edges) from those drawn
/// before, so that the disks stay apart; after 64 refused draws the farthest candidate is taken.
fn hole_centres(
    mesh: &TriMesh,
    removed_area: f64,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<usize>, CutError> {
    let radius = (removed_area / HOLES as f64 / std::f64::consts::PI).sqrt();
    let n = mesh.n_vertices();
    let mut used = vec![false; n];
    for f in &mesh.faces {
        for &v in f {
            used[v as usize] = true;
        }
    }
    let mut draw = || loop {
        let v = rng.random_range(0..n);
        if used[v] {
            break v;
        }
    };
    let mut seeds = vec![draw()];
    while seeds.len() < HOLES {
        let seeds_u32: Vec<u32> = seeds.iter().map(|&s| s as u32).collect();
        let d = cut::edge_distances_from(mesh, &seeds_u32)?;
        let mut best = draw();
        for _ in 0..64 {
            let v = draw();
            if d[v] > d[best] {
                best = v;
            }
            if d[best] >= 3.0 * radius {
                break;
            }
        }
        seeds.push(best);
    }
    Ok(seeds)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;

    /// A degradation that keeps the original vertices.
    fn cut_of(m: &TriMesh, d: Degradation, name: &str) -> Cut {
        match degrade(m, d, name).unwrap() {
            Degraded::Cut(c) => c,
            Degraded::Remeshed(_) => panic!("{d} remeshed"),
        }
    }

    #[test]
    fn degradations_parse_and_print_back() {
        for s in [
            "noise:0.5",
            "holes:10",
            "pose",
            "topology:2",
            "resolution:5000",
            "uneven:2000",
            "caps:5",
        ] {
            assert_eq!(s.parse::<Degradation>().unwrap().to_string(), s);
        }
        assert_eq!(
            "resolution:15k".parse::<Degradation>(),
            Ok(Degradation::Resolution(15000))
        );
        for bad in [
            "noise",
            "noise:-1",
            "holes:x",
            "pose:1",
            "glue:1",
            "topology",
            "topology:12",
            "resolution",
            "resolution:10",
            "resolution:1.5k",
            "uneven:x",
            "caps:0",
            "caps:20",
        ] {
            assert!(bad.parse::<Degradation>().is_err(), "{bad}");
        }
    }

    #[test]
    fn noise_moves_along_the_normal_by_the_asked_deviation() {
        let m = generate::icosphere(4); // unit sphere: the normal is the position
        let c = cut_of(&m, Degradation::Noise(1.0), "a");
        let unit = total_area(&m.positions, &m.faces).sqrt();
        let h: Vec<f64> = c
            .mesh
            .positions
            .iter()
            .zip(&m.positions)
            .map(|(q, p)| {
                let radial = q[0] * p[0] + q[1] * p[1] + q[2] * p[2] - 1.0;
                let along = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
                let off = ((along[0] - radial * p[0]).powi(2)
                    + (along[1] - radial * p[1]).powi(2)
                    + (along[2] - radial * p[2]).powi(2))
                .sqrt();
                assert!(off < 1e-3 * unit, "off the normal by {off}");
                radial
            })
            .collect();
        let sd = (h.iter().map(|x| x * x).sum::<f64>() / h.len() as f64).sqrt();
        assert!(
            (sd / (0.01 * unit) - 1.0).abs() < 0.1,
            "sd {sd} against {}",
            0.01 * unit
        );
        assert_eq!(c.to_original.len(), m.n_vertices());
        assert_eq!(cut_of(&m, Degradation::Noise(1.0), "a").mesh, c.mesh);
        assert_ne!(cut_of(&m, Degradation::Noise(1.0), "b").mesh, c.mesh);
    }

    #[test]
    fn pose_is_a_similarity() {
        let m = generate::torus(1.0, 0.3, 24, 12);
        let c = cut_of(&m, Degradation::Pose, "pair");
        let d = |p: [f64; 3], q: [f64; 3]| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        };
        let s = d(c.mesh.positions[0], c.mesh.positions[1]) / d(m.positions[0], m.positions[1]);
        assert!((0.25..=4.0).contains(&s));
        for (i, j) in [(3, 50), (7, 200), (100, 101)] {
            let ratio =
                d(c.mesh.positions[i], c.mesh.positions[j]) / d(m.positions[i], m.positions[j]);
            assert!((ratio / s - 1.0).abs() < 1e-9, "{ratio} against {s}");
        }
        // orientation kept (a rotation, no reflection)
        assert!(m.signed_volume6() * c.mesh.signed_volume6() > 0.0);
    }

    #[test]
    fn holes_remove_three_disks_of_the_asked_area_and_keep_the_surface_whole() {
        let m = generate::icosphere(4);
        let c = cut_of(&m, Degradation::Holes(10.0), "pair");
        assert!(
            (c.removed_area_fraction - 0.10).abs() < 0.01,
            "{}",
            c.removed_area_fraction
        );
        // three boundary loops: Euler characteristic 2 - 3 of a sphere with three holes
        let (v, f) = (c.mesh.n_vertices() as i64, c.mesh.n_faces() as i64);
        let mut edges = std::collections::HashSet::new();
        for t in &c.mesh.faces {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                edges.insert((a.min(b), a.max(b)));
            }
        }
        assert_eq!(v - edges.len() as i64 + f, 2 - HOLES as i64);
        for (i, &o) in c.to_original.iter().enumerate() {
            assert_eq!(c.mesh.positions[i], m.positions[o as usize]);
        }
    }
}
