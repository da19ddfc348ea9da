//! `heatcorr train --device`: the CPU path trains and records its device; a build without a GPU
//! backend answers `--device wgpu` / `--device cuda[:N]` with a plain error and a failure status, before
//! any preprocessing and without a panic; `match` with the model it writes tells shape files from
//! meshes by content; `--augment` adds a seeded, degraded copy of each training mesh.

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{self, Format};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_heatcorr"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("heatcorr-device-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Two small, different training meshes (642 vertices each): a stretched icosphere and a bent one.
fn tiny_dataset(dir: &Path) -> Vec<PathBuf> {
    let mut a = generate::icosphere(3);
    for p in a.positions.iter_mut() {
        let r = 1.0 + 0.15 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.05 * p[2];
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    let b = generate::bend(&a, 0.4);
    [("a.obj", a), ("b.obj", b)]
        .into_iter()
        .map(|(name, m)| {
            let f = dir.join(name);
            std::fs::write(&f, io::write_mesh(&m, Format::Obj)).unwrap();
            f
        })
        .collect()
}

fn train_with_device(name: &str, device: &str) -> (Output, PathBuf) {
    train_with(name, &["--device", device])
}

fn train_with(name: &str, extra: &[&str]) -> (Output, PathBuf) {
    let dir = tmpdir(name);
    let data = tiny_dataset(&dir);
    let out = dir.join("model");
    let o = bin()
        .arg("train")
        .arg("--data")
        .args(&data)
        .args(extra)
        .args([
            "--iterations",
            "2",
            "--vertices",
            "64",
            "--k",
            "24",
            "--fmap-k",
            "16",
            "--blocks",
            "1",
            "--checkpoint-every",
            "0",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    (o, out)
}

fn assert_no_panic(o: &Output) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("internal error") && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn train_on_the_cpu_device_writes_a_model_and_records_the_device() {
    let (o, out) = train_with_device("cpu", "cpu");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_no_panic(&o);
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("training.json")).unwrap()).unwrap();
    assert_eq!(summary["summary"]["device"], "cpu");
    assert_eq!(summary["summary"]["iterations"], 2);
    assert!(summary["summary"]["final_loss"]
        .as_f64()
        .unwrap()
        .is_finite());
    // the record states the whole objective and the files trained on, by digest
    let terms: Vec<&str> = summary["summary"]["objective"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["term"].as_str().unwrap())
        .collect();
    assert!(terms.contains(&"heat"), "{terms:?}");
    let dir = out.parent().unwrap();
    let files = summary["summary"]["training_files"].as_array().unwrap();
    assert_eq!(files.len(), 2);
    for (f, name) in files.iter().zip(["a.obj", "b.obj"]) {
        let folder = dir.file_name().unwrap().to_string_lossy();
        assert_eq!(f["file"], format!("{folder}/{name}"));
        let bytes = std::fs::read(dir.join(name)).unwrap();
        assert_eq!(f["sha256"], heatcorr::pipeline::content_hash(&bytes));
    }
    assert_eq!(
        summary["summary"]["validation_files"],
        serde_json::json!([])
    );
    std::fs::remove_dir_all(out.parent().unwrap()).ok();
}

/// `--augment noise:0.5,holes:10`: each of the two meshes joins the training set once more per
/// degradation (six shapes), the record lists the augmentations, and the copies are drawn from the
/// files' names: a second run finds every degraded copy in the cache under the same content.
#[test]
fn train_with_augmentations_adds_a_seeded_degraded_copy_of_each_mesh() {
    let cache = tmpdir("augment-cache");
    let cache_arg = cache.to_str().unwrap();
    let args = ["--augment", "noise:0.5,holes:10", "--cache", cache_arg];
    let cached = || std::fs::read_dir(&cache).unwrap().count();
    let (o, out) = train_with("augment", &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("(noise:0.5)") && err.contains("(holes:10)"),
        "{err}"
    );
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("training.json")).unwrap()).unwrap();
    assert_eq!(record["summary"]["training_shapes"], 6);
    assert_eq!(
        record["summary"]["augmentations"],
        serde_json::json!(["noise:0.5", "holes:10"])
    );
    assert_eq!(cached(), 6, "two meshes and four degraded copies");
    let (again, _) = train_with("augment", &args);
    assert!(again.status.success());
    assert_eq!(cached(), 6, "the same copies, so the same cache entries");
    std::fs::remove_dir_all(out.parent().unwrap()).ok();
    std::fs::remove_dir_all(&cache).ok();
}

