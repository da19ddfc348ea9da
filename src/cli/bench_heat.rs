//! `heatcorr bench heat-vs-geodesic`: the timing comparison behind the paper's argument (Aygün, Lähner,
//! Cremers 2020) that heat kernels are much cheaper supervision than geodesic distance matrices.
//!
//! For one mesh at several resolutions (quadric simplification below the input size, midpoint 1 -> 4
//! subdivision above it), all normalised to unit area, it times
//! (a) the heat kernel matrix H_t = Phi exp(-Lambda t) Phi^T (METHOD.md section 3): the Laplacian,
//!     the eigen decomposition (k pairs) and the n x n product, separately. The product is formed in
//!     full, in blocks of rows that are discarded after each block (an n x n f64 matrix of 28k vertices
//!     would take 6 GB), so its time is measured, not extrapolated;
//! (b) the all-pairs geodesic distance matrix by the heat method (Crane et al. 2013,
//!     `GeodesicSolver::distances_from`, sources in blocks): the factorisation, then either every source
//!     (n <= --geodesic-full-max) or a sample of source blocks, extrapolated linearly to n sources
//!     (the cost per source is the same for every source: two triangular solve pairs and two sparse
//!     products). Each row says which.

use clap::Args;
use faer::linalg::matmul::matmul;
use faer::reborrow::ReborrowMut;
use faer::{Accum, Mat, Par};
use heatcorr::eval::plot::{loglog_svg, XySeries};
use heatcorr::geodesic::GeodesicSolver;
use heatcorr::mesh::io::{self, ReadOptions};
use heatcorr::mesh::{repair, simplify, TriMesh};
use heatcorr::spectral::{self, EigenOptions, MassKind};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct HeatVsGeodesicBench {
    /// The mesh (default: FAUST tr_reg_000 from ../shared/data).
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Target vertex counts (reached within a few percent).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "400,1000,2000,5000,7000,14000,28000"
    )]
    pub sizes: Vec<usize>,
    /// Eigenpairs of the heat kernel.
    #[arg(long, default_value_t = 120)]
    pub k: usize,
    /// Heat time on the unit-area shape (the schedule's last t).
    #[arg(long, default_value_t = 0.001)]
    pub t: f64,
    /// Rows of the heat kernel formed per block.
    #[arg(long, default_value_t = 1024)]
    pub heat_block: usize,
    /// Geodesic sources per batched solve.
    #[arg(long, default_value_t = 64)]
    pub geodesic_block: usize,
    /// Up to this many vertices every geodesic source is solved; above it a sample is timed and
    /// extrapolated.
    #[arg(long, default_value_t = 2000)]
    pub geodesic_full_max: usize,
    /// Sources timed above --geodesic-full-max (rounded up to whole blocks).
    #[arg(long, default_value_t = 256)]
    pub geodesic_sample: usize,
    /// Write the timings as a log-log SVG plot.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// The mesh at about `n` vertices: simplified to n / 4^s, then subdivided s times (a closed mesh of V
/// vertices has about 3V edges, so one subdivision gives about 4V vertices), with the smallest s that
/// reaches n. Simplifying after subdividing would collapse along the straight subdivided edges and
/// leave degenerate triangles (the cotangent Laplacian is then not positive semi-definite).
fn at_size(base: &TriMesh, n: usize) -> TriMesh {
    let mut s = 0u32;
    while (base.positions.len() as f64) * 4f64.powi(s as i32) < 0.98 * n as f64 {
        s += 1;
    }
    let before = (n as f64 / 4f64.powi(s as i32)).round() as usize;
    let mut m = if (base.positions.len() as f64) > 1.02 * before as f64 {
        simplify::simplify(base, before).mesh
    } else {
        base.clone()
    };
    for _ in 0..s {
        m = heatcorr::mesh::generate::subdivide_midpoint(&m);
    }
    m
}

fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

