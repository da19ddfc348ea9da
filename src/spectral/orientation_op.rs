//! Orientation-aware operators (Ren, Poulenard, Wonka, Ovsjanikov 2018, "Continuous and
//! orientation-preserving correspondences via functional maps", section 4.2): for a function f on
//! a surface with outward normal n, the operator `D_f h = <n x grad f, grad h>` (the derivative of h
//! along the rotated gradient of f). A map that keeps orientation commutes with it,
//! `C D^X_f = D^Y_g C` for corresponding functions f and g, while a mirror image turns `n x` around
//! and flips its sign. Intrinsic terms (heat kernels, Laplacian commutativity) are blind to that
//! difference, which is why body parts swap left for right.
//!
//! Reduced to an M-orthonormal eigenbasis Phi: `(D_f)_ij = integral phi_i <n x grad f, grad phi_j>`,
//! with f and phi_j piecewise linear (gradients constant per face) and `integral_t phi_i = A_t / 3`
//! exactly for a hat function, so `D_f = sum_t (A_t / 3) (sum_{u in t} Phi_u)^T (sum_{v in t} c_tv Phi_v)`
//! where `c_tv = <n_t x grad f_t, grad phi_v|_t>`.

use super::laplacian::{cross, dot, sub};
use super::SpectralError;
use crate::mesh::TriMesh;
use faer::{Mat, MatRef};

