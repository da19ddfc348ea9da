//! Proof tests for matching (spectral nearest neighbour, ZoomOut, confidence), geodesics and evaluation.

use faer::prelude::Solve;
use faer::{Mat, MatRef, Side};
use heatcorr::matching::*;
use heatcorr::mesh::generate;
use heatcorr::mesh::TriMesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Cotangent eigenbasis from `heatcorr::spectral` with the signature of `graph_basis`.
fn spectral_basis(m: &TriMesh, k: usize) -> (Mat<f64>, Vec<f64>, Vec<f64>) {
    use heatcorr::spectral::{cotan_stiffness, eigenbasis, lumped_mass, EigenOptions, MassKind};
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    let b = eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k,
            ..Default::default()
        },
    )
    .unwrap();
    (b.vectors, b.values, mass)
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
    let (phi, _, mass) = spectral_basis(&m, 40);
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
    let (phi_x, _, mass_x) = spectral_basis(&x, k);
    let (phi_y0, _, mass_y) = spectral_basis(&y, k);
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

/// An icosphere X and a copy Y with its vertices relabelled at random: `perm` takes an X vertex to
/// its Y label (the true map X -> Y), `inv` back.
struct Relabelled {
    x: TriMesh,
    y: TriMesh,
    perm: Vec<u32>,
    inv: Vec<u32>,
}

fn relabelled_icosphere(level: u32, rng: &mut ChaCha8Rng) -> Relabelled {
    let x = generate::icosphere(level);
    let n = x.positions.len();
    let perm = random_perm(n, rng);
    let faces: Vec<usize> = (0..x.faces.len()).collect();
    let y = generate::permuted(&x, &perm, &faces);
    let mut inv = vec![0u32; n];
    for (i, &p) in perm.iter().enumerate() {
        inv[p as usize] = i as u32;
    }
    Relabelled { x, y, perm, inv }
}

#[test]
fn zoomout_recovers_a_correct_map_from_a_noisy_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let Relabelled { x, y, perm, inv } = relabelled_icosphere(3, &mut rng);
    let kmax = 80;
    let (phi_x, _, mass_x) = spectral_basis(&x, kmax);
    let (phi_y, _, _) = spectral_basis(&y, kmax);
    // noisy initial map: every vertex sent to a random vertex of its 2-ring (local noise, which a
    // functional map of the same size cannot remove), and 10% to a random vertex anywhere
    let noisy = two_ring_noise(&x, &perm, &mut rng);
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

/// ZoomOut on a sample of each shape (`zoomout_sampled`): from the same noisy start as above, on a
/// quarter of a 2562-vertex sphere's vertices, it still recovers the permutation; with a sample of
/// every vertex it is plain ZoomOut; a sample drawn for other bases is refused.
#[test]
fn sampled_zoomout_recovers_a_correct_map_from_a_noisy_one() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let Relabelled { x, y, perm, inv } = relabelled_icosphere(4, &mut rng);
    let n = x.positions.len();
    let kmax = 60;
    let (phi_x, _, mass_x) = spectral_basis(&x, kmax);
    let (phi_y, _, _) = spectral_basis(&y, kmax);
    let noisy = two_ring_noise(&x, &perm, &mut rng);
    let params = ZoomOutParams {
        k_start: 10,
        k_end: kmax,
        step: 5,
    };
    let bases = (phi_x.as_ref(), phi_y.as_ref());
    let positions = (x.positions.as_slice(), y.positions.as_slice());
    let quarter = ZoomOutSample::new(bases, &mass_x, positions, n / 4).unwrap();
    assert_eq!(quarter.sizes(), (n / 4, n / 4));
    let never = heatcorr::cancel::Cancel::never();
    let init = ZoomOutInit::PointMap(&noisy);
    let r = zoomout_sampled(&quarter, bases, init, &params, 1.0, &never).unwrap();
    let (e0, x0) = map_error(&x, &noisy, &inv);
    let (e1, x1) = map_error(&x, &r.map_xy, &inv);
    println!(
        "sampled ZoomOut on {} of {n}: mean error {e0:.4} -> {e1:.4}, exact {x0:.3} -> {x1:.3}",
        n / 4
    );
    assert!(x1 > 0.99, "exact fraction after sampled ZoomOut {x1}");
    assert_eq!(r.ks, (10..=kmax).step_by(5).collect::<Vec<_>>());
    let again = point_map_from_fmap(phi_x.as_ref(), phi_y.as_ref(), r.c_xy.as_ref()).unwrap();
    assert_eq!(again, r.map_xy);
    // every vertex as a sample: the same map as ZoomOut on the whole shapes
    let all = ZoomOutSample::new(bases, &mass_x, positions, n).unwrap();
    let full = zoomout(phi_x.as_ref(), phi_y.as_ref(), &mass_x, init, &params).unwrap();
    let sampled_all = zoomout_sampled(&all, bases, init, &params, 1.0, &never).unwrap();
    assert_eq!(sampled_all.map_xy, full.map_xy);
    // drawn for other bases (a smaller target)
    let small = generate::icosphere(3);
    let (phi_s, _, _) = spectral_basis(&small, kmax);
    let other = ZoomOutSample::new(
        (phi_x.as_ref(), phi_s.as_ref()),
        &mass_x,
        (x.positions.as_slice(), small.positions.as_slice()),
        100,
    )
    .unwrap();
    assert!(matches!(
        zoomout_sampled(&other, bases, init, &params, 1.0, &never),
        Err(MatchingError::DimensionMismatch { .. })
    ));
}

