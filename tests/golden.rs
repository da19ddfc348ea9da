//! Golden outputs: what the preprocessing and the matching produce today, recorded in
//! `tests/golden/outputs.json`, so that a change meant to move code without changing behaviour (issue
//! "Architecture") is checked bit for bit.
//!
//! Recorded: the shape file (eigenbasis, SHOT, orientation operators, the network's features) of two
//! generated meshes, two FAUST registrations and `meshes/cow.obj` (non-manifold: the robust
//! Laplacian on the tufted cover), and the maps of five FAUST test pairs with each refinement. The commands run with two threads. Floating point is bit-reproducible for one
//! instruction set only (faer's kernels and this crate's pick AVX-512 or AVX2 at run time), so the
//! record is kept per instruction set: where the running CPU's has one, every digest must be equal;
//! where it has none, the test says so in a visible line and checks the eigenvalues and the maps'
//! errors to a tolerance instead. `HEATCORR_BLESS_GOLDEN=1` records the running CPU's set (only
//! when the outputs are meant to change, and then the commit says why).

use crate::common::{shared_data, shipped_models, skip, TempDir};
use heatcorr::mesh::io::{read_mesh, write_mesh, Format, ReadOptions};
use serde_json::{json, Map, Value};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The five FAUST test pairs: one within a person, four across people and poses.
const PAIRS: [(u32, u32); 5] = [(80, 81), (80, 90), (83, 94), (86, 97), (89, 92)];
const REFINEMENTS: [&str; 3] = ["none", "zoomout", "zoomout-select"];

fn golden_file() -> PathBuf {
    crate::common::repo().join("tests/golden/outputs.json")
}

/// The instruction set the floating point depends on.
fn instruction_set() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "x86_64-avx512".into();
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return "x86_64-avx2".into();
        }
        "x86_64".into()
    }
    #[cfg(not(target_arch = "x86_64"))]
    std::env::consts::ARCH.to_string()
}

fn heatcorr(args: &[&str]) -> Vec<u8> {
    let o = Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .args(args)
        .current_dir(crate::common::repo())
        .env("RAYON_NUM_THREADS", "2")
        .env_remove("HEATCORR_MODEL")
        .env("HEATCORR_MODELS_DIR", shipped_models())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "heatcorr {args:?}: {err}");
    o.stdout
}

fn digest(bytes: &[u8]) -> String {
    heatcorr::pipeline::content_hash(bytes)
}

/// Preprocess `mesh` into a shape file (with the default model's features); its digest and eigenvalues.
fn shape(mesh: &Path, out: &Path) -> Value {
    let (m, o) = (mesh.to_str().unwrap(), out.to_str().unwrap());
    let report: Value =
        serde_json::from_slice(&heatcorr(&["preprocess", m, "--json", "--out", o])).unwrap();
    json!({"sha256": digest(&std::fs::read(out).unwrap()),
           "eigenvalues": report["eigenvalues"]})
}

/// The mean distance of each source vertex's image to its true image (the same vertex: FAUST
/// registrations share their vertex order), over the square root of the target's area.
fn euclidean_error(map: &[u32], target: &Path) -> f64 {
    let bytes = std::fs::read(target).unwrap();
    let t = read_mesh(&bytes, None, &ReadOptions::default()).unwrap();
    let d = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt();
    let sum: f64 = map
        .iter()
        .enumerate()
        .map(|(i, &j)| d(t.positions[i], t.positions[j as usize]))
        .sum();
    sum / map.len() as f64 / heatcorr::mesh::repair::total_area(&t.positions, &t.faces).sqrt()
}

fn map_of(source: &Path, target: &Path, refine: &str) -> Vec<u32> {
    let text = heatcorr(&[
        "match",
        source.to_str().unwrap(),
        target.to_str().unwrap(),
        "--refine",
        refine,
    ]);
    String::from_utf8(text)
        .unwrap()
        .lines()
        .map(|l| l.trim().parse().unwrap())
        .collect()
}

