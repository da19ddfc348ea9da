//! Badly shaped but valid meshes (caps, needles, triangle areas many decades apart) through the
//! eigensolver's escalation: the cotangent eigenproblem is refused on them, the default falls back to
//! the robust Laplacian and records it, an explicit `cotan` is an error that names the way out, and
//! well-shaped meshes are solved at the first run exactly as before.

use heatcorr::mesh::generate::{badly_shaped, icosphere, BadShape};
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::{repair, TriMesh};
use heatcorr::pipeline::preprocess;
use heatcorr::shape::PreprocessParams;
use heatcorr::spectral::eigen::eigenbasis_attempts;
use heatcorr::spectral::{
    cotan_stiffness, eigenbasis, lumped_mass, residual_max, robust_laplacian, EigenOptions,
    LaplacianKind, MassKind,
};

/// The always-run bad mesh: an icosphere (2562 vertices) resampled about three points down to
/// edges of 1e-11, with 400 caps of 179 degrees at the smallest vertices (about 3000 vertices,
/// triangle areas 1e13 apart).
fn bad_sphere() -> TriMesh {
    let (unit, _) = repair::normalise(&icosphere(4)).unwrap();
    badly_shaped(
        &unit,
        1,
        &BadShape {
            foci: 3,
            fine: 1e-11,
            coarse: 0.03,
            grade: 0.4,
            passes: 32,
            max_angle_deg: 179.0,
            caps: 400,
            cap_angle_deg: 179.0,
        },
    )
}

fn params(k: usize, laplacian: Option<LaplacianKind>) -> PreprocessParams {
    PreprocessParams {
        k,
        laplacian,
        ..PreprocessParams::default()
    }
}

fn max_rel_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// The processing mesh as the pipeline builds it (repaired and scaled to unit area).
fn processing_mesh(m: &TriMesh) -> TriMesh {
    repair::normalise(&repair::repair(m).unwrap().mesh)
        .unwrap()
        .0
}

