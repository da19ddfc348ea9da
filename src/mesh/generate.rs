//! Meshes with known geometry, generated in code, for tests and benchmarks that must always run:
//! spheres (analytic Laplace-Beltrami spectrum), tori, and rigidly/non-rigidly deformed copies whose
//! correspondence is the identity.

use super::TriMesh;
use std::collections::HashMap;

/// Unit-radius icosphere: the icosahedron subdivided `levels` times (4^levels x 20 faces,
/// 10 * 4^levels + 2 vertices), vertices projected onto the sphere. Faces are oriented outward.
pub fn icosphere(levels: u32) -> TriMesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut positions: Vec<[f64; 3]> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    for p in positions.iter_mut() {
        *p = normalize(*p);
    }
    let mut faces: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..levels {
        let mut midpoint: HashMap<(u32, u32), u32> = HashMap::new();
        let mut next = Vec::with_capacity(faces.len() * 4);
        let mut mid = |a: u32, b: u32, positions: &mut Vec<[f64; 3]>| -> u32 {
            let key = if a < b { (a, b) } else { (b, a) };
            *midpoint.entry(key).or_insert_with(|| {
                let (pa, pb) = (positions[a as usize], positions[b as usize]);
                positions.push(normalize([pa[0] + pb[0], pa[1] + pb[1], pa[2] + pb[2]]));
                (positions.len() - 1) as u32
            })
        };
        for &[a, b, c] in &faces {
            let ab = mid(a, b, &mut positions);
            let bc = mid(b, c, &mut positions);
            let ca = mid(c, a, &mut positions);
            next.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        faces = next;
    }
    TriMesh::new(positions, faces)
}

/// Torus with major radius `r_major`, minor radius `r_minor`, `n_major` x `n_minor` vertices
/// (a closed surface of genus one), faces oriented outward.
pub fn torus(r_major: f64, r_minor: f64, n_major: usize, n_minor: usize) -> TriMesh {
    let mut positions = Vec::with_capacity(n_major * n_minor);
    for i in 0..n_major {
        let u = 2.0 * std::f64::consts::PI * i as f64 / n_major as f64;
        for j in 0..n_minor {
            let v = 2.0 * std::f64::consts::PI * j as f64 / n_minor as f64;
            let r = r_major + r_minor * v.cos();
            positions.push([r * u.cos(), r * u.sin(), r_minor * v.sin()]);
        }
    }
    let idx = |i: usize, j: usize| ((i % n_major) * n_minor + (j % n_minor)) as u32;
    let mut faces = Vec::with_capacity(2 * n_major * n_minor);
    for i in 0..n_major {
        for j in 0..n_minor {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            faces.push([a, b, c]);
            faces.push([a, c, d]);
        }
    }
    TriMesh::new(positions, faces)
}

/// Midpoint subdivision 1 -> 4: a new vertex at the middle of every edge, each triangle split into
/// four (the surface is unchanged; n grows to n + edges).
pub fn subdivide_midpoint(m: &TriMesh) -> TriMesh {
    let mut positions = m.positions.clone();
    let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
    let mut midpoint = |a: u32, b: u32, positions: &mut Vec<[f64; 3]>| -> u32 {
        *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
            let (p, q) = (positions[a as usize], positions[b as usize]);
            positions.push([
                0.5 * (p[0] + q[0]),
                0.5 * (p[1] + q[1]),
                0.5 * (p[2] + q[2]),
            ]);
            (positions.len() - 1) as u32
        })
    };
    let mut faces = Vec::with_capacity(4 * m.faces.len());
    for f in &m.faces {
        let [a, b, c] = *f;
        let ab = midpoint(a, b, &mut positions);
        let bc = midpoint(b, c, &mut positions);
        let ca = midpoint(c, a, &mut positions);
        faces.extend([[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]);
    }
    TriMesh::new(positions, faces)
}

/// The unit square in the z = 0 plane as an nx x nx grid of vertices, one diagonal per cell (area 1,
/// with a boundary): flat-surface tests have Euclidean distance as their exact geodesics.
pub fn unit_square_grid(nx: usize) -> TriMesh {
    let mut p = Vec::new();
    for j in 0..nx {
        for i in 0..nx {
            p.push([i as f64 / (nx - 1) as f64, j as f64 / (nx - 1) as f64, 0.0]);
        }
    }
    let id = |i: usize, j: usize| (j * nx + i) as u32;
    let mut f = Vec::new();
    for j in 0..nx - 1 {
        for i in 0..nx - 1 {
            f.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
            f.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
        }
    }
    TriMesh::new(p, f)
}

