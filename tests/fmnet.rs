//! FM-Net: network, differentiable functional-map layer, soft map, losses, trainer, model files.
//! Synthetic shapes with exact eigenbases: generated meshes, a cotangent Laplacian and a barycentric
//! mass built here, and a dense generalised eigendecomposition.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use faer::{Mat, Side};
use heatcorr::fmnet::fmap_layer::{
    functional_map, functional_map_host, normalised_eigenvalues, LaplacianReg,
};
use heatcorr::fmnet::loss::*;
use heatcorr::fmnet::soft_map::{soft_correspondence, SoftMapHost};
use heatcorr::fmnet::tensor::{mat_to_tensor, tensor_to_mat, tensor_values};
use heatcorr::fmnet::*;
use heatcorr::mesh::generate::{bend, icosphere, torus};
use heatcorr::mesh::TriMesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::AtomicBool;

// ---------- synthetic shapes ----------

/// Cotangent stiffness (dense) and barycentric mass, scaled to unit total area.
fn cotan_dense(mesh: &TriMesh) -> (Mat<f64>, Vec<f64>) {
    let n = mesh.n_vertices();
    let p = &mesh.positions;
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let area: f64 = mesh
        .faces
        .iter()
        .map(|f| {
            let c = cross(
                sub(p[f[1] as usize], p[f[0] as usize]),
                sub(p[f[2] as usize], p[f[0] as usize]),
            );
            0.5 * dot(c, c).sqrt()
        })
        .sum();
    let s = 1.0 / area.sqrt(); // scale positions to unit area
    let mut w = Mat::<f64>::zeros(n, n);
    let mut mass = vec![0.0; n];
    for f in &mesh.faces {
        let v = [f[0] as usize, f[1] as usize, f[2] as usize];
        let q = |i: usize| {
            let x = p[v[i]];
            [x[0] * s, x[1] * s, x[2] * s]
        };
        let c = cross(sub(q(1), q(0)), sub(q(2), q(0)));
        let a2 = dot(c, c).sqrt();
        for k in 0..3 {
            mass[v[k]] += a2 / 6.0;
            let (i, j, o) = (v[(k + 1) % 3], v[(k + 2) % 3], k);
            let e1 = sub(q((k + 1) % 3), q(o));
            let e2 = sub(q((k + 2) % 3), q(o));
            let cot = dot(e1, e2) / dot(cross(e1, e2), cross(e1, e2)).sqrt();
            w[(i, j)] -= 0.5 * cot;
            w[(j, i)] -= 0.5 * cot;
            w[(i, i)] += 0.5 * cot;
            w[(j, j)] += 0.5 * cot;
        }
    }
    (w, mass)
}

/// First k eigenpairs of W phi = lambda M phi (M-orthonormal), densely.
fn eigen_dense(w: &Mat<f64>, mass: &[f64], k: usize) -> (Vec<f64>, Mat<f64>) {
    let n = mass.len();
    let sym = Mat::from_fn(n, n, |i, j| w[(i, j)] / (mass[i] * mass[j]).sqrt());
    let e = sym.self_adjoint_eigen(Side::Lower).unwrap();
    let evals: Vec<f64> = (0..k).map(|i| e.S().column_vector()[i].max(0.0)).collect();
    let u = e.U();
    let phi = Mat::from_fn(n, k, |i, j| u[(i, j)] / mass[i].sqrt());
    (evals, phi)
}

/// Descriptors: random Fourier features of the TEMPLATE positions (the same random frequencies for
/// every shape), so corresponding vertices of deformed copies get identical descriptors and no
/// symmetry of the shape makes the features degenerate.
fn template_descriptors(template: &TriMesh, width: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let freq: Vec<([f64; 3], f64)> = (0..width)
        .map(|_| {
            (
                [
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                ],
                rng.random_range(0.0..6.3),
            )
        })
        .collect();
    let mut out = Vec::with_capacity(template.n_vertices() * width);
    for p in &template.positions {
        for (w, b) in &freq {
            out.push((0.5 * (w[0] * p[0] + w[1] * p[1] + w[2] * p[2] + b).sin()) as f32);
        }
    }
    out
}

fn synthetic(
    name: &str,
    template: &TriMesh,
    mesh: &TriMesh,
    k: usize,
    width: usize,
) -> TrainingShape {
    let (w, mass) = cotan_dense(mesh);
    let (evals, phi) = eigen_dense(&w, &mass, k.max(24));
    let desc = template_descriptors(template, width);
    let mut t = TrainingShape::new(name, (phi.as_ref(), &evals), mass, (desc, width), k).unwrap();
    t.mesh = Some(std::sync::Arc::new(mesh.clone()));
    // the orientation term's operators (used only where its weight is > 0)
    t.with_orientation_operators(4).unwrap()
}

fn small_set(k: usize, width: usize) -> Vec<TrainingShape> {
    let base = torus(1.0, 0.4, 20, 10);
    [0.0, 0.25, 0.5, 0.75]
        .iter()
        .enumerate()
        .map(|(i, a)| synthetic(&format!("torus{i}"), &base, &bend(&base, *a), k, width))
        .collect()
}

fn random_idx(rng: &mut ChaCha8Rng, n: usize, m: usize) -> Vec<usize> {
    rand::seq::index::sample(rng, n, m).into_vec()
}

fn scalar(t: &Tensor<1>) -> f64 {
    tensor_values(t)[0] as f64
}

// ---------- the basis we test on is right ----------

#[test]
fn synthetic_basis_is_m_orthonormal_and_sphere_spectrum_is_close() {
    let (w, mass) = cotan_dense(&icosphere(3));
    let (evals, phi) = eigen_dense(&w, &mass, 16);
    let n = mass.len();
    let mut worst: f64 = 0.0;
    for a in 0..16 {
        for b in 0..16 {
            let g: f64 = (0..n).map(|i| phi[(i, a)] * mass[i] * phi[(i, b)]).sum();
            worst = worst.max((g - if a == b { 1.0 } else { 0.0 }).abs());
        }
    }
    assert!(worst < 1e-9, "Phi^T M Phi - I = {worst}");
    // Unit-area sphere: radius^2 = 1/(4 pi), eigenvalues l(l+1) 4 pi.
    let exact = [0.0, 2.0, 2.0, 2.0, 6.0, 6.0, 6.0, 6.0, 6.0];
    for (l, e) in exact.iter().enumerate() {
        let want = e * 4.0 * std::f64::consts::PI;
        assert!(
            (evals[l] - want).abs() < 0.02 * want.max(1.0),
            "lambda_{l} = {} vs {want}",
            evals[l]
        );
    }
    assert_eq!(
        k_eff(&evals, 1.0 / (2.0 * 4.0 * std::f64::consts::PI) * 0.99),
        4
    );
}

// ---------- functional-map layer ----------

#[test]
fn fmap_recovers_exact_map_and_matches_dense_least_squares() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (k, d) = (6, 15);
    let a = Mat::from_fn(k, d, |_, _| rng.random_range(-1.0..1.0));
    let c0 = Mat::from_fn(k, k, |_, _| rng.random_range(-1.0..1.0));
    let b = &c0 * &a;
    let c = functional_map_host(a.as_ref(), b.as_ref(), None).unwrap().c;
    // exact up to the relative ridge (eps = RIDGE x the mean eigenvalue of A A^T; here cond(A A^T)
    // is O(10), so the shrinkage of C is O(10 RIDGE))
    let ridge = heatcorr::fmnet::fmap_layer::RIDGE;
    assert!(
        (&c - &c0).norm_max() < 10.0 * ridge,
        "{}",
        (&c - &c0).norm_max()
    );
    // Noisy B: compare with the normal equations solved by plain Gaussian elimination.
    let bn = Mat::from_fn(k, d, |i, j| b[(i, j)] + rng.random_range(-0.3..0.3));
    let evx: Vec<f64> = (0..k).map(|i| (i * i) as f64).collect();
    let evy: Vec<f64> = (0..k).map(|i| (i * i) as f64 * 1.1 + 0.5).collect();
    for lam in [0.0, 0.7] {
        let reg = (lam > 0.0).then_some(LaplacianReg {
            lambda: lam,
            evals_x: &evx,
            evals_y: &evy,
        });
        let c = functional_map_host(a.as_ref(), bn.as_ref(), reg).unwrap().c;
        let (mx, my) = normalised_eigenvalues(&evx, &evy);
        for i in 0..k {
            // (A A^T + lam diag_j((my_i - mx_j)^2)) c_i = A b_i
            let mut m = vec![vec![0.0; k + 1]; k];
            let trace: f64 = (0..k)
                .map(|p| (0..d).map(|s| a[(p, s)] * a[(p, s)]).sum::<f64>())
                .sum();
            let eps = heatcorr::fmnet::fmap_layer::RIDGE * trace / k as f64;
            for p in 0..k {
                for q in 0..k {
                    m[p][q] = (0..d).map(|s| a[(p, s)] * a[(q, s)]).sum::<f64>();
                }
                m[p][p] += eps + lam * (my[i] - mx[p]).powi(2);
                m[p][k] = (0..d).map(|s| a[(p, s)] * bn[(i, s)]).sum::<f64>();
            }
            let x = gauss(m);
            for j in 0..k {
                assert!(
                    (c[(i, j)] - x[j]).abs() < 1e-9,
                    "lam {lam} C[{i},{j}] {} vs {}",
                    c[(i, j)],
                    x[j]
                );
            }
        }
    }
    // Rank-deficient A (rank 1): the ridge keeps the solve defined and finite, not a panic.
    let a1 = Mat::from_fn(k, d, |i, j| (i + 1) as f64 * (j as f64).sin());
    let c1 = functional_map_host(a1.as_ref(), b.as_ref(), None)
        .unwrap()
        .c;
    assert!(c1.norm_max().is_finite());
    // A = 0 carries no information at all: a typed error.
    let a0 = Mat::<f64>::zeros(k, d);
    assert!(matches!(
        functional_map_host(a0.as_ref(), b.as_ref(), None),
        Err(FmNetError::SingularFmap)
    ));
}

