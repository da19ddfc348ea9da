//! Remeshing onto a surface, isotropic or following a density field (Botsch & Kobbelt 2004: split
//! long edges, collapse short ones, flip towards valence 6, relax tangentially, project back onto
//! the input), to a vertex count; and spoiling a mesh with caps and needles. Every remeshed vertex
//! lies on the input surface, and the result records where (`Remeshed::on_original`: the closest
//! point and its triangle's nearest corner), the ground truth of a correspondence with the input.

use super::generate::{cap_position, edge_faces, face_normal, min_corner_cos, resample_nonuniform};
use super::repair::{topology_warnings, total_area, Warning};
use super::simplify::{Lift, Projector};
use super::TriMesh;
use crate::geometry::{dot, norm, sub};
use rand::seq::SliceRandom;
use rand::Rng;
use rayon::prelude::*;
use std::collections::HashSet;

/// The fewest vertices a remesh may be asked for.
pub const MIN_VERTICES: usize = 100;
/// The widest corner a collapse or a flip may make.
const MAX_ANGLE_DEG: f64 = 150.0;
/// How close to the asked vertex count (a fraction of it) a remesh must come to be kept at once.
const COUNT_TOLERANCE: f64 = 0.01;
/// Remeshes made at most to reach the count, each from the input with the edge lengths re-scaled
/// by the count the one before reached.
const ROUNDS: usize = 4;
/// Iterations of one remesh: at least the first, then until the vertex count moves by less than
/// 0.5 %, at most the second.
const ITERATIONS: (usize, usize) = (8, 20);
/// The widest corner of a cap that [`caps_and_needles`] makes.
pub const CAP_ANGLE_DEG: f64 = 179.0;
/// A needle's short edge, as a fraction of that edge's length before.
pub const NEEDLE_EDGE: f64 = 0.01;

/// Why a mesh could not be remeshed.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum RemeshError {
    #[error("the mesh has no triangles")]
    NoTriangles,
    #[error("invalid mesh: {0}")]
    InvalidMesh(String),
    #[error(
        "remeshing needs a closed, manifold, consistently oriented surface; this mesh has {0}"
    )]
    NotClosedManifold(String),
    #[error("{asked} vertices is too few to remesh to (at least {MIN_VERTICES})")]
    TooFewVertices { asked: usize },
    #[error("the density field must be positive and finite on the surface")]
    BadDensity,
}

/// A remeshed surface and where each of its vertices lies on the input.
#[derive(Clone, Debug)]
pub struct Remeshed {
    pub mesh: TriMesh,
    /// Per vertex: the closest point of the input surface (input triangle and barycentric
    /// weights) and that triangle's corner nearest the vertex (`nearest`, the ground truth the
    /// vertex inherits: a corner of the sheet it lies on, where another sheet's vertex may be
    /// nearer in space, as where a body touches itself).
    pub on_original: Vec<Lift>,
}

impl Remeshed {
    /// Each vertex's input vertex (`Lift::nearest` of [`Remeshed::on_original`]).
    pub fn to_original(&self) -> Vec<u32> {
        self.on_original.iter().map(|l| l.nearest).collect()
    }

    /// Each vertex's distance to its input vertex (of `original`, the input).
    pub fn snap_distances(&self, original: &TriMesh) -> Vec<f64> {
        self.on_original
            .iter()
            .zip(&self.mesh.positions)
            .map(|(l, &p)| norm(sub(p, original.positions[l.nearest as usize])))
            .collect()
    }

    /// An injective vertex map onto `original` (the input): of the vertices that share an input
    /// vertex, the closest to it maps to it, every other vertex to `u32::MAX`. It composes
    /// with ground truth on the input's vertices as a cut's map does (`eval::partial`).
    pub fn representatives(&self, original: &TriMesh) -> Vec<u32> {
        let mut best = vec![(f64::INFINITY, u32::MAX); original.n_vertices()];
        for (i, (d, l)) in self
            .snap_distances(original)
            .into_iter()
            .zip(&self.on_original)
            .enumerate()
        {
            let b = &mut best[l.nearest as usize];
            if d < b.0 {
                *b = (d, i as u32);
            }
        }
        let mut out = vec![u32::MAX; self.mesh.n_vertices()];
        for (o, &(_, i)) in best.iter().enumerate() {
            if i != u32::MAX {
                out[i as usize] = o as u32;
            }
        }
        out
    }
}

