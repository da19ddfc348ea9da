//! `heatcorr eval --pairs FILE`: mean geodesic error (x100, in units of sqrt(area)), the cumulative
//! curve over thresholds 0..0.25 and the symmetric-flip rate, as JSON, with the curves as SVG.
//!
//! `--method` picks the maps compared on the same pairs and points: the network alone, the network
//! with ZoomOut, and the descriptor-only ZoomOut baseline (`eval::baseline`). `--partial F` cuts F of
//! each source's area away first (`mesh::cut`) and scores the kept vertices through the cut's index
//! map, with the mean confidence and error near the cut and far from it. `--degrade KIND[:LEVEL]`
//! degrades each source instead (`eval::degrade`: noise, holes, topology, pose, and the remeshes
//! resolution, uneven, caps) and scores it the same way; a remeshed vertex takes the ground truth of
//! an original vertex near it (the nearest corner of its closest point's triangle), and the report
//! says how far that snap reaches.

use super::data;
use clap::{Args, ValueEnum};
use heatcorr::correspond::{correspond, CorrespondOptions, Refine};
use heatcorr::eval::degrade::Degraded;
use heatcorr::eval::plot::{curves_svg, CurveSeries};
use heatcorr::eval::{self, baseline, degrade, partial, EvalReport};
use heatcorr::geodesic::GeodesicSolver;
use heatcorr::matching::ZoomOutParams;
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::repair::total_area;
use heatcorr::pipeline::{self, content_hash};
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

/// How the vertex map of a pair is computed.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum Method {
    /// The network's functional map, spectral nearest neighbour.
    #[value(alias = "none")]
    Network,
    /// The network's functional map refined by ZoomOut (k 20 -> the shapes' k, step 5).
    #[value(alias = "zoomout")]
    NetworkZoomout,
    /// ZoomOut from the network's map, the SHOT map and the learned-feature map, the best-oriented answer
    /// (`match --refine zoomout-select`).
    #[value(alias = "zoomout-select")]
    NetworkZoomoutSelect,
    /// No network (pyFM style): SHOT nearest neighbour -> its k = 20 functional map -> ZoomOut
    /// (k 20 -> the shapes' k, step 5).
    DescriptorZoomout,
    /// No network, no refinement: SHOT nearest neighbour alone (lifted to the uploaded vertices).
    DescriptorNn,
}

impl Method {
    fn name(self) -> &'static str {
        match self {
            Method::Network => "network",
            Method::NetworkZoomout => "network-zoomout",
            Method::NetworkZoomoutSelect => "network-zoomout-select",
            Method::DescriptorZoomout => "descriptor-zoomout",
            Method::DescriptorNn => "descriptor-nn",
        }
    }
}

