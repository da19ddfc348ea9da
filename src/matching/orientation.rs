//! Orientation of a vertex map: does it keep the sides of the surface (a left hand goes to a left
//! hand), or does it mirror them?
//!
//! Everything intrinsic is blind to this. A human body is nearly symmetric, so its left/right swap is
//! as isometric as the true map: heat kernels, geodesic distances and the Laplace-Beltrami basis score
//! both the same, and an unsupervised intrinsic loss cannot prefer one. Extrinsic orientation can: an
//! orientation-preserving map carries a counter-clockwise loop around a source vertex (seen from
//! outside) to a counter-clockwise loop around its image; a map composed with a reflection reverses it.
//! (Ren, Poulenard, Wonka and Ovsjanikov, "Continuous and Orientation-preserving Correspondences via
//! Functional Maps", SIGGRAPH Asia 2018, add the same fact to the functional-map energy; here it only
//! scores finished maps.)
//!
//! [`orientation_score`] estimates, at every source vertex, the sign of the determinant of the map's
//! differential between the two tangent planes by least squares over a ring neighbourhood, and
//! returns the balance of the signs: +1 everywhere orientation-preserving, -1 everywhere mirrored.

use super::MatchingError;
use crate::descriptors::normals::{vertex_normals, NormalWeighting};
use crate::mesh::TriMesh;
use crate::spectral::laplacian::{cross, dot, sub};
use rayon::prelude::*;

/// How a map's orientation was scored.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct OrientationScore {
    /// (preserving - reversing) / (preserving + reversing) over the source vertices with a defined
    /// sign, in [-1, 1]; 0 when none has one.
    pub score: f64,
    /// Source vertices whose local differential keeps / reverses orientation.
    pub preserving: usize,
    pub reversing: usize,
}

/// The sign of the map's differential at every source vertex: +1 where `map_xy` keeps orientation,
/// -1 where it mirrors, 0 where it has no sign.
///
/// At source vertex a with the vertices N of its `rings`-ring neighbourhood, u_j are the offsets
/// p_j - p_a in a right-handed frame (e1, e2, n_X(a)) of the tangent plane and v_j the offsets
/// q_T(j) - q_T(a) in a right-handed frame of the target's tangent plane at T(a). The least-squares
/// differential J = (sum v u^T)(sum u u^T)^-1 has the sign of det(sum v u^T), since sum u u^T is
/// positive definite. Vertices with no normal or a zero determinant (a neighbourhood mapped to one
/// point or one line) have no sign.
///
/// Each mesh's normals are turned outward by the sign of its enclosed volume, so the result does not
/// depend on which winding a file uses. Invariant under rotation, translation and scale of either mesh,
/// and under vertex order.
pub fn local_orientation(
    x: &TriMesh,
    y: &TriMesh,
    map_xy: &[u32],
    rings: usize,
) -> Result<Vec<i8>, MatchingError> {
    let (nx, ny) = (x.n_vertices(), y.n_vertices());
    if nx == 0 {
        return Err(MatchingError::Empty {
            what: "the source mesh",
        });
    }
    if ny == 0 {
        return Err(MatchingError::Empty {
            what: "the target mesh",
        });
    }
    if map_xy.len() != nx {
        return Err(MatchingError::DimensionMismatch {
            what: format!(
                "the map has {} entries for {nx} source vertices",
                map_xy.len()
            ),
        });
    }
    if let Some(&bad) = map_xy.iter().find(|&&t| t as usize >= ny) {
        return Err(MatchingError::IndexOutOfRange {
            what: "map",
            index: bad as usize,
            len: ny,
        });
    }
    if rings == 0 {
        return Err(MatchingError::InvalidParameter {
            what: "orientation rings must be at least 1".into(),
        });
    }
    check_mesh(x, "source")?;
    check_mesh(y, "target")?;
    let normals_x = outward_normals(x);
    let normals_y = outward_normals(y);
    let frames_y: Vec<Option<([f64; 3], [f64; 3])>> =
        normals_y.iter().map(|&n| tangent_frame(n)).collect();
    let adjacency = vertex_adjacency(nx, &x.faces);

    Ok((0..nx)
        .into_par_iter()
        .map_init(
            || (vec![u32::MAX; nx], Vec::<u32>::new()),
            |(stamp, ring), a| {
                let Some((e1, e2)) = tangent_frame(normals_x[a]) else {
                    return 0;
                };
                let b = map_xy[a] as usize;
                let Some((f1, f2)) = frames_y[b] else {
                    return 0;
                };
                ring_neighbourhood(&adjacency, a, rings, stamp, ring);
                let (pa, qb) = (x.positions[a], y.positions[b]);
                let mut m = [[0.0f64; 2]; 2];
                for &j in ring.iter() {
                    let d = sub(x.positions[j as usize], pa);
                    let g = sub(y.positions[map_xy[j as usize] as usize], qb);
                    let u = [dot(d, e1), dot(d, e2)];
                    let v = [dot(g, f1), dot(g, f2)];
                    for r in 0..2 {
                        for c in 0..2 {
                            m[r][c] += v[r] * u[c];
                        }
                    }
                }
                let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
                if det > 0.0 {
                    1
                } else if det < 0.0 {
                    -1
                } else {
                    0
                }
            },
        )
        .collect())
}