/// The orientation-aware solve (conjugate gradients on coupled normal equations) against the same
/// minimiser built densely: with vec() stacking columns, `vec(C A) = (A^T kron I) vec C`,
/// `vec(C D) = (D^T kron I) vec C` and `vec(D C) = (I kron D) vec C`, so the k^2 x k^2 normal
/// equations are `[(S kron I) + (w/d) sum_i M_i^T M_i] vec C = vec(B A^T)`,
/// `M_i = (D^X_i^T kron I) - (I kron D^Y_i)`, solved by Gaussian elimination.
#[test]
fn oriented_fmap_matches_the_dense_minimiser_and_lowers_the_penalty() {
    use heatcorr::fmnet::fmap_layer::{functional_map_oriented, ridge};
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (k, width, d) = (5, 12, 3);
    let a = Mat::from_fn(k, width, |_, _| rng.random_range(-1.0..1.0));
    let b = Mat::from_fn(k, width, |_, _| rng.random_range(-1.0..1.0));
    let ops = |rng: &mut ChaCha8Rng| -> Vec<Mat<f64>> {
        (0..d)
            .map(|_| Mat::from_fn(k, k, |_, _| rng.random_range(-1.0..1.0)))
            .collect()
    };
    let (ox, oy) = (ops(&mut rng), ops(&mut rng));
    let penalty = |c: &Mat<f64>| -> f64 {
        ox.iter()
            .zip(&oy)
            .map(|(dx, dy)| (c * dx - dy * c).squared_norm_l2())
            .sum::<f64>()
    };
    let plain = functional_map_host(a.as_ref(), b.as_ref(), None).unwrap().c;
    let (c0, it0) = functional_map_oriented(a.as_ref(), b.as_ref(), &ox, &oy, 0.0).unwrap();
    assert_eq!(it0, 0);
    assert!((&c0 - &plain).norm_max() == 0.0);
    let mut s = &a * a.transpose();
    let eps = ridge(&s);
    let trace: f64 = (0..k).map(|i| s[(i, i)]).sum();
    for i in 0..k {
        s[(i, i)] += eps;
    }
    let rhs = &b * a.transpose();
    let mut last_penalty = penalty(&plain);
    for weight in [0.05, 1.0, 20.0] {
        let (c, iterations) =
            functional_map_oriented(a.as_ref(), b.as_ref(), &ox, &oy, weight).unwrap();
        let w = weight * trace / k as f64 / d as f64;
        let n = k * k;
        // dense normal equations, index (i, j) of C at i + k j
        let mut m = vec![vec![0.0; n + 1]; n];
        let kron = |left: &Mat<f64>, right: &Mat<f64>| {
            Mat::from_fn(n, n, |r, c| left[(r / k, c / k)] * right[(r % k, c % k)])
        };
        let eye = Mat::<f64>::identity(k, k);
        let mut normal = kron(&s, &eye);
        for (dx, dy) in ox.iter().zip(&oy) {
            let mi = kron(&dx.transpose().to_owned(), &eye) - kron(&eye, dy);
            normal += faer::Scale(w) * (mi.transpose() * &mi);
        }
        for r in 0..n {
            for c in 0..n {
                m[r][c] = normal[(r, c)];
            }
            m[r][n] = rhs[(r % k, r / k)];
        }
        let x = gauss(m);
        let dense = Mat::from_fn(k, k, |i, j| x[i + k * j]);
        let err = (&c - &dense).norm_max() / dense.norm_max();
        println!("weight {weight}: {iterations} iterations, relative error {err:.1e}");
        assert!(err < 1e-7, "weight {weight}: {err}");
        // a larger weight trades descriptor preservation for commutativity
        let p = penalty(&c);
        assert!(
            p < last_penalty,
            "weight {weight}: penalty {p} >= {last_penalty}"
        );
        last_penalty = p;
    }
    assert!(functional_map_oriented(a.as_ref(), b.as_ref(), &ox, &oy, -1.0).is_err());
    assert!(functional_map_oriented(a.as_ref(), b.as_ref(), &ox[..2], &oy, 1.0).is_err());
}

fn gauss(mut m: Vec<Vec<f64>>) -> Vec<f64> {
    let k = m.len();
    for c in 0..k {
        let p = (c..k)
            .max_by(|&x, &y| m[x][c].abs().total_cmp(&m[y][c].abs()))
            .unwrap();
        m.swap(c, p);
        for r in 0..k {
            if r != c {
                let f = m[r][c] / m[c][c];
                for q in c..=k {
                    m[r][q] -= f * m[c][q];
                }
            }
        }
    }
    (0..k).map(|i| m[i][k] / m[i][i]).collect()
}

/// Central differences (h = 1e-5) of `f(A, B)` in every entry of A and B against the gradients
/// `ga`, `gb`: the worst error relative to `1 + |fd|`, and the largest |fd| (that the objective
/// depends on A and B at all).
fn central_difference_error(
    a: &Mat<f64>,
    b: &Mat<f64>,
    ga: &Mat<f64>,
    gb: &Mat<f64>,
    f: impl Fn(&Mat<f64>, &Mat<f64>) -> f64,
) -> (f64, f64) {
    let h = 1e-5;
    let (mut worst, mut largest): (f64, f64) = (0.0, 0.0);
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            let (mut ap, mut am) = (a.clone(), a.clone());
            ap[(i, j)] += h;
            am[(i, j)] -= h;
            let fd_a = (f(&ap, b) - f(&am, b)) / (2.0 * h);
            let (mut bp, mut bm) = (b.clone(), b.clone());
            bp[(i, j)] += h;
            bm[(i, j)] -= h;
            let fd_b = (f(a, &bp) - f(a, &bm)) / (2.0 * h);
            worst = worst.max((fd_a - ga[(i, j)]).abs() / (1.0 + fd_a.abs()));
            worst = worst.max((fd_b - gb[(i, j)]).abs() / (1.0 + fd_b.abs()));
            largest = largest.max(fd_a.abs()).max(fd_b.abs());
        }
    }
    (worst, largest)
}

/// The layer's backward pass against central differences of the host solve (f64), for
/// L = sum(C o W) with a fixed random W, with and without the Laplacian regulariser.
#[test]
fn fmap_layer_gradient_matches_finite_differences() {
    let dev = Device::flex().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (k, d) = (5, 9);
    let a = Mat::from_fn(k, d, |_, _| rng.random_range(-1.0..1.0));
    let b = Mat::from_fn(k, d, |_, _| rng.random_range(-1.0..1.0));
    let wts = Mat::from_fn(k, k, |_, _| rng.random_range(-1.0..1.0));
    let evx: Vec<f64> = (0..k).map(|i| (i * i) as f64).collect();
    let evy: Vec<f64> = (0..k).map(|i| (i * i + 1) as f64).collect();
    for lam in [0.0, 0.5] {
        let reg = (lam > 0.0).then_some(LaplacianReg {
            lambda: lam,
            evals_x: &evx,
            evals_y: &evy,
        });
        let at = mat_to_tensor(a.as_ref(), &dev).require_grad();
        let bt = mat_to_tensor(b.as_ref(), &dev).require_grad();
        let c = functional_map(at.clone(), bt.clone(), reg).unwrap();
        let loss = (c * mat_to_tensor(wts.as_ref(), &dev)).sum();
        let g = loss.backward();
        let ga = tensor_to_mat(&at.grad(&g).unwrap());
        let gb = tensor_to_mat(&bt.grad(&g).unwrap());
        let f = |a: &Mat<f64>, b: &Mat<f64>| {
            let c = functional_map_host(a.as_ref(), b.as_ref(), reg).unwrap().c;
            (0..k)
                .flat_map(|i| (0..k).map(move |j| (i, j)))
                .map(|(i, j)| c[(i, j)] * wts[(i, j)])
                .sum::<f64>()
        };
        let (worst, _) = central_difference_error(&a, &b, &ga, &gb, f);
        println!("fmap layer gradient, lam {lam}: worst relative error {worst:.2e}");
        assert!(worst < 2e-3, "lam {lam}: {worst}");
    }
}

/// The orientation-aware solve's backward pass (adjoint solve, [`OrientedFmap::pullback`]) against
/// central differences of the host solve (f64), for the nonlinear `L = sum(C o W) + sum(C^2) / 2`
/// (so that dL/dC depends on C), at three weights; the ridge's and the weight's dependence on
/// `tr(A A^T)` are part of the function differentiated.
#[test]
fn oriented_fmap_gradient_matches_finite_differences() {
    use heatcorr::fmnet::fmap_layer::{functional_map_oriented, functional_map_oriented_diff};
    let dev = Device::flex().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (k, d, pairs) = (5, 9, 3);
    let a = Mat::from_fn(k, d, |_, _| rng.random_range(-1.0..1.0));
    let b = Mat::from_fn(k, d, |_, _| rng.random_range(-1.0..1.0));
    let wts = Mat::from_fn(k, k, |_, _| rng.random_range(-1.0..1.0));
    let ops = |rng: &mut ChaCha8Rng| -> Vec<Mat<f64>> {
        (0..pairs)
            .map(|_| Mat::from_fn(k, k, |_, _| rng.random_range(-1.0..1.0)))
            .collect()
    };
    let (ox, oy) = (ops(&mut rng), ops(&mut rng));
    let objective = |c: &Mat<f64>| -> f64 {
        (0..k)
            .flat_map(|i| (0..k).map(move |j| (i, j)))
            .map(|(i, j)| c[(i, j)] * wts[(i, j)] + 0.5 * c[(i, j)].powi(2))
            .sum::<f64>()
    };
    for weight in [0.05, 1.0, 20.0] {
        let at = mat_to_tensor(a.as_ref(), &dev).require_grad();
        let bt = mat_to_tensor(b.as_ref(), &dev).require_grad();
        let fmap = functional_map_oriented_diff(&at, &bt, &ox, &oy, weight).unwrap();
        let (c_ref, _) = functional_map_oriented(a.as_ref(), b.as_ref(), &ox, &oy, weight).unwrap();
        let value_err = (fmap.c_host() - &c_ref).norm_max() / c_ref.norm_max();
        assert!(value_err < 1e-5, "weight {weight}: value {value_err}");
        // dL/dC at C*, from a leaf
        let c_leaf = fmap.c(&dev).require_grad();
        let rest = (c_leaf.clone() * mat_to_tensor(wts.as_ref(), &dev)).sum()
            + c_leaf.clone().square().sum().mul_scalar(0.5);
        let grad_c = tensor_to_mat(&c_leaf.grad(&rest.backward()).unwrap());
        let pulled = fmap.pullback(at.clone(), bt.clone(), &grad_c).unwrap();
        // its value is the solve's residual: about zero
        assert!(scalar(&pulled).abs() < 1e-3, "{}", scalar(&pulled));
        let g = pulled.backward();
        let ga = tensor_to_mat(&at.grad(&g).unwrap());
        let gb = tensor_to_mat(&bt.grad(&g).unwrap());
        let f = |a: &Mat<f64>, b: &Mat<f64>| {
            objective(
                &functional_map_oriented(a.as_ref(), b.as_ref(), &ox, &oy, weight)
                    .unwrap()
                    .0,
            )
        };
        let (worst, largest) = central_difference_error(&a, &b, &ga, &gb, f);
        println!("oriented fmap gradient, weight {weight}: worst relative error {worst:.2e} (largest |dL/dx| {largest:.2})");
        assert!(
            largest > 1e-2,
            "weight {weight}: the objective barely depends on A, B"
        );
        assert!(worst < 2e-3, "weight {weight}: {worst}");
    }
}

// ---------- the whole objective: gradient w.r.t. the network input ----------

/// The finite-difference check's networks and objectives: plain, batch norm with every penalty, and
/// the orientation-aware solve (differentiated through its adjoint).
fn gradient_cases(width: usize) -> [(FmNetConfig, LossWeights); 3] {
    [
        (
            FmNetConfig {
                width,
                blocks: 2,
                ..Default::default()
            },
            LossWeights::default(),
        ),
        (
            FmNetConfig {
                width,
                blocks: 3,
                batch_norm: true,
                activation: Activation::Elu,
                init_seed: 4,
            },
            LossWeights {
                heat: 1.0,
                bijectivity: 0.05,
                orthogonality: 0.05,
                laplacian: 0.05,
                fmap_lambda: 1e-2,
                orientation: 0.05,
                fmap_orientation: 0.0,
                twin: 0.0,
            },
        ),
        // the orientation-aware solve, differentiated through its adjoint
        (
            FmNetConfig {
                width,
                blocks: 2,
                batch_norm: true,
                activation: Activation::Elu,
                init_seed: 6,
            },
            LossWeights {
                orientation: 0.05,
                fmap_orientation: 0.5,
                ..Default::default()
            },
        ),
    ]
}