#[test]
fn badly_shaped_sphere_is_refused_by_cotan_and_preprocessed_by_default() {
    let k = 30;
    let bad = bad_sphere();
    let m = processing_mesh(&bad);
    let q = heatcorr::spectral::triangle_quality(&m.positions, &m.faces);
    assert!(q.max_angle_deg > 170.0 && q.face_area_ratio > 1e8, "{q:?}");
    // what preprocessing did before the escalation: the cotangent eigenbasis, refused
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    let opts = EigenOptions {
        k,
        ..EigenOptions::default()
    };
    let err = eigenbasis(&w, &mass, &opts).unwrap_err().to_string();
    assert!(err.contains("relative residual"), "{err}");

    let bytes = io::write_mesh(&bad, Format::Ply);
    let (shape, report) =
        preprocess(&bytes, None, &params(k, None), &ReadOptions::default()).unwrap();
    assert_eq!(report.laplacian, LaplacianKind::Robust);
    assert_eq!(shape.laplacian, LaplacianKind::Robust);
    assert!(report
        .laplacian_fallback
        .as_deref()
        .unwrap()
        .contains("poorly shaped"));
    // a floor estimate above the tolerance: one cotangent run, then the robust Laplacian
    assert!(report.residual_floor_estimate > 1e-8);
    let a = &report.eigen_attempts;
    assert_eq!(a[0].laplacian, LaplacianKind::Cotan);
    assert!(a[0].run.error.is_some() && a.len() >= 2);
    assert!(a[1..].iter().all(|x| x.laplacian == LaplacianKind::Robust));
    assert!(a.last().unwrap().run.error.is_none());
    assert!(report.eigen_residual_max < 1e-8);
    // the eigenbasis is the robust Laplacian's, solved independently here
    let (wr, mr) = robust_laplacian(&m.positions, &m.faces, 1e-5).unwrap();
    let direct = eigenbasis(&wr, &mr, &opts).unwrap();
    assert!(residual_max(&wr, &mr, &direct) < 1e-8);
    assert!(max_rel_diff(&shape.eigenvalues, &direct.values) < 1e-10);
    assert_eq!(shape.mass, mr);

    // asked for cotan explicitly: the retries, then an error naming the way out
    let e = preprocess(
        &bytes,
        None,
        &params(k, Some(LaplacianKind::Cotan)),
        &ReadOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("--laplacian robust") && e.contains("4 runs"),
        "{e}"
    );
    // asked for robust: solved at once
    let (_, r) = preprocess(
        &bytes,
        None,
        &params(k, Some(LaplacianKind::Robust)),
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(r.eigen_attempts.len(), 1);
    assert!(r.laplacian_fallback.is_none());
}

#[test]
fn well_shaped_meshes_are_solved_at_the_first_run_as_before() {
    let k = 30;
    let mut sphere = icosphere(4);
    for (i, p) in sphere.positions.iter_mut().enumerate() {
        let r = 1.0 + 0.1 * (3.0 * p[0]).sin() + 1e-3 * ((i * 7919) % 13) as f64;
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    let bytes = io::write_mesh(&sphere, Format::Ply);
    let (shape, report) =
        preprocess(&bytes, None, &params(k, None), &ReadOptions::default()).unwrap();
    assert_eq!(report.laplacian, LaplacianKind::Cotan);
    assert!(report.laplacian_fallback.is_none());
    assert_eq!(report.eigen_attempts.len(), 1);
    assert!(report.residual_floor_estimate < 1e-11);
    let run = &report.eigen_attempts[0].run;
    assert_eq!((run.seed, run.error.as_ref()), (0, None));
    assert!(run.residual.unwrap() < 1e-8);
    // the same numbers as the plain first run of the solver on the same operator
    let m = processing_mesh(&sphere);
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    let opts = EigenOptions {
        k,
        ..EigenOptions::default()
    };
    let (first, runs) = eigenbasis_attempts(&w, &mass, &opts, 1);
    assert_eq!(runs.len(), 1);
    assert!(max_rel_diff(&shape.eigenvalues, &first.unwrap().values) < 1e-12);
}

#[test]
fn preprocess_command_reports_the_fallback_and_refuses_explicit_cotan() {
    let dir = std::env::temp_dir().join(format!("heatcorr-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mesh = dir.join("bad.ply");
    std::fs::write(&mesh, io::write_mesh(&bad_sphere(), Format::Ply)).unwrap();
    let bin = || std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"));
    let o = bin()
        .args(["preprocess", mesh.to_str().unwrap(), "--k", "30", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["laplacian"], "robust");
    assert!(v["laplacian_fallback"].is_string());
    let a = v["eigen_attempts"].as_array().unwrap();
    assert_eq!(a[0]["laplacian"], "cotan");
    assert!(a[0]["error"].is_string() && a[0]["subspace"].as_u64().unwrap() > 0);
    assert_eq!(a.last().unwrap()["laplacian"], "robust");
    assert!(a.last().unwrap()["residual"].as_f64().unwrap() < 1e-8);
    assert!(v["triangle_quality"]["max_angle_deg"].as_f64().unwrap() > 170.0);
    assert!(v["residual_floor_estimate"].as_f64().unwrap() > 1e-8);
    let o = bin()
        .args([
            "preprocess",
            mesh.to_str().unwrap(),
            "--k",
            "30",
            "--laplacian",
            "cotan",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--laplacian robust"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A FAUST scan resampled non-uniformly (about 8400 vertices, areas 1e11 apart, caps of 178.5
/// degrees): the cotangent eigenproblem is refused at k = 150, the default preprocesses it.
#[test]
fn faust_resampled_badly_preprocesses_by_default() {
    let Some(path) = crate::common::shared_data("faust/registrations/tr_reg_000.off") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let scan = io::read_mesh(&bytes, None, &ReadOptions::default()).unwrap();
    let (unit, _) = repair::normalise(&scan).unwrap();
    let bad = badly_shaped(
        &unit,
        1,
        &BadShape {
            foci: 8,
            fine: 1e-9,
            coarse: 0.016,
            grade: 0.4,
            passes: 24,
            max_angle_deg: 179.0,
            caps: 1000,
            cap_angle_deg: 178.5,
        },
    );
    let m = processing_mesh(&bad);
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
    let (first, _) = eigenbasis_attempts(&w, &mass, &EigenOptions::default(), 1);
    assert!(first.is_err());
    let p = PreprocessParams {
        vertex_budget: 10_000,
        ..PreprocessParams::default()
    };
    let (shape, report) = preprocess(
        &io::write_mesh(&bad, Format::Ply),
        None,
        &p,
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(shape.n_vertices(), m.positions.len());
    assert_eq!(report.laplacian, LaplacianKind::Robust);
    assert_eq!(report.eigenvalues.len(), 150);
    assert!(report.eigen_residual_max < 1e-8 && report.orthonormality_max < 1e-8);
}

/// scipy's `eigsh` (shift-invert ARPACK) on the very matrices the solver used, written as triplets
/// and the lumped mass; `None` (with a visible skip line) when scipy is not installed, which under
/// `CI=true` is a failure (`.ci/run` installs it).
fn scipy_eigenvalues(
    w: &faer::sparse::SparseColMat<usize, f64>,
    mass: &[f64],
    k: usize,
) -> Option<Result<Vec<f64>, String>> {
    use std::fmt::Write;
    let dir = std::env::temp_dir().join(format!(
        "heatcorr-scipy-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let (cp, ri, val) = (w.symbolic().col_ptr(), w.symbolic().row_idx(), w.val());
    let mut text = String::new();
    for j in 0..w.ncols() {
        for p in cp[j]..cp[j + 1] {
            writeln!(text, "{} {j} {:.17e}", ri[p], val[p]).unwrap();
        }
    }
    std::fs::write(dir.join("w.txt"), text).unwrap();
    let m: String = mass.iter().map(|x| format!("{x:.17e}\n")).collect();
    std::fs::write(dir.join("m.txt"), m).unwrap();
    let script = format!(
        "import sys, numpy as np\n\
         try:\n    import scipy.sparse as sp, scipy.sparse.linalg as sl\n\
         except ImportError:\n    print('NO-SCIPY'); sys.exit(0)\n\
         t = np.loadtxt(sys.argv[1] + '/w.txt'); m = np.loadtxt(sys.argv[1] + '/m.txt')\n\
         n = len(m)\n\
         W = sp.csc_matrix((t[:, 2], (t[:, 0].astype(int), t[:, 1].astype(int))), shape=(n, n))\n\
         try:\n    v = sl.eigsh(W, k={k}, M=sp.diags(m).tocsc(), sigma=-1e-8, which='LM', tol=1e-12, return_eigenvectors=False)\n\
         except Exception as e:\n    print('FAILED', str(e).replace(chr(10), ' ')); sys.exit(0)\n\
         print(' '.join('%.17e' % x for x in np.sort(v)))\n"
    );
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(&script)
        .arg(&dir)
        .output();
    std::fs::remove_dir_all(&dir).ok();
    let out = match out {
        Ok(o) => String::from_utf8_lossy(&o.stdout).trim().to_string(),
        Err(e) => format!("NO-SCIPY {e}"),
    };
    if out.starts_with("NO-SCIPY") {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "scipy is needed under CI ({out})"
        );
        crate::common::skip("python3 with numpy and scipy is not installed");
        return None;
    }
    if let Some(why) = out.strip_prefix("FAILED") {
        return Some(Err(why.trim().to_string()));
    }
    Some(Ok(out
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect()))
}

/// Where scipy converges on the same matrices, the eigenvalues the escalation ends with equal its
/// own (the robust Laplacian of the bad sphere, and the cotangent Laplacian of a well-shaped mesh).
#[test]
fn eigenvalues_equal_scipys_for_the_same_laplacian() {
    let k = 30;
    let opts = EigenOptions {
        k,
        ..EigenOptions::default()
    };
    let bad = processing_mesh(&bad_sphere());
    let (wr, mr) = robust_laplacian(&bad.positions, &bad.faces, 1e-5).unwrap();
    // well shaped and without the sphere's symmetries (whose multiplets a cut at k may split
    // differently in two solvers)
    let mut lumpy = icosphere(4);
    for p in lumpy.positions.iter_mut() {
        let r = 1.0 + 0.25 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    let good = processing_mesh(&lumpy);
    let wc = cotan_stiffness(&good.positions, &good.faces).unwrap();
    let mc = lumped_mass(&good.positions, &good.faces, MassKind::Barycentric).unwrap();
    for (what, w, m) in [
        ("robust, bad sphere", &wr, &mr),
        ("cotan, lumpy sphere", &wc, &mc),
    ] {
        let ours = eigenbasis(w, m, &opts).unwrap().values;
        match scipy_eigenvalues(w, m, k) {
            None => return,
            Some(Err(why)) => {
                crate::common::skip(&format!("{what}: scipy did not converge: {why}"))
            }
            Some(Ok(theirs)) => {
                let d = max_rel_diff(&ours, &theirs);
                eprintln!("{what}: max relative difference to scipy {d:.2e}");
                assert!(d < 1e-6, "{what}: {d}\nours {ours:?}\nscipy {theirs:?}");
            }
        }
    }
}