/// The balance of [`local_orientation`]'s signs: +1 for a map that keeps orientation everywhere, -1
/// for one that mirrors everywhere.
pub fn orientation_score(
    x: &TriMesh,
    y: &TriMesh,
    map_xy: &[u32],
    rings: usize,
) -> Result<OrientationScore, MatchingError> {
    Ok(score_of_signs(&local_orientation(x, y, map_xy, rings)?))
}

/// [`OrientationScore`] of a sign field.
fn score_of_signs(signs: &[i8]) -> OrientationScore {
    let preserving = signs.iter().filter(|&&s| s > 0).count();
    let reversing = signs.iter().filter(|&&s| s < 0).count();
    let defined = preserving + reversing;
    OrientationScore {
        score: if defined == 0 {
            0.0
        } else {
            (preserving as f64 - reversing as f64) / defined as f64
        },
        preserving,
        reversing,
    }
}

fn check_mesh(m: &TriMesh, what: &str) -> Result<(), MatchingError> {
    let n = m.n_vertices();
    if let Some(f) = m.faces.iter().find(|f| f.iter().any(|&i| i as usize >= n)) {
        return Err(MatchingError::InvalidParameter {
            what: format!("a face of the {what} mesh indexes a missing vertex ({f:?})"),
        });
    }
    if m.positions.iter().flatten().any(|c| !c.is_finite()) {
        return Err(MatchingError::InvalidParameter {
            what: format!("the {what} mesh has a non-finite position"),
        });
    }
    Ok(())
}

/// Area-weighted vertex normals, negated when the faces enclose a negative volume (inward winding).
/// For an open mesh the volume is the signed volume of the cone from the centroid, which has the
/// same meaning for a scan with holes.
fn outward_normals(m: &TriMesh) -> Vec<[f64; 3]> {
    let normals = vertex_normals(&m.positions, &m.faces, NormalWeighting::Area);
    if m.signed_volume6() < 0.0 {
        normals.into_iter().map(|v| v.map(|c| -c)).collect()
    } else {
        normals
    }
}

/// A right-handed orthonormal frame (e1, e2) of the plane orthogonal to the unit normal n
/// (e1 x e2 = n); `None` for a zero normal.
fn tangent_frame(n: [f64; 3]) -> Option<([f64; 3], [f64; 3])> {
    if dot(n, n) < 0.25 {
        return None;
    }
    // the coordinate axis least aligned with n
    let axis = (0..3)
        .min_by(|&i, &j| n[i].abs().total_cmp(&n[j].abs()))
        .unwrap_or(0);
    let mut h = [0.0; 3];
    h[axis] = 1.0;
    let t = sub(h, n.map(|c| c * dot(h, n)));
    let len = dot(t, t).sqrt();
    if len == 0.0 {
        return None;
    }
    let e1 = t.map(|c| c / len);
    Some((e1, cross(n, e1)))
}

fn vertex_adjacency(n: usize, faces: &[[u32; 3]]) -> Vec<Vec<u32>> {
    let mut adj = vec![Vec::new(); n];
    for f in faces {
        for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
            if a != b {
                adj[a as usize].push(b);
                adj[b as usize].push(a);
            }
        }
    }
    for list in adj.iter_mut() {
        list.sort_unstable();
        list.dedup();
    }
    adj
}

