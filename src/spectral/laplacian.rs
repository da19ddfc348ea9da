//! The cotangent Laplace-Beltrami operator: stiffness W (positive semi-definite) and lumped masses M,
//! so that the discrete eigenproblem is W phi = lambda M phi (METHOD.md section 2).

use super::{validate_mesh, MassKind, SpectralError};
pub(crate) use crate::geometry::{cross, dot, norm, sub, MIN_SIN};
use faer::sparse::{SparseColMat, Triplet};

/// Cotangent of the angle between edge vectors `e1` and `e2` leaving the same corner:
/// cot = (e1 . e2) / |e1 x e2|, with the denominator clamped from below at MIN_SIN |e1| |e2|
/// (guard for near-degenerate triangles, METHOD.md section 2).
#[inline]
pub(crate) fn corner_cotangent(e1: [f64; 3], e2: [f64; 3]) -> f64 {
    let c = norm(cross(e1, e2));
    let floor = MIN_SIN * norm(e1) * norm(e2);
    let den = c.max(floor);
    if den > 0.0 {
        dot(e1, e2) / den
    } else {
        0.0 // a corner with a zero-length edge carries no weight
    }
}

/// Assemble a symmetric Laplacian from edge weights: for each (i, j, w) add w to (i,i) and (j,j), and
/// -w to (i,j) and (j,i). Duplicate entries are summed by faer's triplet constructor, so every row
/// sums to zero by construction (W 1 = 0).
pub(crate) fn assemble_from_edge_weights(
    n: usize,
    weights: impl Iterator<Item = (usize, usize, f64)>,
) -> Result<SparseColMat<usize, f64>, SpectralError> {
    let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::new();
    for (i, j, w) in weights {
        triplets.push(Triplet::new(i, i, w));
        triplets.push(Triplet::new(j, j, w));
        triplets.push(Triplet::new(i, j, -w));
        triplets.push(Triplet::new(j, i, -w));
    }
    SparseColMat::try_new_from_triplets(n, n, &triplets)
        .map_err(|e| SpectralError::Factorisation(format!("sparse assembly: {e:?}")))
}

/// Cotangent stiffness matrix (Pinkall & Polthier 1993; MacNeal 1949):
/// W_ij = -(cot a_ij + cot b_ij) / 2 for an edge ij with opposite angles a_ij, b_ij, and
/// W_ii = -sum_j W_ij. W is positive semi-definite with W 1 = 0. A boundary edge has one opposite
/// angle only, which is the natural (Neumann) boundary condition; a non-manifold edge sums the
/// angles of all its triangles. Assembled per triangle corner: the corner at k contributes
/// cot(k)/2 to the edge (i, j) opposite it.
pub fn cotan_stiffness(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
) -> Result<SparseColMat<usize, f64>, SpectralError> {
    validate_mesh(positions, faces)?;
    let weights = faces.iter().flat_map(|f| {
        let idx = [f[0] as usize, f[1] as usize, f[2] as usize];
        (0..3).map(move |c| {
            let k = idx[c];
            let i = idx[(c + 1) % 3];
            let j = idx[(c + 2) % 3];
            let cot = corner_cotangent(
                sub(positions[i], positions[k]),
                sub(positions[j], positions[k]),
            );
            (i, j, 0.5 * cot)
        })
    });
    assemble_from_edge_weights(positions.len(), weights)
}

/// Area of the triangle (a, b, c): |(b - a) x (c - a)| / 2.
#[inline]
pub(crate) fn triangle_area(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    0.5 * norm(cross(sub(b, a), sub(c, a)))
}

/// Lumped (diagonal) mass matrix, one entry per vertex.
///
/// - `Barycentric`: M_ii = sum over incident triangles of area/3.
/// - `Voronoi`: the mixed Voronoi area of Meyer, Desbrun, Schroeder and Barr (2003, "Discrete
///   differential-geometry operators for triangulated 2-manifolds", fig. 4): in a non-obtuse triangle
///   vertex i gets its Voronoi area (|e_ij|^2 cot(k) + |e_ik|^2 cot(j)) / 8; in an obtuse triangle the
///   obtuse vertex gets area/2 and the other two area/4 each (the circumcentre lies outside).
///
/// Both sum to the total surface area. Vertices in no triangle get zero mass.
pub fn lumped_mass(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    kind: MassKind,
) -> Result<Vec<f64>, SpectralError> {
    validate_mesh(positions, faces)?;
    let mut m = vec![0.0; positions.len()];
    for f in faces {
        let idx = [f[0] as usize, f[1] as usize, f[2] as usize];
        let p = [positions[idx[0]], positions[idx[1]], positions[idx[2]]];
        let area = triangle_area(p[0], p[1], p[2]);
        match kind {
            MassKind::Barycentric => {
                for &i in &idx {
                    m[i] += area / 3.0;
                }
            }
            MassKind::Voronoi => {
                for (c, part) in mixed_voronoi_parts(p, area).into_iter().enumerate() {
                    m[idx[c]] += part;
                }
            }
        }
    }
    Ok(m)
}

