//! One intrinsic triangulation: an oriented halfedge mesh that knows only its edge lengths, and the
//! edge flips that make it intrinsic Delaunay (Bobenko & Springborn 2007; Sharp, Soliman, Crane,
//! "Navigating intrinsic triangulations", 2019, section 3). The vertices and the surface's metric
//! stay those of the input; every flippable edge ends with a cotangent weight (cot a + cot b) / 2 of
//! at least `-DELAUNAY_EPS`, so the cotangent Laplacian of the result has a maximum principle.
//!
//! Two builders: [`intrinsic_delaunay`] on a mesh itself (the heat method's operators), and
//! `tufted::tufted_cover` on the mesh's tufted cover (the robust Laplacian). A halfedge without a
//! twin (a boundary edge, or in the mesh builder a non-manifold or mis-oriented one) is never flipped.

use super::{heron, DELAUNAY_EPS, MIN_SIN};
use std::collections::{HashMap, VecDeque};

/// "No halfedge": the twin of an unflippable edge's halfedge.
pub(crate) const NONE: usize = usize::MAX;

/// An oriented halfedge mesh with lengths only. Halfedge h runs from `tail[h]` to
/// `tail[next[h]]`; the halfedges of a face are h, next[h], next[next[h]]; `twin[h]` runs the other
/// way along the same edge (`NONE` if the edge has no second side); `edge[h]` indexes `length`, and
/// `edge_he[e]` is one halfedge of edge e (it stays on e through flips).
pub(crate) struct IntrinsicMesh {
    pub tail: Vec<usize>,
    pub next: Vec<usize>,
    pub twin: Vec<usize>,
    pub edge: Vec<usize>,
    pub length: Vec<f64>,
    pub edge_he: Vec<usize>,
}

/// Whether a flip may join a vertex to itself (the two triangles of the edge share their third
/// vertex). The tufted cover allows it (its output is edge weights, and a boundary face's two copies
/// are such a pair); the heat method's triangulation refuses, since its output is a face list.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Loops {
    Allow,
    Refuse,
}

impl IntrinsicMesh {
    /// The length of halfedge h's edge.
    pub fn len(&self, h: usize) -> f64 {
        self.length[self.edge[h]]
    }

    /// Half the cotangent of the corner opposite halfedge h, from lengths:
    /// cot = (l_jk^2 + l_ki^2 - l_ij^2) / (4 area), the area clamped from below at
    /// MIN_SIN l_jk l_ki / 2 (the corner's sine at least MIN_SIN), as in the extrinsic cotangent.
    pub fn half_cot(&self, h: usize) -> f64 {
        let h1 = self.next[h];
        let h2 = self.next[h1];
        let (lij, ljk, lki) = (self.len(h), self.len(h1), self.len(h2));
        let area = heron(lij, ljk, lki).max(0.5 * MIN_SIN * ljk * lki);
        if area > 0.0 {
            (ljk * ljk + lki * lki - lij * lij) / (8.0 * area)
        } else {
            0.0
        }
    }

    /// Cotangent weight (cot a + cot b) / 2 of edge e, which has two sides.
    pub fn edge_weight(&self, e: usize) -> f64 {
        let h = self.edge_he[e];
        self.half_cot(h) + self.half_cot(self.twin[h])
    }

    /// Length of the other diagonal of the quadrilateral made by the two triangles of edge e, from
    /// a planar layout: a = (0, 0), b = (l_ab, 0), c above (triangle a b c), d below (b a d).
    fn flipped_length(&self, e: usize) -> f64 {
        let h = self.edge_he[e];
        let t = self.twin[h];
        let (h1, t1) = (self.next[h], self.next[t]);
        let (h2, t2) = (self.next[h1], self.next[t1]);
        let lab = self.len(h);
        let (lbc, lca) = (self.len(h1), self.len(h2));
        let (lad, ldb) = (self.len(t1), self.len(t2));
        let xc = (lab * lab + lca * lca - lbc * lbc) / (2.0 * lab);
        let yc = (lca * lca - xc * xc).max(0.0).sqrt();
        let xd = (lab * lab + lad * lad - ldb * ldb) / (2.0 * lab);
        let yd = -(lad * lad - xd * xd).max(0.0).sqrt();
        ((xc - xd).powi(2) + (yc - yd).powi(2)).sqrt()
    }

    /// Whether edge e may be flipped at all: it has two sides, on two different triangles, and
    /// (with `Loops::Refuse`) their third vertices differ.
    fn flippable(&self, e: usize, loops: Loops) -> bool {
        let h = self.edge_he[e];
        let t = self.twin[h];
        if t == NONE || t == self.next[h] || t == self.next[self.next[h]] {
            return false;
        }
        loops == Loops::Allow
            || self.tail[self.next[self.next[h]]] != self.tail[self.next[self.next[t]]]
    }