/// The vertices within `rings` edges of `a`, `a` itself excluded, into `ring`. `stamp` (one entry per
/// vertex) marks visited vertices with `a`'s index, so it needs no clearing between calls.
fn ring_neighbourhood(
    adjacency: &[Vec<u32>],
    a: usize,
    rings: usize,
    stamp: &mut [u32],
    ring: &mut Vec<u32>,
) {
    ring.clear();
    stamp[a] = a as u32;
    let mut start = 0;
    let mut frontier_end;
    ring.extend(adjacency[a].iter().copied());
    for &j in &adjacency[a] {
        stamp[j as usize] = a as u32;
    }
    for _ in 1..rings {
        frontier_end = ring.len();
        for i in start..frontier_end {
            let v = ring[i] as usize;
            for &w in &adjacency[v] {
                if stamp[w as usize] != a as u32 {
                    stamp[w as usize] = a as u32;
                    ring.push(w);
                }
            }
        }
        start = frontier_end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate::{icosphere, rigid, scaled};

    fn reflected(m: &TriMesh) -> TriMesh {
        TriMesh::new(
            m.positions.iter().map(|p| [-p[0], p[1], p[2]]).collect(),
            m.faces.iter().map(|f| [f[0], f[2], f[1]]).collect(),
        )
    }

    #[test]
    fn identity_preserves_and_reflection_reverses() {
        let m = icosphere(3);
        let id: Vec<u32> = (0..m.n_vertices() as u32).collect();
        let s = orientation_score(&m, &m, &id, 2).unwrap();
        assert_eq!(s.score, 1.0);
        assert_eq!(s.preserving, m.n_vertices());
        // vertex i -> its mirror image: orientation-reversing everywhere
        let r = orientation_score(&m, &reflected(&m), &id, 2).unwrap();
        assert_eq!(r.score, -1.0);
        // under a rigid motion and a scale the identity still preserves orientation
        let moved = scaled(&rigid(&m, [0.3, 1.1, -0.7], [2.0, 0.0, 1.0]), 3.5);
        assert_eq!(orientation_score(&m, &moved, &id, 1).unwrap().score, 1.0);
    }

    #[test]
    fn a_partly_swapped_map_scores_in_between() {
        // the icosphere is symmetric under x -> -x: swap the x < 0 half through that symmetry
        let m = icosphere(3);
        let p = &m.positions;
        let mirror: Vec<u32> = p
            .iter()
            .map(|q| {
                let target = [-q[0], q[1], q[2]];
                (0..p.len())
                    .min_by(|&i, &j| {
                        let d = |k: usize| sub(p[k], target).iter().map(|c| c * c).sum::<f64>();
                        d(i).total_cmp(&d(j))
                    })
                    .unwrap() as u32
            })
            .collect();
        let full: Vec<u32> = mirror.clone();
        assert_eq!(orientation_score(&m, &m, &full, 2).unwrap().score, -1.0);
        let half: Vec<u32> = (0..p.len())
            .map(|i| if p[i][0] < 0.0 { mirror[i] } else { i as u32 })
            .collect();
        let s = orientation_score(&m, &m, &half, 2).unwrap();
        assert!(s.score.abs() < 0.2, "half swapped: {s:?}");
        let quarter: Vec<u32> = (0..p.len())
            .map(|i| if p[i][0] < -0.5 { mirror[i] } else { i as u32 })
            .collect();
        let q = orientation_score(&m, &m, &quarter, 2).unwrap();
        assert!(
            q.score > s.score + 0.2 && q.score < 0.9,
            "a quarter swapped: {q:?}"
        );
    }

    #[test]
    fn winding_does_not_matter() {
        let m = icosphere(3);
        let inward = TriMesh::new(
            m.positions.clone(),
            m.faces.iter().map(|f| [f[0], f[2], f[1]]).collect(),
        );
        let id: Vec<u32> = (0..m.n_vertices() as u32).collect();
        assert_eq!(orientation_score(&m, &inward, &id, 2).unwrap().score, 1.0);
    }

    #[test]
    fn a_constant_map_has_no_sign_and_bad_input_is_an_error() {
        let m = icosphere(2);
        let zero = vec![0u32; m.n_vertices()];
        let s = orientation_score(&m, &m, &zero, 2).unwrap();
        assert_eq!((s.score, s.preserving, s.reversing), (0.0, 0, 0));
        assert!(orientation_score(&m, &m, &zero[1..], 2).is_err());
        let mut far = zero.clone();
        far[3] = m.n_vertices() as u32;
        assert!(orientation_score(&m, &m, &far, 2).is_err());
        assert!(orientation_score(&m, &m, &zero, 0).is_err());
    }
}