/// A smooth non-rigid deformation (bend and bulge) of a mesh: vertex i of the result corresponds to
/// vertex i of the input, so the ground-truth correspondence is the identity. `amount` of 0 returns
/// the mesh unchanged; about 0.3 gives a visibly different but near-isometric pose.
pub fn bend(mesh: &TriMesh, amount: f64) -> TriMesh {
    let mut out = mesh.clone();
    for p in out.positions.iter_mut() {
        let [x, y, z] = *p;
        // rotate about the z axis by an angle that grows with height y: a twist/bend
        let a = amount * y;
        let (s, c) = a.sin_cos();
        *p = [c * x - s * z, y, s * x + c * z];
    }
    out
}

/// Apply the rigid motion x -> R x + t with R given by rotation angles about x, y and z (radians).
pub fn rigid(mesh: &TriMesh, angles: [f64; 3], translation: [f64; 3]) -> TriMesh {
    let r = rotation(angles);
    let mut out = mesh.clone();
    for p in out.positions.iter_mut() {
        let q = *p;
        *p = [
            r[0][0] * q[0] + r[0][1] * q[1] + r[0][2] * q[2] + translation[0],
            r[1][0] * q[0] + r[1][1] * q[1] + r[1][2] * q[2] + translation[1],
            r[2][0] * q[0] + r[2][1] * q[1] + r[2][2] * q[2] + translation[2],
        ];
    }
    out
}

/// Scale every coordinate by `s`.
pub fn scaled(mesh: &TriMesh, s: f64) -> TriMesh {
    let mut out = mesh.clone();
    for p in out.positions.iter_mut() {
        *p = [p[0] * s, p[1] * s, p[2] * s];
    }
    out
}

/// Relabel vertices by `perm` (new index of old vertex i is perm[i]) and reorder faces by `face_order`
/// (new face j is old face face_order[j]). Returns the permuted mesh.
pub fn permuted(mesh: &TriMesh, perm: &[u32], face_order: &[usize]) -> TriMesh {
    let n = mesh.positions.len();
    let mut positions = vec![[0.0; 3]; n];
    for (i, &p) in perm.iter().enumerate() {
        positions[p as usize] = mesh.positions[i];
    }
    let faces = face_order
        .iter()
        .map(|&f| {
            let [a, b, c] = mesh.faces[f];
            [perm[a as usize], perm[b as usize], perm[c as usize]]
        })
        .collect();
    TriMesh::new(positions, faces)
}

