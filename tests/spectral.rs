//! Spectral geometry against independent truths: the analytic spectrum of the sphere, invariances
//! (rigid motion, scale, relabelling), connected components, a dense solver, and (when
//! ../shared/data is present) the eigenvalues of libigl / robust_laplacian + scipy on FAUST tr_reg_000.

use faer::{Mat, Side};
use heatcorr::mesh::generate::{icosphere, permuted, rigid, scaled, torus};
use heatcorr::mesh::TriMesh;
use heatcorr::spectral::{
    cotan_stiffness, eigenbasis, lumped_mass, orthonormality_max, residual_max, robust_laplacian,
    EigenOptions, Eigenbasis, MassKind,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use std::f64::consts::PI;

fn area(m: &TriMesh) -> f64 {
    lumped_mass(&m.positions, &m.faces, MassKind::Barycentric)
        .unwrap()
        .iter()
        .sum()
}

/// Centre at the area-weighted centroid and scale to unit area (METHOD.md section 1).
fn unit_area(m: &TriMesh) -> TriMesh {
    let mut c = [0.0; 3];
    let mut total = 0.0;
    for f in &m.faces {
        let p = f.map(|i| m.positions[i as usize]);
        let e1 = [p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]];
        let e2 = [p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]];
        let cr = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let a = 0.5 * (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt();
        for d in 0..3 {
            c[d] += a * (p[0][d] + p[1][d] + p[2][d]) / 3.0;
        }
        total += a;
    }
    let s = 1.0 / total.sqrt();
    let mut out = m.clone();
    for p in out.positions.iter_mut() {
        for d in 0..3 {
            p[d] = (p[d] - c[d] / total) * s;
        }
    }
    out
}

fn cotan_basis(m: &TriMesh, kind: MassKind, k: usize) -> (Eigenbasis, f64, f64) {
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, kind).unwrap();
    let b = eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k,
            ..Default::default()
        },
    )
    .unwrap();
    let r = residual_max(&w, &mass, &b);
    let o = orthonormality_max(&mass, &b);
    (b, r, o)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-300)
}

#[test]
fn unit_sphere_spectrum_converges_with_multiplicities() {
    // On the unit-area sphere (radius r, 4 pi r^2 = 1) the eigenvalues are l(l+1)/r^2 = 4 pi l(l+1)
    // with multiplicity 2l+1. Eigenvalue i (0-based) belongs to l = floor(sqrt(i)).
    let k = 36; // l = 0..5
    let mut errors = Vec::new();
    for level in [3u32, 4] {
        let m = unit_area(&icosphere(level));
        let (b, r, o) = cotan_basis(&m, MassKind::Barycentric, k);
        assert!(r <= 1e-8, "level {level}: residual {r:e}");
        assert!(o <= 1e-8, "level {level}: orthonormality {o:e}");
        assert!(b.values[0].abs() < 1e-9);
        let mut worst = 0.0f64;
        for (i, &lam) in b.values.iter().enumerate().skip(1) {
            let l = (i as f64).sqrt().floor();
            let exact = 4.0 * PI * l * (l + 1.0);
            worst = worst.max(rel(lam, exact));
        }
        // cluster sizes exact: the gaps between consecutive l are far larger than the spread
        for l in 1..6usize {
            let (lo, hi) = (l * l, (l + 1) * (l + 1));
            let spread = b.values[hi - 1] - b.values[lo];
            let gap_below = b.values[lo] - b.values[lo - 1];
            assert!(
                spread < 0.1 * gap_below,
                "level {level}, l = {l}: spread {spread} vs gap {gap_below}"
            );
            if hi < k {
                let gap_above = b.values[hi] - b.values[hi - 1];
                assert!(
                    spread < 0.1 * gap_above,
                    "level {level}, l = {l}: spread {spread} vs gap {gap_above}"
                );
            }
        }
        println!("icosphere({level}): {} vertices, max relative error to 4 pi l(l+1) = {worst:.3e}, residual {r:.2e}, orthonormality {o:.2e}", m.positions.len());
        errors.push(worst);
    }
    // second-order convergence: halving the edge length divides the error by about 4
    assert!(
        errors[1] < 0.35 * errors[0],
        "no quadratic convergence: {errors:?}"
    );
    assert!(
        errors[1] < 2e-2,
        "level 4 too far from the sphere: {errors:?}"
    );
}

