//! Topological noise: surfaces that come close glued where they touch, as a scanner's
//! reconstruction joins a hand resting on a hip or two thighs (the SHREC'16 topology set's defect).
//!
//! A vertex is in contact when another vertex lies within `contact` of it in space but farther than
//! `apart` from it along the surface (edge paths: two points of one sheet are close both ways; of
//! two touching parts, only in space). Each contact vertex is welded to its nearest such partner;
//! welded clusters become one vertex, at the position of the cluster's first vertex, and faces that
//! collapse or repeat are dropped. The two sheets then share vertices over the contact patch: the
//! surface is joined there (its genus or component count changes, and the welded vertices are
//! non-manifold), which is what the spectrum and the descriptors of a glued scan see.

use super::cut::{Cut, CutError, UnionFind};
use super::repair::total_area;
use super::TriMesh;
use crate::geometry::{norm, sub};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashSet};

/// `mesh` with every contact (see the module doc) welded; `to_original` maps each glued vertex to
/// the original vertex at its position.
pub fn glue_close_surfaces(mesh: &TriMesh, contact: f64, apart: f64) -> Result<Cut, CutError> {
    if !(contact > 0.0 && apart > contact && apart.is_finite()) {
        return Err(CutError::InvalidMesh(format!(
            "gluing needs 0 < contact < apart (got {contact}, {apart})"
        )));
    }
    let n = mesh.n_vertices();
    if mesh.positions.iter().flatten().any(|c| !c.is_finite()) {
        return Err(CutError::InvalidMesh("a vertex is not finite".into()));
    }
    let partners = contact_partners(mesh, contact, apart);
    let rep = clusters(n, &partners);
    Ok(welded(mesh, &rep))
}

/// For each vertex, its nearest vertex within `contact` in space that is farther than `apart` along
/// the surface's edges, if any.
fn contact_partners(mesh: &TriMesh, contact: f64, apart: f64) -> Vec<Option<u32>> {
    let n = mesh.n_vertices();
    let adjacency = edge_adjacency(mesh);
    let tree: ImmutableKdTree<f64, 3> =
        ImmutableKdTree::new_from_slice(&mesh.positions).expect("k-d tree over finite positions");
    (0..n)
        .into_par_iter()
        .map_init(
            || (vec![f64::INFINITY; n], Vec::new()),
            |(dist, touched), v| {
                let mut close: Vec<(f64, u32)> = Vec::new();
                tree.query(&mesh.positions[v])
                    .within::<SquaredEuclidean<f64>>(contact * contact)
                    .unsorted()
                    .visit(|r| {
                        if r.item as usize != v {
                            close.push((r.distance, r.item));
                        }
                    });
                if close.is_empty() {
                    return None;
                }
                bounded_paths(&adjacency, v, apart, dist, touched);
                let partner = close
                    .iter()
                    .filter(|&&(_, u)| dist[u as usize] > apart)
                    .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
                    .map(|&(_, u)| u);
                for &t in touched.iter() {
                    dist[t] = f64::INFINITY;
                }
                touched.clear();
                partner
            },
        )
        .collect()
}

/// Each vertex's neighbours along the edges, with the edges' lengths.
fn edge_adjacency(mesh: &TriMesh) -> Vec<Vec<(u32, f64)>> {
    let mut adjacency: Vec<Vec<(u32, f64)>> = vec![Vec::new(); mesh.n_vertices()];
    for f in &mesh.faces {
        for e in 0..3 {
            let (a, b) = (f[e], f[(e + 1) % 3]);
            let l = norm(sub(mesh.positions[a as usize], mesh.positions[b as usize]));
            adjacency[a as usize].push((b, l));
            adjacency[b as usize].push((a, l));
        }
    }
    adjacency
}

/// Edge-path distances from `source` into `dist`, exact up to `limit` (vertices beyond it stay at
/// +infinity or above the limit); `touched` lists every entry written.
fn bounded_paths(
    adjacency: &[Vec<(u32, f64)>],
    source: usize,
    limit: f64,
    dist: &mut [f64],
    touched: &mut Vec<usize>,
) {
    let mut heap = BinaryHeap::new();
    dist[source] = 0.0;
    touched.push(source);
    heap.push(Reverse((Ordered(0.0), source)));
    while let Some(Reverse((Ordered(d), v))) = heap.pop() {
        if d > dist[v] || d > limit {
            continue;
        }
        for &(u, l) in &adjacency[v] {
            let nd = d + l;
            if nd < dist[u as usize] {
                if dist[u as usize].is_infinite() {
                    touched.push(u as usize);
                }
                dist[u as usize] = nd;
                heap.push(Reverse((Ordered(nd), u as usize)));
            }
        }
    }
}

