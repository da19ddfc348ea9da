//! The "robust" Laplacian of Sharp and Crane ("A Laplacian for Nonmanifold Triangle Meshes",
//! SGP 2020): the cotangent Laplacian of the intrinsic Delaunay triangulation of the mesh's tufted
//! cover, with mollified edge lengths. It has non-negative edge weights (a maximum principle) and is
//! defined for non-manifold, non-orientable and badly shaped meshes, where the plain cotangent
//! Laplacian has negative weights or fails.
//!
//! Steps (paper section 4; conventions of the reference implementation, geometry-central's
//! `buildTuftedLaplacian`, which robust_laplacian 1.1 calls, so that eigenvalues agree):
//! 1. edge lengths of the input, mollified (paper section 4.5): every length grows by the same
//!    amount so that every triangle inequality holds with a margin eps = factor x mean edge length;
//! 2. tufted cover (section 4.2): every face is doubled (both orientations); around each edge the
//!    copies are glued pairwise in the angular order of the faces about the edge, so that every edge of
//!    the cover has exactly two faces and the cover is an oriented closed surface (a boundary edge
//!    becomes a "tuft" between the two copies of its face);
//! 3. intrinsic Delaunay triangulation of the cover by edge flips on lengths (section 4.3), flipping
//!    an edge while its cotangent weight (cot a + cot b)/2 < -1e-6 (the reference's threshold);
//! 4. cotangent stiffness and barycentric lumped mass of the cover, both halved: the cover counts
//!    every face twice.

use super::laplacian::{assemble_from_edge_weights, MIN_SIN};
use super::{validate_mesh, SpectralError};
use crate::geometry::{dot, heron, norm, sub, DELAUNAY_EPS};
use faer::sparse::SparseColMat;
use std::collections::{HashMap, VecDeque};

/// Oriented halfedge mesh of the tufted cover, lengths only (an intrinsic triangulation).
struct Cover {
    tail: Vec<usize>,
    next: Vec<usize>,
    twin: Vec<usize>,
    edge: Vec<usize>,
    face: Vec<usize>,
    length: Vec<f64>,    // per edge
    edge_he: Vec<usize>, // one halfedge per edge
}

impl Cover {
    fn len(&self, h: usize) -> f64 {
        self.length[self.edge[h]]
    }

