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
}
