//! `heatcorr eval --pairs FILE`: mean geodesic error (x100, in units of sqrt(area)), the cumulative
//! curve over thresholds 0..0.25 and the symmetric-flip rate, as JSON, with the curves as SVG.

use super::data;
use clap::{Args, ValueEnum};
use heatcorr::correspond::{correspond, CorrespondOptions, Refine};
use heatcorr::eval::plot::{curves_svg, CurveSeries};
use heatcorr::eval::{self, EvalReport};
use heatcorr::fmnet::model_file::load_model;
use heatcorr::geodesic::GeodesicSolver;
use heatcorr::shape::{PreprocessParams, Shape};
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum GroundTruth {
    /// Vertex i of the source corresponds to vertex i of the target (FAUST registrations).
    Identity,
    /// `corres/<name>.vts` beside each mesh: line k of both files is the same body point (1-based).
    Vts,
}

#[derive(Args)]
pub struct EvalArgs {
    /// A text file with one "SOURCE TARGET" pair of mesh paths per line (# comments allowed).
    #[arg(long)]
    pub pairs: PathBuf,
    #[arg(long, value_enum, default_value_t = GroundTruth::Identity)]
    pub gt: GroundTruth,
    #[arg(long, env = "HEATCORR_MODEL", default_value = super::match_cmd::DEFAULT_MODEL)]
    pub model: PathBuf,
    /// Refinements to evaluate, each as its own curve.
    #[arg(long, value_delimiter = ',', default_value = "none,zoomout")]
    pub refine: Vec<super::match_cmd::RefineArg>,
    /// Write the curves as an SVG plot.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Cache preprocessed shapes here.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Evaluate at most this many source points per pair (evenly spaced through the ground-truth
    /// list; 0 = all). Each distinct ground-truth point costs one geodesic source.
    #[arg(long, default_value_t = 1000)]
    pub sample: usize,
}

use super::data::{read_vts, vts_path};

/// Source vertices to evaluate, their ground-truth target vertices, and (when known) the mirrored
/// ground truth, all in uploaded vertex indices.
type Truth = (Vec<u32>, Vec<u32>, Option<Vec<u32>>);

fn ground_truth(
    gt: GroundTruth,
    src: &Path,
    tgt: &Path,
    s: &Shape,
    t: &Shape,
) -> Result<Truth, String> {
    match gt {
        GroundTruth::Identity => {
            if s.upload_vertices != t.upload_vertices {
                return Err(format!(
                    "--gt identity needs equal vertex counts ({} has {}, {} has {})",
                    src.display(),
                    s.upload_vertices,
                    tgt.display(),
                    t.upload_vertices
                ));
            }
            let idx: Vec<u32> = (0..s.upload_vertices as u32).collect();
            Ok((idx.clone(), idx, None))
        }
        GroundTruth::Vts => {
            let vs = read_vts(&vts_path(src, ".vts"))?;
            let vt = read_vts(&vts_path(tgt, ".vts"))?;
            if vs.len() != vt.len() {
                return Err("the two .vts files have different lengths".into());
            }
            let sym = read_vts(&vts_path(tgt, ".sym.vts"))
                .ok()
                .filter(|v| v.len() == vt.len());
            Ok((vs, vt, sym))
        }
    }
}