/// Everything recorded, computed now (`cow`: `meshes/cow.obj`, when present).
fn outputs(dir: &Path, faust: Option<&Path>, cow: Option<&Path>) -> Map<String, Value> {
    let mut out = Map::new();
    let meshes = [
        ("lumpy", crate::common::lumpy(4, 0.3)),
        ("torus", heatcorr::mesh::generate::torus(1.0, 0.35, 48, 20)),
    ];
    for (name, m) in meshes {
        let file = dir.join(format!("{name}.off"));
        std::fs::write(&file, write_mesh(&m, Format::Off)).unwrap();
        out.insert(
            format!("shape/{name}"),
            shape(&file, &dir.join(format!("{name}.shape"))),
        );
    }
    if let Some(cow) = cow {
        out.insert("shape/cow".into(), shape(cow, &dir.join("cow.shape")));
    }
    let Some(faust) = faust else { return out };
    let off = |i: u32| faust.join(format!("tr_reg_{i:03}.off"));
    let shape_file = |i: u32| dir.join(format!("tr_reg_{i:03}.shape"));
    let mut people: Vec<u32> = PAIRS.iter().flat_map(|&(a, b)| [a, b]).collect();
    people.sort();
    people.dedup();
    for &i in &people {
        let s = shape(&off(i), &shape_file(i));
        if i == 80 || i == 90 {
            out.insert(format!("shape/tr_reg_{i:03}"), s);
        }
    }
    for (a, b) in PAIRS {
        for refine in REFINEMENTS {
            let map = map_of(&shape_file(a), &shape_file(b), refine);
            let bytes: Vec<u8> = map.iter().flat_map(|v| v.to_le_bytes()).collect();
            out.insert(
                format!("map/{a:03}-{b:03}/{refine}"),
                json!({"sha256": digest(&bytes), "euclidean_error": euclidean_error(&map, &off(b))}),
            );
        }
    }
    out
}

/// Without a record for this instruction set: the eigenvalues to 1e-9 relative and the maps' errors
/// to 2 % relative of the recorded ones (of any set).
fn close(key: &str, now: &Value, recorded: &Value) -> Result<(), String> {
    if key.starts_with("shape/") {
        let (a, b) = (
            now["eigenvalues"].as_array().unwrap(),
            recorded["eigenvalues"].as_array().unwrap(),
        );
        assert_eq!(a.len(), b.len(), "{key}: eigenvalue count");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            if (x - y).abs() > 1e-9 * y.abs().max(1.0) {
                return Err(format!("{key}: eigenvalue {i} is {x}, recorded {y}"));
            }
        }
        return Ok(());
    }
    let (x, y) = (
        now["euclidean_error"].as_f64().unwrap(),
        recorded["euclidean_error"].as_f64().unwrap(),
    );
    if (x - y).abs() > 0.02 * y {
        return Err(format!("{key}: error {x}, recorded {y}"));
    }
    Ok(())
}

#[test]
fn preprocessing_and_maps_are_the_recorded_goldens() {
    let dir = TempDir::new("golden");
    let faust = shared_data("faust/registrations");
    let cow = shared_data("meshes/cow.obj");
    let now = outputs(dir.path(), faust.as_deref(), cow.as_deref());
    let isa = instruction_set();
    let mut record: Map<String, Value> = std::fs::read(golden_file())
        .ok()
        .map(|b| serde_json::from_slice(&b).unwrap())
        .unwrap_or_default();
    if std::env::var("HEATCORR_BLESS_GOLDEN").as_deref() == Ok("1") {
        assert!(
            faust.is_some() && cow.is_some(),
            "recording needs ../shared/data"
        );
        record.insert(isa.clone(), json!({"threads": 2, "outputs": now}));
        let text = serde_json::to_string_pretty(&record).unwrap() + "\n";
        std::fs::create_dir_all(golden_file().parent().unwrap()).unwrap();
        std::fs::write(golden_file(), text).unwrap();
        return;
    }
    assert!(!record.is_empty(), "tests/golden/outputs.json is missing");
    let mut failures = Vec::new();
    match record.get(&isa) {
        Some(mine) => {
            for (key, v) in &now {
                let r = &mine["outputs"][key];
                assert!(!r.is_null(), "{key} is not recorded for {isa}");
                if v["sha256"] != r["sha256"] {
                    failures.push(format!(
                        "{key}: not the recorded output bit for bit ({})",
                        close(key, v, r).err().unwrap_or("within tolerance".into())
                    ));
                }
            }
        }
        None => {
            let (other, theirs) = record.iter().next().unwrap();
            skip(&format!(
                "no golden record for {isa}: bit-for-bit check skipped; compared to {other}'s within tolerance"
            ));
            for (key, v) in &now {
                if let Err(e) = close(key, v, &theirs["outputs"][key]) {
                    failures.push(e);
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