#[test]
fn confidence_is_low_where_the_target_lacks_a_counterpart() {
    // Y = X with a cap of vertices removed from the embedding: source vertices of the cap have no match.
    let x = generate::icosphere(3);
    let n = x.positions.len();
    let k = 30;
    let (phi, _, _) = spectral_basis(&x, k);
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

/// The blocked nearest-neighbour search at FAUST size (several query blocks) against brute force on
/// sampled queries. Its speed is measured by `heatcorr bench`, not here.
#[test]
fn nearest_rows_at_6890_by_6890_k150_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (n, k) = (6890, 150);
    let q = Mat::<f64>::from_fn(n, k, |_, _| rng.random_range(-1.0..1.0));
    let d = Mat::<f64>::from_fn(n, k, |_, _| rng.random_range(-1.0..1.0));
    let (idx, dist) = nearest_rows(q.as_ref(), d.as_ref()).unwrap();
    assert_eq!(idx.len(), n);
    for i in (0..n).step_by(37) {
        let sq = |j: usize| (0..k).map(|c| (q[(i, c)] - d[(j, c)]).powi(2)).sum::<f64>();
        let (best, best_d) = (0..n)
            .map(|j| (j, sq(j)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        assert_eq!(idx[i] as usize, best, "query {i}");
        // squared distance, as the f64 brute force computes it
        assert!(
            (dist[i] - best_d).abs() <= 1e-9 * best_d,
            "query {i}: {} vs {best_d}",
            dist[i]
        );
    }
}

use heatcorr::geodesic::{dijkstra_edge_distances, Boundary, GeodesicSolver, HeatMethodOptions};

/// Relative errors |d - d_true| / d_true over the vertices with d_true >= min_d: (mean, max).
fn relative_errors(d: &[f64], truth: &[f64], min_d: f64) -> (f64, f64, usize) {
    let mut s = 0.0;
    let mut mx: f64 = 0.0;
    let mut c = 0;
    for (a, b) in d.iter().zip(truth) {
        if *b >= min_d {
            let r = (a - b).abs() / b;
            s += r;
            mx = mx.max(r);
            c += 1;
        }
    }
    (s / c as f64, mx, c)
}

#[test]
fn heat_method_geodesics_on_the_unit_sphere_match_great_circle_arcs() {
    let m = generate::icosphere(5); // 10242 vertices
    let t = Instant::now();
    let solver = GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap();
    let t_new = t.elapsed().as_secs_f64();
    let h = solver.mean_edge_length();
    let sources = [0usize, 777, 5000, 10000];
    let t = Instant::now();
    let d = solver.distances_from(&sources).unwrap();
    let t_solve = t.elapsed().as_secs_f64();
    println!("icosphere(5): n = {}, h = {h:.4}, t = {:.2e}; factorise {t_new:.3} s, 4 sources {t_solve:.3} s", m.positions.len(), solver.time());
    let (mut hm, mut hx, mut dm, mut dx) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (j, &s) in sources.iter().enumerate() {
        let p = m.positions[s];
        let truth: Vec<f64> = m
            .positions
            .iter()
            .map(|q| {
                (p[0] * q[0] + p[1] * q[1] + p[2] * q[2])
                    .clamp(-1.0, 1.0)
                    .acos()
            })
            .collect();
        let heat: Vec<f64> = (0..m.positions.len()).map(|v| d[(v, j)]).collect();
        let dij = dijkstra_edge_distances(&m.positions, &m.faces, s).unwrap();
        // relative error away from the source (within a few edges it is dominated by the mesh)
        let (a, b, c) = relative_errors(&heat, &truth, 0.1);
        let (e, f, _) = relative_errors(&dij, &truth, 0.1);
        let one = solver.distances_from_one(s).unwrap();
        assert!(one.iter().zip(&heat).all(|(x, y)| (x - y).abs() < 1e-12));
        println!("source {s}: heat mean {:.3}% max {:.3}% | Dijkstra mean {:.3}% max {:.3}% ({c} vertices with d >= 0.1)", 100.0 * a, 100.0 * b, 100.0 * e, 100.0 * f);
        hm = hm.max(a);
        hx = hx.max(b);
        dm = dm.max(e);
        dx = dx.max(f);
        assert_eq!(heat[s], 0.0);
        let (vmax, _) = heat
            .iter()
            .zip(&truth)
            .enumerate()
            .filter(|(_, (_, b))| **b >= 0.1)
            .map(|(v, (a, b))| (v, (a - b).abs() / b))
            .fold((0, 0.0), |acc, x| if x.1 > acc.1 { x } else { acc });
        let abs_max = heat
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        let (all_mean, _, _) = relative_errors(&heat, &truth, 1e-9);
        let (far_mean, far_max, _) = relative_errors(&heat, &truth, 0.5);
        println!("   worst at d = {:.3}; max abs error {:.4} (= {:.2}% of pi); mean over all d > 0: {:.3}%; d >= 0.5: mean {:.3}% max {:.3}%", truth[vmax], abs_max, 100.0 * abs_max / std::f64::consts::PI, 100.0 * all_mean, 100.0 * far_mean, 100.0 * far_max);
        assert!(a < 0.01, "mean relative error {a}");
        assert!(far_max < 0.025, "max relative error at d >= 0.5: {far_max}");
        assert!(abs_max < 0.01 * std::f64::consts::PI);
        assert!(
            e > 5.0 * a,
            "Dijkstra should overestimate by several percent"
        );
    }
    println!(
        "worst over sources: heat mean {:.3}% max {:.3}%, Dijkstra mean {:.3}% max {:.3}%",
        100.0 * hm,
        100.0 * hx,
        100.0 * dm,
        100.0 * dx
    );
}

/// A flat n x n grid on [0, 1]^2 with alternating diagonals.
fn flat_grid(n: usize) -> TriMesh {
    let pos: Vec<[f64; 3]> = (0..n * n)
        .map(|v| {
            [
                (v % n) as f64 / (n - 1) as f64,
                (v / n) as f64 / (n - 1) as f64,
                0.0,
            ]
        })
        .collect();
    let mut faces = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let v = (j * n + i) as u32;
            let nn = n as u32;
            if (i + j) % 2 == 0 {
                faces.push([v, v + 1, v + nn + 1]);
                faces.push([v, v + nn + 1, v + nn]);
            } else {
                faces.push([v, v + 1, v + nn]);
                faces.push([v + 1, v + nn + 1, v + nn]);
            }
        }
    }
    TriMesh::new(pos, faces)
}