#[derive(Args)]
pub struct EvalArgs {
    /// A text file with one "SOURCE TARGET" pair of mesh paths per line (# comments allowed).
    #[arg(long)]
    pub pairs: PathBuf,
    #[arg(long, value_enum, default_value_t = GroundTruth::Identity)]
    pub gt: GroundTruth,
    #[command(flatten)]
    pub model: super::match_cmd::ModelArgs,
    /// Methods to evaluate, each as its own curve (`--refine none,zoomout` is the old spelling of
    /// `--method network,network-zoomout`).
    #[arg(
        long = "method",
        alias = "refine",
        value_enum,
        value_delimiter = ',',
        default_value = "network,network-zoomout"
    )]
    pub methods: Vec<Method>,
    /// Weight of the orientation-aware term in the functional-map solve of the network methods
    /// (`match --fmap-orientation`; 0: the network's plain least squares). Default: the solve the
    /// model was trained with.
    #[arg(long)]
    pub fmap_orientation: Option<f64>,
    /// Solve the network methods' functional maps as for a partial source (`match
    /// --partial-source`): the pullback's equations, which hold when the source is a part of the
    /// target (with `--partial`, or pairs of partial scans).
    #[arg(long)]
    pub partial_source: bool,
    /// ZoomOut's slope (the network methods): the source's basis size over the target's at each
    /// size, in (0, 1]. Default: with --partial-source the part's area over the whole's, else 1.
    #[arg(long)]
    pub zoomout_slope: Option<f64>,
    /// ZoomOut's rounds (the network methods) on this many farthest-point samples of each shape,
    /// its last three rounds and the final map on every vertex; 0: every round on every vertex.
    /// Default: the service's.
    #[arg(long)]
    pub zoomout_samples: Option<usize>,
    /// `network-zoomout-select`: how much higher another start's orientation score must be than
    /// the network's to replace its answer (`match --select-margin`). Default: the service's.
    #[arg(long)]
    pub select_margin: Option<f64>,
    /// Precision of the network's products (`match --precision`). Default: the model's.
    #[arg(long)]
    pub precision: Option<heatcorr::fmnet::host_net::Precision>,
    /// Write the curves as an SVG plot.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Cache preprocessed shapes here.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// For `descriptor-nn`: SHOT heat-diffused in the model's k eigenpairs and blended, "T,BETA"
    /// (`descriptors::diffusion`; docs/RESULTS.md "Heat-diffused SHOT"), instead of SHOT as it is.
    #[arg(long)]
    pub descriptor_diffusion: Option<heatcorr::descriptors::diffusion::DescriptorDiffusion>,
    /// Evaluate at most this many source points per pair (evenly spaced through the ground-truth
    /// list; 0 = all). Each distinct ground-truth point costs one geodesic source.
    #[arg(long, default_value_t = 1000)]
    pub sample: usize,
    /// Partial sources: remove this fraction of each source's area (a geodesic ball around a seed
    /// vertex fixed per pair, `eval::partial::cut_to_fraction`), preprocess the rest with the model's
    /// parameters and match it to the full target. Errors are measured on the kept vertices.
    #[arg(long)]
    pub partial: Option<f64>,
    /// With --partial: vertices within this distance of the cut (along edges, in units of the
    /// original source's sqrt(area)) count as "near the cut" in the split statistics.
    #[arg(long, default_value_t = 0.1)]
    pub near_cut: f64,
    /// With --partial: scale each partial source by its own area (`unit`, as every upload) or by the
    /// target's (`target`: the part keeps its size relative to the whole it is matched into, as for
    /// a scan and a template in the same units; `match --partial-source` does the same).
    #[arg(long, value_enum, default_value_t = PartialScale::Unit)]
    pub partial_scale: PartialScale,
    /// With --partial: mixed into each pair's seed vertex choice (another value cuts other regions).
    #[arg(long, default_value_t = 0)]
    pub partial_seed: u64,
    /// Degrade each source as a scanner would, KIND[:LEVEL] (`eval::degrade`): `noise:P` (normal
    /// displacement, standard deviation P % of sqrt(area)), `holes:P` (three geodesic disks, P % of
    /// the area), `topology:P` (surfaces within P % of sqrt(area) in space and more than 0.15
    /// sqrt(area) apart along the surface glued), `pose` (random rotation, scale and translation),
    /// `resolution:N` (remeshed isotropically to N vertices, e.g. 5000 or 5k), `uneven:N` (N
    /// vertices, density 10 times higher at one end of the body than the other), `caps:P`
    /// (resolution:5000, then P % of the vertices moved to make 179-degree caps and needles). Errors
    /// are measured on the clean target through the degraded source's vertex map (a remeshed vertex:
    /// the ground truth of the nearest corner of the original triangle it lies on).
    #[arg(long, conflicts_with = "partial")]
    pub degrade: Option<heatcorr::eval::degrade::Degradation>,
}

use super::data::{read_vts, vts_path};

/// Source vertices to evaluate, their ground-truth target vertices, and (when known) the mirrored
/// ground truth, all in uploaded vertex indices.
type Truth = (Vec<u32>, Vec<u32>, Option<Vec<u32>>);