/// Unit directions for a directional-derivative check of gradient `gv`: the normalised gradient
/// itself (derivative |g| if and only if the backward pass agrees with the forward one; the signal
/// is largest there), the three single entries of largest gradient, then two random directions.
fn probe_directions(gv: &[f32], gnorm: f64, rng: &mut ChaCha8Rng) -> Vec<Vec<f32>> {
    let mut directions: Vec<Vec<f32>> =
        vec![gv.iter().map(|g| (*g as f64 / gnorm) as f32).collect()];
    // the three single entries of largest gradient
    let mut order: Vec<usize> = (0..gv.len()).collect();
    order.sort_by(|&a, &b| gv[b].abs().total_cmp(&gv[a].abs()));
    for &e in &order[..3] {
        let mut v = vec![0f32; gv.len()];
        v[e] = 1.0;
        directions.push(v);
    }
    for _ in 0..2 {
        let v: Vec<f32> = (0..gv.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        directions.push(v.iter().map(|x| x / n).collect());
    }
    directions
}

/// d loss / d descriptors by backpropagation through the network, the fmap solve, the soft map and the
/// losses, against finite differences of the f32 forward pass along unit directions: the gradient's own
/// direction (where the derivative must equal |g|), the three most sensitive single entries and two
/// random directions. f32: a fourth-order central stencil with h = 1e-2 (descriptors ~0.5) keeps
/// truncation O(h^4); the remaining f32 rounding of the loss gives a noise floor of about 1e-4 absolute
/// (~4e-4 |g|), so errors are bounded by 1.5e-3 |g|. A backward pass that missed the solve (C constant)
/// would give zero, a wrong sign or factor an O(1) |g| error.
#[test]
fn whole_loss_gradient_wrt_input_matches_finite_differences() {
    let dev = Device::flex().autodiff();
    let (k, width) = (10, 24);
    let shapes = small_set(k, width);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let cases = gradient_cases(width);
    for (cfg, w) in cases {
        let net = FmNet::init(&cfg, &dev).unwrap();
        let sx = random_idx(&mut rng, shapes[0].n(), 90);
        let sy = random_idx(&mut rng, shapes[2].n(), 110);
        let x = SpectralSlice::subset(&shapes[0], &sx, &dev).unwrap();
        let y = SpectralSlice::subset(&shapes[2], &sy, &dev).unwrap();
        let t = 0.02;
        let x_in = x.desc.clone().require_grad();
        let xg = SpectralSlice {
            desc: x_in.clone(),
            ..x.clone()
        };
        let (loss, parts) = pair_objective(&net, &cfg, &xg, &y, t, &w).unwrap();
        let g = x_in.grad(&loss.backward()).unwrap();
        let gv = tensor_values(&g);
        let base = tensor_values(&x.desc);
        let eval = |d: &[f32]| -> f64 {
            let xs = SpectralSlice {
                desc: Tensor::from_data(TensorData::new(d.to_vec(), [90, width]), &dev),
                ..x.clone()
            };
            pair_objective(&net, &cfg, &xs, &y, t, &w).unwrap().1.total
        };
        let h = 1e-2f32;
        let gnorm = gv.iter().map(|g| (*g as f64).powi(2)).sum::<f64>().sqrt();
        assert!(gnorm > 1e-4, "gradient vanished: |g| = {gnorm}");
        let directions = probe_directions(&gv, gnorm, &mut rng);
        let mut worst: f64 = 0.0;
        for v in &directions {
            let at = |s: f32| -> f64 {
                eval(
                    &base
                        .iter()
                        .zip(v)
                        .map(|(b, v)| b + s * h * v)
                        .collect::<Vec<f32>>(),
                )
            };
            // fourth-order central stencil: truncation O(h^4), so h can be large enough for f32 rounding
            let fd = (8.0 * (at(1.0) - at(-1.0)) - (at(2.0) - at(-2.0))) / (12.0 * h as f64);
            let an: f64 = gv
                .iter()
                .zip(v)
                .map(|(g, v)| (*g as f64) * (*v as f64))
                .sum();
            // unit directions: the error relative to |g| (the f32 noise floor is ~4e-4 |g| here)
            let rel = (fd - an).abs() / gnorm;
            println!(
                "bn={} loss {:.4e} |g| {gnorm:.3e}: directional derivative fd {fd:.6e} backprop {an:.6e} |fd-bp|/|g| {rel:.2e}",
                cfg.batch_norm, parts.total
            );
            assert!(rel < 1.5e-3, "error {rel} |g|");
            worst = worst.max(rel);
        }
        println!("worst relative error {worst:.2e}");
    }
}

/// A training step with the network's passes on faer (`host_step_gradients`, what `train` runs) gives
/// the parameter gradients of burn's autodiff through the whole objective, which the test above checks
/// against finite differences; with and without batch norm and the SURFMNet penalties.
#[test]
fn host_step_gradients_match_burn_autodiff() {
    use burn::optim::GradientsParams;
    use heatcorr::fmnet::host_net::HostNet;
    use heatcorr::fmnet::train::{host_step_gradients, SlicePair};
    let dev = Device::flex().autodiff();
    let (k, width) = (10, 24);
    let shapes = small_set(k, width);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let penalties = LossWeights {
        heat: 1.0,
        bijectivity: 0.05,
        orthogonality: 0.05,
        laplacian: 0.05,
        fmap_lambda: 1e-2,
        orientation: 0.05,
        fmap_orientation: 0.0,
        twin: 0.0,
    };
    for (bn, w) in [(false, LossWeights::default()), (true, penalties)] {
        let cfg = FmNetConfig {
            width,
            blocks: 3,
            batch_norm: bn,
            init_seed: 2,
            ..Default::default()
        };
        let net = FmNet::init(&cfg, &dev).unwrap();
        let sx = random_idx(&mut rng, shapes[1].n(), 100);
        let sy = random_idx(&mut rng, shapes[3].n(), 120);
        let x = SpectralSlice::subset(&shapes[1], &sx, &dev).unwrap();
        let y = SpectralSlice::subset(&shapes[3], &sy, &dev).unwrap();
        let t = 0.02;
        let (loss, parts) = pair_objective(&net, &cfg, &x, &y, t, &w).unwrap();
        let want = GradientsParams::from_grads(loss.backward(), &net);
        let host = HostNet::from_net(&net, &cfg);
        let (got, _, host_parts) = host_step_gradients(
            &host,
            &net,
            SlicePair {
                x,
                y,
                term: DataTerm::Heat { t },
            },
            &w,
            &dev,
        )
        .unwrap();
        let got = got.expect("a finite loss gives gradients");
        assert!(
            (host_parts.total - parts.total).abs() <= 1e-4 * parts.total.abs(),
            "loss {} (host) vs {} (burn)",
            host_parts.total,
            parts.total
        );
        assert_eq!(got.len(), want.len());
        // weights are 2-D, biases and batch-norm parameters 1-D
        let weights: Vec<_> = net
            .blocks
            .iter()
            .flat_map(|b| [b.lin1.weight.id, b.lin2.weight.id])
            .collect();
        let vals = |g: &GradientsParams, id| -> Vec<f32> {
            if weights.contains(&id) {
                tensor_values(&g.get::<2>(id).unwrap())
            } else {
                tensor_values(&g.get::<1>(id).unwrap())
            }
        };
        let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        for b in &net.blocks {
            let scale = norm(&vals(&want, b.lin1.weight.id));
            let mut ids = vec![b.lin1.weight.id, b.lin2.weight.id];
            ids.extend(b.lin1.bias.iter().chain(&b.lin2.bias).map(|p| p.id));
            for n in [&b.bn1, &b.bn2].into_iter().flatten() {
                ids.extend([n.gamma.id, n.beta.id]);
            }
            for id in ids {
                let (a, e) = (vals(&got, id), vals(&want, id));
                let diff: Vec<f32> = a.iter().zip(&e).map(|(a, e)| a - e).collect();
                // relative to the gradient, or (a bias before batch norm, exactly 0 in exact
                // arithmetic) to the scale of the block's weight gradient
                let rel = norm(&diff) / norm(&e).max(1e-3 * scale);
                assert!(
                    rel < 2e-3,
                    "bn={bn}: gradient differs by {rel:.2e} (relative)"
                );
            }
        }
    }
}

// ---------- soft map and losses against dense f64 loops ----------

#[derive(Clone)]
struct Dense {
    phi_x: Mat<f64>,
    phi_y: Mat<f64>,
    mass_x: Vec<f64>,
    ev_x: Vec<f64>,
    ev_y: Vec<f64>,
    c: Mat<f64>,
}

fn dense_case() -> Dense {
    let shapes = small_set(8, 16);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let sx = random_idx(&mut rng, shapes[1].n(), 40);
    let sy = random_idx(&mut rng, shapes[3].n(), 50);
    let phi_x = Mat::from_fn(40, 8, |i, j| shapes[1].evecs[(sx[i], j)]);
    let phi_y = Mat::from_fn(50, 8, |i, j| shapes[3].evecs[(sy[i], j)]);
    let c = Mat::from_fn(8, 8, |i, j| if i == j { if i % 3 == 1 { -1.0 } else { 1.0 } } else { 0.0 } + rng.random_range(-0.2..0.2));
    Dense {
        phi_x,
        phi_y,
        mass_x: sx.iter().map(|&i| shapes[1].mass[i]).collect(),
        ev_x: shapes[1].evals.clone(),
        ev_y: shapes[3].evals.clone(),
        c,
    }
}

/// Q by the definition: P = |Phi_Y C Phi_X^T M_X|, columns L2-normalised, squared.
fn dense_q(d: &Dense) -> Mat<f64> {
    let (my, mx, k) = (d.phi_y.nrows(), d.phi_x.nrows(), d.c.nrows());
    let mut p = Mat::zeros(my, mx);
    for y in 0..my {
        for x in 0..mx {
            let mut s = 0.0;
            for a in 0..k {
                for b in 0..k {
                    s += d.phi_y[(y, a)] * d.c[(a, b)] * d.phi_x[(x, b)] * d.mass_x[x];
                }
            }
            p[(y, x)] = s.abs();
        }
    }
    for x in 0..mx {
        let n = (0..my).map(|y| p[(y, x)] * p[(y, x)]).sum::<f64>().sqrt();
        for y in 0..my {
            p[(y, x)] = (p[(y, x)] / n).powi(2);
        }
    }
    p
}

fn dense_heat(phi: &Mat<f64>, ev: &[f64], t: f64) -> Mat<f64> {
    let m = phi.nrows();
    Mat::from_fn(m, m, |i, j| {
        (0..ev.len())
            .map(|l| (-ev[l] * t).exp() * phi[(i, l)] * phi[(j, l)])
            .sum()
    })
}

fn dense_pullback_loss(q: &Mat<f64>, kx: &Mat<f64>, ky: &Mat<f64>) -> f64 {
    let (my, mx) = (q.nrows(), q.ncols());
    let mut s = 0.0;
    for i in 0..mx {
        for j in 0..mx {
            let mut v = 0.0;
            for a in 0..my {
                for b in 0..my {
                    v += q[(a, i)] * ky[(a, b)] * q[(b, j)];
                }
            }
            s += (kx[(i, j)] - v).powi(2);
        }
    }
    s / (mx * mx) as f64
}

#[test]
fn soft_map_matches_its_definition() {
    let d = dense_case();
    let dev = Device::flex();
    let q = tensor_to_mat(&soft_correspondence(
        mat_to_tensor(d.phi_y.as_ref(), &dev),
        mat_to_tensor(d.c.as_ref(), &dev),
        mat_to_tensor(d.phi_x.as_ref(), &dev),
    ));
    let qd = dense_q(&d);
    assert!((&q - &qd).norm_max() < 1e-5, "{}", (&q - &qd).norm_max());
    for x in 0..q.ncols() {
        let s: f64 = (0..q.nrows()).map(|y| q[(y, x)]).sum();
        assert!((s - 1.0).abs() < 1e-5);
    }
}

/// The heat-kernel loss as a function of C by the definitions (f64; faer for the m x m products).
fn dense_heat_loss_of_map(d: &Dense, c: &Mat<f64>, t: f64) -> f64 {
    let q = dense_q(&Dense {
        c: c.clone(),
        ..d.clone()
    });
    let (hx, hy) = (
        dense_heat(&d.phi_x, &d.ev_x, t),
        dense_heat(&d.phi_y, &d.ev_y, t),
    );
    let pulled = q.transpose() * &hy * &q;
    let mx = d.phi_x.nrows() as f64;
    (&hx - &pulled).squared_norm_l2() / (mx * mx)
}

/// `grad` against central differences (h = 1e-5) of `f` in every entry of `c`: the worst error
/// within 1e-3 of the largest entry, which must be nonzero (the loss depends on C).
fn check_grad_in_c(c: &Mat<f64>, grad: &Mat<f64>, f: impl Fn(&Mat<f64>) -> f64) {
    let h = 1e-5;
    let (mut worst, mut largest): (f64, f64) = (0.0, 0.0);
    for i in 0..c.nrows() {
        for j in 0..c.ncols() {
            let (mut cp, mut cm) = (c.clone(), c.clone());
            cp[(i, j)] += h;
            cm[(i, j)] -= h;
            let fd = (f(&cp) - f(&cm)) / (2.0 * h);
            worst = worst.max((fd - grad[(i, j)]).abs());
            largest = largest.max(fd.abs());
        }
    }
    assert!(largest > 1e-6, "the loss depends on C");
    assert!(
        worst < 1e-3 * largest,
        "dL/dC off by {worst} (largest entry {largest})"
    );
}

/// The CPU training step's heat term (host soft map, Gram form of the loss, hand-written backward
/// pass) against the definitions: Q, the value, and dL/dC against central differences of the
/// dense f64 loss in every entry of C.
#[test]
fn host_heat_term_matches_the_definitions_and_finite_differences() {
    let d = dense_case();
    let t = 0.03;
    let soft = SoftMapHost::new(d.phi_y.as_ref(), d.c.as_ref(), d.phi_x.as_ref());
    let qd = dense_q(&d);
    let q = soft.q();
    let q_err = (0..qd.nrows())
        .flat_map(|i| (0..qd.ncols()).map(move |j| (i, j)))
        .map(|(i, j)| (q[(i, j)] as f64 - qd[(i, j)]).abs())
        .fold(0.0, f64::max);
    assert!(q_err < 1e-5, "Q off by {q_err}");
    let (value, dq) = heat_kernel_loss_host(
        q,
        (d.phi_x.as_ref(), &d.ev_x),
        (d.phi_y.as_ref(), &d.ev_y),
        t,
        true,
    );
    let dense = dense_heat_loss_of_map(&d, &d.c, t);
    assert!(
        dense > 0.0 && (value - dense).abs() < 1e-4 * dense,
        "{value} vs {dense}"
    );
    let (value_only, none) = heat_kernel_loss_host(
        q,
        (d.phi_x.as_ref(), &d.ev_x),
        (d.phi_y.as_ref(), &d.ev_y),
        t,
        false,
    );
    assert!(none.is_none() && value_only == value);
    let grad = soft.pullback(dq.expect("asked for the gradient"), d.phi_y.as_ref());
    check_grad_in_c(&d.c, &grad, |c| dense_heat_loss_of_map(&d, c, t));
}

/// The twin term's soft error on the host (host soft map, hand-written backward pass) against the
/// definition, and dL/dC against central differences of the dense f64 loss.
#[test]
fn host_supervised_term_matches_the_definitions_and_finite_differences() {
    let d = dense_case();
    let (my, mx) = (d.phi_y.nrows(), d.phi_x.nrows());
    let dgt = Mat::from_fn(my, mx, |y, x| ((y * 7 + x * 3) % 11) as f64 * 0.1);
    let cols: Vec<f32> = (0..mx)
        .flat_map(|x| (0..my).map(move |y| (x, y)))
        .map(|(x, y)| dgt[(y, x)] as f32)
        .collect();
    let dense = |c: &Mat<f64>| {
        let q = dense_q(&Dense {
            c: c.clone(),
            ..d.clone()
        });
        (0..mx)
            .map(|x| (0..my).map(|y| q[(y, x)] * dgt[(y, x)]).sum::<f64>())
            .sum::<f64>()
            / mx as f64
    };
    let soft = SoftMapHost::new(d.phi_y.as_ref(), d.c.as_ref(), d.phi_x.as_ref());
    let (value, dq) = supervised_soft_error_loss_host(soft.q(), &cols, true);
    let want = dense(&d.c);
    assert!(
        want > 0.0 && (value - want).abs() < 1e-5 * want,
        "{value} vs {want}"
    );
    let grad = soft.pullback(dq.expect("asked for the gradient"), d.phi_y.as_ref());
    check_grad_in_c(&d.c, &grad, dense);
}

/// The dense case's soft map Q by the definition, as a tensor on `dev`, and on the host.
fn dense_q_tensor(d: &Dense, dev: &Device) -> (Tensor<2>, Mat<f64>) {
    let qd = dense_q(d);
    (mat_to_tensor(qd.as_ref(), dev), qd)
}

/// ||M - I||_F^2 of a `k` x `k` matrix.
fn frob_minus_i(m: &Mat<f64>, k: usize) -> f64 {
    (0..k)
        .flat_map(|i| (0..k).map(move |j| (i, j)))
        .map(|(i, j)| (m[(i, j)] - if i == j { 1.0 } else { 0.0 }).powi(2))
        .sum::<f64>()
}

/// The size of the dense case's C, on which the penalties are checked.
const PENALTY_K: usize = 8;

/// Heat-kernel loss in low-rank form against the dense m_Y x m_Y kernel.
#[test]
fn heat_kernel_loss_matches_the_dense_kernel() {
    let d = dense_case();
    let dev = Device::flex();
    let (q, qd) = dense_q_tensor(&d, &dev);
    let t = 0.03;
    let hx = heat_kernel_restricted(mat_to_tensor(d.phi_x.as_ref(), &dev), &d.ev_x, t);
    let hx_d = dense_heat(&d.phi_x, &d.ev_x, t);
    assert!((&tensor_to_mat(&hx) - &hx_d).norm_max() < 1e-4 * hx_d.norm_max());
    let heat = scalar(&heat_kernel_loss(
        q,
        hx,
        heat_weights(mat_to_tensor(d.phi_y.as_ref(), &dev), &d.ev_y, t),
    ));
    let heat_d = dense_pullback_loss(&qd, &hx_d, &dense_heat(&d.phi_y, &d.ev_y, t));
    assert!(
        (heat - heat_d).abs() < 1e-4 * heat_d,
        "heat {heat} vs {heat_d}"
    );
}

/// Geodesic-matrix loss with arbitrary symmetric "distance" matrices against the dense sum.
#[test]
fn geodesic_matrix_loss_matches_the_dense_sum() {
    let d = dense_case();
    let dev = Device::flex();
    let (q, qd) = dense_q_tensor(&d, &dev);
    let dist =
        |m: usize, s: f64| Mat::from_fn(m, m, |i, j| ((i as f64 - j as f64) * s).abs().sqrt());
    let (dx, dy) = (dist(40, 0.3), dist(50, 0.2));
    let geo = scalar(&geodesic_matrix_loss(
        q,
        constant(dx.as_ref(), &dev),
        constant(dy.as_ref(), &dev),
    ));
    let geo_d = dense_pullback_loss(&qd, &dx, &dy);
    assert!((geo - geo_d).abs() < 1e-4 * geo_d, "geo {geo} vs {geo_d}");
}

#[test]
fn supervised_soft_error_loss_matches_the_dense_sum() {
    let d = dense_case();
    let dev = Device::flex();
    let (q, qd) = dense_q_tensor(&d, &dev);
    let dgt = Mat::from_fn(50, 40, |y, x| ((y * 7 + x * 3) % 11) as f64 * 0.1);
    let sup = scalar(&supervised_soft_error_loss(q, constant(dgt.as_ref(), &dev)));
    let sup_d: f64 = (0..40)
        .map(|x| (0..50).map(|y| qd[(y, x)] * dgt[(y, x)]).sum::<f64>())
        .sum::<f64>()
        / 40.0;
    assert!((sup - sup_d).abs() < 1e-5 * sup_d.max(1.0));
}

/// SURFMNet's bijectivity penalty ||C C2 - I||_F^2 by the matrix products.
#[test]
fn bijectivity_penalty_matches_the_matrix_products() {
    let d = dense_case();
    let dev = Device::flex();
    let k = PENALTY_K;
    let c = &d.c;
    let c2 = Mat::from_fn(k, k, |i, j| {
        c[(j, i)] * 0.9 + if i == j { 0.05 } else { 0.0 }
    });
    let ct = mat_to_tensor(c.as_ref(), &dev);
    let c2t = mat_to_tensor(c2.as_ref(), &dev);
    let bij = scalar(&bijectivity_penalty(ct, c2t));
    let bij_d = frob_minus_i(
        &Mat::from_fn(k, k, |i, j| (0..k).map(|s| c[(i, s)] * c2[(s, j)]).sum()),
        k,
    );
    assert!((bij - bij_d).abs() < 1e-4 * bij_d.max(1.0));
}

/// SURFMNet's orthogonality penalty ||C^T C - I||_F^2 by the matrix products.
#[test]
fn orthogonality_penalty_matches_the_matrix_products() {
    let d = dense_case();
    let dev = Device::flex();
    let k = PENALTY_K;
    let c = &d.c;
    let orth = scalar(&orthogonality_penalty(mat_to_tensor(c.as_ref(), &dev)));
    let orth_d = frob_minus_i(
        &Mat::from_fn(k, k, |i, j| (0..k).map(|s| c[(s, i)] * c[(s, j)]).sum()),
        k,
    );
    assert!((orth - orth_d).abs() < 1e-4 * orth_d.max(1.0));
}

/// The orientation term sum_s ||C Dx_s - Dy_s C||_F^2 / d by the matrix products.
#[test]
fn orientation_penalty_matches_the_matrix_products() {
    let d = dense_case();
    let dev = Device::flex();
    let k = PENALTY_K;
    let c = &d.c;
    let op = |s: usize, a: usize| {
        Mat::from_fn(k, k, move |i, j| {
            ((i * a + j * 5 + s) % 7) as f64 * 0.1 - 0.3
        })
    };
    let (ox, oy): (Vec<Mat<f64>>, Vec<Mat<f64>>) = (0..3).map(|s| (op(s, 3), op(s, 2))).unzip();
    let tensors = |v: &[Mat<f64>]| -> Vec<Tensor<2>> {
        v.iter().map(|m| mat_to_tensor(m.as_ref(), &dev)).collect()
    };
    let orient = scalar(&orientation_penalty(
        mat_to_tensor(c.as_ref(), &dev),
        &tensors(&ox),
        &tensors(&oy),
    ));
    let orient_d: f64 = ox
        .iter()
        .zip(&oy)
        .map(|(a, b)| {
            let r = c * a - b * c;
            r.norm_l2().powi(2)
        })
        .sum::<f64>()
        / 3.0;
    assert!(
        (orient - orient_d).abs() < 1e-4 * orient_d,
        "orientation {orient} vs {orient_d}"
    );
}

/// The Laplacian-commutativity penalty || C Lambda_X - Lambda_Y C ||_F^2 (normalised eigenvalues)
/// by the matrix products.
#[test]
fn laplacian_commutativity_penalty_matches_the_matrix_products() {
    let d = dense_case();
    let dev = Device::flex();
    let k = PENALTY_K;
    let c = &d.c;
    let lap = scalar(&laplacian_commutativity_penalty(
        mat_to_tensor(c.as_ref(), &dev),
        &d.ev_x[..k],
        &d.ev_y[..k],
    ));
    let (mx, my) = normalised_eigenvalues(&d.ev_x[..k], &d.ev_y[..k]);
    let lap_d: f64 = (0..k)
        .flat_map(|i| (0..k).map(move |j| (i, j)))
        .map(|(i, j)| (c[(i, j)] * mx[j] - my[i] * c[(i, j)]).powi(2))
        .sum();
    assert!(
        (lap - lap_d).abs() < 1e-4 * lap_d.max(1e-3),
        "lap {lap} vs {lap_d}"
    );
}

/// Heat kernel values do not depend on density: the kernel of a subset is the slice of the full one.
#[test]
fn restricted_heat_kernel_is_a_slice_of_the_full_kernel() {
    let s = &small_set(12, 8)[0];
    let dev = Device::flex();
    let full = tensor_to_mat(&heat_kernel_restricted(
        SpectralSlice::full(s, &dev).unwrap().phi,
        &s.evals,
        0.05,
    ));
    let idx = vec![5usize, 17, 3, 150, 42];
    let sub = tensor_to_mat(&heat_kernel_restricted(
        SpectralSlice::subset(s, &idx, &dev).unwrap().phi,
        &s.evals,
        0.05,
    ));
    for (a, &i) in idx.iter().enumerate() {
        for (b, &j) in idx.iter().enumerate() {
            assert!((sub[(a, b)] - full[(i, j)]).abs() < 1e-5);
        }
    }
}

// ---------- trainer, checkpoints, model files, inference ----------

fn tiny_config(iterations: usize) -> TrainConfig {
    TrainConfig {
        model: FmNetConfig {
            width: 24,
            blocks: 2,
            ..Default::default()
        },
        k: 10,
        iterations,
        subset_size: 60,
        lr: 1e-3,
        seed: 11,
        schedule: HeatSchedule::parse("0:0.05,4:0.02").unwrap(),
        weights: LossWeights {
            heat: 1.0,
            bijectivity: 0.01,
            orthogonality: 0.01,
            laplacian: 0.0,
            fmap_lambda: 1e-3,
            orientation: 0.0,
            fmap_orientation: 0.0,
            twin: 0.0,
        },
        validation_pairs: 2,
        validate_every: 2,
        checkpoint_every: 3,
        ..Default::default()
    }
}

/// A freshly initialised model of `cfg`'s network (from its init seed), made in memory.
fn untrained_model(cfg: &TrainConfig) -> FmNetModel {
    FmNetModel {
        config: cfg.model.clone(),
        k: cfg.k,
        preprocess: None,
        net: FmNet::init(&cfg.model, &Device::flex()).unwrap(),
        train: Some(cfg.clone()),
        precision: Default::default(),
        input_diffusion: None,
        weights_sha256: None,
    }
}

fn tmpdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("heatcorr-fmnet-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shapes without their meshes (and so without orientation operators).
fn without_meshes(set: &[TrainingShape]) -> Vec<TrainingShape> {
    set.iter()
        .map(|s| {
            let mut b = s.clone();
            b.mesh = None;
            b.orientation_ops = None;
            b
        })
        .collect()
}

/// The orientation term enters training: with the same seed (same initialisation and first subsets)
/// the first step's loss is the heat-kernel loss plus the weighted, positive orientation penalty,
/// and training with it stays finite. Shapes without a mesh cannot have the term: a clear error.
#[test]
fn orientation_term_enters_training_and_needs_a_mesh() {
    let shapes = small_set(10, 24);
    let (train_set, val_set) = (&shapes[..3], &shapes[2..]);
    let no = AtomicBool::new(false);
    let run = |w: f64, set: &[TrainingShape]| {
        let mut cfg = tiny_config(4);
        cfg.weights.orientation = w;
        train(set, val_set, &cfg, &TrainOptions::default(), |_| {}, &no)
    };
    let plain = run(0.0, train_set).unwrap();
    let oriented = run(0.5, train_set).unwrap();
    assert_eq!(oriented.losses.len(), 4);
    assert!(oriented.losses.iter().all(|l| l.is_finite()));
    assert!(
        oriented.losses[0] > plain.losses[0] * (1.0 + 1e-4),
        "first loss {} with the term, {} without",
        oriented.losses[0],
        plain.losses[0]
    );
    let bare = without_meshes(train_set);
    let e = run(0.5, &bare).err().expect("no mesh, no orientation term");
    assert!(e.to_string().contains("mesh"), "{e}");
}

/// Training through the orientation-aware solve: finite losses, and a first loss that differs from
/// the plain solve's (the same seed, so the same initialisation and first subsets). It needs the
/// shapes' meshes and does not combine with the bijectivity term.
#[test]
fn training_through_the_oriented_solve_runs_and_needs_its_operators() {
    let shapes = small_set(10, 24);
    let (train_set, val_set) = (&shapes[..3], &shapes[2..]);
    let no = AtomicBool::new(false);
    let run = |fmap_orientation: f64, bijectivity: f64, set: &[TrainingShape]| {
        let mut cfg = tiny_config(4);
        cfg.weights.fmap_orientation = fmap_orientation;
        cfg.weights.bijectivity = bijectivity;
        cfg.weights.fmap_lambda = 0.0;
        train(set, val_set, &cfg, &TrainOptions::default(), |_| {}, &no)
    };
    let plain = run(0.0, 0.0, train_set).unwrap();
    let oriented = run(0.5, 0.0, train_set).unwrap();
    assert_eq!(oriented.losses.len(), 4);
    assert!(oriented.losses.iter().all(|l| l.is_finite()));
    assert!(oriented.validation.iter().all(|(_, v)| v.is_finite()));
    let rel = (oriented.losses[0] - plain.losses[0]).abs() / plain.losses[0];
    assert!(
        rel > 1e-4,
        "first loss {} vs {}",
        oriented.losses[0],
        plain.losses[0]
    );
    let e = run(0.5, 0.01, train_set).err().expect("with bijectivity");
    assert!(e.to_string().contains("bijectivity"), "{e}");
    let bare = without_meshes(train_set);
    let e = run(0.5, 0.0, &bare)
        .err()
        .expect("no mesh, no oriented solve");
    assert!(e.to_string().contains("mesh"), "{e}");
}

#[test]
fn resumed_training_reproduces_the_uninterrupted_trajectory() {
    let shapes = small_set(10, 24);
    let (train_set, val_set) = (&shapes[..3], &shapes[2..]);
    let no = AtomicBool::new(false);
    let full = train(
        train_set,
        val_set,
        &tiny_config(6),
        &TrainOptions::default(),
        |_| {},
        &no,
    )
    .unwrap();
    assert_eq!(full.losses.len(), 6);
    let dir = tmpdir("resume");
    let ck = dir.join("run.ckpt");
    let opts = TrainOptions {
        checkpoint: Some(ck.clone()),
        resume: None,
        ..Default::default()
    };
    let first = train(train_set, val_set, &tiny_config(3), &opts, |_| {}, &no).unwrap();
    assert_eq!(first.iteration, 3);
    assert!(ck.exists());
    let opts = TrainOptions {
        checkpoint: None,
        resume: Some(ck.clone()),
        ..Default::default()
    };
    let mut seen = Vec::new();
    let second = train(
        train_set,
        val_set,
        &tiny_config(6),
        &opts,
        |p| seen.push((p.iteration, p.t)),
        &no,
    )
    .unwrap();
    println!(
        "uninterrupted {:?}\nresumed       {:?}",
        full.losses, second.losses
    );
    assert_eq!(second.losses.len(), 6);
    for (a, b) in full.losses.iter().zip(&second.losses) {
        assert!((a - b).abs() <= 1e-6 * a.abs(), "{a} vs {b}");
    }
    assert_eq!(seen, vec![(4, 0.05), (5, 0.02), (6, 0.02)]);
    // the validation loss at the end (first t of the schedule) agrees too
    let (va, vb) = (
        full.validation.last().unwrap(),
        second.validation.last().unwrap(),
    );
    assert_eq!(va.0, 6);
    assert!((va.1 - vb.1).abs() <= 1e-6 * va.1);
    // a checkpoint of another configuration is refused
    let mut other = tiny_config(6);
    other.lr = 1e-2;
    let opts = TrainOptions {
        checkpoint: None,
        resume: Some(ck),
        ..Default::default()
    };
    assert!(matches!(
        train(train_set, val_set, &other, &opts, |_| {}, &no),
        Err(FmNetError::Config(_))
    ));
    std::fs::remove_dir_all(dir).ok();
}

/// The network's weights as the bytes of its safetensors file.
fn weight_bytes(m: &FmNetModel) -> Vec<u8> {
    heatcorr::fmnet::model_file::net_to_safetensors(&m.net).unwrap()
}

/// The bits of every loss (NaN for a skipped step compares equal to itself).
fn loss_bits(l: &[f64]) -> Vec<u64> {
    l.iter().map(|v| v.to_bits()).collect()
}

/// A run stopped at any iteration (a checkpoint written there, the process gone) and resumed from
/// its checkpoint in a fresh call ends with exactly the weights and losses of an uninterrupted run
/// of the same seed, bit for bit, also when stopped several times; two uninterrupted runs agree bit
/// for bit to begin with (issue 29: a service job killed and resumed ended with other weights).
#[test]
fn training_stopped_and_resumed_anywhere_ends_with_the_uninterrupted_weights_bit_for_bit() {
    let shapes = small_set(10, 24);
    let (train_set, val_set) = (&shapes[..3], &shapes[2..]);
    let n = 9;
    let mut cfg = tiny_config(n);
    cfg.checkpoint_every = 4;
    let run = |opts: &TrainOptions, stop_at: Option<usize>| {
        let stop = AtomicBool::new(false);
        let out = train(
            train_set,
            val_set,
            &cfg,
            opts,
            |p| {
                if Some(p.iteration) == stop_at {
                    stop.store(true, std::sync::atomic::Ordering::Relaxed);
                }
            },
            &stop,
        )
        .unwrap();
        assert_eq!(out.cancelled, stop_at.is_some());
        out
    };
    let full = run(&TrainOptions::default(), None);
    let again = run(&TrainOptions::default(), None);
    assert!(
        weight_bytes(&full.model) == weight_bytes(&full.model),
        "one model, two files"
    );
    assert_eq!(loss_bits(&full.losses), loss_bits(&again.losses));
    assert!(
        weight_bytes(&full.model) == weight_bytes(&again.model),
        "two uninterrupted runs of one seed end with different weights"
    );
    let dir = tmpdir("resume-bits");
    // stopped once, at each iteration
    for k in 1..n {
        let ck = dir.join(format!("once-{k}.ckpt"));
        let first = TrainOptions {
            checkpoint: Some(ck.clone()),
            ..Default::default()
        };
        assert_eq!(run(&first, Some(k)).iteration, k);
        let second = TrainOptions {
            checkpoint: Some(ck.clone()),
            resume: Some(ck.clone()),
            ..Default::default()
        };
        let resumed = run(&second, None);
        assert_eq!(
            loss_bits(&resumed.losses),
            loss_bits(&full.losses),
            "stopped at {k}: losses {:?} vs {:?}",
            resumed.losses,
            full.losses
        );
        assert!(
            weight_bytes(&resumed.model) == weight_bytes(&full.model),
            "stopped at {k} and resumed: the weights differ from the uninterrupted run's"
        );
    }
    // stopped at several points in a row, each resume from the last stop's checkpoint
    let ck = dir.join("many.ckpt");
    let mut opts = TrainOptions {
        checkpoint: Some(ck.clone()),
        ..Default::default()
    };
    for k in [2, 3, 6, 7] {
        assert_eq!(run(&opts, Some(k)).iteration, k);
        opts.resume = Some(ck.clone());
    }
    let resumed = run(&opts, None);
    assert_eq!(loss_bits(&resumed.losses), loss_bits(&full.losses));
    assert!(
        weight_bytes(&resumed.model) == weight_bytes(&full.model),
        "stopped four times and resumed: the weights differ from the uninterrupted run's"
    );
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn cancellation_stops_and_checkpoints() {
    let shapes = small_set(10, 24);
    let dir = tmpdir("cancel");
    let ck = dir.join("c.ckpt");
    let flag = AtomicBool::new(false);
    let mut cfg = tiny_config(50);
    cfg.checkpoint_every = 0;
    let opts = TrainOptions {
        checkpoint: Some(ck.clone()),
        resume: None,
        ..Default::default()
    };
    let out = train(
        &shapes,
        &[],
        &cfg,
        &opts,
        |p| {
            if p.iteration == 2 {
                flag.store(true, std::sync::atomic::Ordering::Relaxed)
            }
            assert!(p.iters_per_second > 0.0 && p.eta_seconds.is_finite());
        },
        &flag,
    )
    .unwrap();
    assert!(out.cancelled);
    assert_eq!(out.iteration, 2);
    assert!(
        ck.exists(),
        "a cancelled run with a checkpoint path writes one"
    );
    // bad input: typed errors
    assert!(matches!(
        train(
            &shapes[..1],
            &[],
            &cfg,
            &TrainOptions::default(),
            |_| {},
            &flag
        ),
        Err(FmNetError::Config(_))
    ));
    let mut bad = tiny_config(5);
    bad.k = 20; // the training shapes carry 10 eigenpairs
    assert!(matches!(
        train(
            &shapes,
            &[],
            &bad,
            &TrainOptions::default(),
            |_| {},
            &AtomicBool::new(false)
        ),
        Err(FmNetError::InvalidShape(_))
    ));
    std::fs::remove_dir_all(dir).ok();
}

fn shape_of(s: &TrainingShape, mesh: &TriMesh) -> heatcorr::shape::Shape {
    use heatcorr::shape::{PreprocessParams, Shape};
    use heatcorr::spectral::{LaplacianKind, MassKind};
    Shape {
        params: PreprocessParams {
            k: s.k(),
            vertex_budget: 7000,
            shot_radius: 0.08,
            laplacian: None,
            mass: MassKind::Barycentric,
        },
        content_hash: String::new(),
        upload_vertices: s.n(),
        upload_faces: mesh.n_faces(),
        upload_lift: Vec::new(),
        processing_to_upload: (0..s.n() as u32).collect(),
        mesh: mesh.clone(),
        normalisation: heatcorr::mesh::repair::Normalisation {
            centre: [0.0; 3],
            scale: 1.0,
        },
        warnings: Vec::new(),
        laplacian: LaplacianKind::Cotan,
        mass: s.mass.clone(),
        eigenvalues: s.evals.clone(),
        eigenvectors: s.evecs.clone(),
        shot: s.desc.clone(),
        shot_invalid: vec![false; s.n()],
        orientation: None,
        network_features: None,
    }
}

/// The inference precision: f32 unless the card names another (and an f32 card does not name it, so
/// that cards written before the field load as they did); bf16 round-trips, and its features are the
/// f32 ones `f` up to bf16 rounding; an unknown precision is refused. Leaves `model` saved in f32.
fn check_the_inference_precision_round_trips(
    dir: &std::path::Path,
    model: &mut FmNetModel,
    sx: &heatcorr::shape::Shape,
    f: &Mat<f64>,
) {
    use heatcorr::fmnet::host_net::Precision;
    let loaded = load_model(dir).unwrap();
    assert_eq!(loaded.precision, Precision::F32);
    let card = std::fs::read_to_string(dir.join("card.json")).unwrap();
    assert!(!card.contains("inference_precision"), "{card}");
    // the card states the run's whole objective
    let (stated, implied) = heatcorr::fmnet::model_file::card_objectives(card.as_bytes()).unwrap();
    assert!(!stated.is_empty(), "{card}");
    assert_eq!(stated, implied);
    model.precision = Precision::Bf16;
    save_model(dir, model).unwrap();
    let bf = load_model(dir).unwrap();
    assert_eq!(bf.precision, Precision::Bf16);
    let fb = heatcorr::fmnet::infer::features(&bf, sx).unwrap();
    let rel = (&fb - f).norm_l2() / f.norm_l2();
    assert!(rel > 1e-5 && rel < 3e-2, "bf16 features {rel} from f32");
    let mut card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("card.json")).unwrap()).unwrap();
    assert_eq!(card["inference_precision"], "bf16");
    card["inference_precision"] = "f16".into();
    std::fs::write(dir.join("card.json"), card.to_string()).unwrap();
    assert!(matches!(load_model(dir), Err(FmNetError::Format(_))));
    model.precision = Precision::F32;
    save_model(dir, model).unwrap();
}

/// Tampered weights are refused: by the card's CRC-32C (new cards carry one), and in a card written
/// before the CRC by its SHA-256; a CRC that names other weights is refused even where the SHA-256
/// matches. `c1`: the functional map of `(sx, sy)` with the good weights.
fn check_tampered_weights_are_refused(
    dir: &std::path::Path,
    (sx, sy): (&heatcorr::shape::Shape, &heatcorr::shape::Shape),
    c1: &Mat<f64>,
) {
    let w = dir.join("model.safetensors");
    let good = std::fs::read(&w).unwrap();
    let card_path = dir.join("card.json");
    let mut card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&card_path).unwrap()).unwrap();
    assert_eq!(
        card["weights_crc32c"].as_u64(),
        Some(crc32c::crc32c(&good) as u64)
    );
    let mut bytes = good.clone();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&w, &bytes).unwrap();
    assert!(matches!(load_model(dir), Err(FmNetError::Format(_))));
    // ... and, in a card written before the CRC, by its SHA-256, which such a load still checks
    card.as_object_mut().unwrap().remove("weights_crc32c");
    std::fs::write(&card_path, card.to_string()).unwrap();
    assert!(matches!(load_model(dir), Err(FmNetError::Format(_))));
    std::fs::write(&w, &good).unwrap();
    let old_card = load_model(dir).unwrap();
    let c3 = heatcorr::fmnet::infer::functional_map(&old_card, sx, sy).unwrap();
    assert_eq!((c1 - &c3).norm_max(), 0.0);
    // a CRC that names other weights is refused even where the SHA-256 matches
    card["weights_crc32c"] = (crc32c::crc32c(&good) ^ 1).into();
    std::fs::write(&card_path, card.to_string()).unwrap();
    assert!(matches!(load_model(dir), Err(FmNetError::Format(_))));
}

