//! The preprocessing pipeline end to end: invariances through normalisation, seam welding, the shape
//! file, and the `heatcorr preprocess` command (JSON report, errors).

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::TriMesh;
use heatcorr::pipeline::{connectivity_twin, preprocess};
use heatcorr::shape::{PreprocessParams, Shape};

fn params(k: usize) -> PreprocessParams {
    PreprocessParams {
        k,
        ..PreprocessParams::default()
    }
}

fn run(mesh: &TriMesh, k: usize) -> Shape {
    let bytes = io::write_mesh(mesh, Format::Ply);
    preprocess(&bytes, None, &params(k), &ReadOptions::default())
        .unwrap()
        .0
}

/// A shape without symmetries, so eigenvalues are simple and SHOT frames well defined: a bumpy,
/// stretched icosphere with a small deterministic jitter (the icosphere's regular neighbourhoods give
/// exact ties in SHOT's sign disambiguation, where a rotation may legitimately flip the frame).
fn test_shape() -> TriMesh {
    let mut m = generate::icosphere(4);
    let mut state = 99u64;
    for p in m.positions.iter_mut() {
        let mut jitter = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.01
        };
        let r = 1.0 + 0.2 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.1 * p[2] + jitter();
        *p = [p[0] * r * 1.4, p[1] * r, p[2] * r * 0.7];
    }
    m
}

fn max_rel_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(1.0))
        .fold(0.0, f64::max)
}

#[test]
fn eigenvalues_and_shot_invariant_under_similarity_and_permutation() {
    let base = test_shape();
    let k = 30;
    let s0 = run(&base, k);
    assert!(s0.eigenvalues[0].abs() < 1e-8);
    // unit area: Weyl's law lambda_k ~ 4 pi k
    assert!(
        (s0.eigenvalues[k - 1] / (4.0 * std::f64::consts::PI * (k - 1) as f64) - 1.0).abs() < 0.5
    );

    let moved = generate::scaled(
        &generate::rigid(&base, [0.3, -1.1, 2.0], [5.0, -3.0, 0.25]),
        7.5,
    );
    let s1 = run(&moved, k);
    assert!(
        max_rel_diff(&s0.eigenvalues, &s1.eigenvalues) < 1e-8,
        "eigenvalues change under a similarity"
    );
    assert!(
        (s1.normalisation.scale * 7.5 - s0.normalisation.scale).abs()
            < 1e-9 * s0.normalisation.scale
    );
    let shot_diff = s0
        .shot
        .iter()
        .zip(&s1.shot)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        shot_diff < 1e-3,
        "SHOT changes under a similarity: {shot_diff}"
    );

    // random permutation of vertices and faces: the same values, per vertex through the permutation
    let n = base.positions.len();
    let mut perm: Vec<u32> = (0..n as u32).collect();
    let mut faces: Vec<usize> = (0..base.faces.len()).collect();
    let mut state = 12345u64;
    let mut next = |m: usize| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as usize) % m
    };
    for i in (1..n).rev() {
        perm.swap(i, next(i + 1));
    }
    for i in (1..faces.len()).rev() {
        faces.swap(i, next(i + 1));
    }
    let permuted = generate::permuted(&base, &perm, &faces);
    let s2 = run(&permuted, k);
    assert!(max_rel_diff(&s0.eigenvalues, &s2.eigenvalues) < 1e-8);
    let mut worst = 0.0f32;
    for i in 0..n {
        let j = perm[i] as usize;
        for d in 0..352 {
            worst = worst.max((s0.shot[i * 352 + d] - s2.shot[j * 352 + d]).abs());
        }
        assert_eq!(s0.shot_invalid[i], s2.shot_invalid[j]);
    }
    assert!(worst < 1e-4, "SHOT differs after permutation: {worst}");
}