#[test]
fn heat_method_geodesics_on_a_flat_square_match_euclidean_distance() {
    let n = 81;
    let m = flat_grid(n);
    let solver = GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap();
    let neumann = GeodesicSolver::with_options(
        &m.positions,
        &m.faces,
        &HeatMethodOptions {
            time_factor: 1.0,
            boundary: Boundary::Neumann,
        },
    )
    .unwrap();
    for &(name, s) in &[
        ("centre", (n / 2) * n + n / 2),
        ("corner", 0usize),
        ("edge midpoint", n / 2),
    ] {
        let p = m.positions[s];
        let truth: Vec<f64> = m
            .positions
            .iter()
            .map(|q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
            .collect();
        let heat = solver.distances_from_one(s).unwrap();
        let dij = dijkstra_edge_distances(&m.positions, &m.faces, s).unwrap();
        let (a, b, c) = relative_errors(&heat, &truth, 0.1);
        let (e, f, _) = relative_errors(&dij, &truth, 0.1);
        let (g, k, _) = relative_errors(&neumann.distances_from_one(s).unwrap(), &truth, 0.1);
        println!(
            "   Neumann only: mean {:.3}% max {:.3}%",
            100.0 * g,
            100.0 * k
        );
        println!("grid {n}x{n}, source {name}: heat mean {:.3}% max {:.3}% | Dijkstra mean {:.3}% max {:.3}% ({c} vertices)", 100.0 * a, 100.0 * b, 100.0 * e, 100.0 * f);
        assert!(a < 0.012 && b < 0.035, "{name}: mean {a}, max {b}");
        assert!(e > 4.0 * a);
    }
}

use heatcorr::eval::{self, plot::CurveSeries, EvalReport};
use heatcorr::geodesic::{GeodesicError, SourceDistances};

/// Exact geodesic distances on the unit sphere (great-circle arcs) at the mesh's vertices.
struct UnitSphereArcs<'a>(&'a [[f64; 3]]);
impl SourceDistances for UnitSphereArcs<'_> {
    fn n_vertices(&self) -> usize {
        self.0.len()
    }
    fn distances_from(&self, sources: &[usize]) -> Result<Mat<f64>, GeodesicError> {
        let p = self.0;
        Ok(Mat::from_fn(p.len(), sources.len(), |v, j| {
            let (a, b) = (p[sources[j]], p[v]);
            (a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
                .clamp(-1.0, 1.0)
                .acos()
        }))
    }
    fn method(&self) -> String {
        "exact great-circle arcs".into()
    }
}

#[test]
fn eval_of_perfect_and_rotated_maps_on_the_sphere() {
    let m = generate::icosphere(4); // 2562 vertices
    let n = m.positions.len();
    let solver = GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap();
    let exact = UnitSphereArcs(&m.positions);
    let area = 4.0 * std::f64::consts::PI; // the unit sphere; the mesh is within 0.3% of it
    let id: Vec<u32> = (0..n as u32).collect();
    let r = eval::evaluate("perfect", &solver, &id, &id, None, area).unwrap();
    assert_eq!(r.mean_error, 0.0);
    assert_eq!(r.curve_percent[0], 100.0);
    assert_eq!(r.thresholds.len(), 101);
    // map = rotation by 0.3 rad about z, snapped to the nearest vertex
    let (s, c) = 0.3f64.sin_cos();
    let rotated = Mat::<f64>::from_fn(n, 3, |i, j| {
        let p = m.positions[i];
        [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]][j]
    });
    let pts = Mat::<f64>::from_fn(n, 3, |i, j| m.positions[i][j]);
    let (map, _) = nearest_rows(rotated.as_ref(), pts.as_ref()).unwrap();
    let e_heat = eval::geodesic_errors(&solver, &map, &id, area).unwrap();
    let e_exact = eval::geodesic_errors(&exact, &map, &id, area).unwrap();
    let (mh, me) = (
        e_heat.iter().sum::<f64>() / n as f64,
        e_exact.iter().sum::<f64>() / n as f64,
    );
    println!(
        "rotated map: mean error x100 heat {:.4}, exact {:.4}",
        100.0 * mh,
        100.0 * me
    );
    // exact mean for a continuous rotation: 0.3 * mean(sin polar angle) / sqrt(4 pi) = 0.3 (pi/4) / sqrt(4 pi)
    println!(
        "continuous value {:.4}",
        100.0 * 0.3 * std::f64::consts::FRAC_PI_4 / area.sqrt()
    );
    // The errors here are 1-4 edge lengths long, where the mesh itself (not t: m = 0.05 .. 2 gave
    // 6.28 .. 6.33) makes the heat method read about 3% short of the arc; 5% bounds it.
    assert!((mh - me).abs() < 0.05 * me, "heat {mh} vs exact {me}");
    assert!(mh < me);
    // flips: mirror z -> -z; a rotation about z never maps closer to the mirror for points away from the equator
    let mirror = Mat::<f64>::from_fn(n, 3, |i, j| {
        if j == 2 {
            -m.positions[i][2]
        } else {
            m.positions[i][j]
        }
    });
    let (sym, _) = nearest_rows(mirror.as_ref(), pts.as_ref()).unwrap();
    let f = eval::flip_stats(&exact, &map, &id, &sym, area, 0.05).unwrap();
    let fm = eval::flip_stats(&exact, &sym, &id, &sym, area, 0.05).unwrap();
    println!(
        "flip rate: rotated {:.3} ({} eligible), mirrored {:.3}",
        f.rate, f.eligible, fm.rate
    );
    assert!(f.rate < 0.05 && fm.rate == 1.0);
}