    /// Half the cotangent of the corner opposite halfedge h, from lengths:
    /// cot = (l_jk^2 + l_ki^2 - l_ij^2) / (4 area); the area is clamped from below at
    /// MIN_SIN l_jk l_ki / 2 (the corner's sine at least MIN_SIN), as in the extrinsic cotangent.
    fn half_cot(&self, h: usize) -> f64 {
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

    /// Cotangent weight (cot a + cot b)/2 of edge e.
    fn edge_weight(&self, e: usize) -> f64 {
        let h = self.edge_he[e];
        self.half_cot(h) + self.half_cot(self.twin[h])
    }

    /// Length of the other diagonal of the quadrilateral made by the two triangles of edge e,
    /// from a planar layout of the two triangles.
    fn flipped_length(&self, e: usize) -> f64 {
        let h = self.edge_he[e];
        let t = self.twin[h];
        let (h1, t1) = (self.next[h], self.next[t]);
        let (h2, t2) = (self.next[h1], self.next[t1]);
        let lab = self.len(h);
        // a = (0, 0), b = (lab, 0); c above (triangle a b c), d below (triangle b a d)
        let (lbc, lca) = (self.len(h1), self.len(h2));
        let (lad, ldb) = (self.len(t1), self.len(t2));
        let xc = (lab * lab + lca * lca - lbc * lbc) / (2.0 * lab);
        let yc = (lca * lca - xc * xc).max(0.0).sqrt();
        let xd = (lab * lab + lad * lad - ldb * ldb) / (2.0 * lab);
        let yd = -(lad * lad - xd * xd).max(0.0).sqrt();
        ((xc - xd).powi(2) + (yc - yd).powi(2)).sqrt()
    }

    /// Flip edge e: triangles (a b c) and (b a d) become (d c a) and (c d b).
    fn flip(&mut self, e: usize, new_length: f64) {
        let h = self.edge_he[e];
        let t = self.twin[h];
        let (h1, t1) = (self.next[h], self.next[t]);
        let (h2, t2) = (self.next[h1], self.next[t1]);
        let (fa, fb) = (self.face[h], self.face[t]);
        let c = self.tail[h2];
        let d = self.tail[t2];
        self.next[h] = h2;
        self.next[h2] = t1;
        self.next[t1] = h;
        self.next[t] = t2;
        self.next[t2] = h1;
        self.next[h1] = t;
        self.face[t1] = fa;
        self.face[h1] = fb;
        self.tail[h] = d;
        self.tail[t] = c;
        self.length[e] = new_length;
    }

    /// Flip to the intrinsic Delaunay triangulation (queue of suspect edges, as in Fisher et al. 2007
    /// and the reference). Returns the number of flips.
    fn flip_to_delaunay(&mut self) -> usize {
        let ne = self.length.len();
        let mut queue: VecDeque<usize> = (0..ne).collect();
        let mut in_queue = vec![true; ne];
        let mut flips = 0usize;
        // Delaunay flipping terminates; the cap only guards against floating-point cycling
        let cap = 1000 * ne.max(1);
        while let Some(e) = queue.pop_front() {
            in_queue[e] = false;
            let h = self.edge_he[e];
            let t = self.twin[h];
            if self.face[h] == self.face[t] || self.edge_weight(e) >= -DELAUNAY_EPS {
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
            let (h1, t1) = (self.next[h], self.next[t]);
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

/// Mollified edge lengths (Sharp & Crane 2020, section 4.5): all lengths grow by
/// delta = max(0, max over corners (l_c - l_a - l_b + eps)), eps = factor x mean edge length, so that
/// every triangle satisfies its triangle inequalities with margin eps.
fn mollify(lengths: &mut [f64], faces_edges: &[[usize; 3]], factor: f64) {
    let mean = lengths.iter().sum::<f64>() / lengths.len() as f64;
    let eps = factor * mean;
    let mut delta = 0.0f64;
    for fe in faces_edges {
        for c in 0..3 {
            let (la, lb, lc) = (
                lengths[fe[c]],
                lengths[fe[(c + 1) % 3]],
                lengths[fe[(c + 2) % 3]],
            );
            delta = delta.max(lc - la - lb + eps);
        }
    }
    for l in lengths.iter_mut() {
        *l += delta;
    }
}

/// Build the tufted cover (Sharp & Crane 2020, section 4.2) with the original edge lengths.
/// Front face f has halfedges 3f+i (v_i -> v_{i+1}); its back copy F+f has the reverse orientation,
/// and the back halfedge on the same edge as front halfedge 3f+i is 3(F+f)+(2-i).
fn tufted_cover(positions: &[[f64; 3]], faces: &[[u32; 3]], mollify_factor: f64) -> Cover {
    let nf = faces.len();
    // original edges and their front halfedges
    let mut edge_id: HashMap<(u32, u32), usize> = HashMap::with_capacity(3 * nf / 2 + 8);
    let mut edge_halfedges: Vec<Vec<usize>> = Vec::new();
    let mut faces_edges = vec![[0usize; 3]; nf];
    let mut orig_len: Vec<f64> = Vec::new();
    for (f, tri) in faces.iter().enumerate() {
        for i in 0..3 {
            let (a, b) = (tri[i], tri[(i + 1) % 3]);
            let key = (a.min(b), a.max(b));
            let id = *edge_id.entry(key).or_insert_with(|| {
                edge_halfedges.push(Vec::new());
                orig_len.push(norm(sub(positions[a as usize], positions[b as usize])));
                orig_len.len() - 1
            });
            edge_halfedges[id].push(3 * f + i);
            faces_edges[f][i] = id;
        }
    }
    if mollify_factor > 0.0 {
        mollify(&mut orig_len, &faces_edges, mollify_factor);
    }
    let nh = 6 * nf;
    let mut tail = vec![0usize; nh];
    let mut next = vec![0usize; nh];
    let face: Vec<usize> = (0..nh).map(|h| h / 3).collect();
    for (f, tri) in faces.iter().enumerate() {
        let back = [tri[0], tri[2], tri[1]];
        for i in 0..3 {
            tail[3 * f + i] = tri[i] as usize;
            tail[3 * (nf + f) + i] = back[i] as usize;
            next[3 * f + i] = 3 * f + (i + 1) % 3;
            next[3 * (nf + f) + i] = 3 * (nf + f) + (i + 1) % 3;
        }
    }
    let other = |h: usize| -> usize {
        let (f, i) = (h / 3, h % 3);
        if f < nf {
            3 * (nf + f) + (2 - i)
        } else {
            3 * (f - nf) + (2 - i)
        }
    };
    let mut twin = vec![usize::MAX; nh];
    let mut edge = vec![usize::MAX; nh];
    let mut length = Vec::with_capacity(3 * nf);
    let mut edge_he = Vec::with_capacity(3 * nf);
    for (id, hes) in edge_halfedges.iter().enumerate() {
        let mut hes = hes.clone();
        let t0 = tail[hes[0]];
        let h0 = next[hes[0]];
        let (p_tail, p_tip) = (positions[t0], positions[tail[h0]]);
        // angular order of the faces about the edge (any consistent cyclic order gives the same cover)
        if hes.len() > 2 {
            let e = sub(p_tip, p_tail);
            let (u, v) = perpendicular_basis(e);
            let angle = |h: usize| {
                let opp = positions[tail[next[next[h]]]];
                let out = sub(opp, p_tail);
                dot(v, out).atan2(dot(u, out))
            };
            hes.sort_by(|&a, &b| angle(b).total_cmp(&angle(a)));
        }
        let forward = |h: usize| tail[h] == t0;
        let m = hes.len();
        let mut curr = hes[0];
        if forward(curr) {
            curr = other(curr);
        }
        for i in 0..m {
            let mut nxt = hes[(i + 1) % m];
            if forward(curr) == forward(nxt) {
                nxt = other(nxt);
            }
            let e_new = length.len();
            length.push(orig_len[id]);
            edge_he.push(curr);
            twin[curr] = nxt;
            twin[nxt] = curr;
            edge[curr] = e_new;
            edge[nxt] = e_new;
            curr = other(nxt);
        }
    }
    Cover {
        tail,
        next,
        twin,
        edge,
        face,
        length,
        edge_he,
    }
}

/// Two unit vectors orthogonal to e and to each other.
fn perpendicular_basis(e: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let n = norm(e).max(f64::MIN_POSITIVE);
    let e = [e[0] / n, e[1] / n, e[2] / n];
    let a = if e[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let d = dot(a, e);
    let u = sub(a, [d * e[0], d * e[1], d * e[2]]);
    let un = norm(u);
    let u = [u[0] / un, u[1] / un, u[2] / un];
    let v = crate::geometry::cross(e, u);
    (u, v)
}

/// The robust Laplacian (Sharp & Crane 2020): stiffness W (n x n, positive semi-definite, with
/// non-negative edge weights, W 1 = 0) and lumped mass (length n) on the original vertices.
/// `mollify_factor` is relative to the mean edge length (the reference default is 1e-5; 0 disables
/// mollification). Vertices in no face get zero mass and no stiffness.
pub fn robust_laplacian(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    mollify_factor: f64,
) -> Result<(SparseColMat<usize, f64>, Vec<f64>), SpectralError> {
    validate_mesh(positions, faces)?;
    if !(mollify_factor >= 0.0 && mollify_factor.is_finite()) {
        return Err(SpectralError::InvalidOption(format!(
            "mollify_factor must be >= 0, got {mollify_factor}"
        )));
    }
    let mut cover = tufted_cover(positions, faces, mollify_factor);
    cover.flip_to_delaunay();
    let n = positions.len();
    let ne = cover.length.len();
    let stiffness = assemble_from_edge_weights(
        n,
        (0..ne).map(|e| {
            let h = cover.edge_he[e];
            (
                cover.tail[h],
                cover.tail[cover.twin[h]],
                0.5 * cover.edge_weight(e),
            )
        }),
    )?;
    let mut mass = vec![0.0; n];
    // every corner of every cover face (the tail of each halfedge) gets area/3, halved for the cover
    for h in 0..cover.tail.len() {
        let h1 = cover.next[h];
        let h2 = cover.next[h1];
        let area = heron(cover.len(h), cover.len(h1), cover.len(h2));
        mass[cover.tail[h]] += 0.5 * area / 3.0;
    }
    Ok((stiffness, mass))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate::icosphere;
    use crate::spectral::{cotan_stiffness, lumped_mass, MassKind};

    fn dense_diff(a: &SparseColMat<usize, f64>, b: &SparseColMat<usize, f64>) -> f64 {
        let (a, b) = (a.to_dense(), b.to_dense());
        let mut m = 0.0f64;
        for i in 0..a.nrows() {
            for j in 0..a.ncols() {
                m = m.max((a[(i, j)] - b[(i, j)]).abs());
            }
        }
        m
    }

    #[test]
    fn delaunay_closed_mesh_gives_the_cotan_laplacian() {
        // the icosphere is (extrinsically) Delaunay: no flips, so W and M are cotan + barycentric
        let m = icosphere(2);
        let (w, mass) = robust_laplacian(&m.positions, &m.faces, 0.0).unwrap();
        let wc = cotan_stiffness(&m.positions, &m.faces).unwrap();
        let mc = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
        assert!(dense_diff(&w, &wc) < 1e-12);
        assert!(mass.iter().zip(&mc).all(|(a, b)| (a - b).abs() < 1e-14));
    }

    #[test]
    fn obtuse_boundary_triangle_is_flipped_to_nonnegative_weights() {
        // one very obtuse triangle: its cotan Laplacian has a negative weight (edge 0-1 opposite 160
        // degrees); the robust Laplacian's off-diagonal entries are all <= 0 (weights >= 0)
        let pos = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.15, 0.0]];
        let faces = [[0u32, 1, 2]];
        let wc = cotan_stiffness(&pos, &faces).unwrap().to_dense();
        assert!(wc[(0, 1)] > 0.0);
        let (w, mass) = robust_laplacian(&pos, &faces, 1e-5).unwrap();
        let w = w.to_dense();
        for i in 0..3 {
            for j in 0..3 {
                if i != j {
                    assert!(w[(i, j)] <= 1e-12, "entry ({i},{j}) = {}", w[(i, j)]);
                }
            }
            assert!((0..3).map(|j| w[(i, j)]).sum::<f64>().abs() < 1e-12);
        }
        let total: f64 = mass.iter().sum();
        assert!((total - 0.15).abs() < 1e-6, "area {total}");
    }

    #[test]
    fn nonmanifold_edge_is_handled() {
        // three triangles sharing edge 0-1 (a "book" with three pages)
        let pos = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 1.0, 0.0],
            [0.5, -0.5, 0.8],
            [0.5, -0.5, -0.8],
        ];
        let faces = [[0u32, 1, 2], [1, 0, 3], [0, 1, 4]];
        let (w, mass) = robust_laplacian(&pos, &faces, 1e-5).unwrap();
        let w = w.to_dense();
        for i in 0..5 {
            assert!((0..5).map(|j| w[(i, j)]).sum::<f64>().abs() < 1e-12);
            assert!(w[(i, i)] > 0.0 && mass[i] > 0.0);
        }
        // symmetric
        for i in 0..5 {
            for j in 0..5 {
                assert!((w[(i, j)] - w[(j, i)]).abs() < 1e-14);
            }
        }
    }
}
