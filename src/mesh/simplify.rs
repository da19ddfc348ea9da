//! Quadric edge-collapse simplification (Garland & Heckbert 1997, through meshoptimizer) with a lift map.
//!
//! meshoptimizer's collapses keep a subset of the original vertices (no new positions), so every vertex of
//! the simplified mesh is an original vertex. The lift map places every original vertex on the simplified
//! surface (closest point: a triangle and barycentric weights, plus the nearest kept vertex), so a map
//! computed on the simplified mesh answers for every original vertex.

use super::TriMesh;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZero;

/// Where an original vertex lies on the simplified mesh.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lift {
    /// Face of the simplified mesh holding the closest point.
    pub triangle: u32,
    /// Barycentric weights of the closest point in that face (sum to 1).
    pub bary: [f64; 3],
    /// The simplified vertex nearest to the original vertex (Euclidean).
    pub nearest: u32,
}

/// A simplified mesh and how it relates to the original.
#[derive(Clone, Debug)]
pub struct Simplified {
    pub mesh: TriMesh,
    /// `kept[j]` = the original vertex that simplified vertex j is.
    pub kept: Vec<u32>,
    /// One entry per original vertex.
    pub lift: Vec<Lift>,
}

/// Simplify `mesh` to about `target_vertices` vertices by quadric edge collapse.
///
/// meshoptimizer's target is an index count; a closed triangle mesh has about two faces per vertex, so
/// we ask for `6 * target` indices and correct once from the vertex count reached. The result may keep
/// more vertices where collapses would change the topology. A mesh already at or below the target is
/// returned unchanged (identity lift).
pub fn simplify(mesh: &TriMesh, target_vertices: usize) -> Simplified {
    let n = mesh.positions.len();
    if n <= target_vertices || target_vertices < 4 {
        return identity(mesh);
    }
    let positions_f32: Vec<[f32; 3]> = mesh
        .positions
        .iter()
        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
        .collect();
    let indices: Vec<u32> = mesh.faces.iter().flatten().copied().collect();
    let run = |target_indices: usize| -> Vec<u32> {
        meshopt::simplify_decoder(
            &indices,
            &positions_f32,
            target_indices,
            f32::MAX,
            meshopt::SimplifyOptions::None,
            None,
        )
    };
    let ratio = mesh.faces.len() as f64 / n as f64;
    let mut target_indices = ((target_vertices as f64 * ratio).round() as usize * 3).max(3);
    let mut out = run(target_indices);
    let reached = count_used(&out, n);
    if reached > 0
        && (reached as f64 - target_vertices as f64).abs() > 0.02 * target_vertices as f64
    {
        // one proportional correction: vertex and face counts of a simplified mesh scale together
        target_indices =
            ((target_indices as f64) * target_vertices as f64 / reached as f64) as usize;
        target_indices -= target_indices % 3;
        out = run(target_indices.max(3));
    }
    let mut new_index = vec![u32::MAX; n];
    let mut kept = Vec::new();
    for &v in &out {
        if new_index[v as usize] == u32::MAX {
            new_index[v as usize] = kept.len() as u32;
            kept.push(v);
        }
    }
    let faces: Vec<[u32; 3]> = out
        .chunks_exact(3)
        .map(|t| {
            [
                new_index[t[0] as usize],
                new_index[t[1] as usize],
                new_index[t[2] as usize],
            ]
        })
        .collect();
    let positions: Vec<[f64; 3]> = kept.iter().map(|&v| mesh.positions[v as usize]).collect();
    let simplified = TriMesh::new(positions, faces);
    let lift = lift_to_surface(&mesh.positions, &simplified);
    Simplified {
        mesh: simplified,
        kept,
        lift,
    }
}

fn count_used(indices: &[u32], n: usize) -> usize {
    let mut seen = vec![false; n];
    let mut c = 0;
    for &i in indices {
        if !std::mem::replace(&mut seen[i as usize], true) {
            c += 1;
        }
    }
    c
}