/// `--augment` with a loss that needs each shape's own ground truth or pool is a one-line error
/// before any preprocessing; an unknown degradation is refused by the argument parser.
#[test]
fn augmentations_take_the_heat_loss_only_and_known_kinds() {
    let (o, out) = train_with(
        "augment-geodesic",
        &["--augment", "noise:0.5", "--loss", "geodesic"],
    );
    assert_eq!(o.status.code(), Some(1));
    assert_no_panic(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--augment takes the heat loss only"), "{err}");
    assert!(!out.exists());
    let (o, _) = train_with("augment-kind", &["--augment", "sideways"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown degradation"));
    for d in ["augment-geodesic", "augment-kind"] {
        std::fs::remove_dir_all(tmpdir(d)).ok();
    }
}

/// A GPU device this build lacks: exit status 1 with the rebuild hint, nothing written.
fn assert_missing_backend(name: &str, device: &str, message: &str) {
    let (o, out) = train_with_device(name, device);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_no_panic(&o);
    assert!(err.contains(&format!("heatcorr: {message}")), "{err}");
    // refused before preprocessing and before the output directory is made
    assert!(!err.contains("preprocessing"), "{err}");
    assert!(!out.exists());
    std::fs::remove_dir_all(out.parent().unwrap()).ok();
}

#[cfg(not(feature = "wgpu"))]
#[test]
fn train_device_wgpu_without_the_feature_fails_with_a_plain_message() {
    assert_missing_backend(
        "wgpu",
        "wgpu",
        "this build has no wgpu support: rebuild with --features wgpu",
    );
}

#[cfg(not(feature = "cuda"))]
#[test]
fn train_device_cuda_without_the_feature_fails_with_a_plain_message() {
    for (name, dev) in [("cuda", "cuda"), ("cuda1", "cuda:1")] {
        assert_missing_backend(
            name,
            dev,
            "this build has no cuda support: rebuild with --features cuda",
        );
    }
}

#[test]
fn train_rejects_an_unknown_device_name() {
    let (o, out) = train_with_device("unknown", "tpu");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}"); // clap's usage error
    assert_no_panic(&o);
    assert!(err.contains("unknown compute device"), "{err}");
    assert!(!out.exists());
    std::fs::remove_dir_all(out.parent().unwrap()).ok();
}

/// `train --twin`: each training mesh gets a connectivity twin (a second, simplified
/// discretisation), the run trains and its card records the weight; fractions outside (0, 1] are
/// a plain error before any preprocessing, with nothing written.
#[test]
fn train_with_twins_records_the_weight_and_checks_the_fractions() {
    let (o, out) = train_with("twin", &["--twin", "100", "--twin-fractions", "0.7"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_no_panic(&o);
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("card.json")).unwrap()).unwrap();
    assert_eq!(card["train"]["weights"]["twin"], 100.0, "{card}");
    std::fs::remove_dir_all(out.parent().unwrap()).ok();
    let (o, out) = train_with(
        "twin-bad",
        &["--twin", "100", "--twin-fractions", "0.5,1.5"],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_no_panic(&o);
    assert!(err.contains("--twin-fractions"), "{err}");
    assert!(!err.contains("preprocessing") && !out.exists(), "{err}");
    std::fs::remove_dir_all(out.parent().unwrap()).ok();
}

/// `train --init`: the card of a run that continued another model records that model (its weights'
/// SHA-256 and its own training run), so the card tells the whole history of the weights; a run
/// from scratch records none.
#[test]
fn train_from_a_base_model_records_it_in_the_card() {
    let card = |dir: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join("card.json")).unwrap()).unwrap()
    };
    let (o, base) = train_with("init-base", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let base_card = card(&base);
    assert!(base_card["train"].get("init").is_none(), "{base_card}");
    let (o, cont) = train_with(
        "init-cont",
        &["--init", base.to_str().unwrap(), "--seed", "5"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_no_panic(&o);
    let c = card(&cont);
    let init = &c["train"]["init"];
    assert_eq!(init["weights_sha256"], base_card["weights_sha256"], "{c}");
    assert_eq!(init["train"], base_card["train"], "{c}");
    assert_eq!(c["train"]["seed"], 5);
    assert_ne!(c["weights_sha256"], base_card["weights_sha256"]);
    // the recorded card still loads as a model
    heatcorr::fmnet::load_model(&cont).unwrap();
    for d in [base, cont] {
        std::fs::remove_dir_all(d.parent().unwrap()).ok();
    }
}

/// `match` with the model `train` wrote: its inputs are told by their content, not their names, so
/// a preprocessed shape file saved under another extension is read as one (the map that of the
/// meshes it came from), and a mesh named like a shape file is still preprocessed as a mesh.
#[test]
fn match_tells_shape_files_from_meshes_by_content() {
    let (o, model) = train_with("match-content", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = model.parent().unwrap().to_path_buf();
    let (a, b) = (dir.join("a.obj"), dir.join("b.obj"));
    let run = |c: &mut Command| {
        let o = c.output().unwrap();
        assert_no_panic(&o);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let map_of = |src: &Path, tgt: &Path, name: &str| {
        let out = dir.join(name);
        run(bin()
            .arg("match")
            .args(["--refine", "none"])
            .args([src, tgt])
            .arg("--model")
            .arg(&model)
            .arg("--out")
            .arg(&out));
        std::fs::read_to_string(&out).unwrap()
    };
    let from_meshes = map_of(&a, &b, "meshes.map");
    assert_eq!(from_meshes.lines().count(), 642);
    let shape_a = dir.join("a.shape");
    run(bin()
        .args(["preprocess", a.to_str().unwrap(), "--k", "24"])
        .args([
            "--orientation-k",
            "0",
            "--no-features",
            "--out",
            shape_a.to_str().unwrap(),
        ]));
    assert_eq!(map_of(&shape_a, &b, "shape.map"), from_meshes);
    let mesh_named_hcs = dir.join("b.hcs");
    std::fs::copy(&b, &mesh_named_hcs).unwrap();
    assert_eq!(map_of(&a, &mesh_named_hcs, "hcs.map"), from_meshes);
    std::fs::remove_dir_all(&dir).ok();
}

/// `match --refine none SRC TGT --partial-source --model MODEL` (and `--out OUT` when given), which
/// must not panic.
fn match_partial(src: &Path, tgt: &Path, model: &Path, out: Option<&Path>) -> Output {
    let mut c = bin();
    c.arg("match")
        .args(["--refine", "none"])
        .args([src, tgt])
        .arg("--partial-source")
        .arg("--model")
        .arg(model);
    if let Some(out) = out {
        c.arg("--out").arg(out);
    }
    let o = c.output().unwrap();
    assert_no_panic(&o);
    o
}

/// `preprocess MESH ARGS --orientation-k 0 --no-features --out OUT`, which must succeed.
fn preprocess_without_features(mesh: &Path, args: &[&str], out: &Path) {
    let o = bin()
        .arg("preprocess")
        .arg(mesh)
        .args(args)
        .args(["--orientation-k", "0", "--no-features", "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A part of the mesh file `mesh` (a geodesic ball cut away) written as `part.ply` in `dir`; its
/// path and vertex count.
fn a_part_of(mesh: &Path, dir: &Path) -> (PathBuf, usize) {
    use heatcorr::mesh::io::ReadOptions;
    let m = io::read_mesh(
        &std::fs::read(mesh).unwrap(),
        Some(Format::Obj),
        &ReadOptions::default(),
    )
    .unwrap();
    let cut = heatcorr::mesh::cut::cut_geodesic_ball(&m, 17, 0.2).unwrap();
    let part = dir.join("part.ply");
    std::fs::write(&part, io::write_mesh(&cut.mesh, Format::Ply)).unwrap();
    (part, cut.mesh.positions.len())
}

/// `match --partial-source`: a part of a mesh (a geodesic ball cut away) maps into the whole, one
/// target vertex per vertex of the part; a source preprocessed at its own unit area is refused with
/// a message, without a panic; one preprocessed with `--part-of` the whole gives the mesh's map.
#[test]
fn match_maps_a_partial_source_into_the_whole_and_needs_its_mesh() {
    let (o, model) = train_with("match-partial", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = model.parent().unwrap().to_path_buf();
    let (a, b) = (dir.join("a.obj"), dir.join("b.obj"));
    let (part, part_vertices) = a_part_of(&a, &dir);
    let out = dir.join("part.map");
    let o = match_partial(&part, &b, &model, Some(&out));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map: Vec<usize> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert_eq!(map.len(), part_vertices);
    assert!(
        map.iter().all(|&v| v < 642),
        "indices of the whole's 642 vertices"
    );
    // preprocessed at its own unit area: refused
    let shape = dir.join("part.shape");
    preprocess_without_features(&part, &["--k", "24"], &shape);
    let o = match_partial(&shape, &b, &model, None);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("at the target's scale"), "{err}");
    // preprocessed as a part of the whole (`preprocess --part-of`, match's parameters): taken as
    // it is, with the mesh file's map
    let at_whole = dir.join("part_at_whole.shape");
    preprocess_without_features(&part, &["--part-of", b.to_str().unwrap()], &at_whole);
    let out2 = dir.join("part_shape.map");
    let o = match_partial(&at_whole, &b, &model, Some(&out2));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read_to_string(&out2).unwrap(),
        std::fs::read_to_string(&out).unwrap()
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `preprocess --model` keeps the model's network features in the shape file: `match` with that
/// model reads them (`features_stored` in its JSON) and gives the map it computes from the meshes;
/// with another model (another seed) it runs its own network and gives that model's map. Without
/// --out, --model is refused with a message.
#[test]
fn match_reads_the_network_features_that_preprocess_kept_for_its_model() {
    let (o, model_a) = train_with("kept-features-a", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (o, model_b) = train_with("kept-features-b", &["--seed", "5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dir = model_a.parent().unwrap().to_path_buf();
    let (a, b) = (dir.join("a.obj"), dir.join("b.obj"));
    let ok = |c: &mut Command| {
        let o = c.output().unwrap();
        assert_no_panic(&o);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        o
    };
    let map_of = |src: &Path, tgt: &Path, model: &Path, name: &str| {
        let out = dir.join(name);
        let o = ok(bin()
            .arg("match")
            .args(["--refine", "none"])
            .args([src, tgt])
            .arg("--model")
            .arg(model)
            .arg("--json")
            .arg("--out")
            .arg(&out));
        let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let stored = &j["features_stored"];
        let stored = [stored["source"].as_bool(), stored["target"].as_bool()];
        (std::fs::read_to_string(&out).unwrap(), stored)
    };
    let (mesh_a, none) = map_of(&a, &b, &model_a, "meshes-a.map");
    assert_eq!(none, [Some(false), Some(false)]);
    let (mesh_b, _) = map_of(&a, &b, &model_b, "meshes-b.map");
    assert_ne!(mesh_a, mesh_b, "two models that agree test nothing");
    let kept = |mesh: &Path, name: &str| {
        let out = dir.join(name);
        ok(bin()
            .arg("preprocess")
            .arg(mesh)
            .args(["--k", "24", "--out", out.to_str().unwrap(), "--model"])
            .arg(&model_a));
        out
    };
    let (sa, sb) = (kept(&a, "a.shape"), kept(&b, "b.shape"));
    assert_eq!(
        map_of(&sa, &sb, &model_a, "kept-a.map"),
        (mesh_a, [Some(true), Some(true)])
    );
    assert_eq!(
        map_of(&sa, &sb, &model_b, "kept-b.map"),
        (mesh_b, [Some(false), Some(false)])
    );
    let o = bin()
        .arg("preprocess")
        .arg(&a)
        .arg("--model")
        .arg(&model_a)
        .output()
        .unwrap();
    assert_no_panic(&o);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--out"));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(model_b.parent().unwrap()).ok();
}