/// Cotangent eigenbasis from `heatcorr::spectral` (shift-invert Krylov-Schur), k pairs.
fn cotan_basis(m: &TriMesh, k: usize) -> (Mat<f64>, Vec<f64>) {
    use heatcorr::spectral::{cotan_stiffness, eigenbasis, lumped_mass, EigenOptions, MassKind};
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    let b = eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k,
            ..Default::default()
        },
    )
    .unwrap();
    (b.vectors, mass)
}

/// X: a flat 1.6 x 1 sheet, 65 x 41 vertices, irregular diagonals (no exact symmetry); Y: the same
/// sheet rolled onto a cylinder of radius 0.5 (an isometry), vertices relabelled by `perm` (the
/// ground truth).
fn rolled_sheet(rng: &mut ChaCha8Rng) -> (TriMesh, TriMesh, Vec<u32>) {
    let (nu, nv) = (65usize, 41usize);
    let mut faces_x = Vec::new();
    for j in 0..nv - 1 {
        for i in 0..nu - 1 {
            let v = (j * nu + i) as u32;
            let w = nu as u32;
            if rng.random_bool(0.5) {
                faces_x.push([v, v + 1, v + w + 1]);
                faces_x.push([v, v + w + 1, v + w]);
            } else {
                faces_x.push([v, v + 1, v + w]);
                faces_x.push([v + 1, v + w + 1, v + w]);
            }
        }
    }
    let uv: Vec<(f64, f64)> = (0..nu * nv)
        .map(|k| {
            (
                1.6 * (k % nu) as f64 / (nu - 1) as f64,
                (k / nu) as f64 / (nv - 1) as f64,
            )
        })
        .collect();
    let x = TriMesh::new(uv.iter().map(|&(u, v)| [u, v, 0.0]).collect(), faces_x);
    let r = 0.5;
    let rolled = TriMesh::new(
        uv.iter()
            .map(|&(u, v)| [r * (u / r).sin(), r * (1.0 - (u / r).cos()), v])
            .collect(),
        x.faces.clone(),
    );
    let n = x.positions.len();
    let perm = random_perm(n, rng);
    let faces: Vec<usize> = (0..x.faces.len()).collect();
    let y = generate::permuted(&rolled, &perm, &faces);
    (x, y, perm)
}

/// A noisy initial map of X onto its relabelled copy: each vertex's image drawn from the true
/// image's 2-ring, and 10 % of them at random (as in the graph-Laplacian test).
fn two_ring_noise(x: &TriMesh, perm: &[u32], rng: &mut ChaCha8Rng) -> Vec<u32> {
    let n = x.positions.len();
    let mut nbr = vec![std::collections::BTreeSet::new(); n];
    for f in &x.faces {
        for e in 0..3 {
            nbr[f[e] as usize].insert(f[(e + 1) % 3] as usize);
            nbr[f[(e + 1) % 3] as usize].insert(f[e] as usize);
        }
    }
    (0..n)
        .map(|i| {
            if rng.random_bool(0.1) {
                return rng.random_range(0..n as u32);
            }
            let mut r2: Vec<usize> = nbr[i]
                .iter()
                .flat_map(|&j| nbr[j].iter().copied())
                .collect();
            r2.sort();
            r2.dedup();
            perm[r2[rng.random_range(0..r2.len())]]
        })
        .collect()
}

/// ZoomOut from `init` at k = 10 up to `k_end` in steps of 1.
fn zoomout_from_10(
    (phi_x, phi_y): (MatRef<'_, f64>, MatRef<'_, f64>),
    mass_x: &[f64],
    init: ZoomOutInit<'_>,
    k_end: usize,
) -> ZoomOutResult {
    zoomout(
        phi_x,
        phi_y,
        mass_x,
        init,
        &ZoomOutParams {
            k_start: 10,
            k_end,
            step: 1,
        },
    )
    .unwrap()
}

/// Each named map X -> Y evaluated at the `sample` source vertices against the truth `perm`, with
/// `solver`'s geodesics on Y (one source per distinct image); printed.
fn evaluate_at_sample(
    solver: &GeodesicSolver,
    sample: &[usize],
    perm: &[u32],
    maps: &[(&str, &Vec<u32>)],
    area_y: f64,
) -> Vec<EvalReport> {
    let gt_s: Vec<u32> = sample.iter().map(|&v| perm[v]).collect();
    let reports: Vec<EvalReport> = maps
        .iter()
        .map(|(name, map)| {
            let m: Vec<u32> = sample.iter().map(|&v| map[v]).collect();
            eval::evaluate(name, solver, &m, &gt_s, None, area_y).unwrap()
        })
        .collect();
    for r in &reports {
        println!(
            "{}: mean x100 {:.3}, median {:.4}, max {:.4}, at 0: {:.1}%, at 0.05: {:.1}%",
            r.name,
            r.mean_error_x100,
            r.median_error,
            r.max_error,
            r.curve_percent[0],
            r.curve_percent[20]
        );
    }
    reports
}

/// The reports' error curves (`{stem}-curves.svg`, titled `title`) and the reports themselves
/// (`{stem}-reports.json`) in the temporary directory; the figure's path.
fn write_curves(reports: &[EvalReport], title: &str, stem: &str) -> std::path::PathBuf {
    let series: Vec<CurveSeries> = reports
        .iter()
        .map(|r| CurveSeries::from_report(&r.name, r))
        .collect();
    let svg = eval::plot::curves_svg(&series, title);
    let path = std::env::temp_dir().join(format!("{stem}-curves.svg"));
    std::fs::write(&path, svg).unwrap();
    std::fs::write(
        std::env::temp_dir().join(format!("{stem}-reports.json")),
        serde_json::to_string_pretty(reports).unwrap(),
    )
    .unwrap();
    path
}