#[test]
fn krylov_matches_dense_solver() {
    // 642 vertices: the shift-invert path; compare with a full dense diagonalisation of M^-1/2 W M^-1/2
    let m = unit_area(&icosphere(3));
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Voronoi).unwrap();
    let b = eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k: 60,
            ..Default::default()
        },
    )
    .unwrap();
    let n = mass.len();
    let wd = w.to_dense();
    let c = Mat::<f64>::from_fn(n, n, |i, j| wd[(i, j)] / (mass[i] * mass[j]).sqrt());
    let evd = c.self_adjoint_eigen(Side::Lower).unwrap();
    let mut dense: Vec<f64> = (0..n).map(|i| evd.S()[i]).collect();
    dense.sort_by(f64::total_cmp);
    for i in 1..60 {
        assert!(
            rel(b.values[i], dense[i]) < 1e-10,
            "eigenvalue {i}: {} vs dense {}",
            b.values[i],
            dense[i]
        );
    }
    assert!(b.values[0].abs() < 1e-9 && dense[0].abs() < 1e-9);
}

#[test]
fn spectrum_invariant_under_rigid_motion_scale_and_relabelling() {
    let base = torus(1.0, 0.35, 40, 16);
    let k = 40;
    let (b0, _, _) = cotan_basis(&base, MassKind::Barycentric, k);
    let moved = rigid(&base, [0.3, -1.1, 2.0], [5.0, -2.0, 0.5]);
    let (b1, _, _) = cotan_basis(&moved, MassKind::Barycentric, k);
    let s = 3.7;
    let big = scaled(&base, s);
    let (b2, _, _) = cotan_basis(&big, MassKind::Barycentric, k);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut perm: Vec<u32> = (0..base.positions.len() as u32).collect();
    perm.shuffle(&mut rng);
    let mut order: Vec<usize> = (0..base.faces.len()).collect();
    order.shuffle(&mut rng);
    let shuffled = permuted(&base, &perm, &order);
    let (b3, _, _) = cotan_basis(&shuffled, MassKind::Barycentric, k);
    // unit-area normalisation removes the scale
    let (b4, _, _) = cotan_basis(&unit_area(&big), MassKind::Barycentric, k);
    let (b5, _, _) = cotan_basis(&unit_area(&base), MassKind::Barycentric, k);
    for i in 1..k {
        let v = b0.values[i];
        assert!(rel(b1.values[i], v) < 1e-8, "rigid {i}");
        assert!(rel(b2.values[i] * s * s, v) < 1e-8, "scale {i}");
        assert!(rel(b3.values[i], v) < 1e-8, "permutation {i}");
        assert!(rel(b4.values[i], b5.values[i]) < 1e-8, "unit area {i}");
    }
    // torus sanity: one zero, the rest positive, Weyl's law lambda_k ~ 4 pi k / area to within 30%
    assert!(b0.values[0].abs() < 1e-9 && b0.values[1] > 1e-3);
    let weyl = 4.0 * PI * (k - 1) as f64 / area(&base);
    assert!(
        (b0.values[k - 1] / weyl - 1.0).abs() < 0.3,
        "{} vs Weyl {weyl}",
        b0.values[k - 1]
    );
}