/// `mesh` (closed and manifold) remeshed to about `vertices` vertices (within 1 % where four
/// rounds reach it), the vertex density proportional to `density` (positive and finite on the
/// surface; a constant gives an isotropic mesh). Deterministic.
pub fn remesh(
    mesh: &TriMesh,
    vertices: usize,
    density: &dyn Fn([f64; 3]) -> f64,
) -> Result<Remeshed, RemeshError> {
    check(mesh)?;
    if vertices < MIN_VERTICES {
        return Err(RemeshError::TooFewVertices { asked: vertices });
    }
    // edge lengths scale / sqrt(density) in equilateral triangles, two per vertex, give about
    // sum_f area_f density_f / (sqrt(3)/2 scale^2) vertices
    let mass: f64 = mesh
        .faces
        .iter()
        .map(|&f| {
            let [a, b, c] = f.map(|i| mesh.positions[i as usize]);
            let centroid = std::array::from_fn(|k| (a[k] + b[k] + c[k]) / 3.0);
            0.5 * norm(face_normal(&mesh.positions, f)) * density(centroid)
        })
        .sum();
    if !(mass > 0.0 && mass.is_finite()) {
        return Err(RemeshError::BadDensity);
    }
    let projector = Projector::new(mesh);
    let mut scale = (mass / (0.75f64.sqrt() * vertices as f64)).sqrt();
    let off = |m: &TriMesh| (m.n_vertices() as f64 / vertices as f64 - 1.0).abs();
    let mut best: Option<TriMesh> = None;
    for _ in 0..ROUNDS {
        let length = |x: [f64; 3]| scale / density(x).sqrt();
        let m = remesh_at(mesh, &projector, &length);
        let reached = m.n_vertices() as f64;
        let close = off(&m) <= COUNT_TOLERANCE;
        if best.as_ref().is_none_or(|b| off(&m) < off(b)) {
            best = Some(m);
        }
        if close {
            break;
        }
        scale *= (reached / vertices as f64).sqrt();
    }
    let out = best.expect("at least one round");
    Ok(Remeshed {
        on_original: lift_onto(&projector, &out.positions),
        mesh: out,
    })
}

/// `points` placed on the projector's surface: the closest point, and as `nearest` the corner of
/// its triangle nearest the point ([`Remeshed::on_original`]).
pub fn lift_onto(projector: &Projector, points: &[[f64; 3]]) -> Vec<Lift> {
    let m = projector.mesh();
    points
        .par_iter()
        .map(|&p| {
            let mut l = projector.lift(p);
            let corners = m.faces[l.triangle as usize];
            let d = |c: u32| norm(sub(p, m.positions[c as usize]));
            l.nearest = corners
                .into_iter()
                .min_by(|&a, &b| d(a).total_cmp(&d(b)))
                .expect("three corners");
            l
        })
        .collect()
}

/// Finite positions, valid non-degenerate faces, and a closed manifold oriented surface.
fn check(mesh: &TriMesh) -> Result<(), RemeshError> {
    if mesh.faces.is_empty() {
        return Err(RemeshError::NoTriangles);
    }
    let n = mesh.n_vertices();
    if let Some(v) = mesh
        .positions
        .iter()
        .position(|p| p.iter().any(|c| !c.is_finite()))
    {
        return Err(RemeshError::InvalidMesh(format!(
            "vertex {v} has a non-finite coordinate"
        )));
    }
    if let Some(f) = mesh.faces.iter().position(|t| {
        t.iter().any(|&i| i as usize >= n) || t[0] == t[1] || t[1] == t[2] || t[0] == t[2]
    }) {
        return Err(RemeshError::InvalidMesh(format!(
            "face {f} has an index out of range or a repeated vertex"
        )));
    }
    let area = total_area(&mesh.positions, &mesh.faces);
    if !(area > 0.0 && area.is_finite()) {
        return Err(RemeshError::InvalidMesh(
            "zero or non-finite total area".into(),
        ));
    }
    let bad: Vec<String> = topology_warnings(mesh)
        .iter()
        .filter_map(|w| match w {
            Warning::BoundaryEdges { count } => Some(format!("{count} boundary edges")),
            Warning::NonManifoldEdges { count } => Some(format!("{count} non-manifold edges")),
            Warning::NonManifoldVertices { count } => {
                Some(format!("{count} non-manifold vertices"))
            }
            Warning::InconsistentOrientation { count } => {
                Some(format!("{count} inconsistently oriented edges"))
            }
            _ => None,
        })
        .collect();
    if !bad.is_empty() {
        return Err(RemeshError::NotClosedManifold(bad.join(", ")));
    }
    Ok(())
}

