//! What scanners do to a clean mesh, as seeded and parameterised degradations for evaluation, each
//! with the ground truth carried through as the degraded mesh's vertex map onto the clean one (a
//! [`Cut`]: the degraded mesh and `to_original`):
//!
//! - `noise:P`: every vertex moved along its (area-weighted) normal by a Gaussian of standard
//!   deviation P % of sqrt(area) (the levels: 0.25, 0.5, 1);
//! - `holes:P`: three geodesic disks removed at vertices drawn apart from each other, P % of the
//!   area in all (`mesh::cut::cut_disks`; levels 5, 10, 20);
//! - `pose`: a uniformly random rotation, a scale drawn log-uniformly in [1/4, 4] and a translation
//!   of up to 10 sqrt(area) along each axis: every pipeline step must be blind to it;
//! - `topology:P`: topological noise, surfaces within P % of sqrt(area) of each other in space but
//!   more than 0.15 sqrt(area) apart along the surface (other body parts) welded together
//!   (`mesh::glue`; levels 1, 2, 4).
//!
//! Remeshing is not built yet. Every draw comes from a ChaCha8 stream seeded by the pair's name, so
//! a run is reproducible and pairs differ (gluing draws nothing).

use crate::descriptors::normals::{vertex_normals, NormalWeighting};
use crate::mesh::cut::{self, Cut, CutError};
use crate::mesh::repair::total_area;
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
}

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
        let has_level = level.is_some();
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
        match kind {
            "noise" => Ok(Degradation::Noise(level(0.0..10.0)?)),
            "holes" => Ok(Degradation::Holes(level(0.0..60.0)?)),
            "topology" => Ok(Degradation::Topology(level(0.0..10.0)?)),
            "pose" if !has_level => Ok(Degradation::Pose),
            "pose" => Err("pose takes no level".into()),
            other => Err(format!(
                "unknown degradation '{other}': noise:PERCENT, holes:PERCENT, topology:PERCENT or pose"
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
pub fn degrade(mesh: &TriMesh, d: Degradation, name: &str) -> Result<Cut, CutError> {
    let mut rng = stream(&format!("{name} {d}"));
    let area = total_area(&mesh.positions, &mesh.faces);
    if !(area > 0.0) || !area.is_finite() {
        return Err(CutError::InvalidMesh(
            "zero or non-finite total area".into(),
        ));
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
    match d {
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
            Ok(moved(positions))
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
            Ok(moved(positions))
        }
        Degradation::Topology(percent) if percent > 0.0 => {
            let contact = percent / 100.0 * unit;
            crate::mesh::glue::glue_close_surfaces(mesh, contact, GLUE_APART * unit)
        }
        Degradation::Topology(_) => Ok(moved(mesh.positions.clone())),
        Degradation::Holes(percent) => {
            let fraction = percent / 100.0;
            let seeds = hole_centres(mesh, fraction * area, &mut rng)?;
            cut::cut_disks(mesh, &seeds, fraction)
        }
    }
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

    #[test]
    fn degradations_parse_and_print_back() {
        for s in ["noise:0.5", "holes:10", "pose", "topology:2"] {
            assert_eq!(s.parse::<Degradation>().unwrap().to_string(), s);
        }
        for bad in [
            "noise",
            "noise:-1",
            "holes:x",
            "pose:1",
            "glue:1",
            "topology",
            "topology:12",
        ] {
            assert!(bad.parse::<Degradation>().is_err(), "{bad}");
        }
    }

    #[test]
    fn noise_moves_along_the_normal_by_the_asked_deviation() {
        let m = generate::icosphere(4); // unit sphere: the normal is the position
        let c = degrade(&m, Degradation::Noise(1.0), "a").unwrap();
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
        assert_eq!(
            degrade(&m, Degradation::Noise(1.0), "a").unwrap().mesh,
            c.mesh
        );
        assert_ne!(
            degrade(&m, Degradation::Noise(1.0), "b").unwrap().mesh,
            c.mesh
        );
    }

    #[test]
    fn pose_is_a_similarity() {
        let m = generate::torus(1.0, 0.3, 24, 12);
        let c = degrade(&m, Degradation::Pose, "pair").unwrap();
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
        let c = degrade(&m, Degradation::Holes(10.0), "pair").unwrap();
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
