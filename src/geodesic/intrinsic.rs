//! Intrinsic Delaunay triangulation of a manifold, consistently oriented triangle mesh by edge flips
//! on edge lengths (Bobenko & Springborn 2007; Sharp, Soliman, Crane, "Navigating intrinsic
//! triangulations", 2019, section 3): the vertices and the surface's metric are those of the input,
//! but every interior edge ends up with a non-negative cotangent weight (cot a + cot b >= 0), so the
//! cotangent Laplacian of the result has a maximum principle. Edges that are not flippable stay:
//! boundary edges, non-manifold edges (more than two faces) and edges between faces of opposite
//! orientation; where such an edge keeps a negative weight the caller uses the tufted-cover
//! Laplacian of `spectral::robust_laplacian` for the heat step.

use crate::geometry::{heron, DELAUNAY_EPS};
use std::collections::{HashMap, VecDeque};

const NONE: usize = usize::MAX;

/// The result: triangles on the original vertex indices (an edge may now join two vertices that
/// share no edge of the input) and, per triangle, the length of the edge opposite each corner.
pub(crate) struct IntrinsicTriangulation {
    pub faces: Vec<[u32; 3]>,
    pub lengths: Vec<[f64; 3]>,
    pub flips: usize,
}

struct Halfedges {
    tail: Vec<usize>,
    next: Vec<usize>,
    twin: Vec<usize>,
    edge: Vec<usize>,
    length: Vec<f64>, // per edge
}

impl Halfedges {
    fn len(&self, h: usize) -> f64 {
        self.length[self.edge[h]]
    }

    /// Cotangent of the corner opposite halfedge h in its triangle, from lengths:
    /// cot = (l1^2 + l2^2 - l0^2) / (4 area).
    fn cot_opposite(&self, h: usize) -> f64 {
        let h1 = self.next[h];
        let h2 = self.next[h1];
        let (l0, l1, l2) = (self.len(h), self.len(h1), self.len(h2));
        let area = heron(l0, l1, l2).max(0.5 * 1e-10 * l1 * l2);
        (l1 * l1 + l2 * l2 - l0 * l0) / (4.0 * area)
    }

    fn is_delaunay(&self, h: usize) -> bool {
        let t = self.twin[h];
        t == NONE || 0.5 * (self.cot_opposite(h) + self.cot_opposite(t)) >= -DELAUNAY_EPS
    }

    /// Flip the interior edge of halfedge h (a -> b in triangle (a, b, c), its twin b -> a in
    /// (b, a, d)) to the edge c - d, with the length of the diagonal of the two triangles laid out
    /// flat: triangles (a, d, c) and (b, c, d).
    fn flip(&mut self, h: usize) {
        let t = self.twin[h];
        let (h1, t1) = (self.next[h], self.next[t]);
        let (h2, t2) = (self.next[h1], self.next[t1]);
        let (a, b) = (self.tail[h], self.tail[t]);
        let (c, d) = (self.tail[h2], self.tail[t2]);
        debug_assert!(self.tail[h1] == b && self.tail[t1] == a && a != b);
        let l_ab = self.len(h);
        let place = |l_a: f64, l_b: f64| -> (f64, f64) {
            let x = (l_ab * l_ab + l_a * l_a - l_b * l_b) / (2.0 * l_ab);
            (x, (l_a * l_a - x * x).max(0.0).sqrt())
        };
        let (cx, cy) = place(self.len(h2), self.len(h1));
        let (dx, dy) = place(self.len(t1), self.len(t2));
        let new_len = ((cx - dx).powi(2) + (cy + dy).powi(2)).sqrt();
        self.length[self.edge[h]] = new_len;
        self.tail[h] = d;
        self.tail[t] = c;
        self.next[h] = h2;
        self.next[h2] = t1;
        self.next[t1] = h;
        self.next[t] = t2;
        self.next[t2] = h1;
        self.next[h1] = t;
        let _ = (a, b);
    }
}