/// One remesh of `input` towards the edge length field `length`.
fn remesh_at(input: &TriMesh, projector: &Projector, length: &dyn Fn([f64; 3]) -> f64) -> TriMesh {
    let mut m = input.clone();
    for i in 0..ITERATIONS.1 {
        let before = m.n_vertices();
        m = resample_nonuniform(&m, length, 1, MAX_ANGLE_DEG);
        flip_towards_valence_six(&mut m);
        relax(&mut m, projector, length);
        let moved = (m.n_vertices() as f64 / before as f64 - 1.0).abs();
        if i + 1 >= ITERATIONS.0 && moved < 0.005 {
            break;
        }
    }
    m
}

/// One pass of edge flips, in edge order, each face at most once: an edge is flipped when that
/// brings the valences of its four vertices closer to 6 (sum of squared differences), the flipped
/// edge is new, the new faces face the way the old ones did and make no corner wider than
/// [`MAX_ANGLE_DEG`].
fn flip_towards_valence_six(m: &mut TriMesh) {
    let edges = edge_faces(&m.faces);
    let mut valence = vec![0i64; m.n_vertices()];
    for &(a, b) in edges.keys() {
        valence[a as usize] += 1;
        valence[b as usize] += 1;
    }
    let mut keys: Vec<(u32, u32)> = edges.keys().copied().collect();
    keys.sort_unstable();
    let cos_max = MAX_ANGLE_DEG.to_radians().cos();
    let mut touched = vec![false; m.faces.len()];
    let mut made: HashSet<(u32, u32)> = HashSet::new();
    for (a, b) in keys {
        let &[f1, f2] = edges[&(a, b)].as_slice() else {
            continue;
        };
        if touched[f1] || touched[f2] {
            continue;
        }
        // f1 runs a -> b, f2 b -> a; c and d the corners opposite the edge
        let runs = |t: [u32; 3], x: u32, y: u32| (0..3).find(|&i| t[i] == x && t[(i + 1) % 3] == y);
        let (f1, f2) = match runs(m.faces[f1], a, b) {
            Some(_) => (f1, f2),
            None => (f2, f1),
        };
        let (Some(i), Some(j)) = (runs(m.faces[f1], a, b), runs(m.faces[f2], b, a)) else {
            continue;
        };
        let (c, d) = (m.faces[f1][(i + 2) % 3], m.faces[f2][(j + 2) % 3]);
        let key = (c.min(d), c.max(d));
        if c == d || edges.contains_key(&key) || made.contains(&key) {
            continue;
        }
        let v = |x: u32| valence[x as usize];
        if v(a) <= 3 || v(b) <= 3 {
            continue;
        }
        let dev = |x: i64| (x - 6) * (x - 6);
        let before = dev(v(a)) + dev(v(b)) + dev(v(c)) + dev(v(d));
        let after = dev(v(a) - 1) + dev(v(b) - 1) + dev(v(c) + 1) + dev(v(d) + 1);
        if after >= before {
            continue;
        }
        let old = face_normal(&m.positions, m.faces[f1]);
        let old2 = face_normal(&m.positions, m.faces[f2]);
        let normal = [old[0] + old2[0], old[1] + old2[1], old[2] + old2[2]];
        let (n1, n2) = ([c, a, d], [d, b, c]);
        let fine = |t: [u32; 3]| {
            dot(face_normal(&m.positions, t), normal) > 0.0
                && min_corner_cos(&m.positions, t) >= cos_max
        };
        if !fine(n1) || !fine(n2) {
            continue;
        }
        m.faces[f1] = n1;
        m.faces[f2] = n2;
        touched[f1] = true;
        touched[f2] = true;
        made.insert(key);
        valence[a as usize] -= 1;
        valence[b as usize] -= 1;
        valence[c as usize] += 1;
        valence[d as usize] += 1;
    }
}

/// Faces around each vertex.
fn vertex_faces(m: &TriMesh) -> Vec<Vec<u32>> {
    let mut vf: Vec<Vec<u32>> = vec![Vec::new(); m.n_vertices()];
    for (f, t) in m.faces.iter().enumerate() {
        for &v in t {
            vf[v as usize].push(f as u32);
        }
    }
    vf
}