/// Non-uniform resampling by unguarded edge splits and collapses towards a target edge length
/// field `target(midpoint)`: each pass splits every edge longer than 4/3 of its target at its
/// midpoint, then collapses every edge shorter than 4/5 of its target into its first endpoint. There
/// are no flips, no smoothing and no shape checks, so strongly varying targets leave caps, needles
/// and triangle areas many decades apart, as a careless remesher does; collapses keep the surface
/// a manifold (link condition) and consistently oriented (no face turns over), and make no corner
/// wider than `max_angle_deg`.
pub fn resample_nonuniform(
    mesh: &TriMesh,
    target: &dyn Fn([f64; 3]) -> f64,
    passes: usize,
    max_angle_deg: f64,
) -> TriMesh {
    let cos_max = max_angle_deg.to_radians().cos();
    let mut pos = mesh.positions.clone();
    let mut faces: Vec<[u32; 3]> = mesh.faces.clone();
    let len = |pos: &[[f64; 3]], a: u32, b: u32| dist(pos[a as usize], pos[b as usize]);
    let mid = |pos: &[[f64; 3]], a: u32, b: u32| {
        let (p, q) = (pos[a as usize], pos[b as usize]);
        [
            0.5 * (p[0] + q[0]),
            0.5 * (p[1] + q[1]),
            0.5 * (p[2] + q[2]),
        ]
    };
    for _ in 0..passes {
        // splits: longest first, each face at most once a pass
        let edges = edge_faces(&faces);
        let mut long: Vec<((u32, u32), f64)> = edges
            .keys()
            .map(|&(a, b)| ((a, b), len(&pos, a, b)))
            .filter(|&((a, b), l)| l > 4.0 / 3.0 * target(mid(&pos, a, b)))
            .collect();
        long.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
        let mut touched = vec![false; faces.len()];
        for ((a, b), _) in long {
            let fs = &edges[&(a, b)];
            if fs.iter().any(|&f| touched[f]) {
                continue;
            }
            let m = pos.len() as u32;
            pos.push(mid(&pos, a, b));
            for &f in fs {
                touched[f] = true;
                let t = faces[f];
                // the corner opposite the edge, and the face's own direction along it
                let c = (0..3).find(|&i| t[i] != a && t[i] != b).unwrap();
                let (u, v) = (t[(c + 1) % 3], t[(c + 2) % 3]);
                faces[f] = [t[c], u, m];
                faces.push([t[c], m, v]);
                touched.push(true);
            }
        }
        // collapses: shortest first; a collapse locks both ends and their neighbours for the pass
        let edges = edge_faces(&faces);
        let mut short: Vec<((u32, u32), f64)> = edges
            .keys()
            .map(|&(a, b)| ((a, b), len(&pos, a, b)))
            .filter(|&((a, b), l)| l < 0.8 * target(mid(&pos, a, b)))
            .collect();
        short.sort_by(|x, y| x.1.total_cmp(&y.1).then(x.0.cmp(&y.0)));
        let mut vf: Vec<Vec<usize>> = vec![Vec::new(); pos.len()];
        for (f, t) in faces.iter().enumerate() {
            for &i in t {
                vf[i as usize].push(f);
            }
        }
        let mut alive = vec![true; faces.len()];
        let mut locked = vec![false; pos.len()];
        for ((a, b), _) in short {
            if locked[a as usize] || locked[b as usize] || edges[&(a, b)].len() != 2 {
                continue;
            }
            let ring = |v: u32| -> Vec<u32> {
                let mut r: Vec<u32> = vf[v as usize]
                    .iter()
                    .flat_map(|&f| faces[f])
                    .filter(|&u| u != v)
                    .collect();
                r.sort_unstable();
                r.dedup();
                r
            };
            let (ra, rb) = (ring(a), ring(b));
            let common = ra.iter().filter(|u| rb.binary_search(u).is_ok()).count();
            if common != 2 || ra.len() < 4 || rb.len() < 4 {
                continue; // the link condition, and no vertex left with two neighbours
            }
            let flips = vf[b as usize].iter().any(|&f| {
                let t = faces[f];
                if t.contains(&a) {
                    return false;
                }
                let moved = t.map(|i| if i == b { a } else { i });
                dot3(face_normal(&pos, t), face_normal(&pos, moved)) <= 0.0
                    || min_corner_cos(&pos, moved) < cos_max
            });
            if flips {
                continue;
            }
            for &f in &vf[b as usize].clone() {
                if faces[f].contains(&a) {
                    alive[f] = false;
                } else {
                    faces[f] = faces[f].map(|i| if i == b { a } else { i });
                    vf[a as usize].push(f);
                }
            }
            vf[a as usize].retain(|&f| alive[f]);
            for v in ra.iter().chain(&rb).chain([&a, &b]) {
                locked[*v as usize] = true;
            }
        }
        faces = faces
            .into_iter()
            .zip(alive)
            .filter_map(|(f, keep)| keep.then_some(f))
            .collect();
    }
    // drop the vertices collapses left unreferenced
    let mut new_id = vec![u32::MAX; pos.len()];
    let mut positions = Vec::new();
    for f in faces.iter_mut() {
        for i in f.iter_mut() {
            if new_id[*i as usize] == u32::MAX {
                new_id[*i as usize] = positions.len() as u32;
                positions.push(pos[*i as usize]);
            }
            *i = new_id[*i as usize];
        }
    }
    TriMesh::new(positions, faces)
}

/// Settings of [`badly_shaped`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BadShape {
    /// Points (random vertices) where the target edge length is finest.
    pub foci: usize,
    /// Target edge length at a focus.
    pub fine: f64,
    /// Largest target edge length.
    pub coarse: f64,
    /// Growth of the target length per unit of distance from the nearest focus.
    pub grade: f64,
    /// Split-and-collapse passes.
    pub passes: usize,
    /// Widest corner a collapse may make.
    pub max_angle_deg: f64,
    /// Caps made afterwards: a vertex moved towards the opposite edge of one of its triangles until
    /// that corner is `cap_angle_deg` wide, the vertices chosen among those with the least area.
    pub caps: usize,
    pub cap_angle_deg: f64,
}