/// `D_f` (k x k) in the basis `evecs` (n x k) for each column of `functions` (n x d). Normals face
/// outward by the sign of the enclosed volume ([`TriMesh::signed_volume6`]), so the winding of the
/// faces does not matter; degenerate faces contribute nothing.
pub fn orientation_operators(
    mesh: &TriMesh,
    evecs: MatRef<'_, f64>,
    functions: MatRef<'_, f64>,
) -> Result<Vec<Mat<f64>>, SpectralError> {
    let n = mesh.n_vertices();
    if mesh.faces.is_empty() {
        return Err(SpectralError::NoTriangles);
    }
    if evecs.nrows() != n || functions.nrows() != n {
        return Err(SpectralError::InvalidOption(format!(
            "{} basis rows and {} function rows for {n} vertices",
            evecs.nrows(),
            functions.nrows()
        )));
    }
    for (fi, f) in mesh.faces.iter().enumerate() {
        if let Some(&v) = f.iter().find(|&&v| v as usize >= n) {
            return Err(SpectralError::IndexOutOfRange {
                face: fi,
                index: v,
                vertices: n,
            });
        }
    }
    let (k, nf) = (evecs.ncols(), mesh.n_faces());
    let outward = if mesh.signed_volume6() < 0.0 {
        -1.0
    } else {
        1.0
    };
    // per face: A_t / 3, the unit winding normal, and the gradients of its three hat functions
    type FaceGeometry = (f64, [f64; 3], [[f64; 3]; 3]);
    let mut geo: Vec<Option<FaceGeometry>> = Vec::with_capacity(nf);
    for f in &mesh.faces {
        let p = f.map(|i| mesh.positions[i as usize]);
        let nrm2 = cross(sub(p[1], p[0]), sub(p[2], p[0]));
        let twice_area = dot(nrm2, nrm2).sqrt();
        if !(twice_area > 1e-300) {
            geo.push(None);
            continue;
        }
        let nu = nrm2.map(|c| c / twice_area);
        // grad phi_i = nu x e_i / (2A), e_i the edge opposite vertex i, counter-clockwise about nu
        let g = [0, 1, 2].map(|i| {
            let e = sub(p[(i + 2) % 3], p[(i + 1) % 3]);
            cross(nu, e).map(|c| c / twice_area)
        });
        geo.push(Some((twice_area / 6.0, nu.map(|c| c * outward), g)));
    }
    // The sum over faces gathered per vertex: `D_f = Phi^T K_f Phi` with
    // `(K_f Phi)_u = sum_{t ni u} (A_t / 3) sum_{v in t} c_tv Phi_v`, so the one dense product has
    // n (not the 2n faces) as its inner dimension. The basis is transposed once so that a vertex's
    // k values are contiguous (the face loop reads three of them per face).
    let phi_t = evecs.transpose().to_owned(); // k x n
    let mut k_phi_t = Mat::<f64>::zeros(k, n); // (K_f Phi)^T, one column per vertex
    let mut q = vec![0.0; k];
    let mut out = Vec::with_capacity(functions.ncols());
    for j in 0..functions.ncols() {
        k_phi_t.fill(0.0);
        for (f, g) in mesh.faces.iter().zip(&geo) {
            let Some((w, n_out, grads)) = g else {
                continue;
            };
            let mut gf = [0.0; 3];
            for (a, &v) in f.iter().enumerate() {
                let fv = functions[(v as usize, j)];
                for d in 0..3 {
                    gf[d] += fv * grads[a][d];
                }
            }
            let rot = cross(*n_out, gf);
            let cv = grads.map(|gv| w * dot(rot, gv));
            let [p0, p1, p2] = f.map(|v| phi_t.col_as_slice(v as usize));
            for c in 0..k {
                q[c] = cv[0] * p0[c] + cv[1] * p1[c] + cv[2] * p2[c];
            }
            for &u in f {
                for (acc, qc) in k_phi_t.col_as_slice_mut(u as usize).iter_mut().zip(&q) {
                    *acc += qc;
                }
            }
        }
        out.push(&phi_t * k_phi_t.transpose());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;
    use crate::spectral::{cotan_stiffness, eigenbasis, lumped_mass, EigenOptions, MassKind};

    fn basis(m: &TriMesh, k: usize) -> (Mat<f64>, Vec<f64>) {
        let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
        let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
        let opts = EigenOptions {
            k,
            ..Default::default()
        };
        (eigenbasis(&w, &mass, &opts).unwrap().vectors, mass)
    }

    fn coord(m: &TriMesh, a: usize) -> Mat<f64> {
        Mat::from_fn(m.n_vertices(), 1, |i, _| m.positions[i][a])
    }

    fn coefficients(phi: &Mat<f64>, mass: &[f64], f: &Mat<f64>) -> Vec<f64> {
        (0..phi.ncols())
            .map(|c| {
                (0..phi.nrows())
                    .map(|i| phi[(i, c)] * mass[i] * f[(i, 0)])
                    .sum()
            })
            .collect()
    }

    fn dist(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    /// On the unit sphere with outward normals, `n x grad z = n x e_z`, so `D_z x = n_y = y` and
    /// `D_z y = -x`: the operator turns the coefficients of x into those of y (and y into -x).
    #[test]
    fn rotated_gradient_of_height_on_the_unit_sphere() {
        let m = generate::icosphere(4);
        let (phi, mass) = basis(&m, 4);
        let d = &orientation_operators(&m, phi.as_ref(), coord(&m, 2).as_ref()).unwrap()[0];
        let (x, y) = (
            coefficients(&phi, &mass, &coord(&m, 0)),
            coefficients(&phi, &mass, &coord(&m, 1)),
        );
        let dx: Vec<f64> = (0..4)
            .map(|i| (0..4).map(|j| d[(i, j)] * x[j]).sum())
            .collect();
        let dy: Vec<f64> = (0..4)
            .map(|i| (0..4).map(|j| d[(i, j)] * y[j]).sum())
            .collect();
        let neg_x: Vec<f64> = x.iter().map(|v| -v).collect();
        let scale = dist(&y, &[0.0; 4]);
        assert!(dist(&dx, &y) < 0.02 * scale, "D_z x {dx:?} vs y {y:?}");
        assert!(
            dist(&dy, &neg_x) < 0.02 * scale,
            "D_z y {dy:?} vs -x {neg_x:?}"
        );
    }

    /// A mirror image (with the same basis and function values, since a reflection is an isometry)
    /// gives exactly the negated operator, whatever its winding; a rigid rotation gives the same one.
    /// The rotated gradient is divergence-free, so on a closed surface the operator is skew.
    #[test]
    fn mirror_negates_rotation_keeps_and_operator_is_skew() {
        let m = generate::torus(1.0, 0.4, 40, 20);
        let (phi, _) = basis(&m, 20);
        let f = Mat::from_fn(m.n_vertices(), 2, |i, j| {
            let p = m.positions[i];
            if j == 0 {
                p[0] + 0.3 * p[2] * p[1]
            } else {
                (2.0 * p[1]).sin() + p[2]
            }
        });
        let d = orientation_operators(&m, phi.as_ref(), f.as_ref()).unwrap();
        let norm = |a: &Mat<f64>| a.norm_l2();
        let mut mirror = m.clone();
        for p in &mut mirror.positions {
            p[0] = -p[0];
        }
        let mut flipped = mirror.clone();
        for f in &mut flipped.faces {
            f.swap(1, 2);
        }
        let (c, s) = (0.6f64, 0.8f64);
        let mut rotated = m.clone();
        for p in &mut rotated.positions {
            *p = [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2] + 3.0];
        }
        for (name, mesh, sign) in [
            ("mirror", &mirror, -1.0),
            ("mirror, rewound", &flipped, -1.0),
            ("rotated", &rotated, 1.0),
        ] {
            let e = orientation_operators(mesh, phi.as_ref(), f.as_ref()).unwrap();
            for (a, b) in d.iter().zip(&e) {
                let diff = a * sign - b;
                assert!(norm(&diff) < 1e-9 * norm(a), "{name}: {}", norm(&diff));
            }
        }
        for a in &d {
            let skew = a + a.transpose();
            assert!(
                norm(&skew) < 1e-12 * norm(a),
                "not skew: {} of {}",
                norm(&skew),
                norm(a)
            );
        }
        assert!(orientation_operators(&m, phi.as_ref(), Mat::zeros(3, 1).as_ref()).is_err());
    }

    /// With a boundary the rotated gradient has a flux through it, and the operator is not skew
    /// (what makes the solve in `fmnet::fmap_layer` fall back to its general form).
    #[test]
    fn a_hole_breaks_the_skew_symmetry() {
        let mut m = generate::torus(1.0, 0.4, 40, 20);
        m.faces.drain(0..2); // a hole of two triangles, no vertex left without a face
        let (phi, _) = basis(&m, 20);
        let f = Mat::from_fn(m.n_vertices(), 1, |i, _| {
            let p = m.positions[i];
            p[0] + 0.3 * p[2] * p[1]
        });
        let d = &orientation_operators(&m, phi.as_ref(), f.as_ref()).unwrap()[0];
        let skew = (d + d.transpose()).norm_l2() / d.norm_l2();
        assert!(skew > 1e-3, "{skew}");
    }
}
