//! `heatcorr match --out`: the map's format by the file's extension or `--format` (a NumPy `.npy`, JSON
//! or text), the same map in each, and `--format` on standard output.

use crate::common::TempDir;
use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_heatcorr"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("HEATCORR_MODEL");
    c
}

/// Two meshes of 642 vertices with local detail (a bumpy ellipsoid and its bent pose).
fn pair(dir: &Path) -> (PathBuf, PathBuf) {
    let mut m = generate::icosphere(3);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.15 * (4.0 * p[0]).sin() * (3.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    let (a, b) = (dir.join("a.off"), dir.join("b.ply"));
    std::fs::write(&a, write_mesh(&m, Format::Off)).unwrap();
    std::fs::write(&b, write_mesh(&generate::bend(&m, 0.4), Format::Ply)).unwrap();
    (a, b)
}

fn ok(o: Output) -> Output {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    o
}

#[test]
fn match_writes_npy_json_or_text_by_extension_or_format() {
    crate::common::shipped_models();
    let dir = TempDir::new("cli-match");
    let (a, b) = pair(&dir.0);
    let run = |out: &Path, extra: &[&str]| {
        ok(bin()
            .arg("match")
            .args([&a, &b])
            .args(["--refine", "none", "--out"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap())
    };
    // text: one index a line
    let txt = dir.0.join("m.txt");
    run(&txt, &[]);
    let text_map: Vec<u32> = std::fs::read_to_string(&txt)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert_eq!(text_map.len(), 642);
    assert!(text_map.iter().all(|&j| j < 642));

    // .npy by the extension: a 1-D uint32 array holding the same map
    let npy = dir.0.join("m.npy");
    run(&npy, &[]);
    let bytes = std::fs::read(&npy).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY", "not a .npy file");
    let (shape, npy_map) = heatcorr::npy::read_npy_u32(&bytes).unwrap();
    assert_eq!(shape, vec![642]);
    assert_eq!(npy_map, text_map);
    // upper case extension too
    let upper = dir.0.join("M.NPY");
    run(&upper, &[]);
    assert_eq!(std::fs::read(&upper).unwrap(), bytes);

    // JSON by the extension: the map with the confidences and the vertex counts
    let json_out = dir.0.join("m.json");
    run(&json_out, &[]);
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json_out).unwrap()).unwrap();
    let json_map: Vec<u32> = v["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(json_map, text_map);
    assert_eq!(v["confidence"].as_array().unwrap().len(), 642);
    assert_eq!(
        (v["source_vertices"].as_u64(), v["target_vertices"].as_u64()),
        (Some(642), Some(642))
    );

    // --format wins over the extension
    let named = dir.0.join("m.map");
    run(&named, &["--format", "npy"]);
    assert_eq!(std::fs::read(&named).unwrap(), bytes);
    run(&named, &["--format", "txt"]);
    assert_eq!(
        std::fs::read_to_string(&named).unwrap(),
        std::fs::read_to_string(&txt).unwrap()
    );

    // without --out: --format on standard output (a pipe here)
    let o = ok(bin()
        .arg("match")
        .args([&a, &b])
        .args(["--refine", "none", "--format", "npy"])
        .output()
        .unwrap());
    assert_eq!(o.stdout, bytes);
    // --format without --out and --json would mix the map with the report
    let o = bin()
        .arg("match")
        .args([&a, &b])
        .args(["--refine", "none", "--format", "json", "--json"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--out"));
    // an unknown format is refused by the argument parser
    let o = bin()
        .arg("match")
        .args([&a, &b])
        .args(["--format", "csv", "--out"])
        .arg(&named)
        .output()
        .unwrap();
    assert!(!o.status.success());
}