/// The identity simplification: every vertex kept, each lifted onto a face incident to it.
pub fn identity(mesh: &TriMesh) -> Simplified {
    let n = mesh.positions.len();
    let mut lift = vec![
        Lift {
            triangle: u32::MAX,
            bary: [1.0, 0.0, 0.0],
            nearest: 0,
        };
        n
    ];
    for (f, face) in mesh.faces.iter().enumerate() {
        for (corner, &v) in face.iter().enumerate() {
            let l = &mut lift[v as usize];
            if l.triangle == u32::MAX {
                let mut bary = [0.0; 3];
                bary[corner] = 1.0;
                *l = Lift {
                    triangle: f as u32,
                    bary,
                    nearest: v,
                };
            }
        }
    }
    for (v, l) in lift.iter_mut().enumerate() {
        l.nearest = v as u32;
        if l.triangle == u32::MAX {
            // a vertex in no face (only possible before repair); keep it answerable through `nearest`
            l.triangle = 0;
        }
    }
    Simplified {
        mesh: mesh.clone(),
        kept: (0..n as u32).collect(),
        lift,
    }
}

/// Place every point on the surface of `target`: the closest point among the faces incident to its
/// few nearest target vertices (exact for points on or near a surface that `target` approximates).
pub fn lift_to_surface(points: &[[f64; 3]], target: &TriMesh) -> Vec<Lift> {
    let projector = Projector::new(target);
    points.par_iter().map(|p| projector.lift(*p)).collect()
}

/// Closest points on one mesh's surface, for many queries: a k-d tree over its vertices and the
/// faces around each ([`lift_to_surface`]'s search, one point at a time).
pub struct Projector<'a> {
    mesh: &'a TriMesh,
    tree: ImmutableKdTree<f64, 3>,
    incident: Vec<Vec<u32>>,
}

impl<'a> Projector<'a> {
    /// The search structure over `mesh` (finite positions, at least one face).
    pub fn new(mesh: &'a TriMesh) -> Projector<'a> {
        let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&mesh.positions)
            .expect("k-d tree over finite positions");
        let mut incident: Vec<Vec<u32>> = vec![Vec::new(); mesh.positions.len()];
        for (f, face) in mesh.faces.iter().enumerate() {
            for &v in face {
                incident[v as usize].push(f as u32);
            }
        }
        Projector {
            mesh,
            tree,
            incident,
        }
    }

    /// The closest point to `p` among the faces incident to its few nearest vertices, and the
    /// nearest vertex.
    pub fn lift(&self, p: [f64; 3]) -> Lift {
        const CANDIDATE_VERTICES: usize = 6;
        let target = self.mesh;
        let k = NonZero::new(CANDIDATE_VERTICES.min(target.positions.len()).max(1)).unwrap();
        let near = self
            .tree
            .query(&p)
            .nearest_n::<SquaredEuclidean<f64>>(k)
            .execute();
        let nearest = near[0].item;
        let mut best = (f64::INFINITY, 0u32, [1.0, 0.0, 0.0]);
        for cand in &near {
            for &f in &self.incident[cand.item as usize] {
                let [a, b, c] = target.faces[f as usize];
                let (d2, bary) = closest_point_on_triangle(
                    p,
                    target.positions[a as usize],
                    target.positions[b as usize],
                    target.positions[c as usize],
                );
                if d2 < best.0 {
                    best = (d2, f, bary);
                }
            }
        }
        Lift {
            triangle: best.1,
            bary: best.2,
            nearest,
        }
    }

    /// The mesh searched.
    pub fn mesh(&self) -> &'a TriMesh {
        self.mesh
    }

    /// The point a lift stands for.
    pub fn point(&self, l: &Lift) -> [f64; 3] {
        let f = self.mesh.faces[l.triangle as usize];
        std::array::from_fn(|k| {
            (0..3)
                .map(|c| l.bary[c] * self.mesh.positions[f[c] as usize][k])
                .sum()
        })
    }
}