/// Sets vertex `v` to `q` unless one of its faces `around` would turn over; whether it did.
fn try_move(m: &mut TriMesh, around: &[u32], v: usize, q: [f64; 3]) -> bool {
    let before: Vec<[f64; 3]> = around
        .iter()
        .map(|&f| face_normal(&m.positions, m.faces[f as usize]))
        .collect();
    let old = m.positions[v];
    m.positions[v] = q;
    let turns = around
        .iter()
        .zip(&before)
        .any(|(&f, nb)| dot(face_normal(&m.positions, m.faces[f as usize]), *nb) <= 0.0);
    if turns {
        m.positions[v] = old;
    }
    !turns
}

/// One pass of tangential relaxation, vertex by vertex: each vertex moves half-way towards the
/// centroid of its neighbours weighted by 1 / target length (so that the spacing follows the
/// target), within its tangent plane, onto the input surface (the closest point); where that would
/// turn a face over, jump more than half a target length or land on a triangle facing away (another
/// sheet, where a body touches itself), it is only projected, or stays.
fn relax(m: &mut TriMesh, projector: &Projector, length: &dyn Fn([f64; 3]) -> f64) {
    let vf = vertex_faces(m);
    for (v, around) in vf.iter().enumerate() {
        let p = m.positions[v];
        let (mut normal, mut q, mut w_sum) = ([0.0; 3], [0.0; 3], 0.0);
        for &f in around {
            let t = m.faces[f as usize];
            let nf = face_normal(&m.positions, t);
            // on a closed manifold each neighbour follows the vertex in exactly one of its faces
            let c = (0..3).find(|&i| t[i] as usize == v).unwrap();
            let u = m.positions[t[(c + 1) % 3] as usize];
            let w = 1.0 / length(u);
            for k in 0..3 {
                normal[k] += nf[k];
                q[k] += w * u[k];
            }
            w_sum += w;
        }
        let nn = norm(normal);
        if !(nn > 0.0 && w_sum > 0.0 && w_sum.is_finite()) {
            continue;
        }
        let nrm = normal.map(|x| x / nn);
        let d: [f64; 3] = std::array::from_fn(|k| q[k] / w_sum - p[k]);
        let along = dot(d, nrm);
        let moved: [f64; 3] = std::array::from_fn(|k| p[k] + 0.5 * (d[k] - along * nrm[k]));
        let reach = 0.5 * length(p);
        let input = projector.mesh();
        for candidate in [moved, p] {
            let l = projector.lift(candidate);
            let on = projector.point(&l);
            let facing = dot(
                face_normal(&input.positions, input.faces[l.triangle as usize]),
                nrm,
            ) > 0.0;
            if facing && norm(sub(on, candidate)) <= reach && try_move(m, around, v, on) {
                break;
            }
        }
    }
}

/// Spoils `mesh` in place: `count` of its vertices, in random order and none next to another
/// moved, are moved within the surface, alternately towards the opposite edge of one of their
/// triangles until that corner is [`CAP_ANGLE_DEG`] wide (a cap) and along one of their edges
/// until that edge is [`NEEDLE_EDGE`] of its length (two needles on it). A move that would turn a
/// face over is not made. Returns the caps and the needle edges made.
pub fn caps_and_needles(mesh: &mut TriMesh, count: usize, rng: &mut impl Rng) -> (usize, usize) {
    let vf = vertex_faces(mesh);
    let mut order: Vec<usize> = (0..mesh.n_vertices()).collect();
    order.shuffle(rng);
    let mut locked = vec![false; mesh.n_vertices()];
    let (mut caps, mut needles) = (0, 0);
    for v in order {
        if caps + needles == count {
            break;
        }
        if locked[v] || vf[v].is_empty() {
            continue;
        }
        let t = mesh.faces[vf[v][rng.random_range(0..vf[v].len())] as usize];
        let c = (0..3).find(|&i| t[i] as usize == v).unwrap();
        let (a, b) = (
            mesh.positions[t[(c + 1) % 3] as usize],
            mesh.positions[t[(c + 2) % 3] as usize],
        );
        let p = mesh.positions[v];
        let cap = caps <= needles;
        let q = if cap {
            cap_position(p, a, b, CAP_ANGLE_DEG)
        } else {
            Some(std::array::from_fn(|k| a[k] + NEEDLE_EDGE * (p[k] - a[k])))
        };
        let Some(q) = q else {
            continue;
        };
        if !try_move(mesh, &vf[v], v, q) {
            continue;
        }
        if cap {
            caps += 1;
        } else {
            needles += 1;
        }
        for &f in &vf[v] {
            for &i in &mesh.faces[f as usize] {
                locked[i as usize] = true;
            }
        }
    }
    (caps, needles)
}