    /// Flip edge e: triangles (a b c) and (b a d) become (d c a) and (c d b).
    fn flip(&mut self, e: usize, new_length: f64) {
        let h = self.edge_he[e];
        let t = self.twin[h];
        let (h1, t1) = (self.next[h], self.next[t]);
        let (h2, t2) = (self.next[h1], self.next[t1]);
        let (c, d) = (self.tail[h2], self.tail[t2]);
        self.next[h] = h2;
        self.next[h2] = t1;
        self.next[t1] = h;
        self.next[t] = t2;
        self.next[t2] = h1;
        self.next[h1] = t;
        self.tail[h] = d;
        self.tail[t] = c;
        self.length[e] = new_length;
    }

    /// Flip to the intrinsic Delaunay triangulation: a queue of suspect edges (Fisher et al. 2007),
    /// each flipped while its weight is below `-DELAUNAY_EPS`, its four neighbours queued again.
    /// Returns the number of flips.
    pub fn flip_to_delaunay(&mut self, loops: Loops) -> usize {
        let ne = self.length.len();
        let mut queue: VecDeque<usize> = (0..ne).collect();
        let mut in_queue = vec![true; ne];
        let mut flips = 0usize;
        // Delaunay flipping terminates; the cap only guards against floating-point cycling
        let cap = 1000 * ne.max(1);
        while let Some(e) = queue.pop_front() {
            in_queue[e] = false;
            if !self.flippable(e, loops) || self.edge_weight(e) >= -DELAUNAY_EPS {
                continue;
            }
            let l = self.flipped_length(e);
            if !(l.is_finite() && l > 0.0) {
                continue;
            }
            self.flip(e, l);
            flips += 1;
            if flips > cap {
                break;
            }
            let h = self.edge_he[e];
            let (h1, t1) = (self.next[h], self.next[self.twin[h]]);
            for x in [h1, self.next[h1], t1, self.next[t1]] {
                let ex = self.edge[x];
                if !in_queue[ex] {
                    in_queue[ex] = true;
                    queue.push_back(ex);
                }
            }
        }
        flips
    }
}

/// An intrinsic Delaunay triangulation of a mesh: triangles on the original vertex indices (an edge
/// may now join two vertices that share no edge of the input) and, per triangle, the length of the
/// edge opposite each corner.
pub(crate) struct IntrinsicTriangulation {
    pub faces: Vec<[u32; 3]>,
    pub lengths: Vec<[f64; 3]>,
    pub flips: usize,
}

/// The intrinsic Delaunay triangulation of a mesh whose faces are non-degenerate, flipping its
/// interior, manifold, consistently oriented edges; `None` if a face repeats a vertex. An edge with
/// other than two faces, or between faces of opposite orientation, stays as it is: the result is
/// intrinsic Delaunay on the manifold, oriented part (the heat method then takes the tufted
/// Laplacian for its heat step where such an edge keeps a negative weight).
pub(crate) fn intrinsic_delaunay(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
) -> Option<IntrinsicTriangulation> {
    let mut mesh = halfedges_of(positions, faces)?;
    let flips = mesh.flip_to_delaunay(Loops::Refuse);
    let nh = mesh.tail.len();
    let mut seen = vec![false; nh];
    let mut out_faces = Vec::with_capacity(faces.len());
    let mut lengths = Vec::with_capacity(faces.len());
    for h in 0..nh {
        if seen[h] {
            continue;
        }
        let (h1, h2) = (mesh.next[h], mesh.next[mesh.next[h]]);
        seen[h] = true;
        seen[h1] = true;
        seen[h2] = true;
        out_faces.push([
            mesh.tail[h] as u32,
            mesh.tail[h1] as u32,
            mesh.tail[h2] as u32,
        ]);
        // corner 0 (tail of h) is opposite h1, corner 1 opposite h2, corner 2 opposite h
        lengths.push([mesh.len(h1), mesh.len(h2), mesh.len(h)]);
    }
    Some(IntrinsicTriangulation {
        faces: out_faces,
        lengths,
        flips,
    })
}