/// Training lowers the validation loss, and the trained model's functional map between two deformed
/// copies moves towards the ground-truth map (identity correspondence): C_gt = Phi_Y^T M_Y Phi_X.
/// The model survives a save / load round trip bit for bit, and a tampered file is refused.
#[test]
fn training_helps_and_model_files_round_trip() {
    let k = 10;
    let shapes = small_set(k, 24);
    let mut cfg = tiny_config(60);
    cfg.subset_size = 120;
    cfg.lr = 3e-3;
    cfg.validate_every = 0;
    cfg.checkpoint_every = 0;
    cfg.schedule = HeatSchedule::constant(0.03).unwrap();
    let gt_error = |model: &FmNetModel| {
        let (x, y) = (&shapes[0], &shapes[3]);
        let c = heatcorr::fmnet::infer::functional_map_of(model, x, y).unwrap();
        let n = x.n();
        let cgt = Mat::from_fn(k, k, |i, j| {
            (0..n)
                .map(|v| y.evecs[(v, i)] * y.mass[v] * x.evecs[(v, j)])
                .sum::<f64>()
        });
        (&c - &cgt).norm_l2() / cgt.norm_l2()
    };
    assert_eq!(k, cfg.k);
    let untrained = untrained_model(&cfg);
    let e0 = gt_error(&untrained);
    let out = train(
        &shapes[..3],
        &shapes[1..],
        &cfg,
        &TrainOptions::default(),
        |_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    let (v0, v1) = (
        out.validation.first().unwrap().1,
        out.validation.last().unwrap().1,
    );
    let e1 = gt_error(&out.model);
    println!("validation loss {v0:.4e} -> {v1:.4e}; ||C - C_gt|| / ||C_gt|| {e0:.3} -> {e1:.3}");
    assert!(v1 < 0.9 * v0, "validation loss {v0} -> {v1}");
    assert!(
        e1 < e0,
        "C did not move towards the ground truth: {e0} -> {e1}"
    );

    let dir = tmpdir("model");
    let mut model = out.model;
    let mesh = bend(&torus(1.0, 0.4, 20, 10), 0.0);
    let sx = shape_of(&shapes[0], &mesh);
    let sy = shape_of(&shapes[3], &mesh);
    model.preprocess = Some(sx.params.clone());
    save_model(&dir, &model).unwrap();
    let loaded = load_model(&dir).unwrap();
    assert_eq!(loaded.config, model.config);
    let c1 = heatcorr::fmnet::infer::functional_map(&model, &sx, &sy).unwrap();
    let c2 = heatcorr::fmnet::infer::functional_map(&loaded, &sx, &sy).unwrap();
    assert_eq!((&c1 - &c2).norm_max(), 0.0);
    assert_eq!((c1.nrows(), c1.ncols()), (k, k));
    let f = heatcorr::fmnet::infer::features(&loaded, &sx).unwrap();
    assert_eq!((f.nrows(), f.ncols()), (shapes[0].n(), 24));
    check_the_inference_precision_round_trips(&dir, &mut model, &sx, &f);
    // shapes preprocessed otherwise are refused
    let mut other = sx.clone();
    other.params.shot_radius = 0.05;
    assert!(matches!(
        heatcorr::fmnet::infer::functional_map(&loaded, &other, &sy),
        Err(FmNetError::Config(_))
    ));
    check_tampered_weights_are_refused(&dir, (&sx, &sy), &c1);
    assert!(load_model(&dir.join("missing")).is_err());
    std::fs::remove_dir_all(dir).ok();
}

/// A model whose input is heat-diffused SHOT keeps that through training, save and load, and its
/// inference feeds the network the diffused descriptors that training saw
/// (`TrainingShape::diffuse_input`), not the raw ones; a SHOT-input card does not name the field,
/// so cards written before it load as they did.
#[test]
fn a_diffused_input_model_round_trips_and_infers_on_what_it_was_trained_on() {
    use heatcorr::descriptors::diffusion::DescriptorDiffusion;
    use heatcorr::fmnet::infer::{features, features_of, functional_map, functional_map_of};
    let k = 10;
    let d = DescriptorDiffusion { t: 0.02, beta: 0.5 };
    let shapes = small_set(k, 24);
    let diffused_set: Vec<TrainingShape> = shapes
        .iter()
        .map(|s| {
            let mut s = s.clone();
            s.diffuse_input(d);
            s
        })
        .collect();
    let mut cfg = tiny_config(2);
    cfg.input_diffusion = Some(d);
    let out = train(
        &diffused_set[..2],
        &diffused_set[2..],
        &cfg,
        &TrainOptions::default(),
        |_| {},
        &AtomicBool::new(false),
    )
    .unwrap();
    assert_eq!(out.model.input_diffusion, Some(d));

    let mesh = bend(&torus(1.0, 0.4, 20, 10), 0.0);
    let (sx, sy) = (shape_of(&shapes[0], &mesh), shape_of(&shapes[3], &mesh));
    let model = |input_diffusion| FmNetModel {
        config: cfg.model.clone(),
        k,
        preprocess: Some(sx.params.clone()),
        // one init seed: the same weights in both
        net: FmNet::init(&cfg.model, &Device::flex()).unwrap(),
        train: None,
        precision: Default::default(),
        input_diffusion,
        weights_sha256: None,
    };
    let dir = tmpdir("diffused-input");
    save_model(&dir, &model(Some(d))).unwrap();
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("card.json")).unwrap()).unwrap();
    assert_eq!(card["input_diffusion"]["t"], 0.02);
    assert_eq!(card["input_diffusion"]["beta"], 0.5);
    let loaded = load_model(&dir).unwrap();
    assert_eq!(loaded.input_diffusion, Some(d));
    let plain = model(None);
    save_model(&dir, &plain).unwrap();
    let card = std::fs::read_to_string(dir.join("card.json")).unwrap();
    assert!(!card.contains("input_diffusion"), "{card}");
    assert_eq!(load_model(&dir).unwrap().input_diffusion, None);
    std::fs::remove_dir_all(dir).ok();

    // inference on a preprocessed shape = the same weights on the diffused training shape
    let on_shape = features(&loaded, &sx).unwrap();
    let as_trained = features_of(&plain, &diffused_set[0]).unwrap();
    let raw = features(&plain, &sx).unwrap();
    let gap = (&on_shape - &as_trained).norm_max() / as_trained.norm_max();
    assert!(gap < 1e-6, "inference and training inputs differ: {gap}");
    let moved = (&on_shape - &raw).norm_l2() / raw.norm_l2();
    assert!(
        moved > 1e-2,
        "the diffusion did not reach the network: {moved}"
    );
    let c = functional_map(&loaded, &sx, &sy).unwrap();
    let c_trained = functional_map_of(&plain, &diffused_set[0], &diffused_set[3]).unwrap();
    let gap = (&c - &c_trained).norm_max() / c_trained.norm_max();
    assert!(gap < 1e-6, "functional maps differ: {gap}");

    // the loaders' path (a model's or a run's input on a preprocessed shape) gives the same rows
    for ts in [
        TrainingShape::for_model("x", &sx, &loaded).unwrap(),
        TrainingShape::with_input("x", &sx, k, Some(d)).unwrap(),
    ] {
        let diff = ts
            .desc
            .iter()
            .zip(&diffused_set[0].desc)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-6, "training input from the shape differs: {diff}");
    }
    let raw_input = TrainingShape::with_input("x", &sx, k, None).unwrap();
    assert_eq!(raw_input.desc, sx.shot);
}