/// Closest point to `p` on triangle (a, b, c): squared distance and barycentric weights
/// (Ericson, "Real-Time Collision Detection", 5.1.5: Voronoi regions of the vertices, edges and face).
pub fn closest_point_on_triangle(
    p: [f64; 3],
    a: [f64; 3],
    b: [f64; 3],
    c: [f64; 3],
) -> (f64, [f64; 3]) {
    let sub = |u: [f64; 3], v: [f64; 3]| [u[0] - v[0], u[1] - v[1], u[2] - v[2]];
    let dot = |u: [f64; 3], v: [f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    let bary = if d1 <= 0.0 && d2 <= 0.0 {
        [1.0, 0.0, 0.0]
    } else {
        let bp = sub(p, b);
        let d3 = dot(ab, bp);
        let d4 = dot(ac, bp);
        if d3 >= 0.0 && d4 <= d3 {
            [0.0, 1.0, 0.0]
        } else {
            let vc = d1 * d4 - d3 * d2;
            if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
                let v = d1 / (d1 - d3);
                [1.0 - v, v, 0.0]
            } else {
                let cp = sub(p, c);
                let d5 = dot(ab, cp);
                let d6 = dot(ac, cp);
                if d6 >= 0.0 && d5 <= d6 {
                    [0.0, 0.0, 1.0]
                } else {
                    let vb = d5 * d2 - d1 * d6;
                    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
                        let w = d2 / (d2 - d6);
                        [1.0 - w, 0.0, w]
                    } else {
                        let va = d3 * d6 - d5 * d4;
                        if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
                            let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
                            [0.0, 1.0 - w, w]
                        } else {
                            let denom = va + vb + vc;
                            if denom.abs() < 1e-300 {
                                [1.0, 0.0, 0.0] // degenerate triangle: its first corner
                            } else {
                                let v = vb / denom;
                                let w = vc / denom;
                                [1.0 - v - w, v, w]
                            }
                        }
                    }
                }
            }
        }
    };
    let q = [
        bary[0] * a[0] + bary[1] * b[0] + bary[2] * c[0],
        bary[0] * a[1] + bary[1] * b[1] + bary[2] * c[1],
        bary[0] * a[2] + bary[1] * b[2] + bary[2] * c[2],
    ];
    let d = sub(p, q);
    (dot(d, d), bary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;

    #[test]
    fn closest_point_regions() {
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
        let (d, w) = closest_point_on_triangle([0.25, 0.25, 2.0], a, b, c);
        assert!((d - 4.0).abs() < 1e-12);
        assert!((w[0] - 0.5).abs() < 1e-12 && (w[1] - 0.25).abs() < 1e-12);
        let (d, w) = closest_point_on_triangle([-1.0, -1.0, 0.0], a, b, c);
        assert!((d - 2.0).abs() < 1e-12 && w == [1.0, 0.0, 0.0]);
        let (d, w) = closest_point_on_triangle([1.0, 1.0, 0.0], a, b, c);
        assert!(
            (d - 0.5).abs() < 1e-12 && (w[1] - 0.5).abs() < 1e-12 && (w[2] - 0.5).abs() < 1e-12
        );
    }

    #[test]
    fn simplify_sphere_to_target_keeps_original_vertices() {
        let sphere = generate::icosphere(5); // 10242 vertices
        let s = simplify(&sphere, 2000);
        let nv = s.mesh.positions.len();
        assert!((1900..=2100).contains(&nv), "reached {nv} vertices");
        for (j, &orig) in s.kept.iter().enumerate() {
            assert_eq!(s.mesh.positions[j], sphere.positions[orig as usize]);
        }
        assert_eq!(s.lift.len(), sphere.positions.len());
        // kept vertices lift onto themselves; every original vertex lies close to the surface
        for (j, &orig) in s.kept.iter().enumerate() {
            assert_eq!(s.lift[orig as usize].nearest, j as u32);
        }
        let mut max_d: f64 = 0.0;
        for (i, l) in s.lift.iter().enumerate() {
            let f = s.mesh.faces[l.triangle as usize];
            let q: Vec<f64> = (0..3)
                .map(|c| {
                    (0..3)
                        .map(|k| l.bary[k] * s.mesh.positions[f[k] as usize][c])
                        .sum()
                })
                .collect();
            let p = sphere.positions[i];
            let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
            max_d = max_d.max(d);
            assert!((l.bary.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        }
        // chord sag of triangles with ~0.08 edges on the unit sphere is < 0.01
        assert!(max_d < 0.01, "max lift distance {max_d}");
    }

    #[test]
    fn below_budget_is_identity() {
        let sphere = generate::icosphere(2);
        let s = simplify(&sphere, 10_000);
        assert_eq!(s.mesh, sphere);
        for (i, l) in s.lift.iter().enumerate() {
            assert_eq!(l.nearest, i as u32);
            let f = sphere.faces[l.triangle as usize];
            let corner = f.iter().position(|&v| v == i as u32).unwrap();
            assert_eq!(l.bary[corner], 1.0);
        }
    }
}