/// An f64 with a total order, for the heap.
#[derive(Clone, Copy, PartialEq)]
struct Ordered(f64);
impl Eq for Ordered {}
impl PartialOrd for Ordered {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Ordered {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

/// Each vertex's cluster representative (its smallest vertex) when every vertex is joined to its
/// partner.
fn clusters(n: usize, partners: &[Option<u32>]) -> Vec<u32> {
    let mut sets = UnionFind::new(n);
    for (v, p) in partners.iter().enumerate() {
        if let Some(u) = *p {
            sets.union(v as u32, u);
        }
    }
    (0..n as u32).map(|v| sets.find(v)).collect()
}

/// The mesh with every vertex replaced by its representative; collapsed and repeated faces dropped.
fn welded(mesh: &TriMesh, rep: &[u32]) -> Cut {
    let mut new_index = vec![u32::MAX; rep.len()];
    let mut to_original = Vec::new();
    for (v, &r) in rep.iter().enumerate() {
        if r as usize == v {
            new_index[v] = to_original.len() as u32;
            to_original.push(v as u32);
        }
    }
    let mut seen = HashSet::new();
    let faces: Vec<[u32; 3]> = mesh
        .faces
        .iter()
        .map(|f| f.map(|v| new_index[rep[v as usize] as usize]))
        .filter(|f| f[0] != f[1] && f[1] != f[2] && f[0] != f[2])
        .filter(|f| {
            let mut key = *f;
            key.sort_unstable();
            seen.insert(key)
        })
        .collect();
    let positions: Vec<[f64; 3]> = to_original
        .iter()
        .map(|&v| mesh.positions[v as usize])
        .collect();
    let before = total_area(&mesh.positions, &mesh.faces);
    let after = total_area(&positions, &faces);
    Cut {
        mesh: TriMesh {
            positions,
            faces,
            colors: None,
        },
        to_original,
        removed_area_fraction: (1.0 - after / before).max(0.0),
        cut_boundary: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;

    /// Two unit spheres 0.01 apart at their closest points, contact 0.2: glued over the caps where
    /// the gap is below 0.2 (about 0.45 rad around the axis, some 30 vertices of each), one component
    /// after, every vertex elsewhere untouched and the map onto the originals exact.
    #[test]
    fn two_touching_spheres_are_glued_where_they_touch_only() {
        let a = generate::icosphere(3);
        let mut b = a.clone();
        for p in b.positions.iter_mut() {
            p[0] += 2.01;
        }
        let n = a.n_vertices();
        let both = TriMesh {
            positions: [a.positions.clone(), b.positions].concat(),
            faces: [
                a.faces.clone(),
                b.faces
                    .iter()
                    .map(|f| f.map(|v| v + n as u32))
                    .collect::<Vec<_>>(),
            ]
            .concat(),
            colors: None,
        };
        let glued = glue_close_surfaces(&both, 0.2, 1.0).unwrap();
        let merged = 2 * n - glued.mesh.n_vertices();
        assert!((10..80).contains(&merged), "{merged} vertices welded");
        for (i, &o) in glued.to_original.iter().enumerate() {
            assert_eq!(glued.mesh.positions[i], both.positions[o as usize]);
        }
        // every welded vertex lies in a contact cap (within 0.45 rad of the axis: |x - 1.005| < 0.11)
        let kept: HashSet<u32> = glued.to_original.iter().copied().collect();
        for v in 0..2 * n as u32 {
            if !kept.contains(&v) {
                let x = both.positions[v as usize][0];
                assert!((x - 1.005).abs() < 0.11, "vertex {v} at x = {x} was welded");
            }
        }
        // one surface now: every vertex reaches every other along edges
        let adjacency = edge_adjacency(&glued.mesh);
        let (mut dist, mut touched) = (vec![f64::INFINITY; glued.mesh.n_vertices()], Vec::new());
        bounded_paths(&adjacency, 0, f64::MAX, &mut dist, &mut touched);
        assert!(dist.iter().all(|d| d.is_finite()), "one component");
        assert!(glued.removed_area_fraction < 0.01);
    }

    /// A single sphere has no contact at any distance below its diameter's path length: nothing
    /// changes; a bad contact distance is an error.
    #[test]
    fn one_surface_is_left_alone() {
        let s = generate::icosphere(3);
        let glued = glue_close_surfaces(&s, 0.3, 3.0).unwrap();
        assert_eq!(glued.mesh.positions, s.positions);
        assert_eq!(glued.mesh.faces, s.faces);
        assert!(glue_close_surfaces(&s, 0.0, 1.0).is_err());
        assert!(glue_close_surfaces(&s, 0.5, 0.1).is_err());
    }
}
