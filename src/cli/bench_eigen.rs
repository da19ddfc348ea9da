//! `heatcorr bench eigen`: the shift-invert eigensolve alone, on the stiffness and mass matrices
//! that `preprocess --export-mm` writes, so that a peer (scipy's `eigsh`, `eval/perf/peers.py`)
//! solves the very same problem in the same run.

use clap::Args;
use faer::sparse::{SparseColMat, Triplet};
use heatcorr::spectral::{eigenbasis, orthonormality_max, residual_max, EigenOptions};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args)]
pub struct EigenBench {
    /// A folder with W.mtx (stiffness) and M.mtx (diagonal mass), from `preprocess --export-mm`.
    pub matrices: PathBuf,
    /// Eigenpairs computed (the pipeline's default).
    #[arg(long, default_value_t = EigenOptions::default().k)]
    pub k: usize,
    /// Timed solves (after one untimed one); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Run the triangular solves and products on every rayon thread (`RAYON_NUM_THREADS`); without
    /// it on one, as the pipeline runs it (beside SHOT on the other cores).
    #[arg(long)]
    pub parallel: bool,
    /// Krylov subspace size as a multiple of the pairs computed (the solver's default otherwise).
    #[arg(long)]
    pub subspace_factor: Option<f64>,
    /// Vectors per Lanczos step.
    #[arg(long, default_value_t = EigenOptions::default().block)]
    pub block: usize,
}

/// A Matrix Market coordinate file as a faer matrix (duplicates summed).
fn read_matrix(path: &Path) -> Result<SparseColMat<usize, f64>, String> {
    let tri: sprs::TriMat<f64> =
        sprs::io::read_matrix_market(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let triplets: Vec<Triplet<usize, usize, f64>> = tri
        .triplet_iter()
        .map(|(v, (i, j))| Triplet::new(i, j, *v))
        .collect();
    SparseColMat::try_new_from_triplets(tri.rows(), tri.cols(), &triplets)
        .map_err(|e| format!("{}: {e:?}", path.display()))
}

pub fn run(args: &EigenBench) -> Result<(), String> {
    let w = read_matrix(&args.matrices.join("W.mtx"))?;
    let m = read_matrix(&args.matrices.join("M.mtx"))?;
    let n = w.nrows();
    if w.ncols() != n || m.nrows() != n || m.ncols() != n {
        return Err(format!(
            "W is {} x {} and M {} x {}: both must be n x n",
            w.nrows(),
            w.ncols(),
            m.nrows(),
            m.ncols()
        ));
    }
    let mut mass = vec![0.0; n];
    for (j, d) in mass.iter_mut().enumerate() {
        *d = m.get(j, j).copied().unwrap_or(0.0);
    }
    if mass.iter().any(|&d| !(d > 0.0 && d.is_finite())) {
        return Err("M must be diagonal with positive entries".into());
    }
    let opts = EigenOptions {
        k: args.k,
        parallel: args.parallel,
        block: args.block,
        max_dim_factor: args
            .subspace_factor
            .unwrap_or(EigenOptions::default().max_dim_factor),
        ..EigenOptions::default()
    };
    let mut times = Vec::new();
    let mut basis = None;
    for run in 0..=args.repeat.max(1) {
        let t = Instant::now();
        let b = eigenbasis(&w, &mass, &opts).map_err(|e| e.to_string())?;
        if run > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        basis = Some(b);
    }
    let basis = basis.expect("one solve at least");
    times.sort_by(f64::total_cmp);
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "benchmark": "eigen",
            "vertices": n,
            "k": args.k,
            "parallel": args.parallel,
            "subspace_factor": opts.max_dim_factor,
            "block": opts.block,
            "threads": if args.parallel { rayon::current_num_threads() } else { 1 },
            "runs": times.len(),
            "median_ms": times[times.len() / 2],
            "min_ms": times[0],
            "max_ms": times[times.len() - 1],
            "residual_max": residual_max(&w, &mass, &basis),
            "orthonormality_max": orthonormality_max(&mass, &basis),
            "eigenvalues": [basis.values[0], basis.values[1], basis.values[args.k - 1]],
        }))
        .expect("a JSON value prints")
    );
    Ok(())
}