fn ground_truth(
    gt: GroundTruth,
    src: &Path,
    tgt: &Path,
    n_src: usize,
    n_tgt: usize,
) -> Result<Truth, String> {
    match gt {
        GroundTruth::Identity => {
            if n_src != n_tgt {
                return Err(format!(
                    "--gt identity needs equal vertex counts ({} has {n_src}, {} has {n_tgt})",
                    src.display(),
                    tgt.display(),
                ));
            }
            let idx: Vec<u32> = (0..n_src as u32).collect();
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

/// How `--partial` scales the partial source (see [`EvalArgs::partial_scale`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PartialScale {
    Unit,
    Target,
}

/// A cut may remove this much more area than asked (see `eval::partial::cut_to_fraction`).
const CUT_TOLERANCE: f64 = 0.02;

/// A source cut for `--partial` or degraded for `--degrade`: the preprocessed shape, the degraded
/// mesh and its ground truth, and which of its vertices lie near the cut.
struct PartialSource {
    shape: Shape,
    /// The seed vertex of a `--partial` cut.
    seed: Option<usize>,
    degraded: Degraded,
    /// The injective vertex map onto the original that the ground truth is composed through
    /// (`Degraded::scored_to_original`).
    scored: Vec<u32>,
    n_original: usize,
    near: Vec<bool>,
    /// Remeshes: each vertex's distance to its original vertex, in units of the original's
    /// sqrt(area), and its closest point on the original (the original triangle's corners and the
    /// barycentric weights).
    snap: Option<Vec<f64>>,
    counterparts: Option<Vec<([u32; 3], [f64; 3])>>,
    /// Milliseconds to degrade the source and to preprocess it.
    degrade_ms: f64,
    preprocess_ms: f64,
}

/// The partial source of the pair (`src`, `tgt`); `target_area`: the loaded target's area before its
/// normalisation, the area `--partial-scale target` preprocesses the part at (as `match
/// --partial-source` does).
fn partial_source(
    (src, tgt): (&Path, &Path),
    target_area: f64,
    args: &EvalArgs,
    how: SourceChange,
    params: &PreprocessParams,
    limits: &ReadOptions,
) -> Result<PartialSource, String> {
    let bytes = std::fs::read(src).map_err(|e| format!("cannot read {}: {e}", src.display()))?;
    let mesh = io::read_mesh(&bytes, io::format_from_extension(src), limits)
        .map_err(|e| format!("{}: {e}", src.display()))?;
    let pair = format!("{} -> {}", data::stem(src), data::stem(tgt));
    let t0 = std::time::Instant::now();
    let (degraded, seed) = match how {
        SourceChange::Partial(fraction) => {
            let name = format!("{pair} #{}", args.partial_seed);
            partial::cut_to_fraction(&mesh, &name, fraction, CUT_TOLERANCE)
                .map(|(c, s)| (Degraded::Cut(c), Some(s)))
                .map_err(|e| format!("{}: cut: {e}", src.display()))?
        }
        SourceChange::Degrade(d) => degrade::degrade(&mesh, d, &pair)
            .map(|c| (c, None))
            .map_err(|e| format!("{}: {d}: {e}", src.display()))?,
    };
    let degrade_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t0 = std::time::Instant::now();
    let ply = io::write_mesh(degraded.mesh(), Format::Ply);
    let shape = preprocess_part(&ply, src, target_area, args, params, limits)?;
    let preprocess_ms = t0.elapsed().as_secs_f64() * 1e3;
    let n = degraded.mesh().n_vertices();
    if shape.upload_vertices != n {
        return Err(format!(
            "{}: the partial shape has {} uploaded vertices, the cut {n}",
            src.display(),
            shape.upload_vertices,
        ));
    }
    let unit = total_area(&mesh.positions, &mesh.faces).sqrt();
    let (near, snap, counterparts) = match &degraded {
        Degraded::Cut(c) => (
            partial::near_cut(c, args.near_cut * unit).map_err(|e| e.to_string())?,
            None,
            None,
        ),
        // a remesh has no cut; its vertices are new points, each some way from its original vertex
        Degraded::Remeshed(r) => (
            vec![false; n],
            Some(r.snap_distances(&mesh).iter().map(|d| d / unit).collect()),
            Some(
                r.on_original
                    .iter()
                    .map(|l| (mesh.faces[l.triangle as usize], l.bary))
                    .collect(),
            ),
        ),
    };
    Ok(PartialSource {
        shape,
        seed,
        scored: degraded.scored_to_original(&mesh),
        degraded,
        n_original: mesh.n_vertices(),
        near,
        snap,
        counterparts,
        degrade_ms,
        preprocess_ms,
    })
}

/// The cut or degraded mesh `ply` of the source `src`, preprocessed at its own area or the
/// target's (`--partial-scale`), through the shape cache where there is one.
fn preprocess_part(
    ply: &[u8],
    src: &Path,
    target_area: f64,
    args: &EvalArgs,
    params: &PreprocessParams,
    limits: &ReadOptions,
) -> Result<Shape, String> {
    Ok(match (&args.cache, args.partial_scale) {
        (_, PartialScale::Target) => {
            pipeline::preprocess_at_area(ply, Some(Format::Ply), params, limits, Some(target_area))
                .map_err(|e| format!("{} (partial): {e}", src.display()))?
                .0
        }
        (Some(dir), PartialScale::Unit) => {
            // through the shape cache: the partial mesh is written beside it, named by its content
            let d = dir.join("partial");
            std::fs::create_dir_all(&d).map_err(|e| format!("{}: {e}", d.display()))?;
            let p = d.join(format!(
                "{}-{}.ply",
                data::stem(src),
                &content_hash(ply)[..16]
            ));
            if !p.exists() {
                heatcorr::fsutil::write_atomic(&p, ply)
                    .map_err(|e| format!("{}: {e}", p.display()))?;
            }
            data::load_shape(&p, params, limits, Some(dir))?
        }
        (None, PartialScale::Unit) => {
            pipeline::preprocess(ply, Some(Format::Ply), params, limits)
                .map_err(|e| format!("{} (partial): {e}", src.display()))?
                .0
        }
    })
}

/// What is done to each source before it is matched.
#[derive(Clone, Copy)]
enum SourceChange {
    /// `--partial F`
    Partial(f64),
    /// `--degrade KIND[:LEVEL]`
    Degrade(heatcorr::eval::degrade::Degradation),
}

impl SourceChange {
    fn of(args: &EvalArgs) -> Option<SourceChange> {
        match (args.partial, args.degrade) {
            (Some(f), _) => Some(SourceChange::Partial(f)),
            (None, Some(d)) => Some(SourceChange::Degrade(d)),
            (None, None) => None,
        }
    }
}

/// Everything gathered for one method over all pairs.
struct Variant {
    method: Method,
    errors: Vec<f64>,
    per_pair: Vec<serde_json::Value>,
    flipped: usize,
    eligible: usize,
    /// (sum, count) of confidences of partial vertices near / far from the cut
    conf_near: (f64, usize),
    conf_far: (f64, usize),
    err_near: Vec<f64>,
    err_far: Vec<f64>,
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

impl Variant {
    fn new(method: Method) -> Variant {
        Variant {
            method,
            errors: Vec::new(),
            per_pair: Vec::new(),
            flipped: 0,
            eligible: 0,
            conf_near: (0.0, 0),
            conf_far: (0.0, 0),
            err_near: Vec::new(),
            err_far: Vec::new(),
        }
    }
}

/// The pairs file: one "SOURCE TARGET" per line, `#` comments; relative paths that do not exist from
/// the working directory are taken from the file's own directory.
fn read_pairs(path: &Path) -> Result<Vec<(PathBuf, PathBuf)>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let resolve = |p: &str| {
        let p = PathBuf::from(p);
        if p.is_absolute() || p.exists() {
            p
        } else {
            base.join(p)
        }
    };
    let mut pairs = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap().trim();
        if line.is_empty() {
            continue;
        }
        match line.split_whitespace().collect::<Vec<_>>()[..] {
            [a, b] => pairs.push((resolve(a), resolve(b))),
            _ => {
                return Err(format!(
                    "{}:{}: expected 'SOURCE TARGET'",
                    path.display(),
                    ln + 1
                ))
            }
        }
    }
    if pairs.is_empty() {
        return Err("no pairs".into());
    }
    Ok(pairs)
}

/// One pair, loaded and ready to score: the shapes, the partial source (with `--partial`), the
/// evaluated source vertices (uploaded indices), their ground truth and mirrored ground truth on the
/// target's processing mesh, and the geodesic solver on it (unit area).
struct Pair {
    s: Shape,
    t: Shape,
    part: Option<PartialSource>,
    xs: Vec<u32>,
    gt_p: Vec<u32>,
    sym_p: Option<Vec<u32>>,
    solver: GeodesicSolver,
    /// Remeshes with `--gt identity`: the mean error (x100) of the ground truth's own map
    /// ([`truth_map_error`]).
    truth_map_x100: Option<f64>,
}

fn load_pair(
    src: &Path,
    tgt: &Path,
    args: &EvalArgs,
    params: &PreprocessParams,
    limits: &ReadOptions,
) -> Result<Pair, String> {
    let t = data::load_shape(tgt, params, limits, args.cache.as_deref())?;
    let part = match SourceChange::of(args) {
        Some(how) => {
            let target_area = t.normalisation.scale.powi(-2);
            Some(partial_source(
                (src, tgt),
                target_area,
                args,
                how,
                params,
                limits,
            )?)
        }
        None => None,
    };
    let s = match &part {
        Some(p) => p.shape.clone(),
        None => data::load_shape(src, params, limits, args.cache.as_deref())?,
    };
    let n_src = part.as_ref().map_or(s.upload_vertices, |p| p.n_original);
    let (mut xs, mut gt, mut sym) = ground_truth(args.gt, src, tgt, n_src, t.upload_vertices)?;
    if let Some(p) = &part {
        // original source vertices -> partial vertices; cut-away ones are dropped
        let (px, pg, kept) = partial::compose_truth(&p.scored, p.n_original, &xs, &gt);
        sym = sym.map(|v| kept.iter().map(|&j| v[j]).collect());
        xs = px;
        gt = pg;
    }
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
    let solver =
        GeodesicSolver::new(&t.mesh.positions, &t.mesh.faces, 1.0).map_err(|e| e.to_string())?;
    let to_proc = |v: u32| t.upload_lift[v as usize].nearest;
    let gt_p: Vec<u32> = gt.iter().map(|&v| to_proc(v)).collect();
    let sym_p = sym.map(|s| s.iter().map(|&v| to_proc(v)).collect());
    let truth_map_x100 = match (&part, args.gt) {
        (Some(p), GroundTruth::Identity) => truth_map_error(p, &xs, &t, &solver, &gt_p)?,
        _ => None,
    };
    Ok(Pair {
        s,
        t,
        part,
        xs,
        gt_p,
        sym_p,
        solver,
        truth_map_x100,
    })
}

/// A remesh's snap seen on the target, with ground truth vertex i -> vertex i: the mean error (x100)
/// of the map that sends each scored vertex `xs` to the target vertex nearest its true counterpart
/// (its closest point on the original, at the same weights in the target's same three vertices),
/// against the ground truth it is scored by (its original vertex's). None for a cut.
fn truth_map_error(
    p: &PartialSource,
    xs: &[u32],
    t: &Shape,
    solver: &GeodesicSolver,
    gt_p: &[u32],
) -> Result<Option<f64>, String> {
    let Some(counterparts) = &p.counterparts else {
        return Ok(None);
    };
    let to_proc = |v: u32| t.upload_lift[v as usize].nearest;
    let mapped: Vec<u32> = xs
        .iter()
        .map(|&x| {
            let (corners, bary) = counterparts[x as usize];
            let c = corners.map(|v| t.mesh.positions[to_proc(v) as usize]);
            let q: [f64; 3] =
                std::array::from_fn(|k| bary[0] * c[0][k] + bary[1] * c[1][k] + bary[2] * c[2][k]);
            let d = |i: usize| heatcorr::geometry::norm(heatcorr::geometry::sub(c[i], q));
            let nearest = (0..3).min_by(|&i, &j| d(i).total_cmp(&d(j))).unwrap();
            to_proc(corners[nearest])
        })
        .collect();
    let errors = eval::geodesic_errors(solver, &mapped, gt_p, 1.0).map_err(|e| e.to_string())?;
    Ok(mean(&errors).map(|e| 100.0 * e))
}

/// A method's answer on one pair.
struct Answer {
    map: Vec<u32>,
    confidence: Vec<f32>,
    match_ms: f64,
    processing_map: Vec<u32>,
    selection: Option<heatcorr::correspond::Selection>,
}

fn answer(
    method: Method,
    model: &heatcorr::fmnet::model_file::FmNetModel,
    args: &EvalArgs,
    s: &Shape,
    t: &Shape,
) -> Result<Answer, String> {
    match method {
        Method::Network | Method::NetworkZoomout | Method::NetworkZoomoutSelect => {
            let opts = CorrespondOptions {
                refine: match method {
                    Method::Network => Refine::None,
                    Method::NetworkZoomout => Refine::Zoomout,
                    _ => Refine::ZoomoutSelect,
                },
                zoomout: None,
                fmap_orientation: args.fmap_orientation,
                partial_source: args.partial_source,
                zoomout_slope: args.zoomout_slope,
                zoomout_samples: args.zoomout_samples,
                select_margin: args.select_margin,
                cancel: Default::default(),
                solved: None,
            };
            let c = correspond(model, s, t, &opts).map_err(|e| e.to_string())?;
            Ok(Answer {
                map: c.map,
                confidence: c.confidence,
                match_ms: c.timings_ms.total,
                processing_map: c.processing_map,
                selection: c.selection,
            })
        }
        Method::DescriptorNn => {
            let t0 = std::time::Instant::now();
            let (map, processing_map) = baseline::descriptor_nearest_neighbour_lifted(
                s,
                t,
                args.descriptor_diffusion.map(|d| (d, model.k)),
            )
            .map_err(|e| e.to_string())?;
            Ok(Answer {
                // no confidence: the baseline has no functional map to measure it by
                confidence: vec![0f32; s.upload_vertices],
                map,
                match_ms: t0.elapsed().as_secs_f64() * 1e3,
                processing_map,
                selection: None,
            })
        }
        Method::DescriptorZoomout => {
            let zo = ZoomOutParams {
                k_start: 20.min(model.k),
                k_end: s.k().min(t.k()),
                step: 5,
            };
            let b = baseline::descriptor_zoomout(s, t, &zo).map_err(|e| e.to_string())?;
            Ok(Answer {
                map: b.map,
                confidence: b.confidence,
                match_ms: b.nearest_neighbour_ms + b.zoomout_ms,
                processing_map: b.processing_map,
                selection: None,
            })
        }
    }
}

/// Scores `variant`'s method on one pair and adds the pair's row and errors to it.
fn score_pair(
    variant: &mut Variant,
    model: &heatcorr::fmnet::model_file::FmNetModel,
    args: &EvalArgs,
    (src, tgt): (&Path, &Path),
    pair: &Pair,
    geodesic_method: &str,
) -> Result<(), String> {
    let a = answer(variant.method, model, args, &pair.s, &pair.t)?;
    let to_proc = |v: u32| pair.t.upload_lift[v as usize].nearest;
    let mapped: Vec<u32> = pair
        .xs
        .iter()
        .map(|&x| to_proc(a.map[x as usize]))
        .collect();
    let errors =
        eval::geodesic_errors(&pair.solver, &mapped, &pair.gt_p, 1.0).map_err(|e| e.to_string())?;
    let flip = match &pair.sym_p {
        Some(sp) => Some(
            eval::flip_stats(&pair.solver, &mapped, &pair.gt_p, sp, 1.0, 0.05)
                .map_err(|e| e.to_string())?,
        ),
        None => None,
    };
    let rep = EvalReport::from_errors(
        &format!("{} -> {}", src.display(), tgt.display()),
        geodesic_method,
        &errors,
        &eval::default_thresholds(101),
        flip,
    );
    if let Some(f) = &rep.flip {
        variant.flipped += f.flipped;
        variant.eligible += f.eligible;
    }
    let mut row = json!({
        "source": src.display().to_string(),
        "target": tgt.display().to_string(),
        "mean_error_x100": rep.mean_error_x100,
        "flip_rate": rep.flip.as_ref().map(|f| f.rate),
        "match_ms": a.match_ms,
    });
    // the unsupervised orientation score of the answer (`matching::orientation`): a map with part
    // of the body swapped left for right scores low
    let score = heatcorr::matching::orientation_score(
        &pair.s.mesh,
        &pair.t.mesh,
        &a.processing_map,
        heatcorr::correspond::ORIENTATION_RINGS,
    )
    .map_err(|e| e.to_string())?;
    row["orientation_score"] = json!(score.score);
    if let Some(sel) = &a.selection {
        row["selection"] = json!(sel);
    }
    if let Some(p) = &pair.part {
        row["partial"] = score_near_cut(variant, pair, p, &a.confidence, &errors);
    }
    variant.errors.extend(errors);
    variant.per_pair.push(row);
    Ok(())
}

/// With `--partial`: adds the pair's confidences and errors near the cut and far from it to
/// `variant`'s sums; the pair's own split, as JSON.
fn score_near_cut(
    variant: &mut Variant,
    pair: &Pair,
    p: &PartialSource,
    confidence: &[f32],
    errors: &[f64],
) -> serde_json::Value {
    let xs = &pair.xs;
    let conf: Vec<f64> = confidence.iter().map(|&c| c as f64).collect();
    let (cn, cf) = partial::split_means(&conf, &p.near);
    for (&c, &near) in conf.iter().zip(&p.near) {
        let acc = if near {
            &mut variant.conf_near
        } else {
            &mut variant.conf_far
        };
        acc.0 += c;
        acc.1 += 1;
    }
    let near_x: Vec<bool> = xs.iter().map(|&x| p.near[x as usize]).collect();
    let (en, ef) = partial::split_means(errors, &near_x);
    for (&e, &near) in errors.iter().zip(&near_x) {
        if near {
            variant.err_near.push(e)
        } else {
            variant.err_far.push(e)
        }
    }
    json!({
        "removed_area_fraction": match &p.degraded {
            Degraded::Cut(c) => Some(c.removed_area_fraction),
            Degraded::Remeshed(_) => None,
        },
        "seed_vertex": p.seed,
        "source_vertices": p.degraded.mesh().n_vertices(),
        "snap_distance_x100": snap_x100(p, xs),
        "truth_map_error_x100": pair.truth_map_x100,
        "laplacian": p.shape.laplacian,
        "degrade_ms": p.degrade_ms,
        "source_preprocess_ms": p.preprocess_ms,
        "evaluated": xs.len(),
        "mean_confidence_near_cut": cn,
        "mean_confidence_far": cf,
        "mean_error_x100_near_cut": en.map(|e| 100.0 * e),
        "mean_error_x100_far": ef.map(|e| 100.0 * e),
    })
}

/// A method's summary over all pairs (its curve, means and per-pair rows).
fn summary(v: &Variant, geodesic_method: &str, partial: bool) -> (CurveSeries, serde_json::Value) {
    let name = v.method.name();
    let rep = EvalReport::from_errors(
        name,
        geodesic_method,
        &v.errors,
        &eval::default_thresholds(101),
        None,
    );
    let mut row = json!({
        "method": name,
        "pairs": v.per_pair.len(),
        "mean_error_x100": rep.mean_error_x100,
        "median_error": rep.median_error,
        "flip_rate": if v.eligible > 0 { Some(v.flipped as f64 / v.eligible as f64) } else { None },
        "thresholds": rep.thresholds,
        "curve_percent": rep.curve_percent,
        "per_pair": v.per_pair,
    });
    if partial {
        let m = |(s, c): (f64, usize)| (c > 0).then(|| s / c as f64);
        row["partial"] = json!({
            "mean_confidence_near_cut": m(v.conf_near),
            "mean_confidence_far": m(v.conf_far),
            "vertices_near_cut": v.conf_near.1,
            "vertices_far": v.conf_far.1,
            "mean_error_x100_near_cut": mean(&v.err_near).map(|e| 100.0 * e),
            "mean_error_x100_far": mean(&v.err_far).map(|e| 100.0 * e),
            "evaluated_near_cut": v.err_near.len(),
            "evaluated_far": v.err_far.len(),
        });
    }
    (CurveSeries::from_report(name, &rep), row)
}

/// What the cut or degraded sources were, pair by pair, for the report's sections.
#[derive(Default)]
struct SourceStats {
    /// Cuts (every vertex an original one): the fraction of the area removed, and of the vertices
    /// not in the degraded mesh (removed by holes, welded by gluing).
    removed_fractions: Vec<f64>,
    vertex_losses: Vec<f64>,
    /// Remeshes: the vertex count, and the mean snap distance (x100) of the scored vertices.
    vertices: Vec<f64>,
    snap_x100: Vec<f64>,
    /// Remeshes with `--gt identity`: the ground truth's own map's mean error (x100).
    truth_map_x100: Vec<f64>,
    /// Sources preprocessed on the robust Laplacian.
    robust: usize,
    degrade_ms: Vec<f64>,
    preprocess_ms: Vec<f64>,
}

impl SourceStats {
    fn add(&mut self, p: &PartialSource, pair: &Pair) {
        let n = p.degraded.mesh().n_vertices() as f64;
        match &p.degraded {
            Degraded::Cut(c) => {
                self.removed_fractions.push(c.removed_area_fraction);
                self.vertex_losses.push(1.0 - n / p.n_original as f64);
            }
            Degraded::Remeshed(_) => self.vertices.push(n),
        }
        self.snap_x100.extend(snap_x100(p, &pair.xs));
        self.truth_map_x100.extend(pair.truth_map_x100);
        self.robust += (p.shape.laplacian == heatcorr::spectral::LaplacianKind::Robust) as usize;
        self.degrade_ms.push(p.degrade_ms);
        self.preprocess_ms.push(p.preprocess_ms);
    }
}

/// A remesh's mean snap distance over the scored vertices `xs`, x100 (None for a cut).
fn snap_x100(p: &PartialSource, xs: &[u32]) -> Option<f64> {
    let d = p.snap.as_ref()?;
    let d: Vec<f64> = xs.iter().map(|&x| d[x as usize]).collect();
    mean(&d).map(|m| 100.0 * m)
}

/// The report's `degradation` section (null without `--degrade`).
fn degradation_settings(args: &EvalArgs, stats: &SourceStats) -> serde_json::Value {
    let Some(d) = args.degrade else {
        return serde_json::Value::Null;
    };
    let mut v = json!({
        "degradation": d.to_string(),
        "applied_to": "each source; errors on the clean target through the source's vertex map",
        "seeded_by": "the pair's name (eval::degrade)",
        "mean_removed_area_fraction": mean(&stats.removed_fractions),
        "mean_vertex_loss_fraction": mean(&stats.vertex_losses),
        "near_cut_radius_sqrt_area": args.near_cut,
        "sources_on_robust_laplacian": stats.robust,
        "mean_degrade_ms": mean(&stats.degrade_ms),
        "mean_source_preprocess_ms": mean(&stats.preprocess_ms),
    });
    if !stats.vertices.is_empty() {
        v["mean_source_vertices"] = json!(mean(&stats.vertices));
        v["mean_snap_distance_x100"] = json!(mean(&stats.snap_x100));
        v["mean_truth_map_error_x100"] = json!(mean(&stats.truth_map_x100));
        v["snap"] = json!(
            "remeshed vertices are new points: each scored one takes the ground truth of its \
             original vertex, the corner of its closest point's triangle nearest it (of those \
             sharing one, the closest stands for it); the snap distance (Euclidean, x100 \
             sqrt(area)) bounds what that moves any map's error by on near-isometric pairs; the \
             truth map (--gt identity) sends each to the target vertex nearest its true \
             counterpart, and its error is what the snap charges a perfect map"
        );
    }
    v
}

/// The report's `partial` section (null without `--partial`).
fn partial_settings(args: &EvalArgs, removed_fractions: &[f64]) -> serde_json::Value {
    let Some(f) = args.partial else {
        return serde_json::Value::Null;
    };
    json!({
        "fraction": f,
        "cut": "geodesic ball (edge distance) around a per-pair seed vertex, removed area within +0.02 of the fraction (eval::partial::cut_to_fraction)",
        "partial_seed": args.partial_seed,
        "scale": match args.partial_scale {
            PartialScale::Unit => "unit area (its own)",
            PartialScale::Target => "the target's area",
        },
        "partial_source_solve": args.partial_source,
        "zoomout_slope": args.zoomout_slope.map_or(json!("auto"), |s| json!(s)),
        "mean_removed_area_fraction": mean(removed_fractions),
        "near_cut_radius_sqrt_area": args.near_cut,
    })
}

fn check_args(args: &EvalArgs) -> Result<(), String> {
    if let Some(f) = args.partial {
        if !(f > 0.0 && f < 1.0) {
            return Err(format!("--partial {f}: the fraction must lie in (0, 1)"));
        }
    }
    if !(args.near_cut > 0.0 && args.near_cut.is_finite()) {
        return Err(format!("--near-cut {} must be positive", args.near_cut));
    }
    if let Some(p) = &args.plot {
        heatcorr::fsutil::check_writable(p)?;
    }
    Ok(())
}

pub fn run(args: EvalArgs) -> Result<(), String> {
    check_args(&args)?;
    let source = args.model.resolve()?;
    let mut model = source
        .load()
        .map_err(|e| format!("model {}: {e}", source.label()))?;
    if let Some(p) = args.precision {
        model.precision = p;
    }
    let params = model
        .preprocess
        .clone()
        .unwrap_or_else(PreprocessParams::default);
    let limits = ReadOptions::default();
    let pairs = read_pairs(&args.pairs)?;
    let mut variants: Vec<Variant> = args.methods.iter().map(|&m| Variant::new(m)).collect();
    let mut stats = SourceStats::default();
    let mut geodesic_method = String::new();
    // a bar on a terminal, a line a pair otherwise
    let bar = super::progress::bar(pairs.len() as u64);
    for (i, (src, tgt)) in pairs.iter().enumerate() {
        let what = format!("{} -> {}", data::stem(src), data::stem(tgt));
        if super::progress::on_terminal() {
            bar.set_message(what);
        } else {
            eprintln!("pair {}/{}: {what}", i + 1, pairs.len());
        }
        let pair = load_pair(src, tgt, &args, &params, &limits)?;
        geodesic_method = heatcorr::geodesic::SourceDistances::method(&pair.solver);
        if let Some(p) = &pair.part {
            stats.add(p, &pair);
        }
        for variant in variants.iter_mut() {
            score_pair(variant, &model, &args, (src, tgt), &pair, &geodesic_method)?;
        }
        bar.inc(1);
    }
    // the bar goes, so that the report (standard output, often the same terminal) starts on its own line
    bar.finish_and_clear();
    let (series, out): (Vec<_>, Vec<_>) = variants
        .iter()
        .map(|v| summary(v, &geodesic_method, SourceChange::of(&args).is_some()))
        .unzip();
    if let Some(p) = &args.plot {
        let title = match SourceChange::of(&args) {
            Some(SourceChange::Partial(f)) => format!(
                "{} ({} pairs, partial sources: {:.0}% of the area removed)",
                args.pairs.display(),
                pairs.len(),
                100.0 * f
            ),
            Some(SourceChange::Degrade(d)) => format!(
                "{} ({} pairs, sources degraded: {d})",
                args.pairs.display(),
                pairs.len()
            ),
            None => format!("{} ({} pairs)", args.pairs.display(), pairs.len()),
        };
        let svg = curves_svg(&series, &title);
        heatcorr::fsutil::write_atomic(p, svg.as_bytes())
            .map_err(|e| format!("{}: {e}", p.display()))?;
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "model": source.label(),
            // which weights gave these figures (the model card's digest of its weights file)
            "weights_sha256": model.weights_sha256,
            "ground_truth": format!("{:?}", args.gt).to_lowercase(),
            "geodesics": geodesic_method,
            "sample": args.sample,
            "precision": model.precision.name(),
            "threads": rayon::current_num_threads(),
            "select_margin": args.select_margin.unwrap_or(heatcorr::correspond::SELECT_MARGIN),
            "zoomout_samples": args.zoomout_samples.unwrap_or(heatcorr::correspond::ZOOMOUT_SAMPLES),
            "partial": partial_settings(&args, &stats.removed_fractions),
            "degradation": degradation_settings(&args, &stats),
            "results": out,
        }))
        .unwrap()
    );
    Ok(())
}