#[test]
fn zoomout_on_a_rolled_sheet_with_cotan_bases_and_geodesic_evaluation() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (x, y, perm) = rolled_sheet(&mut rng);
    let n = x.positions.len();
    let kmax = 60;
    let t0 = Instant::now();
    let (phi_x, mass_x) = cotan_basis(&x, kmax);
    let (phi_y, mass_y) = cotan_basis(&y, kmax);
    println!(
        "two cotan eigenbases (k = {kmax}, n = {n}): {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let area_y: f64 = mass_y.iter().sum();
    let noisy = two_ring_noise(&x, &perm, &mut rng);
    let solver = GeodesicSolver::new(&y.positions, &y.faces, 1.0).unwrap();
    let bases = (phi_x.as_ref(), phi_y.as_ref());
    let c0 = fmap_from_point_map(bases.0, bases.1, &mass_x, &noisy, kmax, kmax).unwrap();
    let direct = point_map_from_fmap(bases.0, bases.1, c0.as_ref()).unwrap();
    let t1 = Instant::now();
    let zo = zoomout_from_10(bases, &mass_x, ZoomOutInit::PointMap(&noisy), kmax);
    println!(
        "ZoomOut 10 -> {kmax} step 1: {:.2} s",
        t1.elapsed().as_secs_f64()
    );
    let t2 = Instant::now();
    let cgt = fmap_from_point_map(bases.0, bases.1, &mass_x, &perm, 10, 10).unwrap();
    let cn = Mat::<f64>::from_fn(10, 10, |i, j| {
        cgt[(i, j)] + 0.1 * rng.random_range(-1.0..1.0)
    });
    let nn10 = point_map_from_fmap(bases.0, bases.1, cn.as_ref()).unwrap();
    let zo_c = zoomout_from_10(bases, &mass_x, ZoomOutInit::Fmap(cn.as_ref()), kmax);
    // evaluate on 600 random source vertices (the geodesic cost is one source per distinct g(x))
    let sample: Vec<usize> = random_perm(n, &mut rng)[..600]
        .iter()
        .map(|&v| v as usize)
        .collect();
    let maps = [
        ("noisy point map", &noisy),
        ("its C at k = 60, nearest neighbour", &direct),
        ("ZoomOut 10 -> 60 from it", &zo.map_xy),
        ("noisy 10 x 10 C, nearest neighbour", &nn10),
        ("ZoomOut 10 -> 60 from that C", &zo_c.map_xy),
    ];
    let reports = evaluate_at_sample(&solver, &sample, &perm, &maps, area_y);
    println!("three evaluations: {:.2} s", t2.elapsed().as_secs_f64());
    // the last map is the best by a wide margin and mostly exact
    // ZoomOut recovers the exact map from both starts; the nearest neighbour of the noisy 10 x 10 C
    // alone does not
    assert!(reports[2].curve_percent[0] >= 99.0 && reports[4].curve_percent[0] >= 99.0);
    assert!(reports[3].curve_percent[0] < 50.0 && reports[3].mean_error_x100 > 0.5);
    assert!(reports[0].mean_error_x100 > 5.0);
    let path = write_curves(
        &reports,
        "Sheet (2665 vertices) rolled onto a cylinder; heat-method geodesics on Y",
        "heatcorr-zoomout",
    );
    println!("wrote {}", path.display());
}

fn read_vts(path: &std::path::Path) -> Vec<u32> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.trim().parse::<u32>().unwrap() - 1)
        .collect()
}

/// Wave kernel signatures at `q` log-energies spread over the spectrum (Aubry et al. 2011), sigma = 7
/// energy steps; n x q.
fn wks(b: &heatcorr::spectral::Eigenbasis, q: usize) -> Mat<f64> {
    let lmin = b.values.iter().copied().find(|&l| l > 1e-8).unwrap().ln();
    let lmax = b.values.last().unwrap().ln();
    let step = (lmax - lmin) / (q + 13) as f64;
    let cols: Vec<Vec<f64>> = (0..q)
        .map(|i| {
            heatcorr::spectral::wave_kernel_signature(b, lmin + (7 + i) as f64 * step, 7.0 * step)
                .unwrap()
        })
        .collect();
    Mat::from_fn(b.vectors.nrows(), q, |v, i| cols[i][v])
}

/// C_XY (k x k) from descriptors: least squares C A = B with A = Phi_X^T M_X F_X, B = Phi_Y^T M_Y F_Y
/// and the Laplacian-commutativity penalty mu (lambda_Y,i - lambda_X,j)^2 per entry (METHOD.md 5).
/// Each shape comes as (eigenbasis, lumped mass, descriptors).
fn fmap_from_descriptors(
    (bx, mx, fx): (&heatcorr::spectral::Eigenbasis, &[f64], &Mat<f64>),
    (by, my, fy): (&heatcorr::spectral::Eigenbasis, &[f64], &Mat<f64>),
    k: usize,
    mu: f64,
) -> Mat<f64> {
    let proj = |phi: &Mat<f64>, m: &[f64], f: &Mat<f64>| {
        let mf = Mat::<f64>::from_fn(f.nrows(), f.ncols(), |i, j| m[i] * f[(i, j)]);
        phi.subcols(0, k).transpose() * &mf
    };
    let a = proj(&bx.vectors, mx, fx);
    let b = proj(&by.vectors, my, fy);
    let aat = &a * a.transpose();
    let abt = &a * b.transpose(); // k x k; column i is A b_i
    let scale = by.values[k - 1].max(bx.values[k - 1]);
    let mut c = Mat::<f64>::zeros(k, k);
    for i in 0..k {
        let mut sys = aat.clone();
        for j in 0..k {
            sys[(j, j)] += mu * ((by.values[i] - bx.values[j]) / scale).powi(2);
        }
        let rhs = abt.col(i).to_owned();
        let sol = sys.llt(Side::Lower).unwrap().solve(&rhs);
        for j in 0..k {
            c[(i, j)] = sol[j];
        }
    }
    c
}

