//! `heatcorr bench ...`: benchmarks that print JSON (speed targets live here, not in timed tests).

use clap::{Args, Subcommand};
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::{generate, simplify, TriMesh};
use heatcorr::pipeline;
use heatcorr::shape::PreprocessParams;
use serde_json::{json, Value};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time every preprocessing phase on FAUST (when present) and on generated meshes of several sizes.
    Preprocess(PreprocessBench),
    /// Time a training step and the network's share of it (JSON).
    TrainStep(super::bench_train::TrainStepBench),
    /// Time the heat kernel matrix against the all-pairs geodesic matrix (heat method) per mesh size.
    HeatVsGeodesic(super::bench_heat::HeatVsGeodesicBench),
}

#[derive(Args)]
pub struct PreprocessBench {
    /// Vertex counts of generated test shapes (a bumpy sphere simplified to each size).
    #[arg(long, value_delimiter = ',', default_value = "5000,15000,30000,50000")]
    pub sizes: Vec<usize>,
    /// Real meshes to time as well (default: FAUST tr_reg_000 from ../shared/data when present).
    #[arg(long)]
    pub mesh: Vec<PathBuf>,
    /// Runs per input; the median is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    #[arg(long, default_value_t = PreprocessParams::default().k)]
    pub k: usize,
    /// Internal: time one input in this process and print its JSON (each input runs in its own
    /// process so that its peak memory is its own).
    #[arg(long, hide = true)]
    pub single: Option<String>,
}

/// A smooth shape without the symmetries of a sphere (whose eigenvalues cluster in multiplets):
/// a radially modulated icosphere, simplified to `n` vertices, so each size has irregular triangles.
fn bumpy_sphere(n: usize) -> TriMesh {
    let level = if n <= 40_000 { 6 } else { 7 };
    let mut m = generate::icosphere(level);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.25 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    simplify::simplify(&m, n).mesh
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn time_one(
    name: &str,
    bytes: &[u8],
    hint: Option<Format>,
    args: &PreprocessBench,
) -> Result<Value, String> {
    let params = PreprocessParams {
        k: args.k,
        // time the whole mesh: no simplification inside the benchmark
        vertex_budget: usize::MAX / 2,
        ..PreprocessParams::default()
    };
    let limits = ReadOptions::default();
    let mut phases: Vec<[f64; 7]> = Vec::new();
    let mut last = None;
    for _ in 0..args.repeat.max(1) {
        let (_, r) = pipeline::preprocess(bytes, hint, &params, &limits)
            .map_err(|e| format!("{name}: {e}"))?;
        let t = &r.timings_ms;
        phases.push([
            t.load,
            t.repair,
            t.simplify,
            t.laplacian,
            t.eigen,
            t.shot,
            t.total,
        ]);
        last = Some(r);
    }
    let r = last.unwrap();
    let col = |i: usize| median(phases.iter().map(|p| p[i]).collect());
    Ok(json!({
        "input": name,
        "vertices": r.processing_vertices,
        "k": args.k,
        "runs": phases.len(),
        "median_ms": {
            "load": col(0), "repair": col(1), "simplify": col(2), "laplacian": col(3),
            "eigen": col(4), "shot": col(5), "total": col(6),
        },
        "eigen_residual_max": r.eigen_residual_max,
        "orthonormality_max": r.orthonormality_max,
        "peak_rss_mb": peak_rss_mb(),
    }))
}

fn input_bytes(spec: &str) -> Result<(String, Vec<u8>, Option<Format>), String> {
    if let Some(n) = spec.strip_prefix("bumpy:") {
        let n: usize = n.parse().map_err(|_| format!("bad size {n}"))?;
        let m = bumpy_sphere(n);
        Ok((
            format!("bumpy-sphere-{}", m.positions.len()),
            io::write_mesh(&m, Format::Ply),
            Some(Format::Ply),
        ))
    } else {
        let p = PathBuf::from(spec);
        let b = std::fs::read(&p).map_err(|e| format!("cannot read {spec}: {e}"))?;
        Ok((spec.to_string(), b, io::format_from_extension(&p)))
    }
}

pub fn run(cmd: BenchCommand) -> Result<(), String> {
    let args = match cmd {
        BenchCommand::Preprocess(args) => args,
        BenchCommand::TrainStep(args) => return super::bench_train::run(args),
        BenchCommand::HeatVsGeodesic(args) => return super::bench_heat::run(args),
    };
    if let Some(spec) = &args.single {
        let (name, bytes, hint) = input_bytes(spec)?;
        println!("{}", time_one(&name, &bytes, hint, &args)?);
        return Ok(());
    }
    let mut specs: Vec<String> = args.mesh.iter().map(|p| p.display().to_string()).collect();
    if specs.is_empty() {
        let faust = PathBuf::from("../shared/data/faust/registrations/tr_reg_000.off");
        if faust.exists() {
            specs.push(faust.display().to_string());
        }
    }
    specs.extend(args.sizes.iter().map(|n| format!("bumpy:{n}")));
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let mut results = Vec::new();
    for spec in &specs {
        let out = std::process::Command::new(&exe)
            .args([
                "bench",
                "preprocess",
                "--repeat",
                &args.repeat.to_string(),
                "--k",
                &args.k.to_string(),
                "--single",
                spec,
            ])
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(format!(
                "{spec}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        let v: Value = serde_json::from_slice(&out.stdout).map_err(|e| format!("{spec}: {e}"))?;
        eprintln!("{v}");
        results.push(v);
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "benchmark": "preprocess",
            "threads": rayon::current_num_threads(),
            "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            "results": results,
        }))
        .unwrap()
    );
    Ok(())
}