#[test]
fn seam_split_mesh_has_the_welded_spectrum_and_answers_every_vertex() {
    let welded = test_shape();
    // split every vertex with x > 0.3 into a copy used by faces on one side: a UV-seam style split
    let mut split = welded.clone();
    let n = welded.positions.len();
    let mut copy_of = vec![u32::MAX; n];
    for f in split.faces.iter_mut().step_by(2) {
        for v in f.iter_mut() {
            if welded.positions[*v as usize][0] > 0.3 {
                if copy_of[*v as usize] == u32::MAX {
                    copy_of[*v as usize] = split.positions.len() as u32;
                    split.positions.push(welded.positions[*v as usize]);
                }
                *v = copy_of[*v as usize];
            }
        }
    }
    assert!(split.positions.len() > n + 50);
    let a = run(&welded, 20);
    let b = run(&split, 20);
    assert_eq!(b.n_vertices(), n, "seam copies weld back");
    assert!(max_rel_diff(&a.eigenvalues, &b.eigenvalues) < 1e-9);
    assert_eq!(b.upload_lift.len(), split.positions.len());
    for (i, &c) in copy_of.iter().enumerate() {
        if c != u32::MAX {
            let (li, lc) = (b.upload_lift[i], b.upload_lift[c as usize]);
            assert_eq!(
                li.nearest, lc.nearest,
                "a seam copy answers as its original"
            );
        }
    }
}

#[test]
fn shape_file_round_trip_from_pipeline() {
    let s = run(&test_shape(), 10);
    let r = Shape::from_bytes(&s.to_bytes()).unwrap();
    assert_eq!(r.eigenvalues, s.eigenvalues);
    assert_eq!(r.eigenvectors, s.eigenvectors);
    assert_eq!(r.shot, s.shot);
    assert_eq!(r.upload_lift, s.upload_lift);
}

fn area(m: &TriMesh) -> f64 {
    m.faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| m.positions[i as usize]);
            let (u, v) = (
                [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
                [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
            );
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
        })
        .sum()
}