/// The halfedge mesh of `faces` (halfedge 3f + k runs from corner k to corner k + 1), twinned where
/// an edge has exactly two faces that traverse it in opposite directions; edges are numbered in the
/// order of their sorted vertex pairs, so the result is deterministic.
fn halfedges_of(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> Option<IntrinsicMesh> {
    let nh = 3 * faces.len();
    let mut tail = Vec::with_capacity(nh);
    let mut next = Vec::with_capacity(nh);
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::with_capacity(nh);
    for (f, tri) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            if a == b {
                return None; // a repeated vertex: not a triangle
            }
            by_edge
                .entry((a.min(b), a.max(b)))
                .or_default()
                .push(3 * f + k);
            tail.push(a as usize);
            next.push(3 * f + (k + 1) % 3);
        }
    }
    let (mut twin, mut edge, mut length) = (vec![NONE; nh], vec![NONE; nh], Vec::new());
    let mut keys: Vec<(u32, u32)> = by_edge.keys().copied().collect();
    keys.sort_unstable();
    for key in keys {
        let hs = &by_edge[&key];
        let len = super::norm(super::sub(
            positions[key.0 as usize],
            positions[key.1 as usize],
        ));
        if hs.len() == 2 && tail[hs[0]] != tail[hs[1]] {
            (edge[hs[0]], edge[hs[1]]) = (length.len(), length.len());
            (twin[hs[0]], twin[hs[1]]) = (hs[1], hs[0]);
            length.push(len);
        } else {
            for &h in hs {
                edge[h] = length.len();
                length.push(len);
            }
        }
    }
    let mut edge_he = vec![NONE; length.len()];
    for h in 0..nh {
        if edge_he[edge[h]] == NONE {
            edge_he[edge[h]] = h;
        }
    }
    Some(IntrinsicMesh {
        tail,
        next,
        twin,
        edge,
        length,
        edge_he,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thin_rhombus_gets_its_short_diagonal() {
        // two triangles sharing the long diagonal of a flat rhombus: angles opposite it are obtuse
        let p = [
            [-2.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 0.5, 0.0],
            [0.0, -0.5, 0.0],
        ];
        let f = [[0u32, 1, 2], [1, 0, 3]];
        let it = intrinsic_delaunay(&p, &f).unwrap();
        assert_eq!(it.flips, 1);
        let total: f64 = it.lengths.iter().map(|l| heron(l[0], l[1], l[2])).sum();
        assert!((total - 2.0).abs() < 1e-12, "{total}"); // area 4 x 1 / 2 preserved
        for (tri, l) in it.faces.iter().zip(&it.lengths) {
            // the new edge joins 2 and 3 (length 1); each face has it
            assert!(tri.contains(&2) && tri.contains(&3));
            let mut ls = l.to_vec();
            ls.sort_by(f64::total_cmp);
            assert!((ls[0] - 1.0).abs() < 1e-12, "{ls:?}");
            assert!((ls[1] - 4.25f64.sqrt()).abs() < 1e-12);
        }
    }

    #[test]
    fn non_manifold_and_mis_oriented_edges_are_not_flipped() {
        let p = [
            [-2.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 0.5, 0.0],
            [0.0, -0.5, 0.0],
        ];
        // an edge with three faces
        let f3 = [[0u32, 1, 2], [1, 0, 3], [0, 1, 3]];
        let it3 = intrinsic_delaunay(&p, &f3).unwrap();
        assert_eq!(it3.flips, 0);
        assert_eq!(it3.faces.len(), 3);
        // inconsistent orientation
        let f2 = [[0u32, 1, 2], [0, 1, 3]];
        assert_eq!(intrinsic_delaunay(&p, &f2).unwrap().flips, 0);
        // a repeated vertex is not a triangle
        assert!(intrinsic_delaunay(&p, &[[0u32, 1, 1]]).is_none());
    }

    #[test]
    fn a_flip_that_would_make_a_loop_is_refused_or_allowed() {
        // a pillow: two copies of one obtuse triangle glued along all three edges (a b c) and (b a c):
        // edge a-b has the same third vertex on both sides
        let p = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.15, 0.0]];
        let f = [[0u32, 1, 2], [1, 0, 2]];
        let mut refuse = halfedges_of(&p, &f).unwrap();
        assert!(refuse.edge_weight(0) < -DELAUNAY_EPS); // edge 0 is a-b (sorted vertex pairs)
        assert_eq!(refuse.flip_to_delaunay(Loops::Refuse), 0);
        let mut allow = halfedges_of(&p, &f).unwrap();
        assert!(allow.flip_to_delaunay(Loops::Allow) >= 1);
        let h = allow.edge_he[0];
        assert_eq!((allow.tail[h], allow.tail[allow.twin[h]]), (2, 2)); // now the loop c-c
        let area = |m: &IntrinsicMesh| -> f64 {
            (0..m.tail.len())
                .map(|h| heron(m.len(h), m.len(m.next[h]), m.len(m.next[m.next[h]])) / 3.0)
                .sum()
        };
        assert!((area(&allow) - area(&refuse)).abs() < 1e-12);
    }
}