/// Real data (skipped when ../shared/data is absent): the orientation-aware operators of
/// `spectral::orientation_op` (built from wave kernel signatures, which cannot tell left from right)
/// commute with the ground-truth functional map of a remeshed FAUST pair and anticommute with its
/// left/right mirror: the penalty `sum_i ||C D^X_i - D^Y_i C||^2` of the true map is well below the
/// mirror's (measured 0.65 vs 2.38), a far stronger preference than the Laplacian commutativity's
/// (33 400 vs 46 900).
#[test]
fn faust_orientation_operators_tell_the_true_map_from_its_mirror() {
    use heatcorr::descriptors::wks::wave_kernel_signature;
    use heatcorr::spectral::orientation_op::orientation_operators;
    use heatcorr::spectral::{cotan_stiffness, eigenbasis, lumped_mass, EigenOptions, MassKind};
    let Some(dir) = crate::common::shared_data("faust/remeshed_5k") else {
        return;
    };
    let dir = dir.as_path();
    let k = 30;
    let load = |name: &str| {
        let bytes = std::fs::read(dir.join(format!("{name}.off"))).unwrap();
        let m = heatcorr::mesh::io::read_mesh(&bytes, None, &Default::default()).unwrap();
        let m = heatcorr::mesh::repair::normalise(&m).unwrap().0;
        let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
        let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
        let opts = EigenOptions {
            k,
            ..Default::default()
        };
        let b = eigenbasis(&w, &mass, &opts).unwrap();
        let f = wave_kernel_signature(&b.values, b.vectors.as_ref(), 8);
        let ops = orientation_operators(&m, b.vectors.as_ref(), f.as_ref()).unwrap();
        let ops: Vec<Mat<f64>> = ops.iter().map(|o| o / o.norm_l2()).collect();
        (b, ops)
    };
    let (sx, sy) = ("tr_reg_010", "tr_reg_025");
    let ((bx, ox), (by, oy)) = (load(sx), load(sy));
    let vx = read_vts(&dir.join(format!("corres/{sx}.vts")));
    let (vy, sym_y) = (
        read_vts(&dir.join(format!("corres/{sy}.vts"))),
        read_vts(&dir.join(format!("corres/{sy}.sym.vts"))),
    );
    // C (X coefficients -> Y coefficients) from point pairs: Phi_Y[y] C ~= Phi_X[x], least squares
    let fit = |ys: &[u32]| -> Mat<f64> {
        let a = Mat::from_fn(vx.len(), k, |r, c| by.vectors[(ys[r] as usize, c)]);
        let rhs = Mat::from_fn(vx.len(), k, |r, c| bx.vectors[(vx[r] as usize, c)]);
        let ata = a.transpose() * &a;
        ata.llt(Side::Lower).unwrap().solve(a.transpose() * &rhs)
    };
    let penalty = |c: &Mat<f64>| -> f64 {
        ox.iter()
            .zip(&oy)
            .map(|(a, b)| (c * a - b * c).norm_l2().powi(2))
            .sum::<f64>()
            / ox.len() as f64
    };
    let laplacian = |c: &Mat<f64>| -> f64 {
        (0..k)
            .flat_map(|i| (0..k).map(move |j| (i, j)))
            .map(|(i, j)| (c[(i, j)] * (bx.values[j] - by.values[i])).powi(2))
            .sum::<f64>()
    };
    let (c_true, c_mirror) = (fit(&vy), fit(&sym_y));
    let (p_true, p_mirror) = (penalty(&c_true), penalty(&c_mirror));
    let (l_true, l_mirror) = (laplacian(&c_true), laplacian(&c_mirror));
    println!(
        "{sx} -> {sy}, k = {k}: orientation penalty true {p_true:.4} / mirror {p_mirror:.4}; \
         Laplacian commutativity true {l_true:.1} / mirror {l_mirror:.1}"
    );
    assert!(
        p_true < 0.5 * p_mirror,
        "true {p_true} vs mirror {p_mirror}"
    );
    // the intrinsic term barely prefers the true map (the fitted mirror map is a little less
    // isometric); the orientation term's preference is far stronger
    assert!(
        p_mirror / p_true > 2.0 * (l_mirror / l_true),
        "orientation ratio {} vs Laplacian ratio {}",
        p_mirror / p_true,
        l_mirror / l_true
    );
}

/// FAUST mesh `name` (OFF, in `dir`) read and normalised.
fn faust_mesh(dir: &std::path::Path, name: &str) -> TriMesh {
    let bytes = std::fs::read(dir.join(format!("{name}.off"))).unwrap();
    let m = heatcorr::mesh::io::read_mesh(&bytes, None, &Default::default()).unwrap();
    heatcorr::mesh::repair::normalise(&m).unwrap().0
}

/// The cotangent eigenbasis of `m` (`k` pairs) and its barycentric lumped mass.
fn eigenbasis_and_mass(m: &TriMesh, k: usize) -> (heatcorr::spectral::Eigenbasis, Vec<f64>) {
    use heatcorr::spectral::{cotan_stiffness, eigenbasis, lumped_mass, EigenOptions, MassKind};
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    let opts = EigenOptions {
        k,
        ..Default::default()
    };
    (eigenbasis(&w, &mass, &opts).unwrap(), mass)
}

/// The ground-truth points of a FAUST pair (`corres/{name}.vts`, 1-based) and the target's mirror.
struct FaustTruth {
    vx: Vec<u32>,
    vy: Vec<u32>,
    sym_y: Vec<u32>,
}