/// The three mixed-Voronoi shares of one triangle (Meyer et al. 2003), summing to `area`.
fn mixed_voronoi_parts(p: [[f64; 3]; 3], area: f64) -> [f64; 3] {
    // squared length of the edge opposite each corner
    let l2 = [0, 1, 2].map(|c| {
        let e = sub(p[(c + 2) % 3], p[(c + 1) % 3]);
        dot(e, e)
    });
    // obtuse corner: the squared opposite edge exceeds the sum of the other two (law of cosines)
    for c in 0..3 {
        if l2[c] > l2[(c + 1) % 3] + l2[(c + 2) % 3] {
            let mut out = [0.25 * area; 3];
            out[c] = 0.5 * area;
            return out;
        }
    }
    let cot =
        [0, 1, 2].map(|c| corner_cotangent(sub(p[(c + 1) % 3], p[c]), sub(p[(c + 2) % 3], p[c])));
    // vertex c: edges to c+1 (opposite corner c+2) and to c+2 (opposite corner c+1)
    [0, 1, 2].map(|c| {
        let (a, b) = ((c + 1) % 3, (c + 2) % 3);
        (l2[b] * cot[b] + l2[a] * cot[a]) / 8.0
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn single_right_triangle_weights_and_masses() {
        // right angle at vertex 0, legs 1 and 1
        let pos = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let faces = [[0u32, 1, 2]];
        let w = cotan_stiffness(&pos, &faces).unwrap();
        let d = w.to_dense();
        // edge 1-2 is opposite the right angle: cot 90 = 0; edges 0-1 and 0-2 opposite 45 degrees: cot = 1
        assert!((d[(1, 2)]).abs() < 1e-15);
        assert!((d[(0, 1)] + 0.5).abs() < 1e-15);
        assert!((d[(0, 2)] + 0.5).abs() < 1e-15);
        for i in 0..3 {
            let s: f64 = (0..3).map(|j| d[(i, j)]).sum();
            assert!(s.abs() < 1e-15);
        }
        let mb = lumped_mass(&pos, &faces, MassKind::Barycentric).unwrap();
        assert!(mb.iter().all(|&x| (x - 0.5 / 3.0).abs() < 1e-15));
        // right triangle: circumcentre at the hypotenuse midpoint, Voronoi shares 1/4, 1/8, 1/8
        let mv = lumped_mass(&pos, &faces, MassKind::Voronoi).unwrap();
        assert!(
            (mv[0] - 0.25).abs() < 1e-15
                && (mv[1] - 0.125).abs() < 1e-15
                && (mv[2] - 0.125).abs() < 1e-15
        );
    }

    #[test]
    fn obtuse_triangle_voronoi_split() {
        let pos = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.2, 0.0]];
        let faces = [[0u32, 1, 2]];
        let area = 0.2;
        let mv = lumped_mass(&pos, &faces, MassKind::Voronoi).unwrap();
        assert!((mv[2] - area / 2.0).abs() < 1e-15);
        assert!((mv[0] - area / 4.0).abs() < 1e-15 && (mv[1] - area / 4.0).abs() < 1e-15);
    }

    #[test]
    fn bad_input_is_a_typed_error() {
        let pos = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(matches!(
            cotan_stiffness(&pos, &[[0, 1, 3]]),
            Err(SpectralError::IndexOutOfRange { .. })
        ));
        assert!(matches!(
            cotan_stiffness(&pos, &[]),
            Err(SpectralError::NoTriangles)
        ));
        let bad = [[0.0, f64::NAN, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(matches!(
            lumped_mass(&bad, &[[0, 1, 2]], MassKind::Barycentric),
            Err(SpectralError::NonFinite { .. })
        ));
        // a zero-area (collinear) triangle gives finite weights
        let flat = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let w = cotan_stiffness(&flat, &[[0, 1, 2]]).unwrap();
        assert!(w.val().iter().all(|x| x.is_finite()));
    }
}