fn time_one(mesh: &TriMesh, args: &HeatVsGeodesicBench) -> Result<Value, String> {
    let (mesh, _) = repair::normalise(mesh).map_err(|e| e.to_string())?;
    let n = mesh.positions.len();
    if n <= args.k {
        return Err(format!("{n} vertices: too few for k = {}", args.k));
    }
    // (a) heat kernel
    let t0 = Instant::now();
    let w = spectral::cotan_stiffness(&mesh.positions, &mesh.faces).map_err(|e| e.to_string())?;
    let mass = spectral::lumped_mass(&mesh.positions, &mesh.faces, MassKind::Barycentric)
        .map_err(|e| e.to_string())?;
    let laplacian_s = secs(t0);
    let t0 = Instant::now();
    let basis = spectral::eigenbasis(
        &w,
        &mass,
        &EigenOptions {
            k: args.k,
            ..EigenOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;
    let eigen_s = secs(t0);
    // H_t = (Phi exp(-Lambda t)) Phi^T, one block of rows at a time
    let t0 = Instant::now();
    let phi = &basis.vectors;
    let d: Vec<f64> = basis.values.iter().map(|&l| (-l * args.t).exp()).collect();
    let phi_d = Mat::<f64>::from_fn(n, args.k, |i, j| phi[(i, j)] * d[j]);
    let rb = args.heat_block.max(1);
    let mut block = Mat::<f64>::zeros(rb.min(n), n);
    let mut trace = 0.0;
    let mut r0 = 0;
    let mut first_block: Option<Mat<f64>> = None;
    while r0 < n {
        let rows = rb.min(n - r0);
        let mut out = block.as_mut().subrows_mut(0, rows);
        matmul(
            out.rb_mut(),
            Accum::Replace,
            phi_d.as_ref().subrows(r0, rows),
            phi.as_ref().transpose(),
            1.0,
            Par::rayon(0),
        );
        for i in 0..rows {
            trace += out[(i, r0 + i)] * mass[r0 + i];
        }
        if r0 == 0 {
            first_block = Some(out.submatrix(0, 0, rows.min(8), 8.min(n)).to_owned());
        }
        r0 += rows;
    }
    let heat_matrix_s = secs(t0);
    // check: the first block agrees with spectral::heat_kernel_block, and the M-weighted trace
    // sum_i m_i H(i, i) is the heat trace sum_j exp(-lambda_j t)
    let fb = first_block.unwrap();
    let rows: Vec<usize> = (0..fb.nrows()).collect();
    let cols: Vec<usize> = (0..fb.ncols()).collect();
    let reference =
        spectral::heat_kernel_block(&basis, args.t, &rows, &cols).map_err(|e| e.to_string())?;
    let mut check = 0.0f64;
    for i in 0..fb.nrows() {
        for j in 0..fb.ncols() {
            check = check.max((fb[(i, j)] - reference[(i, j)]).abs());
        }
    }
    let heat_trace_error = (trace - d.iter().sum::<f64>()).abs();

    // (b) geodesic distance matrix by the heat method
    let t0 = Instant::now();
    let solver =
        GeodesicSolver::new(&mesh.positions, &mesh.faces, 1.0).map_err(|e| e.to_string())?;
    let geodesic_setup_s = secs(t0);
    let gb = args.geodesic_block.max(1);
    let full = n <= args.geodesic_full_max;
    let n_sources = if full {
        n
    } else {
        args.geodesic_sample.max(1).div_ceil(gb) * gb
    }
    .min(n);
    // sources spread over the mesh (every stride-th vertex), in blocks
    let stride = (n / n_sources).max(1);
    let sources: Vec<usize> = (0..n_sources).map(|i| (i * stride) % n).collect();
    let t0 = Instant::now();
    let mut symmetric_check = 0.0f64;
    for chunk in sources.chunks(gb) {
        let dist = solver.distances_from(chunk).map_err(|e| e.to_string())?;
        // the heat method is symmetric only approximately; record the worst asymmetry within a block
        for (a, &sa) in chunk.iter().enumerate() {
            for (b, &sb) in chunk.iter().enumerate() {
                symmetric_check = symmetric_check.max((dist[(sb, a)] - dist[(sa, b)]).abs());
            }
        }
    }
    let solve_s = secs(t0);
    let per_source_s = solve_s / n_sources as f64;
    let geodesic_s = geodesic_setup_s + per_source_s * n as f64;
    let heat_total_s = laplacian_s + eigen_s + heat_matrix_s;
    Ok(json!({
        "n": n,
        "faces": mesh.faces.len(),
        "topology_warnings": repair::topology_warnings(&mesh),
        "k": args.k,
        "t": args.t,
        "laplacian_s": laplacian_s,
        "eigen_s": eigen_s,
        "heat_matrix_s": heat_matrix_s,
        "heat_matrix_mode": format!("formed in full, {rb}-row blocks, not stored"),
        "heat_total_s": heat_total_s,
        "heat_block_check_max_abs": check,
        "heat_trace_abs_error": heat_trace_error,
        "geodesic_setup_s": geodesic_setup_s,
        "geodesic_sources_timed": n_sources,
        "geodesic_per_source_ms": 1e3 * per_source_s,
        "geodesic_s": geodesic_s,
        "geodesic_extrapolated": !full,
        "geodesic_block_asymmetry_max": symmetric_check,
        "geodesic_method": heatcorr::geodesic::SourceDistances::method(&solver),
        "geodesic_over_heat": geodesic_s / heat_total_s,
        "matrix_gb_f64": (n * n * 8) as f64 / 1e9,
    }))
}

pub fn run(args: HeatVsGeodesicBench) -> Result<(), String> {
    let path = args
        .mesh
        .clone()
        .unwrap_or_else(|| PathBuf::from("../shared/data/faust/registrations/tr_reg_000.off"));
    let bytes = std::fs::read(&path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let raw = io::read_mesh(
        &bytes,
        io::format_from_extension(&path),
        &ReadOptions::default(),
    )
    .map_err(|e| format!("{}: {e}", path.display()))?;
    let base = repair::repair(&raw)
        .map_err(|e| format!("{}: {e}", path.display()))?
        .mesh;
    if !(args.t > 0.0 && args.t.is_finite()) || args.k == 0 {
        return Err("--t must be positive and --k at least 1".into());
    }
    let mut rows = Vec::new();
    for &n in &args.sizes {
        let m = at_size(&base, n);
        let row = time_one(&m, &args)?;
        eprintln!("{row}");
        rows.push(row);
    }
    if let Some(p) = &args.plot {
        let col = |key: &str| -> Vec<f64> {
            rows.iter()
                .map(|r| r[key].as_f64().unwrap_or(f64::NAN))
                .collect()
        };
        let n = col("n");
        let series = |label: String, key: &str, dashed: bool| XySeries {
            label,
            x: n.clone(),
            y: col(key),
            dashed,
        };
        let svg = loglog_svg(
            &[
                series(format!("eigenbasis (k = {})", args.k), "eigen_s", false),
                series("heat kernel n x n product".into(), "heat_matrix_s", false),
                series(
                    "heat kernel total (Laplacian + eigen + product)".into(),
                    "heat_total_s",
                    false,
                ),
                series(
                    format!(
                        "geodesic matrix, heat method (extrapolated above n = {})",
                        args.geodesic_full_max
                    ),
                    "geodesic_s",
                    true,
                ),
            ],
            &format!(
                "heat kernel vs geodesic distance matrix ({} threads)",
                rayon::current_num_threads()
            ),
            "vertices",
            "seconds",
        );
        heatcorr::fsutil::write_atomic(p, svg.as_bytes())
            .map_err(|e| format!("{}: {e}", p.display()))?;
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "benchmark": "heat-vs-geodesic",
            "mesh": path.display().to_string(),
            "threads": rayon::current_num_threads(),
            "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            "results": rows,
        }))
        .unwrap()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use heatcorr::mesh::generate;

    #[test]
    fn midpoint_subdivision_keeps_the_surface() {
        let m = generate::icosphere(1); // 42 vertices, 80 faces, 120 edges
        let s = heatcorr::mesh::generate::subdivide_midpoint(&m);
        assert_eq!(s.positions.len(), 42 + 120);
        assert_eq!(s.faces.len(), 320);
        let a0 = repair::total_area(&m.positions, &m.faces);
        let a1 = repair::total_area(&s.positions, &s.faces);
        assert!((a0 - a1).abs() < 1e-12 * a0);
        assert!(repair::topology_warnings(&s).is_empty());
        assert_eq!(at_size(&m, 42).positions.len(), 42);
        assert_eq!(at_size(&m, 168).positions.len(), 162); // one subdivision, no simplification
        let big = generate::icosphere(3); // 642 vertices
        let n = at_size(&big, 2000).positions.len(); // simplified to 500, then subdivided
        assert!((n as f64 - 2000.0).abs() < 0.1 * 2000.0, "{n}");
        let small = at_size(&big, 300);
        assert!((small.positions.len() as f64 - 300.0).abs() < 30.0);
    }
}