#[test]
fn two_disjoint_spheres_have_two_zero_eigenvalues() {
    let a = icosphere(3);
    let b = scaled(&rigid(&icosphere(3), [0.2, 0.1, 0.0], [4.0, 0.0, 0.0]), 0.8);
    let mut positions = a.positions.clone();
    positions.extend_from_slice(&b.positions);
    let off = a.positions.len() as u32;
    let mut faces = a.faces.clone();
    faces.extend(b.faces.iter().map(|f| f.map(|i| i + off)));
    let both = TriMesh::new(positions, faces);
    let k = 30;
    let (bb, r, o) = cotan_basis(&both, MassKind::Barycentric, k);
    assert!(
        r <= 1e-8 && o <= 1e-8,
        "residual {r:e}, orthonormality {o:e}"
    );
    assert!(
        bb.values[0].abs() < 1e-10 && bb.values[1].abs() < 1e-10,
        "{:?}",
        &bb.values[..3]
    );
    assert!(bb.values[2] > 0.5);
    // the spectrum is the union of the two spectra
    let (ba, _, _) = cotan_basis(&a, MassKind::Barycentric, k);
    let (bs, _, _) = cotan_basis(&b, MassKind::Barycentric, k);
    let mut union: Vec<f64> = ba.values.iter().chain(bs.values.iter()).copied().collect();
    union.sort_by(f64::total_cmp);
    for i in 2..k {
        assert!(
            rel(bb.values[i], union[i]) < 1e-8,
            "{i}: {} vs {}",
            bb.values[i],
            union[i]
        );
    }
}

#[test]
fn bad_input_is_rejected() {
    let m = icosphere(1);
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mut mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    assert!(eigenbasis(
        &w,
        &mass[1..],
        &EigenOptions {
            k: 5,
            ..Default::default()
        }
    )
    .is_err());
    assert!(eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k: 500,
            ..Default::default()
        }
    )
    .is_err());
    assert!(eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k: 5,
            sigma: 0.1,
            ..Default::default()
        }
    )
    .is_err());
    mass[3] = 0.0;
    assert!(eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k: 5,
            ..Default::default()
        }
    )
    .is_err());
}

fn read_off(text: &str) -> Option<TriMesh> {
    heatcorr::mesh::io::read_mesh(
        text.as_bytes(),
        Some(heatcorr::mesh::io::Format::Off),
        &Default::default(),
    )
    .ok()
}

fn faust_000() -> Option<(TriMesh, serde_json::Value)> {
    let off = crate::common::shared_data("faust/registrations/tr_reg_000.off")?;
    let json = crate::common::shared_data("reference/tr_reg_000.lbo.json")?;
    let mesh = read_off(&std::fs::read_to_string(off).unwrap()).expect("tr_reg_000.off parses");
    let reference: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    Some((unit_area(&mesh), reference))
}

fn compare(name: &str, ours: &[f64], reference: &serde_json::Value) {
    let refv: Vec<f64> = reference["eigenvalues"][name]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(refv.len(), 150);
    assert!(ours[0].abs() < 1e-8 && refv[0].abs() < 1e-8);
    let worst = (1..150)
        .map(|i| rel(ours[i], refv[i]))
        .fold(0.0f64, f64::max);
    println!(
        "{name}: max relative difference to the reference over eigenvalues 1..149 = {worst:.3e}"
    );
    assert!(worst <= 1e-6, "{name}: {worst:e}");
}

#[test]
fn faust_cotan_eigenvalues_match_reference() {
    let Some((m, reference)) = faust_000() else {
        return;
    };
    for (kind, name) in [
        (MassKind::Barycentric, "cotan_barycentric"),
        (MassKind::Voronoi, "cotan_mixed_voronoi"),
    ] {
        let (b, r, o) = cotan_basis(&m, kind, 150);
        println!("{name}: residual {r:.2e}, orthonormality {o:.2e}");
        assert!(r <= 1e-8 && o <= 1e-8);
        compare(name, &b.values, &reference);
    }
}

#[test]
fn faust_robust_eigenvalues_match_reference() {
    let Some((m, reference)) = faust_000() else {
        return;
    };
    let (w, mass) = robust_laplacian(&m.positions, &m.faces, 1e-5).unwrap();
    let b = eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k: 150,
            ..Default::default()
        },
    )
    .unwrap();
    let (r, o) = (residual_max(&w, &mass, &b), orthonormality_max(&mass, &b));
    println!("robust: residual {r:.2e}, orthonormality {o:.2e}");
    assert!(r <= 1e-8 && o <= 1e-8);
    compare("robust_intrinsic_delaunay", &b.values, &reference);
}
