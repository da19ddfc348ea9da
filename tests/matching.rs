//! Proof tests for matching (spectral nearest neighbour, ZoomOut, confidence), geodesics and evaluation.

use faer::{Mat, MatRef, Side};
use heatcorr::matching::*;
use heatcorr::mesh::generate;
use heatcorr::mesh::TriMesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Barycentric lumped mass (one third of each incident triangle's area).
fn bary_mass(m: &TriMesh) -> Vec<f64> {
    let mut mass = vec![0.0; m.positions.len()];
    for f in &m.faces {
        let [a, b, c] = f.map(|i| m.positions[i as usize]);
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let cr = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        let area = 0.5 * (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt();
        for &i in f {
            mass[i as usize] += area / 3.0;
        }
    }
    mass
}

/// Dense M-orthonormal eigenbasis of the uniform graph Laplacian L = D - A with lumped mass M:
/// L phi = lambda M phi through B = M^-1/2 L M^-1/2. Returns (phi n x k, eigenvalues, mass).
fn graph_basis(m: &TriMesh, k: usize) -> (Mat<f64>, Vec<f64>, Vec<f64>) {
    let n = m.positions.len();
    let mass = bary_mass(m);
    let mut l = Mat::<f64>::zeros(n, n);
    let mut seen = std::collections::HashSet::new();
    for f in &m.faces {
        for e in 0..3 {
            let (a, b) = (f[e] as usize, f[(e + 1) % 3] as usize);
            if seen.insert((a.min(b), a.max(b))) {
                l[(a, b)] -= 1.0;
                l[(b, a)] -= 1.0;
                l[(a, a)] += 1.0;
                l[(b, b)] += 1.0;
            }
        }
    }
    let s: Vec<f64> = mass.iter().map(|v| 1.0 / v.sqrt()).collect();
    let b = Mat::<f64>::from_fn(n, n, |i, j| s[i] * l[(i, j)] * s[j]);
    let evd = b.self_adjoint_eigen(Side::Lower).unwrap();
    let u = evd.U();
    let phi = Mat::<f64>::from_fn(n, k, |i, j| s[i] * u[(i, j)]);
    let lam = (0..k).map(|j| evd.S()[j]).collect();
    (phi, lam, mass)
}

fn random_perm(n: usize, rng: &mut ChaCha8Rng) -> Vec<u32> {
    let mut p: Vec<u32> = (0..n as u32).collect();
    for i in (1..n).rev() {
        let j = rng.random_range(0..=i);
        p.swap(i, j);
    }
    p
}

fn max_orthonormality_error(phi: MatRef<'_, f64>, mass: &[f64]) -> f64 {
    let k = phi.ncols();
    let mut e: f64 = 0.0;
    for a in 0..k {
        for b in 0..k {
            let s: f64 = (0..phi.nrows())
                .map(|i| mass[i] * phi[(i, a)] * phi[(i, b)])
                .sum();
            e = e.max((s - if a == b { 1.0 } else { 0.0 }).abs());
        }
    }
    e
}

#[test]
fn identity_fmap_on_same_shape_gives_identity_map() {
    let m = generate::icosphere(3); // 642 vertices
    let (phi, _, mass) = graph_basis(&m, 40);
    assert!(max_orthonormality_error(phi.as_ref(), &mass) < 1e-10);
    let c = Mat::<f64>::identity(40, 40);
    let id: Vec<u32> = (0..642).collect();
    assert_eq!(
        point_map_from_fmap(phi.as_ref(), phi.as_ref(), c.as_ref()).unwrap(),
        id
    );
    assert_eq!(
        pullback_map_from_fmap(phi.as_ref(), phi.as_ref(), c.as_ref()).unwrap(),
        id
    );
    // the identity map induces the identity functional map in both conventions
    let c1 = fmap_from_point_map(phi.as_ref(), phi.as_ref(), &mass, &id, 40, 40).unwrap();
    let c2 = fmap_from_pullback_map(phi.as_ref(), phi.as_ref(), &mass, &id, 40, 40).unwrap();
    for i in 0..40 {
        for j in 0..40 {
            let e = if i == j { 1.0 } else { 0.0 };
            assert!((c1[(i, j)] - e).abs() < 1e-10 && (c2[(i, j)] - e).abs() < 1e-10);
        }
    }
}

#[test]
fn known_permutation_is_recovered_in_both_directions() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let x = generate::torus(1.0, 0.35, 29, 13);
    let n = x.positions.len();
    let perm = random_perm(n, &mut rng);
    let mut face_order: Vec<usize> = (0..x.faces.len()).collect();
    for i in (1..face_order.len()).rev() {
        face_order.swap(i, rng.random_range(0..=i));
    }
    let y = generate::permuted(&x, &perm, &face_order);
    let k = 50;
    let (phi_x, _, mass_x) = graph_basis(&x, k);
    let (phi_y0, _, mass_y) = graph_basis(&y, k);
    // Any M-orthonormal basis of the same space must work: rotate Y's basis by a random orthogonal
    // k x k matrix, so that C is a dense orthogonal matrix (not the signed identity).
    let g = Mat::<f64>::from_fn(k, k, |_, _| rng.random_range(-1.0..1.0));
    let r = g.qr().compute_Q();
    let phi_y = &phi_y0 * &r;
    // ground truth X -> Y is perm; Y -> X is its inverse
    let mut inv = vec![0u32; n];
    for (i, &p) in perm.iter().enumerate() {
        inv[p as usize] = i as u32;
    }
    let c_xy = fmap_from_point_map(phi_x.as_ref(), phi_y.as_ref(), &mass_x, &perm, k, k).unwrap();
    // for a bijection that preserves mass, the pushforward adjoint and the pullback of the inverse agree
    let c_pull =
        fmap_from_pullback_map(phi_x.as_ref(), phi_y.as_ref(), &mass_y, &inv, k, k).unwrap();
    let mut diff: f64 = 0.0;
    for i in 0..k {
        for j in 0..k {
            diff = diff.max((c_xy[(i, j)] - c_pull[(i, j)]).abs());
        }
    }
    assert!(diff < 1e-10, "adjoint vs pullback C differ by {diff}");
    // C is far from the identity (independent bases) yet the maps come back exactly
    let off_identity: f64 = (0..k).map(|i| (c_xy[(i, i)] - 1.0).abs()).sum::<f64>() / k as f64;
    println!("mean |C_ii - 1| = {off_identity:.3}");
    assert_eq!(
        point_map_from_fmap(phi_x.as_ref(), phi_y.as_ref(), c_xy.as_ref()).unwrap(),
        perm
    );
    assert_eq!(
        pullback_map_from_fmap(phi_x.as_ref(), phi_y.as_ref(), c_xy.as_ref()).unwrap(),
        inv
    );
    // the wrong direction (using C_XY as if it were C_YX) does not give the permutation
    let wrong = pullback_map_from_fmap(phi_y.as_ref(), phi_x.as_ref(), c_xy.as_ref()).unwrap();
    let agree = wrong.iter().zip(&perm).filter(|(a, b)| a == b).count();
    println!("wrong-direction agreement {agree}/{n}");
    assert!(agree < n / 2);
}

/// Mean Euclidean distance on X between the true point and the point a map X -> Y sends x to
/// (Y a relabelled copy of X: `inv` takes a Y vertex back to X).
fn map_error(x: &TriMesh, map: &[u32], inv: &[u32]) -> (f64, f64) {
    let n = map.len();
    let mut sum = 0.0;
    let mut exact = 0usize;
    for (i, &y) in map.iter().enumerate() {
        let j = inv[y as usize] as usize;
        let (p, q) = (x.positions[i], x.positions[j]);
        sum += ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        exact += (i == j) as usize;
    }
    (sum / n as f64, exact as f64 / n as f64)
}

#[test]
fn zoomout_recovers_a_correct_map_from_a_noisy_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let x = generate::icosphere(3);
    let n = x.positions.len();
    let perm = random_perm(n, &mut rng);
    let faces: Vec<usize> = (0..x.faces.len()).collect();
    let y = generate::permuted(&x, &perm, &faces);
    let mut inv = vec![0u32; n];
    for (i, &p) in perm.iter().enumerate() {
        inv[p as usize] = i as u32;
    }
    let kmax = 80;
    let (phi_x, _, mass_x) = graph_basis(&x, kmax);
    let (phi_y, _, _) = graph_basis(&y, kmax);
    // noisy initial map: every vertex sent to a random vertex of its 2-ring (local noise, which a
    // functional map of the same size cannot remove), and 10% to a random vertex anywhere
    let mut nbr = vec![std::collections::BTreeSet::new(); n];
    for f in &x.faces {
        for e in 0..3 {
            nbr[f[e] as usize].insert(f[(e + 1) % 3] as usize);
            nbr[f[(e + 1) % 3] as usize].insert(f[e] as usize);
        }
    }
    let noisy: Vec<u32> = (0..n)
        .map(|i| {
            if rng.random_bool(0.1) {
                return rng.random_range(0..n as u32);
            }
            let mut ring2: Vec<usize> = nbr[i]
                .iter()
                .flat_map(|&j| nbr[j].iter().copied())
                .collect();
            ring2.sort();
            ring2.dedup();
            perm[ring2[rng.random_range(0..ring2.len())]]
        })
        .collect();
    let (e0, x0) = map_error(&x, &noisy, &inv);
    let params = ZoomOutParams {
        k_start: 10,
        k_end: kmax,
        step: 1,
    };
    let t = Instant::now();
    let r = zoomout(
        phi_x.as_ref(),
        phi_y.as_ref(),
        &mass_x,
        ZoomOutInit::PointMap(&noisy),
        &params,
    )
    .unwrap();
    let dt = t.elapsed().as_secs_f64();
    let (e1, x1) = map_error(&x, &r.map_xy, &inv);
    println!("ZoomOut 10->{kmax} step 1 ({dt:.2} s): mean error {e0:.4} -> {e1:.4}, exact {x0:.3} -> {x1:.3}");
    assert_eq!(r.ks.len(), kmax - 10 + 1);
    assert_eq!(r.c_xy.nrows(), kmax);
    assert!(x1 > 0.99, "exact fraction after ZoomOut {x1}");
    // the initial C from the noisy map alone (no ZoomOut) is much worse
    let c0 =
        fmap_from_point_map(phi_x.as_ref(), phi_y.as_ref(), &mass_x, &noisy, kmax, kmax).unwrap();
    let direct = point_map_from_fmap(phi_x.as_ref(), phi_y.as_ref(), c0.as_ref()).unwrap();
    let (ed, xd) = map_error(&x, &direct, &inv);
    println!("direct k={kmax} from the noisy map: mean error {ed:.4}, exact {xd:.3}");
    assert!(e1 < 0.1 * e0);
    assert!(
        xd < 0.95,
        "the noisy map alone already gives {xd}: the test would not show ZoomOut's gain"
    );
    // the result is consistent: its map is the nearest neighbour of its C
    let again = point_map_from_fmap(phi_x.as_ref(), phi_y.as_ref(), r.c_xy.as_ref()).unwrap();
    assert_eq!(again, r.map_xy);
    // a larger step reaches the same result here
    let p5 = ZoomOutParams {
        k_start: 10,
        k_end: kmax,
        step: 5,
    };
    let r5 = zoomout(
        phi_x.as_ref(),
        phi_y.as_ref(),
        &mass_x,
        ZoomOutInit::PointMap(&noisy),
        &p5,
    )
    .unwrap();
    let (e5, x5) = map_error(&x, &r5.map_xy, &inv);
    println!("ZoomOut step 5: mean error {e5:.4}, exact {x5:.3}");
    assert!(x5 > 0.99);
    // from a functional map: the ground-truth C cut to 10 x 10 plus noise
    let c_gt = fmap_from_point_map(phi_x.as_ref(), phi_y.as_ref(), &mass_x, &perm, 10, 10).unwrap();
    let c_noisy = Mat::<f64>::from_fn(10, 10, |i, j| {
        c_gt[(i, j)] + 0.05 * rng.random_range(-1.0..1.0)
    });
    let rf = zoomout(
        phi_x.as_ref(),
        phi_y.as_ref(),
        &mass_x,
        ZoomOutInit::Fmap(c_noisy.as_ref()),
        &params,
    )
    .unwrap();
    let (ef, xf) = map_error(&x, &rf.map_xy, &inv);
    println!("ZoomOut from a noisy 10x10 C: mean error {ef:.4}, exact {xf:.3}");
    assert!(xf > 0.99);
    assert!(zoomout(
        phi_x.as_ref(),
        phi_y.as_ref(),
        &mass_x,
        ZoomOutInit::PointMap(&noisy),
        &ZoomOutParams {
            k_start: 10,
            k_end: 500,
            step: 1
        }
    )
    .is_err());
}