/// The intrinsic Delaunay triangulation of a mesh whose faces are non-degenerate (flipping the
/// interior, manifold, consistently oriented edges); `None` if a face repeats a vertex.
pub(crate) fn intrinsic_delaunay(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
) -> Option<IntrinsicTriangulation> {
    let nh = 3 * faces.len();
    let mut he = Halfedges {
        tail: Vec::with_capacity(nh),
        next: Vec::with_capacity(nh),
        twin: vec![NONE; nh],
        edge: vec![NONE; nh],
        length: Vec::new(),
    };
    // halfedges by undirected edge; an edge is interior (twinned, flippable) only if it has
    // exactly two faces that traverse it in opposite directions. A non-manifold edge, or one
    // between faces of inconsistent orientation, stays as it is (each of its halfedges alone):
    // the triangulation is then intrinsic Delaunay on the manifold, oriented part.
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
            he.tail.push(a as usize);
            he.next.push(3 * f + (k + 1) % 3);
        }
    }
    let mut keys: Vec<(u32, u32)> = by_edge.keys().copied().collect();
    keys.sort_unstable(); // deterministic edge numbering
    for key in keys {
        let hs = &by_edge[&key];
        let (p, q) = (positions[key.0 as usize], positions[key.1 as usize]);
        let len = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        let opposite = hs.len() == 2 && he.tail[hs[0]] != he.tail[hs[1]];
        if opposite {
            let e = he.length.len();
            he.length.push(len);
            he.edge[hs[0]] = e;
            he.edge[hs[1]] = e;
            he.twin[hs[0]] = hs[1];
            he.twin[hs[1]] = hs[0];
        } else {
            for &h in hs {
                he.edge[h] = he.length.len();
                he.length.push(len);
            }
        }
    }
    // flip non-Delaunay edges until none is left (terminates: Bobenko & Springborn 2007)
    let ne = he.length.len();
    let mut edge_he = vec![NONE; ne];
    for h in 0..nh {
        if edge_he[he.edge[h]] == NONE {
            edge_he[he.edge[h]] = h;
        }
    }
    let mut queued = vec![true; ne];
    let mut queue: VecDeque<usize> = (0..ne).collect();
    let mut flips = 0;
    let limit = 100 * ne + 1000; // a guard against round-off cycling; never reached in practice
    while let Some(e) = queue.pop_front() {
        queued[e] = false;
        let h = edge_he[e];
        if he.is_delaunay(h) || flips >= limit {
            continue;
        }
        // two faces (a, b, c), (b, a, c) glued along two edges: the flip would make a loop
        if he.tail[he.next[he.next[h]]] == he.tail[he.next[he.next[he.twin[h]]]] {
            continue;
        }
        he.flip(h);
        flips += 1;
        let t = he.twin[h];
        for x in [
            he.next[h],
            he.next[he.next[h]],
            he.next[t],
            he.next[he.next[t]],
        ] {
            let ex = he.edge[x];
            if !queued[ex] {
                queued[ex] = true;
                queue.push_back(ex);
            }
        }
    }
    let mut seen = vec![false; nh];
    let mut out_faces = Vec::with_capacity(faces.len());
    let mut lengths = Vec::with_capacity(faces.len());
    for h in 0..nh {
        if seen[h] {
            continue;
        }
        let (h1, h2) = (he.next[h], he.next[he.next[h]]);
        seen[h] = true;
        seen[h1] = true;
        seen[h2] = true;
        out_faces.push([he.tail[h] as u32, he.tail[h1] as u32, he.tail[h2] as u32]);
        // corner 0 (tail of h) is opposite h1, corner 1 opposite h2, corner 2 opposite h
        lengths.push([he.len(h1), he.len(h2), he.len(h)]);
    }
    Some(IntrinsicTriangulation {
        faces: out_faces,
        lengths,
        flips,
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
        // an edge with three faces is kept (not flippable)
        let f3 = [[0u32, 1, 2], [1, 0, 3], [0, 1, 3]];
        let it3 = intrinsic_delaunay(&p, &f3).unwrap();
        assert_eq!(it3.flips, 0);
        assert_eq!(it3.faces.len(), 3);
        // inconsistent orientation: not flippable either
        let f2 = [[0u32, 1, 2], [0, 1, 3]];
        assert_eq!(intrinsic_delaunay(&p, &f2).unwrap().flips, 0);
    }
}
