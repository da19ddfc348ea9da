//! Measurement behind docs/RESULTS.md "Badly shaped meshes": FAUST scans resampled badly at five
//! levels of severity, each through the cotangent eigensolve as preprocessing ran it before the
//! escalation (three runs of the retry schedule) and through `pipeline::preprocess` with the default
//! Laplacian. One JSON object a mesh on stdout.
//! Usage: bad_meshes DATA_DIR SHAPES SEEDS (e.g. ../shared/data 3 2)

use heatcorr::mesh::generate::{badly_shaped, BadShape};
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::repair;
use heatcorr::pipeline::preprocess;
use heatcorr::shape::PreprocessParams;
use heatcorr::spectral::eigen::eigenbasis_attempts;
use heatcorr::spectral::{cotan_stiffness, lumped_mass, triangle_quality, EigenOptions, MassKind};
use std::time::Instant;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let data = std::path::Path::new(&a[1]);
    let shapes: usize = a[2].parse().unwrap();
    let seeds: u64 = a[3].parse().unwrap();
    // (finest edge, cap angle): triangle areas about 1e6 .. 1e12 apart
    let levels = [
        (1e-6, 0.0),
        (1e-7, 172.0),
        (1e-8, 178.0),
        (1e-9, 178.5),
        (1e-10, 179.0),
    ];
    for s in 0..shapes {
        let name = format!("tr_reg_{:03}", s * 11);
        let bytes = std::fs::read(data.join(format!("faust/registrations/{name}.off"))).unwrap();
        let scan = io::read_mesh(&bytes, None, &ReadOptions::default()).unwrap();
        let (unit, _) = repair::normalise(&scan).unwrap();
        for (level, &(fine, cap)) in levels.iter().enumerate() {
            for seed in 0..seeds {
                let t = Instant::now();
                let bad = badly_shaped(
                    &unit,
                    seed,
                    &BadShape {
                        foci: 8,
                        fine,
                        coarse: 0.016,
                        grade: 0.4,
                        passes: 24,
                        max_angle_deg: 179.0,
                        caps: if cap > 0.0 { 1000 } else { 0 },
                        cap_angle_deg: cap,
                    },
                );
                let generate_ms = t.elapsed().as_secs_f64() * 1e3;
                let m = repair::normalise(&repair::repair(&bad).unwrap().mesh)
                    .unwrap()
                    .0;
                let q = triangle_quality(&m.positions, &m.faces);
                let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
                let mass = lumped_mass(&m.positions, &m.faces, MassKind::Barycentric).unwrap();
                let mass_ratio = mass.iter().cloned().fold(0.0, f64::max)
                    / mass.iter().cloned().fold(f64::INFINITY, f64::min);
                let max_w = w.val().iter().map(|x| x.abs()).fold(0.0, f64::max);
                let t = Instant::now();
                let (before, runs) = eigenbasis_attempts(&w, &mass, &EigenOptions::default(), 3);
                let before_ms = t.elapsed().as_secs_f64() * 1e3;
                let params = PreprocessParams {
                    vertex_budget: 10_000,
                    ..PreprocessParams::default()
                };
                let after = preprocess(
                    &io::write_mesh(&bad, Format::Ply),
                    None,
                    &params,
                    &ReadOptions::default(),
                );
                let after_json = match &after {
                    Ok((_, r)) => serde_json::json!({
                        "ok": true,
                        "laplacian": r.laplacian,
                        "fallback": r.laplacian_fallback,
                        "attempts": r.eigen_attempts,
                        "residual": r.eigen_residual_max,
                        "floor_estimate": r.residual_floor_estimate,
                        "eigen_ms": r.timings_ms.eigen,
                        "total_ms": r.timings_ms.total,
                    }),
                    Err(e) => serde_json::json!({"ok": false, "error": e.to_string()}),
                };
                println!(
                    "{}",
                    serde_json::json!({
                        "shape": name, "level": level, "fine": fine, "cap_angle_deg": cap,
                        "seed": seed, "vertices": m.positions.len(), "generate_ms": generate_ms,
                        "quality": q, "mass_ratio": mass_ratio, "max_abs_w": max_w,
                        "before": {
                            "ok": before.is_ok(), "ms": before_ms,
                            "first_residual": runs[0].residual, "runs": runs,
                        },
                        "after": after_json,
                    })
                );
            }
        }
    }
}