// ---------- geodesic-matrix loss in the trainer, fine-tuning from base weights ----------

fn c_error_to_truth(model: &FmNetModel, x: &TrainingShape, y: &TrainingShape) -> f64 {
    let k = model.k;
    let c = heatcorr::fmnet::infer::functional_map_of(model, x, y).unwrap();
    let cgt = Mat::from_fn(k, k, |i, j| {
        (0..x.n())
            .map(|v| y.evecs[(v, i)] * y.mass[v] * x.evecs[(v, j)])
            .sum::<f64>()
    });
    (&c - &cgt).norm_l2() / cgt.norm_l2()
}

/// Trains on the first three of `shapes` (validating on `val`) and returns the mean loss of the first
/// and the last ten steps, ||C - C_gt|| / ||C_gt|| between shapes 0 and 3 before and after, and the run.
fn pooled_run(
    shapes: &[TrainingShape],
    val: &[TrainingShape],
    cfg: &TrainConfig,
) -> (f64, f64, f64, f64, TrainOutcome) {
    let untrained = untrained_model(cfg);
    let e0 = c_error_to_truth(&untrained, &shapes[0], &shapes[3]);
    let no = AtomicBool::new(false);
    let out = train(
        &shapes[..3],
        val,
        cfg,
        &TrainOptions::default(),
        |_| {},
        &no,
    )
    .unwrap();
    let e1 = c_error_to_truth(&out.model, &shapes[0], &shapes[3]);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let n = out.losses.len();
    let (l0, l1) = (mean(&out.losses[..10]), mean(&out.losses[n - 10..]));
    (l0, l1, e0, e1, out)
}

