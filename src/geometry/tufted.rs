//! The tufted cover of a triangle mesh (Sharp & Crane, "A Laplacian for Nonmanifold Triangle
//! Meshes", SGP 2020, section 4.2) as an intrinsic triangulation: every face doubled (both
//! orientations) and, around each edge, the copies glued pairwise in the angular order of the faces
//! about the edge, so that every edge of the cover has exactly two sides and the cover is an oriented
//! closed surface (a boundary edge becomes a "tuft" between the two copies of its face). Edge lengths
//! may be mollified first (section 4.5) so that every triangle inequality holds with a margin.

use super::intrinsic::IntrinsicMesh;
use super::{cross, dot, norm, sub};
use std::collections::HashMap;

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
pub(crate) fn tufted_cover(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    mollify_factor: f64,
) -> IntrinsicMesh {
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
    IntrinsicMesh {
        tail,
        next,
        twin,
        edge,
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
    let v = cross(e, u);
    (u, v)
}