/// A badly shaped copy of `mesh`, deterministic in `seed`: [`resample_nonuniform`] under a target
/// edge length `fine + grade * d` (d the distance to the nearest of `foci` random vertices), capped
/// at `coarse`. With `fine` / `coarse` about 1e-4, triangle areas span about 8 decades.
pub fn badly_shaped(mesh: &TriMesh, seed: u64, s: &BadShape) -> TriMesh {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let centres: Vec<[f64; 3]> = (0..s.foci)
        .map(|_| mesh.positions[rng.random_range(0..mesh.positions.len())])
        .collect();
    let (fine, coarse, grade) = (s.fine, s.coarse, s.grade);
    let target = move |x: [f64; 3]| {
        let d = centres
            .iter()
            .map(|&c| dist(x, c))
            .fold(f64::INFINITY, f64::min);
        (fine + grade * d).min(coarse)
    };
    let mut out = resample_nonuniform(mesh, &target, s.passes, s.max_angle_deg);
    make_caps(&mut out, s.caps, s.cap_angle_deg, &mut rng);
    out
}

/// Move up to `count` vertices, from the smallest vertex area up (each one's neighbours left
/// alone), towards the opposite edge of one of their triangles (chosen at random) until the corner
/// there is `angle_deg` wide; a move that would turn a triangle over is not made.
fn make_caps(m: &mut TriMesh, count: usize, angle_deg: f64, rng: &mut impl rand::Rng) {
    let n = m.positions.len();
    let mut vf: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut area = vec![0.0; n];
    for (f, t) in m.faces.iter().enumerate() {
        let a = 0.5 * dot3(face_normal(&m.positions, *t), face_normal(&m.positions, *t)).sqrt();
        for &i in t {
            vf[i as usize].push(f);
            area[i as usize] += a;
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| area[a].total_cmp(&area[b]).then(a.cmp(&b)));
    let mut locked = vec![false; n];
    let mut made = 0;
    for v in order {
        if made == count {
            break;
        }
        if locked[v] || vf[v].is_empty() {
            continue;
        }
        let t = m.faces[vf[v][rng.random_range(0..vf[v].len())]];
        let c = (0..3).find(|&i| t[i] as usize == v).unwrap();
        let (a, b) = (
            m.positions[t[(c + 1) % 3] as usize],
            m.positions[t[(c + 2) % 3] as usize],
        );
        let Some(q) = cap_position(m.positions[v], a, b, angle_deg) else {
            continue;
        };
        let old = m.positions[v];
        let before: Vec<[f64; 3]> = vf[v]
            .iter()
            .map(|&f| face_normal(&m.positions, m.faces[f]))
            .collect();
        m.positions[v] = q;
        let flips = vf[v]
            .iter()
            .zip(&before)
            .any(|(&f, nb)| dot3(face_normal(&m.positions, m.faces[f]), *nb) <= 0.0);
        if flips {
            m.positions[v] = old;
            continue;
        }
        made += 1;
        for &f in &vf[v] {
            for &i in &m.faces[f] {
                locked[i as usize] = true;
            }
        }
    }
}

/// Where the corner `p` of the triangle (p, a, b) goes to be `angle_deg` wide: towards the foot of
/// its height on the edge ab, in the triangle's plane; None when the foot lies outside the middle
/// 90 % of the edge.
pub(crate) fn cap_position(
    p: [f64; 3],
    a: [f64; 3],
    b: [f64; 3],
    angle_deg: f64,
) -> Option<[f64; 3]> {
    let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let s = dot3([p[0] - a[0], p[1] - a[1], p[2] - a[2]], ab) / dot3(ab, ab);
    if !(0.05..=0.95).contains(&s) {
        return None;
    }
    let foot = [a[0] + s * ab[0], a[1] + s * ab[1], a[2] + s * ab[2]];
    let la = s * dot3(ab, ab).sqrt();
    let lb = (1.0 - s) * dot3(ab, ab).sqrt();
    // the height at which atan(la/h) + atan(lb/h) is the angle asked for, by bisection
    let (mut lo, mut hi) = (0.0f64, dist(p, foot));
    for _ in 0..100 {
        let h = 0.5 * (lo + hi);
        if ((la / h).atan() + (lb / h).atan()).to_degrees() > angle_deg {
            lo = h;
        } else {
            hi = h;
        }
    }
    let r = hi / dist(p, foot);
    Some([0, 1, 2].map(|k| foot[k] + r * (p[k] - foot[k])))
}

/// Cheap edge -> incident faces map, keys with the lower index first.
pub(crate) fn edge_faces(faces: &[[u32; 3]]) -> HashMap<(u32, u32), Vec<usize>> {
    let mut m: HashMap<(u32, u32), Vec<usize>> = HashMap::with_capacity(faces.len() * 3 / 2);
    for (f, t) in faces.iter().enumerate() {
        for c in 0..3 {
            let (a, b) = (t[c], t[(c + 1) % 3]);
            m.entry((a.min(b), a.max(b))).or_default().push(f);
        }
    }
    m
}

fn dist(p: [f64; 3], q: [f64; 3]) -> f64 {
    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The smallest cosine of the corners of face t (its widest corner's).
pub(crate) fn min_corner_cos(pos: &[[f64; 3]], t: [u32; 3]) -> f64 {
    (0..3)
        .map(|c| {
            let [a, b, d] = [t[c], t[(c + 1) % 3], t[(c + 2) % 3]].map(|i| pos[i as usize]);
            let (u, v) = (
                [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
                [d[0] - a[0], d[1] - a[1], d[2] - a[2]],
            );
            dot3(u, v) / (dot3(u, u) * dot3(v, v)).sqrt()
        })
        .fold(1.0, f64::min)
}

/// (b - a) x (c - a) of the face (a, b, c): the normal times twice the area.
pub(crate) fn face_normal(pos: &[[f64; 3]], t: [u32; 3]) -> [f64; 3] {
    let [a, b, c] = t.map(|i| pos[i as usize]);
    let (u, v) = (
        [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
        [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
    );
    [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ]
}

/// Rotation matrix R = Rz * Ry * Rx.
pub fn rotation(angles: [f64; 3]) -> [[f64; 3]; 3] {
    let (sx, cx) = angles[0].sin_cos();
    let (sy, cy) = angles[1].sin_cos();
    let (sz, cz) = angles[2].sin_cos();
    let rx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
    matmul3(rz, matmul3(ry, rx))
}

fn matmul3(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn normalize(p: [f64; 3]) -> [f64; 3] {
    let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    [p[0] / n, p[1] / n, p[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosphere_counts() {
        for l in 0..4 {
            let m = icosphere(l);
            assert_eq!(m.faces.len(), 20 * 4usize.pow(l));
            assert_eq!(m.positions.len(), 10 * 4usize.pow(l) + 2);
        }
    }

    #[test]
    fn torus_euler_characteristic_zero() {
        let m = torus(1.0, 0.3, 20, 10);
        // V - E + F = 0 with E = 3F/2 for a closed triangle mesh
        let (v, f) = (m.positions.len() as i64, m.faces.len() as i64);
        assert_eq!(v - 3 * f / 2 + f, 0);
    }

    /// Every directed edge once and its reverse once: closed, manifold, consistently oriented.
    fn closed_and_oriented(m: &TriMesh) -> bool {
        let mut directed = std::collections::HashSet::new();
        for f in &m.faces {
            for c in 0..3 {
                if !directed.insert((f[c], f[(c + 1) % 3])) {
                    return false;
                }
            }
        }
        directed.iter().all(|&(a, b)| directed.contains(&(b, a)))
    }

    #[test]
    fn nonuniform_resampling_keeps_a_closed_oriented_surface_and_spoils_its_triangles() {
        let sphere = icosphere(3);
        let mut s = BadShape {
            foci: 3,
            fine: 1e-8,
            coarse: 0.3,
            grade: 0.4,
            passes: 28,
            max_angle_deg: 175.0,
            caps: 0,
            cap_angle_deg: 0.0,
        };
        let q0 = crate::spectral::triangle_quality(&sphere.positions, &sphere.faces);
        assert!(q0.max_angle_deg < 90.0 && q0.face_area_ratio < 3.0);
        for caps in [0, 100] {
            s.caps = caps;
            s.cap_angle_deg = 179.0;
            let bad = badly_shaped(&sphere, 7, &s);
            assert!(closed_and_oriented(&bad));
            // a sphere stays a sphere: V - E + F = 2, every vertex on or inside it
            let (v, f) = (bad.positions.len() as i64, bad.faces.len() as i64);
            assert_eq!(v - 3 * f / 2 + f, 2);
            assert!(bad
                .positions
                .iter()
                .all(|p| p.iter().map(|x| x * x).sum::<f64>() <= 1.0 + 1e-12));
            let q = crate::spectral::triangle_quality(&bad.positions, &bad.faces);
            assert!(q.face_area_ratio > 1e7, "{q:?}");
            if caps == 0 {
                assert!(q.max_angle_deg <= 175.0 + 1e-9, "{q:?}");
            } else {
                assert!(q.max_angle_deg >= 179.0 - 1e-6, "{q:?}");
            }
            assert_eq!(bad, badly_shaped(&sphere, 7, &s));
        }
    }
}