/// A connectivity twin (the training's twin term): under a budget at least the shape's vertex count
/// it is the shape itself, its positions back in the shape's frame; under a smaller one it has
/// about that many vertices and unit area in its own frame, which is another than the shape's
/// (so the positions must be mapped back), and every twin vertex, mapped back, is a vertex of the
/// shape at the same place (quadric collapse keeps a subset of the vertices).
#[test]
fn connectivity_twins_keep_the_surface_in_the_shapes_frame() {
    let s = run(&test_shape(), 20);
    let (same, pos) = connectivity_twin(&s, s.n_vertices()).unwrap();
    assert_eq!(same.n_vertices(), s.n_vertices());
    assert_eq!(pos.len(), s.n_vertices());
    for (a, b) in pos.iter().zip(&s.mesh.positions) {
        assert!((0..3).all(|d| (a[d] - b[d]).abs() < 1e-9), "{a:?} vs {b:?}");
    }
    let (twin, pos) = connectivity_twin(&s, 1200).unwrap();
    assert!(
        (1100..=1300).contains(&twin.n_vertices()),
        "{}",
        twin.n_vertices()
    );
    assert_eq!(pos.len(), twin.n_vertices());
    assert!((area(&twin.mesh) - 1.0).abs() < 1e-9);
    let n = twin.normalisation;
    let moved = (n.scale - 1.0).abs() + n.centre.iter().map(|c| c.abs()).sum::<f64>();
    assert!(moved > 1e-6, "the twin's frame is the shape's: {n:?}");
    let worst = pos
        .iter()
        .map(|p| {
            s.mesh
                .positions
                .iter()
                .map(|q| (0..3).map(|d| (p[d] - q[d]).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-9,
        "a twin vertex lies {worst} from every vertex of the shape"
    );
    assert_eq!(twin.params.k, s.params.k);
}

#[test]
fn over_budget_meshes_are_simplified_and_lifted() {
    let m = test_shape(); // 2562 vertices
    let bytes = io::write_mesh(&m, Format::Obj);
    let p = PreprocessParams {
        k: 20,
        vertex_budget: 1000,
        ..PreprocessParams::default()
    };
    let (s, r) = preprocess(&bytes, None, &p, &ReadOptions::default()).unwrap();
    assert!((900..=1100).contains(&s.n_vertices()), "{}", s.n_vertices());
    assert_eq!(r.input_vertices, m.positions.len());
    assert_eq!(s.upload_lift.len(), m.positions.len());
    // every processing vertex is an uploaded vertex at the same (normalised) position
    let (c, sc) = (s.normalisation.centre, s.normalisation.scale);
    for (p, &u) in s.processing_to_upload.iter().enumerate() {
        let q = m.positions[u as usize];
        for d in 0..3 {
            assert!(((q[d] - c[d]) * sc - s.mesh.positions[p][d]).abs() < 1e-9);
        }
    }
}

#[test]
fn limits_and_parameters_are_checked() {
    let bytes = io::write_mesh(&test_shape(), Format::Off);
    let e = preprocess(
        &bytes,
        None,
        &params(10),
        &ReadOptions { max_vertices: 100 },
    )
    .unwrap_err();
    assert!(e.to_string().contains("limit"), "{e}");
    let bad = PreprocessParams {
        shot_radius: 0.0,
        ..params(10)
    };
    assert!(preprocess(&bytes, None, &bad, &ReadOptions::default()).is_err());
}

fn bin() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"))
}

/// A fresh temporary directory of this test process, with `test_shape()` in it as `shape.obj`.
fn dir_with_test_mesh(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("heatcorr-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mesh = dir.join("shape.obj");
    std::fs::write(&mesh, io::write_mesh(&test_shape(), Format::Obj)).unwrap();
    (dir, mesh)
}

#[test]
fn preprocess_command_prints_the_report_and_writes_the_shape() {
    let (dir, mesh) = dir_with_test_mesh("cli");
    let out = dir.join("shape.hcs");
    let o = bin()
        .args([
            "preprocess",
            mesh.to_str().unwrap(),
            "--k",
            "40",
            "--json",
            "--out",
            out.to_str().unwrap(),
            // 40 eigenpairs are too few for the default model's features
            "--no-features",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["input_vertices"], 2562);
    assert_eq!(v["eigenvalues"].as_array().unwrap().len(), 40);
    assert!(v["eigen_residual_max"].as_f64().unwrap() < 1e-8);
    assert!(v["orthonormality_max"].as_f64().unwrap() < 1e-8);
    for phase in [
        "load",
        "repair",
        "simplify",
        "laplacian",
        "eigen",
        "shot",
        "total",
    ] {
        assert!(v["timings_ms"][phase].as_f64().is_some(), "{phase}");
    }
    let shape = Shape::from_bytes(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(shape.k(), 40);
    // fewer eigenpairs than the shipped models read: no orientation operators unless asked for
    assert!(shape.orientation.is_none());
    let with_ops = |ok: &str| {
        bin()
            .args(["preprocess", mesh.to_str().unwrap(), "--k", "40"])
            .args([
                "--orientation-k",
                ok,
                "--no-features",
                "--out",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap()
    };
    assert!(with_ops("20").status.success());
    let shape = Shape::from_bytes(&std::fs::read(&out).unwrap()).unwrap();
    let ops = shape.orientation.as_ref().unwrap();
    assert_eq!((ops.k, ops.ops.len()), (20, 8));
    assert!(ops.ops.iter().all(|o| o.nrows() == 20 && o.ncols() == 20));
    let o = with_ops("41");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--orientation-k 41"), "{err}");
    // the refused run left the previous file as it was
    let kept = Shape::from_bytes(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(kept.orientation.as_ref().map(|o| o.k), Some(20));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `preprocess --export-mesh` writes the processing mesh: simplified to the budget, at unit area, and
/// preprocessed again it is itself; an extension that names no format is refused before any work.
#[test]
fn the_processing_mesh_is_exported_and_reads_back_as_itself() {
    let (dir, mesh) = dir_with_test_mesh("cli-export");
    // the processing mesh, exported: simplified to the budget, unit area, and read back as itself
    let exported = dir.join("processing.off");
    let prep = |mesh: &std::path::Path, budget: &str, export: Option<&std::path::Path>| {
        let mut c = bin();
        c.args(["preprocess", mesh.to_str().unwrap(), "--k", "20"])
            .args(["--vertex-budget", budget, "--json"]);
        if let Some(e) = export {
            c.args(["--export-mesh", e.to_str().unwrap()]);
        }
        c.output().unwrap()
    };
    let o = prep(&mesh, "1000", Some(&exported));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let first: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let m = io::read_mesh(
        &std::fs::read(&exported).unwrap(),
        None,
        &ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(
        m.positions.len() as u64,
        first["processing_vertices"].as_u64().unwrap()
    );
    assert!(m.positions.len() < 1100, "{}", m.positions.len());
    let area = heatcorr::mesh::repair::total_area(&m.positions, &m.faces);
    assert!((area - 1.0).abs() < 1e-9, "area {area}");
    // (the simplification may stop a few vertices above the budget: read back under the default)
    let o = prep(&exported, "8000", None);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let again: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(again["processing_vertices"], first["processing_vertices"]);
    let evals = |v: &serde_json::Value| -> Vec<f64> {
        v["eigenvalues"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    assert!(max_rel_diff(&evals(&again), &evals(&first)) < 1e-6);
    // an extension that names no format is refused before any work, and nothing is written
    let unnamed = dir.join("processing.mesh");
    let o = prep(&mesh, "1000", Some(&unnamed));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--export-mesh"), "{err}");
    assert!(!unnamed.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A bad mesh or a missing file: one plain line on stderr, a non-zero exit, no backtrace.
#[test]
fn preprocess_errors_are_one_plain_line() {
    let (dir, _mesh) = dir_with_test_mesh("cli-errors");
    // errors: one plain line on stderr, non-zero exit, no backtrace
    let bad = dir.join("bad.off");
    std::fs::write(&bad, "OFF\n3 1 0\n0 0 0\n1 0 0\n").unwrap();
    let o = bin()
        .args(["preprocess", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(!err.contains("panicked") && !err.contains("backtrace"));
    let o = bin()
        .args(["preprocess", dir.join("missing.obj").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot read"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// With --out, `preprocess` keeps the network features of the model `match` uses by default
/// (models/default), so that `match` on two such files skips the network (`features_stored`);
/// `--no-features` keeps none; a shape the model does not fit (a smaller --k) or a model that
/// cannot be used, named or by default, is an error that writes nothing.
#[test]
fn preprocess_keeps_the_default_models_features_unless_told_not_to() {
    let (dir, mesh) = dir_with_test_mesh("features");
    let run = |out: &std::path::Path, extra: &[&str], model_env: Option<&str>| {
        let mut c = bin();
        c.args(["preprocess", mesh.to_str().unwrap(), "--json", "--out"])
            .arg(out)
            .args(extra)
            .env_remove("HEATCORR_MODEL");
        if let Some(m) = model_env {
            c.env("HEATCORR_MODEL", m);
        }
        let o = c.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!err.contains("panicked"), "{err}");
        (o, err)
    };
    let stored = |p: &std::path::Path| {
        Shape::from_bytes(&std::fs::read(p).unwrap())
            .unwrap()
            .network_features
            .is_some()
    };
    let (a, b) = (dir.join("a.hcs"), dir.join("b.hcs"));
    for out in [&a, &b] {
        let (o, err) = run(out, &[], None);
        assert!(o.status.success(), "{err}");
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["network_features"], "models/default");
        assert!(stored(out));
    }
    let o = bin()
        // zoomout-select runs the network for its per-vertex features, so stored ones are read
        // without it (and with zoomout)
        .args(["match", a.to_str().unwrap(), b.to_str().unwrap(), "--json"])
        .args(["--refine", "none"])
        .env_remove("HEATCORR_MODEL")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["features_stored"]["source"], true, "{j}");
    assert_eq!(j["features_stored"]["target"], true, "{j}");

    let none = dir.join("none.hcs");
    let (o, err) = run(&none, &["--no-features"], None);
    assert!(o.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["network_features"].is_null());
    assert!(!stored(&none));
    // the default model needs 120 eigenpairs: with 40 it is an error that names --no-features,
    // and the file is left as it was
    let before_none = std::fs::read(&none).unwrap();
    let (o, err) = run(&none, &["--k", "40"], None);
    assert!(!o.status.success());
    assert!(err.contains("--no-features"), "{err}");
    assert_eq!(std::fs::read(&none).unwrap(), before_none);
    let (o, err) = run(&none, &[], Some(dir.join("no-model").to_str().unwrap()));
    assert!(!o.status.success());
    assert!(err.contains("not a model directory"), "{err}");
    assert_eq!(std::fs::read(&none).unwrap(), before_none);
    // a model named on the command line must be usable: an error, the earlier file left as it was
    let before = std::fs::read(&a).unwrap();
    let (o, err) = run(
        &a,
        &["--model", dir.join("no-model").to_str().unwrap()],
        None,
    );
    assert!(!o.status.success());
    assert!(err.contains("no-model"), "{err}");
    assert_eq!(std::fs::read(&a).unwrap(), before);
    let (o, err) = run(&a, &["--k", "40", "--model", "models/default"], None);
    assert!(!o.status.success(), "{err}");
    assert_eq!(std::fs::read(&a).unwrap(), before);
    std::fs::remove_dir_all(&dir).unwrap();
}