#[test]
fn confidence_is_low_where_the_target_lacks_a_counterpart() {
    // Y = X with a cap of vertices removed from the embedding: source vertices of the cap have no match.
    let x = generate::icosphere(3);
    let n = x.positions.len();
    let k = 30;
    let (phi, _, _) = graph_basis(&x, k);
    let keep: Vec<usize> = (0..n).filter(|&i| x.positions[i][2] < 0.7).collect();
    // target embedding = source rows of the kept vertices plus a small perturbation, so that even good
    // matches have a non-zero residual (as on real pairs)
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let scale = (phi.squared_norm_l2() / n as f64).sqrt() * 0.05 / (k as f64).sqrt();
    let phi_y = Mat::<f64>::from_fn(keep.len(), k, |i, j| {
        phi[(keep[i], j)] + scale * rng.random_range(-1.0..1.0)
    });
    let c = Mat::<f64>::identity(k, k);
    let (map, res) =
        point_map_from_fmap_with_residuals(phi.as_ref(), phi_y.as_ref(), c.as_ref()).unwrap();
    let conf = map_confidence(phi.as_ref(), phi_y.as_ref(), c.as_ref(), &map).unwrap();
    let conf2 = confidence_from_residuals(&res).unwrap();
    for (a, b) in conf.iter().zip(&conf2) {
        assert!((a - b).abs() < 1e-9);
    }
    assert!(conf.iter().all(|&v| (0.0..=1.0).contains(&v)));
    let cap: Vec<usize> = (0..n).filter(|&i| x.positions[i][2] > 0.85).collect();
    let kept_mean = keep.iter().map(|&i| conf[i]).sum::<f64>() / keep.len() as f64;
    let cap_mean = cap.iter().map(|&i| conf[i]).sum::<f64>() / cap.len() as f64;
    println!("confidence: kept {kept_mean:.3}, deep in the removed cap {cap_mean:.3}");
    let far: Vec<usize> = (0..n).filter(|&i| x.positions[i][2] < 0.5).collect();
    let far_min = far.iter().map(|&i| conf[i]).fold(1.0, f64::min);
    let cap_max = cap.iter().map(|&i| conf[i]).fold(0.0, f64::max);
    println!("min confidence away from the cut {far_min:.3}, max in the cap {cap_max:.3}");
    // every vertex of the missing cap is less confident than every vertex far from it
    assert!(cap_max < far_min);
    assert!(cap_mean < 0.1 && kept_mean > 0.4);
}

#[test]
fn nearest_rows_speed_6890_by_6890_k150() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (n, k) = (6890, 150);
    let q = Mat::<f64>::from_fn(n, k, |_, _| rng.random_range(-1.0..1.0));
    let d = Mat::<f64>::from_fn(n, k, |_, _| rng.random_range(-1.0..1.0));
    let _ = nearest_rows(q.subrows(0, 300), d.as_ref()).unwrap(); // warm-up
    let t = Instant::now();
    let (idx, _) = nearest_rows(q.as_ref(), d.as_ref()).unwrap();
    let dt = t.elapsed().as_secs_f64();
    println!(
        "nearest_rows 6890 x 6890, k = 150: {dt:.3} s on {} rayon threads",
        rayon::current_num_threads()
    );
    assert_eq!(idx.len(), n);
    // loose bound for a shared 2-core machine at test opt-level; the measured figure is in the report
    assert!(dt < 3.0, "{dt} s");
}