pub fn run(args: EvalArgs) -> Result<(), String> {
    let model =
        load_model(&args.model).map_err(|e| format!("model {}: {e}", args.model.display()))?;
    let params = model
        .preprocess
        .clone()
        .unwrap_or_else(PreprocessParams::default);
    let limits = heatcorr::mesh::io::ReadOptions::default();
    let text = std::fs::read_to_string(&args.pairs)
        .map_err(|e| format!("{}: {e}", args.pairs.display()))?;
    let base = args.pairs.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap().trim();
        if line.is_empty() {
            continue;
        }
        let parts: Vec<&str> = line.split_whitespace().collect();
        if parts.len() != 2 {
            return Err(format!(
                "{}:{}: expected 'SOURCE TARGET'",
                args.pairs.display(),
                ln + 1
            ));
        }
        let resolve = |p: &str| {
            let p = PathBuf::from(p);
            if p.is_absolute() || p.exists() {
                p
            } else {
                base.join(p)
            }
        };
        pairs.push((resolve(parts[0]), resolve(parts[1])));
    }
    if pairs.is_empty() {
        return Err("no pairs".into());
    }
    let mut per_variant: Vec<(String, Vec<f64>, Vec<serde_json::Value>, (usize, usize))> = args
        .refine
        .iter()
        .map(|r| {
            (
                format!("{r:?}").to_lowercase(),
                Vec::new(),
                Vec::new(),
                (0, 0),
            )
        })
        .collect();
    let mut geodesic_method = String::new();
    for (i, (src, tgt)) in pairs.iter().enumerate() {
        eprint!(
            "\rpair {}/{}: {} -> {}        ",
            i + 1,
            pairs.len(),
            data::stem(src),
            data::stem(tgt)
        );
        let s = data::load_shape(src, &params, &limits, args.cache.as_deref())?;
        let t = data::load_shape(tgt, &params, &limits, args.cache.as_deref())?;
        let (mut xs, mut gt, mut sym) = ground_truth(args.gt, src, tgt, &s, &t)?;
        if args.sample > 0 && xs.len() > args.sample {
            let step = xs.len() as f64 / args.sample as f64;
            let pick: Vec<usize> = (0..args.sample)
                .map(|i| (i as f64 * step) as usize)
                .collect();
            xs = pick.iter().map(|&i| xs[i]).collect();
            gt = pick.iter().map(|&i| gt[i]).collect();
            sym = sym.map(|v| pick.iter().map(|&i| v[i]).collect());
        }
        // geodesics on the target's processing mesh (unit area); uploaded indices through the lift
        let solver = GeodesicSolver::new(&t.mesh.positions, &t.mesh.faces, 1.0)
            .map_err(|e| e.to_string())?;
        geodesic_method = heatcorr::geodesic::SourceDistances::method(&solver);
        let to_proc = |v: u32| t.upload_lift[v as usize].nearest;
        let gt_p: Vec<u32> = gt.iter().map(|&v| to_proc(v)).collect();
        let sym_p: Option<Vec<u32>> = sym.map(|s| s.iter().map(|&v| to_proc(v)).collect());
        for (variant, r) in per_variant.iter_mut().zip(&args.refine) {
            let opts = CorrespondOptions {
                refine: match r {
                    super::match_cmd::RefineArg::None => Refine::None,
                    super::match_cmd::RefineArg::Zoomout => Refine::Zoomout,
                },
                zoomout: None,
            };
            let c = correspond(&model, &s, &t, &opts).map_err(|e| e.to_string())?;
            let mapped: Vec<u32> = xs.iter().map(|&x| to_proc(c.map[x as usize])).collect();
            let errors =
                eval::geodesic_errors(&solver, &mapped, &gt_p, 1.0).map_err(|e| e.to_string())?;
            let flip = match &sym_p {
                Some(sp) => Some(
                    eval::flip_stats(&solver, &mapped, &gt_p, sp, 1.0, 0.05)
                        .map_err(|e| e.to_string())?,
                ),
                None => None,
            };
            let rep = EvalReport::from_errors(
                &format!("{} -> {}", src.display(), tgt.display()),
                &geodesic_method,
                &errors,
                &eval::default_thresholds(101),
                flip,
            );
            variant.1.extend(errors);
            if let Some(f) = &rep.flip {
                variant.3 .0 += f.flipped;
                variant.3 .1 += f.eligible;
            }
            variant.2.push(json!({
                "source": src.display().to_string(),
                "target": tgt.display().to_string(),
                "mean_error_x100": rep.mean_error_x100,
                "flip_rate": rep.flip.as_ref().map(|f| f.rate),
                "match_ms": c.timings_ms.total,
            }));
        }
    }
    eprintln!();
    let mut series = Vec::new();
    let mut out = Vec::new();
    for (name, errors, pairs_json, (flipped, eligible)) in &per_variant {
        let rep = EvalReport::from_errors(
            name,
            &geodesic_method,
            errors,
            &eval::default_thresholds(101),
            None,
        );
        series.push(CurveSeries::from_report(name, &rep));
        out.push(json!({
            "refine": name,
            "pairs": pairs_json.len(),
            "mean_error_x100": rep.mean_error_x100,
            "median_error": rep.median_error,
            "flip_rate": if *eligible > 0 { Some(*flipped as f64 / *eligible as f64) } else { None },
            "thresholds": rep.thresholds,
            "curve_percent": rep.curve_percent,
            "per_pair": pairs_json,
        }));
    }
    if let Some(p) = &args.plot {
        let svg = curves_svg(
            &series,
            &format!("{} ({} pairs)", args.pairs.display(), pairs.len()),
        );
        heatcorr::fsutil::write_atomic(p, svg.as_bytes())
            .map_err(|e| format!("{}: {e}", p.display()))?;
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "model": args.model.display().to_string(),
            "ground_truth": format!("{:?}", args.gt).to_lowercase(),
            "geodesics": geodesic_method,
            "results": out,
        }))
        .unwrap()
    );
    Ok(())
}