/// The pool's heat-method distances on a unit sphere against great-circle arcs.
#[test]
fn geodesic_pool_matches_great_circle_distances() {
    let mesh = icosphere(4);
    let r = {
        let p = mesh.positions[0];
        (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
    };
    let pool = GeodesicPool::compute(&mesh, 40, 3).unwrap();
    let p = pool.len();
    assert_eq!(p, 40);
    let mut worst: f64 = 0.0;
    for a in 0..p {
        assert_eq!(pool.dist[a * p + a], 0.0);
        for b in 0..p {
            assert_eq!(pool.dist[a * p + b], pool.dist[b * p + a]);
            let (u, v) = (
                mesh.positions[pool.vertices[a]],
                mesh.positions[pool.vertices[b]],
            );
            let cos = (u[0] * v[0] + u[1] * v[1] + u[2] * v[2]) / (r * r);
            let exact = r * cos.clamp(-1.0, 1.0).acos();
            if exact > 0.3 * r {
                worst = worst.max((pool.dist[a * p + b] as f64 - exact).abs() / exact);
            }
        }
    }
    // exactly the solver's symmetrised distances between the pool members
    let solver =
        heatcorr::geodesic::GeodesicSolver::new(&mesh.positions, &mesh.faces, 1.0).unwrap();
    let d = solver.distances_from(&pool.vertices).unwrap();
    for a in 0..p {
        for b in 0..p {
            let want = 0.5 * (d[(pool.vertices[b], a)] + d[(pool.vertices[a], b)]);
            assert!((pool.dist[a * p + b] as f64 - want).abs() < 1e-6 * (1.0 + want));
        }
    }
    println!("geodesic pool on a 2562-vertex sphere: worst relative error {worst:.4}");
    assert!(worst < 0.05, "worst relative error {worst}");
    // the submatrix is the pool's distances among the chosen members
    let idx = [3usize, 7, 1];
    let sub = tensor_to_mat(&pool.submatrix(&idx, &Device::flex()));
    for (i, &a) in idx.iter().enumerate() {
        for (j, &b) in idx.iter().enumerate() {
            assert_eq!(sub[(i, j)], pool.dist[a * p + b] as f64);
        }
    }
}

/// Training with the geodesic-matrix loss (Halimi et al.) lowers that loss and moves C towards the
/// ground-truth map; a run without pools is refused.
#[test]
fn geodesic_loss_training_moves_the_map_towards_the_truth() {
    let k = 10;
    let base = torus(1.0, 0.4, 20, 10);
    let bends = [0.0, 0.25, 0.5, 0.75];
    let plain = small_set(k, 24);
    let shapes: Vec<TrainingShape> = plain
        .iter()
        .zip(bends)
        .enumerate()
        .map(|(i, (s, a))| {
            let pool = GeodesicPool::compute(&bend(&base, a), 180, i as u64).unwrap();
            s.clone().with_geodesics(pool).unwrap()
        })
        .collect();
    let mut cfg = tiny_config(60);
    cfg.subset_size = 120;
    cfg.lr = 3e-3;
    cfg.validate_every = 0;
    cfg.checkpoint_every = 0;
    cfg.validation_pairs = 2;
    cfg.loss = TrainLoss::Geodesic;
    let no = AtomicBool::new(false);
    let err = train(
        &plain[..3],
        &[],
        &cfg,
        &TrainOptions::default(),
        |_| {},
        &no,
    );
    assert!(matches!(err, Err(FmNetError::Config(_))));
    let (l0, l1, e0, e1, out) = pooled_run(&shapes, &plain[2..], &cfg);
    // held-out shapes need no pools (validation is the heat-kernel loss)
    assert_eq!(out.validation.len(), 2);
    println!("geodesic loss {l0:.4e} -> {l1:.4e}; ||C - C_gt|| / ||C_gt|| {e0:.3} -> {e1:.3}");
    assert!(l1 < 0.8 * l0, "geodesic loss {l0} -> {l1}");
    assert!(
        e1 < e0,
        "C did not move towards the ground truth: {e0} -> {e1}"
    );
}

/// A run from base weights starts exactly from them (zero iterations return them unchanged), and
/// weights of another configuration are refused.
#[test]
fn training_starts_from_base_weights() {
    let k = 10;
    let shapes = small_set(k, 24);
    let cfg = tiny_config(0);
    let other = FmNetConfig {
        width: 24,
        blocks: 2,
        init_seed: 99,
        ..Default::default()
    };
    let base = FmNet::init(&other, &Device::flex()).unwrap();
    let weights = heatcorr::fmnet::model_file::net_to_safetensors(&base).unwrap();
    let opts = TrainOptions {
        base_weights: Some(weights.clone()),
        ..Default::default()
    };
    let no = AtomicBool::new(false);
    let out = train(&shapes[..2], &[], &cfg, &opts, |_| {}, &no).unwrap();
    let desc = Tensor::<2>::from_data(
        TensorData::new(shapes[0].desc.clone(), [shapes[0].n(), 24]),
        &Device::flex(),
    );
    let act = cfg.model.activation;
    let f_base = tensor_values(&base.forward(desc.clone(), act));
    let f_out = tensor_values(&out.model.net.valid().forward(desc, act));
    assert_eq!(f_base, f_out);
    let wrong = FmNetConfig {
        width: 24,
        blocks: 3,
        ..Default::default()
    };
    let wrong_w = heatcorr::fmnet::model_file::net_to_safetensors(
        &FmNet::init(&wrong, &Device::flex()).unwrap(),
    )
    .unwrap();
    let opts = TrainOptions {
        base_weights: Some(wrong_w),
        ..Default::default()
    };
    assert!(train(&shapes[..2], &[], &cfg, &opts, |_| {}, &no).is_err());
}

/// The supervised soft-error loss on pools at corresponding vertices (the bent tori share one
/// connectivity, so vertex v is the same point on each) lowers its loss and moves C towards the
/// ground truth; pools of different lengths are refused.
#[test]
fn supervised_loss_training_moves_the_map_towards_the_truth() {
    let k = 10;
    let base = torus(1.0, 0.4, 20, 10);
    let bends = [0.0, 0.25, 0.5, 0.75];
    let plain = small_set(k, 24);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let points = random_idx(&mut rng, base.positions.len(), 180);
    let shapes: Vec<TrainingShape> = plain
        .iter()
        .zip(bends)
        .map(|(s, a)| {
            let pool = GeodesicPool::at(&bend(&base, a), points.clone()).unwrap();
            s.clone().with_geodesics(pool).unwrap()
        })
        .collect();
    let mut cfg = tiny_config(60);
    cfg.subset_size = 120;
    cfg.lr = 3e-3;
    cfg.validate_every = 0;
    cfg.checkpoint_every = 0;
    cfg.validation_pairs = 0;
    cfg.loss = TrainLoss::Supervised;
    let no = AtomicBool::new(false);
    let mut uneven = shapes[..3].to_vec();
    uneven[1] = plain[1]
        .clone()
        .with_geodesics(GeodesicPool::at(&bend(&base, 0.25), points[..150].to_vec()).unwrap())
        .unwrap();
    assert!(matches!(
        train(&uneven, &[], &cfg, &TrainOptions::default(), |_| {}, &no),
        Err(FmNetError::Config(_))
    ));
    let (l0, l1, e0, e1, _) = pooled_run(&shapes, &[], &cfg);
    println!("supervised loss {l0:.4e} -> {l1:.4e}; ||C - C_gt|| / ||C_gt|| {e0:.3} -> {e1:.3}");
    // the expected error under a k = 10 soft map has a floor (Q is blurred), so the loss falls less
    // than the map improves: C must come at least halfway to the truth
    assert!(l1 < l0, "supervised loss {l0} -> {l1}");
    assert!(
        e1 < 0.5 * e0,
        "C did not move towards the ground truth: {e0} -> {e1}"
    );
    // a repeated pool vertex is refused
    assert!(GeodesicPool::at(&base, vec![1, 2, 1]).is_err());
}

// ---------- the twin term: a shape and its connectivity twin ----------

/// The four bent tori of `small_set`, each with a twin: the same bent torus discretised on a
/// coarser grid (16 x 8 instead of 20 x 10; the descriptors are the same functions of the surface
/// point), its positions in the shape's frame as they are.
fn twinned_set(k: usize, width: usize) -> Vec<TrainingShape> {
    let coarse = torus(1.0, 0.4, 16, 8);
    small_set(k, width)
        .into_iter()
        .zip([0.0, 0.25, 0.5, 0.75])
        .map(|(s, a)| {
            let mesh = bend(&coarse, a);
            let twin = synthetic(&format!("{}~twin", s.name), &coarse, &mesh, k, width);
            s.with_twin(twin, mesh.positions.clone()).unwrap()
        })
        .collect()
}

/// The twin term's distances are the scaled Euclidean distances, m_Y x m_X.
#[test]
fn twin_distances_are_scaled_euclidean_distances() {
    use heatcorr::fmnet::data::twin_distances;
    let x = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
    let y = [[0.0, 0.0, 1.0], [3.0, 4.0, 0.0]];
    let d = twin_distances(&x, &[2, 0], &y, &[1, 0, 1], 10.0, &Device::flex());
    assert_eq!(d.dims(), [3, 2]);
    let v = tensor_values(&d);
    let want = [
        10.0 * (9.0f64 + 4.0).sqrt(),
        50.0,
        10.0 * 5.0f64.sqrt(),
        10.0,
        10.0 * 13.0f64.sqrt(),
        50.0,
    ];
    for (a, b) in v.iter().zip(want) {
        assert!((*a as f64 - b).abs() < 1e-4 * b, "{a} vs {b}");
    }
}

/// The twin term enters training as a second pair per step, drawn from its own random stream: the
/// heat-kernel pair of each step is the one a run without the term draws, so the first step's loss
/// is the plain run's plus the reported twin loss. The term alone (heat weight 0) lowers the soft
/// error between shapes and their twins; a run with the term resumes on the same trajectory; and
/// without twins the term is refused.
#[test]
fn the_twin_term_enters_training_resumes_and_lowers_the_twin_error() {
    let shapes = twinned_set(10, 24);
    let (train_set, val_set) = (&shapes[..3], &shapes[2..]);
    let no = AtomicBool::new(false);
    let plain = train(
        train_set,
        val_set,
        &tiny_config(4),
        &TrainOptions::default(),
        |_| {},
        &no,
    )
    .unwrap();
    let mut cfg = tiny_config(4);
    cfg.weights.twin = 100.0;
    let mut twin_losses = Vec::new();
    let twinned = train(
        train_set,
        val_set,
        &cfg,
        &TrainOptions::default(),
        |p| twin_losses.push(p.twin_loss),
        &no,
    )
    .unwrap();
    let t0 = twin_losses[0].expect("a twin loss on the first step");
    assert!(t0 > 0.0 && t0.is_finite());
    assert!(
        (twinned.losses[0] - (plain.losses[0] + t0)).abs() <= 1e-6 * twinned.losses[0],
        "first loss {} with the term, {} + {t0} without",
        twinned.losses[0],
        plain.losses[0]
    );
    assert!(twin_losses.iter().all(|t| t.is_some()));
    // resumed from iteration 2: the same losses
    let dir = tmpdir("twin-resume");
    let ck = dir.join("run.ckpt");
    let mut first = cfg.clone();
    first.iterations = 2;
    first.checkpoint_every = 2;
    let opts = TrainOptions {
        checkpoint: Some(ck.clone()),
        ..Default::default()
    };
    train(train_set, val_set, &first, &opts, |_| {}, &no).unwrap();
    let opts = TrainOptions {
        resume: Some(ck),
        ..Default::default()
    };
    let resumed = train(train_set, val_set, &cfg, &opts, |_| {}, &no).unwrap();
    for (a, b) in twinned.losses.iter().zip(&resumed.losses) {
        assert!((a - b).abs() <= 1e-6 * a.abs(), "{a} vs {b}");
    }
    std::fs::remove_dir_all(dir).ok();
    // the term alone lowers the twin pairs' soft error
    let mut alone = tiny_config(60);
    alone.weights.heat = 0.0;
    alone.weights.twin = 100.0;
    alone.subset_size = 120;
    alone.lr = 3e-3;
    alone.validation_pairs = 0;
    alone.checkpoint_every = 0;
    let mut seen = Vec::new();
    train(
        train_set,
        &[],
        &alone,
        &TrainOptions::default(),
        |p| seen.push(p.twin_loss.unwrap()),
        &no,
    )
    .unwrap();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (l0, l1) = (mean(&seen[..10]), mean(&seen[seen.len() - 10..]));
    println!("twin soft error x100: {l0:.3} -> {l1:.3}");
    assert!(l1 < 0.8 * l0, "twin soft error {l0} -> {l1}");
    // no twins: refused
    let bare = small_set(10, 24);
    let e = train(&bare[..3], &[], &cfg, &TrainOptions::default(), |_| {}, &no)
        .err()
        .expect("no twins, no twin term");
    assert!(e.to_string().contains("twin"), "{e}");
}

/// A loaded model knows its weights by the SHA-256 its card names (serialising them again need
/// not give the same bytes), and a single-pair fine-tune of it (`match --optimize --save-model`)
/// records it as its start; a model made in memory has no digest and records none.
#[test]
fn a_loaded_model_names_its_weights_and_a_pair_fine_tune_records_them() {
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for name in ["default", "oriented", "plain"] {
        let dir = models.join(name);
        let card: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("card.json")).unwrap()).unwrap();
        let m = load_model(&dir).unwrap();
        assert_eq!(
            m.weights_sha256.as_deref(),
            card["weights_sha256"].as_str(),
            "{name}"
        );
    }
    let cfg = tiny_config(1);
    let k = cfg.k;
    let shapes = small_set(k, cfg.model.width);
    let model = untrained_model(&cfg);
    let dir = tmpdir("pair-fine-tune-base");
    save_model(&dir, &model).unwrap();
    let loaded = load_model(&dir).unwrap();
    let sha = loaded.weights_sha256.clone().unwrap();
    let opts = PairOptimization {
        steps: 1,
        subset_size: 40,
        ..Default::default()
    };
    let no = AtomicBool::new(false);
    let (tuned, _) = optimize_pair(&loaded, &shapes[0], &shapes[1], &opts, |_| {}, &no).unwrap();
    let init = tuned.train.as_ref().unwrap().init.as_ref().unwrap();
    assert_eq!(init.weights_sha256, sha);
    assert_eq!(init.train, loaded.train);
    let (fresh, _) = optimize_pair(&model, &shapes[0], &shapes[1], &opts, |_| {}, &no).unwrap();
    assert!(fresh.train.unwrap().init.is_none());
    std::fs::remove_dir_all(&dir).ok();
}