/// Each named map X -> Y evaluated at the ground-truth points `pick` (indices into the truth), with
/// `solver`'s geodesics on Y and the flip rate against the mirror; printed.
fn evaluate_with_flips(
    solver: &GeodesicSolver,
    truth: &FaustTruth,
    pick: &[usize],
    maps: &[(&str, &Vec<u32>)],
    area_y: f64,
) -> Vec<EvalReport> {
    let gt: Vec<u32> = pick.iter().map(|&k| truth.vy[k]).collect();
    let gs: Vec<u32> = pick.iter().map(|&k| truth.sym_y[k]).collect();
    let mut reports = Vec::new();
    for (name, map) in maps {
        let m: Vec<u32> = pick.iter().map(|&k| map[truth.vx[k] as usize]).collect();
        let r = eval::evaluate(name, solver, &m, &gt, Some(&gs), area_y).unwrap();
        let f = r.flip.clone().unwrap();
        println!(
            "{name}: mean x100 {:.2}, median {:.4}, at 0.05: {:.1}%, flip rate {:.3} ({} of {})",
            r.mean_error_x100, r.median_error, r.curve_percent[20], f.rate, f.flipped, f.eligible
        );
        reports.push(r);
    }
    reports
}

/// Real data (skipped when ../shared/data is absent): remeshed FAUST pair, WKS functional map, nearest
/// neighbour and ZoomOut, evaluated with heat-method geodesics and the flip rate on the 5000 ground-truth
/// points (a random 1000 of them, to bound the number of geodesic sources).
#[test]
fn faust_remeshed_pair_wks_then_zoomout() {
    let Some(dir) = crate::common::shared_data("faust/remeshed_5k") else {
        return;
    };
    let dir = dir.as_path();
    let (sx, sy) = ("tr_reg_000", "tr_reg_001");
    let (x, y) = (faust_mesh(dir, sx), faust_mesh(dir, sy));
    let kmax = 100;
    let t0 = Instant::now();
    let ((bx, mx), (by, my)) = (eigenbasis_and_mass(&x, kmax), eigenbasis_and_mass(&y, kmax));
    println!(
        "FAUST remeshed {sx} ({} v) -> {sy} ({} v): eigenbases k = {kmax} in {:.2} s",
        x.positions.len(),
        y.positions.len(),
        t0.elapsed().as_secs_f64()
    );
    let k0 = 30;
    let c = fmap_from_descriptors(
        (&bx, &mx, &wks(&bx, 100)),
        (&by, &my, &wks(&by, 100)),
        k0,
        1e-3,
    );
    let nn = point_map_from_fmap(bx.vectors.as_ref(), by.vectors.as_ref(), c.as_ref()).unwrap();
    let t1 = Instant::now();
    let zo = zoomout(
        bx.vectors.as_ref(),
        by.vectors.as_ref(),
        &mx,
        ZoomOutInit::Fmap(c.as_ref()),
        &ZoomOutParams {
            k_start: k0,
            k_end: kmax,
            step: 5,
        },
    )
    .unwrap();
    println!(
        "ZoomOut {k0} -> {kmax} step 5: {:.2} s",
        t1.elapsed().as_secs_f64()
    );
    let truth = FaustTruth {
        vx: read_vts(&dir.join(format!("corres/{sx}.vts"))),
        vy: read_vts(&dir.join(format!("corres/{sy}.vts"))),
        sym_y: read_vts(&dir.join(format!("corres/{sy}.sym.vts"))),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let pick: Vec<usize> = random_perm(truth.vx.len(), &mut rng)[..1000]
        .iter()
        .map(|&v| v as usize)
        .collect();
    let area_y: f64 = my.iter().sum();
    let solver = GeodesicSolver::new(&y.positions, &y.faces, 1.0).unwrap();
    let t2 = Instant::now();
    let maps = [
        ("WKS C 30 x 30, nearest neighbour", &nn),
        ("ZoomOut 30 -> 100", &zo.map_xy),
    ];
    let reports = evaluate_with_flips(&solver, &truth, &pick, &maps, area_y);
    println!("evaluations: {:.2} s", t2.elapsed().as_secs_f64());
    assert!(reports.iter().all(|r| r.mean_error.is_finite()));
    // ZoomOut sharpens the coarse WKS map (measured: median 0.27 -> 0.11, flips 43% -> 27%)
    assert!(reports[1].median_error < reports[0].median_error);
    write_curves(
        &reports,
        &format!("FAUST remeshed {sx} -> {sy}, 1000 points, heat-method geodesics"),
        "heatcorr-faust",
    );
}

#[test]
fn descriptor_point_map_recovers_a_permutation_and_refuses_bad_input() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (n, dim) = (500, 24);
    let desc_y: Vec<f32> = (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
    let perm = random_perm(n, &mut rng);
    // source vertex x carries the descriptor of target vertex perm[x], slightly perturbed
    let mut desc_x = vec![0f32; n * dim];
    for x in 0..n {
        for j in 0..dim {
            desc_x[x * dim + j] =
                desc_y[perm[x] as usize * dim + j] + rng.random_range(-1e-3..1e-3);
        }
    }
    let map = heatcorr::matching::descriptor_point_map(&desc_x, &desc_y, dim).unwrap();
    assert_eq!(map, perm);
    assert!(heatcorr::matching::descriptor_point_map(&desc_x[1..], &desc_y, dim).is_err());
    let mut bad = desc_x.clone();
    bad[7] = f32::NAN;
    assert!(heatcorr::matching::descriptor_point_map(&bad, &desc_y, dim).is_err());
    assert!(heatcorr::matching::descriptor_point_map(&desc_x, &desc_y, 0).is_err());
}

/// A part of a shape and the whole, for ZoomOut: the whole Y a bumpy sphere, the part X with 40 % of
/// its area cut away (in the whole's units), their cotangent bases (k = 60), the part's share of
/// the area, and a noisy start: the truth with 20 % of the vertices sent anywhere.
struct PartInWhole {
    y: TriMesh,
    truth: Vec<u32>,
    phi_x: Mat<f64>,
    phi_y: Mat<f64>,
    mass_x: Vec<f64>,
    slope: f64,
    noisy: Vec<u32>,
}

/// The cut's largest basis size.
const PART_KMAX: usize = 60;

fn part_in_whole() -> PartInWhole {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut y = generate::icosphere(4);
    for p in y.positions.iter_mut() {
        let r = 1.0 + 0.1 * (5.0 * p[0]).sin() * (4.0 * p[1]).cos() + 0.05 * (7.0 * p[2]).sin();
        *p = [r * p[0], 0.8 * r * p[1], 0.6 * r * p[2]];
    }
    let cut = heatcorr::mesh::cut::cut_geodesic_ball(&y, 17, 0.4).unwrap();
    let truth = cut.to_original.clone();
    let (phi_x, _, mass_x) = spectral_basis(&cut.mesh, PART_KMAX);
    let (phi_y, _, mass_y) = spectral_basis(&y, PART_KMAX);
    let slope = mass_x.iter().sum::<f64>() / mass_y.iter().sum::<f64>();
    assert!((slope - 0.6).abs() < 0.03, "area share {slope}");
    let n_y = y.positions.len() as u32;
    let noisy: Vec<u32> = truth
        .iter()
        .map(|&t| {
            if rng.random_bool(0.2) {
                rng.random_range(0..n_y)
            } else {
                t
            }
        })
        .collect();
    PartInWhole {
        y,
        truth,
        phi_x,
        phi_y,
        mass_x,
        slope,
        noisy,
    }
}

impl PartInWhole {
    fn params() -> ZoomOutParams {
        ZoomOutParams {
            k_start: 10,
            k_end: PART_KMAX,
            step: 2,
        }
    }

    /// Slanted ZoomOut from the noisy start at slope `s`.
    fn slanted(&self, s: f64) -> Result<ZoomOutResult, MatchingError> {
        zoomout_slanted(
            self.phi_x.as_ref(),
            self.phi_y.as_ref(),
            &self.mass_x,
            ZoomOutInit::PointMap(&self.noisy),
            &Self::params(),
            s,
        )
    }

    /// The mean distance in the whole from the truth, and the share of exact vertices, of `map`.
    fn error(&self, map: &[u32]) -> (f64, f64) {
        let (y, truth) = (&self.y, &self.truth);
        let mut sum = 0.0;
        for (&m, &t) in map.iter().zip(truth) {
            let (p, q) = (y.positions[m as usize], y.positions[t as usize]);
            sum += ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        }
        let exact = map.iter().zip(truth).filter(|(a, b)| a == b).count();
        (sum / map.len() as f64, exact as f64 / map.len() as f64)
    }
}

/// ZoomOut on a part of a shape, mapped into the whole from a noisy start. Slanted maps (the part's
/// basis round(k s) for the whole's k, s the part's share of the area) keep their shape and their
/// consistency (the map is the nearest neighbour of the last C), and land nearer the cut's ground
/// truth than square ones, whose extra part eigenfunctions have no counterpart in the whole (over 3
/// seeds x cuts of 15 / 25 / 40 %, the slanted mean error was lower in 8 of 9, 0.07 against
/// 0.17-0.20 at 40 %; higher in one 15 % cut, 0.029 against 0.010).
#[test]
fn slanted_zoomout_maps_a_part_into_the_whole_nearer_the_truth_than_square() {
    let f = part_in_whole();
    let (kmax, slope) = (PART_KMAX, f.slope);
    let (square, slanted) = (f.slanted(1.0).unwrap(), f.slanted(slope).unwrap());
    let (e0, x0) = f.error(&f.noisy);
    let (es, xs) = f.error(&square.map_xy);
    let (et, xt) = f.error(&slanted.map_xy);
    println!(
        "part ({:.2} of the area) into the whole: start {e0:.4} ({x0:.3} exact), square ZoomOut \
         {es:.4} ({xs:.3}), slanted {et:.4} ({xt:.3})",
        slope
    );
    assert_eq!(
        (slanted.c_xy.nrows(), slanted.c_xy.ncols()),
        (kmax, slanted_k(kmax, slope))
    );
    assert_eq!(
        slanted_k(kmax, slope),
        (kmax as f64 * slope).round() as usize
    );
    let again =
        point_map_from_fmap(f.phi_x.as_ref(), f.phi_y.as_ref(), slanted.c_xy.as_ref()).unwrap();
    assert_eq!(again, slanted.map_xy);
    assert!(et < 0.6 * es, "slanted {et} against square {es}");
}

#[test]
fn slanted_zoomout_at_slope_one_is_square_zoomout() {
    let f = part_in_whole();
    let one = zoomout(
        f.phi_x.as_ref(),
        f.phi_y.as_ref(),
        &f.mass_x,
        ZoomOutInit::PointMap(&f.noisy),
        &PartInWhole::params(),
    )
    .unwrap();
    assert_eq!(one.map_xy, f.slanted(1.0).unwrap().map_xy);
}

#[test]
fn slanted_zoomout_refuses_a_slope_outside_zero_to_one() {
    let f = part_in_whole();
    for bad in [0.0, -0.5, 1.5, f64::NAN] {
        assert!(f.slanted(bad).is_err());
    }
}

/// A set cancel flag stops slanted ZoomOut before its next round.
#[test]
fn slanted_zoomout_stops_on_a_set_cancel_flag() {
    let f = part_in_whole();
    let stop = heatcorr::cancel::Cancel::new();
    stop.cancel();
    let cancelled = heatcorr::matching::zoomout_slanted_cancellable(
        (f.phi_x.as_ref(), f.phi_y.as_ref()),
        &f.mass_x,
        ZoomOutInit::PointMap(&f.noisy),
        &PartInWhole::params(),
        f.slope,
        &stop,
    );
    assert!(
        matches!(
            cancelled,
            Err(heatcorr::matching::MatchingError::Cancelled(_))
        ),
        "{:?}",
        cancelled.map(|r| r.ks)
    );
}
