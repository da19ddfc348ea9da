//! The "robust" Laplacian of Sharp and Crane ("A Laplacian for Nonmanifold Triangle Meshes",
//! SGP 2020): the cotangent Laplacian of the intrinsic Delaunay triangulation of the mesh's tufted
//! cover, with mollified edge lengths. It has non-negative edge weights (a maximum principle) and is
//! defined for non-manifold, non-orientable and badly shaped meshes, where the plain cotangent
//! Laplacian has negative weights or fails.
//!
//! Steps (paper section 4; conventions of the reference implementation, geometry-central's
//! `buildTuftedLaplacian`, which robust_laplacian 1.1 calls, so that eigenvalues agree):
//! 1. edge lengths of the input, mollified (section 4.5: every length grows by the same amount so
//!    that every triangle inequality holds with a margin eps = factor x mean edge length);
//! 2. the tufted cover (section 4.2, `geometry::tufted`);
//! 3. its intrinsic Delaunay triangulation by edge flips on lengths (section 4.3,
//!    `geometry::intrinsic`), flipping an edge while its cotangent weight (cot a + cot b)/2 < -1e-6;
//! 4. cotangent stiffness and barycentric lumped mass of the cover, both halved: the cover counts
//!    every face twice.

use super::laplacian::assemble_from_edge_weights;
use super::{validate_mesh, SpectralError};
use crate::geometry::heron;
use crate::geometry::intrinsic::Loops;
use crate::geometry::tufted::tufted_cover;
use faer::sparse::SparseColMat;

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
    cover.flip_to_delaunay(Loops::Allow);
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