/// `match --optimize` on a model trained with the twin term (the shipped default): the pair has no
/// connectivity twins, so the fine-tune drops that term and keeps the rest of the model's
/// objective, instead of failing.
#[test]
fn a_pair_fine_tune_of_a_twin_trained_model_drops_the_twin_term() {
    let mut cfg = tiny_config(1);
    cfg.weights.twin = 10000.0;
    let shapes = small_set(cfg.k, cfg.model.width);
    assert!(shapes[0].twin.is_none() && shapes[1].twin.is_none());
    let model = untrained_model(&cfg);
    let opts = PairOptimization {
        steps: 2,
        subset_size: 40,
        ..Default::default()
    };
    let no = AtomicBool::new(false);
    let (tuned, losses) = optimize_pair(&model, &shapes[0], &shapes[1], &opts, |_| {}, &no)
        .expect("the twin term is dropped for a single pair");
    assert_eq!(losses.len(), 2);
    assert!(losses.iter().all(|l| l.is_finite()));
    let w = &tuned.train.as_ref().unwrap().weights;
    assert_eq!(w.twin, 0.0);
    assert_eq!(
        LossWeights {
            twin: 10000.0,
            ..w.clone()
        },
        cfg.weights,
        "every other weight as the model was trained"
    );
}

/// Network features kept with a shape (`correspond::attach_network_features`, what `preprocess
/// --model` writes) are read by `correspond` under the model that computed them and give its map
/// vertex for vertex, through a shape file too; under another model (another initialisation, or
/// the same weights at another precision) they are ignored and that model's own map comes out.
/// Altered kept features change the map: they are what was read. A model made in memory has no
/// name to keep features under.
#[test]
fn network_features_kept_with_a_shape_give_the_models_map_and_only_its() {
    use heatcorr::correspond::{attach_network_features, correspond, CorrespondOptions};
    use heatcorr::fmnet::host_net::Precision;
    let cfg = tiny_config(1);
    let shapes = small_set(cfg.k, cfg.model.width);
    let mesh = bend(&torus(1.0, 0.4, 20, 10), 0.0);
    let (px, py) = (shape_of(&shapes[0], &mesh), shape_of(&shapes[3], &mesh));
    let dir = tmpdir("kept-features");
    let mut other_cfg = cfg.clone();
    other_cfg.model.init_seed += 1;
    save_model(&dir.join("a"), &untrained_model(&cfg)).unwrap();
    save_model(&dir.join("b"), &untrained_model(&other_cfg)).unwrap();
    let a = load_model(&dir.join("a")).unwrap();
    let b = load_model(&dir.join("b")).unwrap();
    let opts = CorrespondOptions::default();
    let plain_a = correspond(&a, &px, &py, &opts).unwrap();
    let plain_b = correspond(&b, &px, &py, &opts).unwrap();
    assert_ne!(
        plain_a.processing_map, plain_b.processing_map,
        "two models that agree test nothing"
    );
    assert_eq!(plain_a.features_stored, [false, false]);

    let (mut sx, mut sy) = (px.clone(), py.clone());
    attach_network_features(&a, &mut sx).unwrap();
    attach_network_features(&a, &mut sy).unwrap();
    let kept = correspond(&a, &sx, &sy, &opts).unwrap();
    assert_eq!(kept.features_stored, [true, true]);
    assert_eq!(kept.processing_map, plain_a.processing_map);
    let under_b = correspond(&b, &sx, &sy, &opts).unwrap();
    assert_eq!(under_b.features_stored, [false, false]);
    assert_eq!(under_b.processing_map, plain_b.processing_map);
    let mut a_bf16 = load_model(&dir.join("a")).unwrap();
    a_bf16.precision = Precision::Bf16;
    assert_ne!(a_bf16.feature_key(), a.feature_key());
    let bf16 = correspond(&a_bf16, &sx, &sy, &opts).unwrap();
    assert_eq!(bf16.features_stored, [false, false]);
    assert_eq!(
        bf16.processing_map,
        correspond(&a_bf16, &px, &py, &opts).unwrap().processing_map
    );

    let mut altered = sx.clone();
    let c = &mut altered.network_features.as_mut().unwrap().coefficients;
    *c = c.reverse_cols().to_owned();
    let changed = correspond(&a, &altered, &sy, &opts).unwrap();
    assert_eq!(changed.features_stored, [true, true]);
    assert_ne!(changed.processing_map, plain_a.processing_map);

    let mut in_memory = px.clone();
    assert!(attach_network_features(&untrained_model(&cfg), &mut in_memory).is_err());
    assert!(in_memory.network_features.is_none());
    std::fs::remove_dir_all(&dir).ok();
}
