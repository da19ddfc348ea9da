//! `heatcorr match SRC TGT`: the vertex map from SRC to TGT with a trained model.

use super::data;
use clap::{Args, ValueEnum};
use heatcorr::correspond::{correspond, CorrespondOptions, Refine};
use heatcorr::fmnet::data::TrainingShape;
use heatcorr::fmnet::model_file::save_model;
use heatcorr::fmnet::{optimize_pair, PairOptimization};
use heatcorr::shape::PreprocessParams;
use std::io::Write;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RefineArg {
    /// The network's map alone (fastest).
    None,
    /// ZoomOut from the network's map.
    Zoomout,
    /// ZoomOut from the network's map, the SHOT map and the learned-feature map; keep the best-oriented.
    ZoomoutSelect,
}

impl RefineArg {
    /// The library's refinement.
    pub fn refine(self) -> Refine {
        match self {
            RefineArg::None => Refine::None,
            RefineArg::Zoomout => Refine::Zoomout,
            RefineArg::ZoomoutSelect => Refine::ZoomoutSelect,
        }
    }

    /// The argument naming `r`.
    pub fn of(r: Refine) -> RefineArg {
        match r {
            Refine::None => RefineArg::None,
            Refine::Zoomout => RefineArg::Zoomout,
            Refine::ZoomoutSelect => RefineArg::ZoomoutSelect,
        }
    }
}

/// Which model a subcommand uses (`heatcorr::models::resolve`).
#[derive(Args, Clone)]
pub struct ModelArgs {
    /// The model: a name looked up in the models directory (`default` falls back to the model
    /// built into this binary when the directory has none), or a model directory (a path with a
    /// slash, or an existing directory).
    #[arg(long, env = "HEATCORR_MODEL", default_value = heatcorr::models::DEFAULT_MODEL, value_name = "NAME|DIR")]
    pub model: String,
    /// Where model names are looked up, as for `serve`.
    #[arg(long, env = "HEATCORR_MODELS_DIR", default_value = heatcorr::models::DEFAULT_MODELS_DIR)]
    pub models_dir: PathBuf,
}

impl ModelArgs {
    /// The model these arguments name; a one-line error.
    pub fn resolve(&self) -> Result<heatcorr::models::ModelSource, String> {
        heatcorr::models::resolve(&self.model, &self.models_dir)
    }
}

/// How `match` writes the map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MapFormat {
    /// One 0-based target vertex index a line.
    Txt,
    /// `{"map": [...], "confidence": [...], "source_vertices": n, "target_vertices": m}`.
    Json,
    /// NumPy `.npy`, a 1-D little-endian uint32 array.
    Npy,
}

impl MapFormat {
    /// The format `--format` names, else the one `--out`'s extension names (`.npy`, `.json`, any
    /// other: text).
    pub fn resolve(explicit: Option<MapFormat>, out: Option<&std::path::Path>) -> MapFormat {
        explicit.unwrap_or_else(|| {
            let ext = out
                .and_then(|p| p.extension())
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase);
            match ext.as_deref() {
                Some("npy") => MapFormat::Npy,
                Some("json") => MapFormat::Json,
                _ => MapFormat::Txt,
            }
        })
    }

    /// The map (and each source vertex's confidence, for JSON) in this format.
    pub fn encode(self, c: &heatcorr::correspond::Correspondence) -> Vec<u8> {
        match self {
            MapFormat::Txt => {
                let mut text = Vec::with_capacity(c.map.len() * 6);
                for j in &c.map {
                    writeln!(text, "{j}").expect("writing to memory");
                }
                text
            }
            MapFormat::Json => {
                let mut v = serde_json::to_vec(&serde_json::json!({
                    "map": c.map,
                    "confidence": c.confidence,
                    "source_vertices": c.source_vertices,
                    "target_vertices": c.target_vertices,
                }))
                .expect("a JSON value serialises");
                v.push(b'\n');
                v
            }
            MapFormat::Npy => heatcorr::npy::write_npy_u32(&[c.map.len()], &c.map),
        }
    }
}

#[derive(Args)]
pub struct MatchArgs {
    /// Source mesh, or a shape file from `preprocess --out` (told by its content).
    pub source: PathBuf,
    /// Target mesh, or a shape file from `preprocess --out` (told by its content).
    pub target: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
    /// How the network's functional map becomes the vertex map (the service's default too).
    #[arg(long, value_enum, default_value_t = RefineArg::of(heatcorr::correspond::DEFAULT_REFINE))]
    pub refine: RefineArg,
    /// Weight of the orientation-aware term (Ren et al. 2018) in the functional-map solve: C then
    /// also commutes with each shape's orientation operators, which keeps left and right apart.
    /// 0: the network's plain least squares. Default: the solve the model was trained with
    /// (`train --fmap-orientation`, in the model card: 100 for the shipped `models/default`, 0 for
    /// `models/plain`).
    #[arg(long)]
    pub fmap_orientation: Option<f64>,
    /// SRC is a part of TGT (a scan with a region missing, matched into a complete shape), in the
    /// same units: SRC is preprocessed at TGT's scale instead of its own unit area (so SHOT's radius
    /// covers the same piece of body on both), and the functional map's pullback is solved, whose
    /// equations hold on the part (Rodola et al. 2017); the maps are slanted (the part's basis in
    /// proportion to its share of the whole's area, in the network's point map and in ZoomOut). SRC is a mesh file, or a shape file
    /// made by `preprocess --part-of TGT`. For two complete shapes leave it off.
    #[arg(long)]
    pub partial_source: bool,
    /// With `--refine zoomout-select`: how much higher the SHOT or feature start's orientation
    /// score must be than the network's to replace its answer, in [0, 2]. Default: the service's
    /// (docs/RESULTS.md "The selection's margin").
    #[arg(long)]
    pub select_margin: Option<f64>,
    /// Precision of the network's products: f32, or bf16 inputs with f32 sums (on Intel AMX tiles
    /// where the CPU has them, else the same rounding in f32 products). Default: the model card's
    /// `inference_precision`.
    #[arg(long)]
    pub precision: Option<heatcorr::fmnet::host_net::Precision>,
    /// Write the map here: for each SRC vertex, in SRC's vertex order, the 0-based TGT vertex matched
    /// to it. The format follows the extension unless --format names one: `.npy` a NumPy 1-D uint32
    /// array (`numpy.load`), `.json` an object with `map`, `confidence`, `source_vertices` and
    /// `target_vertices`, anything else text (one index a line).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The map's format, for --out or (without --out) standard output: txt, json or npy. Default:
    /// by --out's extension, else txt.
    #[arg(long, value_enum)]
    pub format: Option<MapFormat>,
    /// Also write a viewer page here: one self-contained HTML file (three.js inlined, works offline)
    /// showing SRC and TGT side by side with orbit controls, each TGT vertex coloured by its position
    /// and each SRC vertex like the TGT vertex matched to it (the service's
    /// `/v1/correspondences/{id}/view`). SRC and TGT must be mesh files, not shape files.
    #[arg(long, value_name = "FILE.html")]
    pub view: Option<PathBuf>,
    /// Print timings per phase and the model used as JSON.
    #[arg(long)]
    pub json: bool,
    /// The paper's single-pair experiment: N unsupervised heat-kernel training steps on this pair alone
    /// (from the model's weights), then the map. 0: the model as it is.
    #[arg(long, default_value_t = 0)]
    pub optimize: usize,
    /// Adam learning rate of --optimize (1e-3 beat 1e-4 on a validation pair, remeshed 070 -> 075).
    #[arg(long, default_value_t = 1e-3)]
    pub optimize_lr: f64,
    /// Diffusion time of --optimize (default: the last t of the model's schedule).
    #[arg(long)]
    pub optimize_t: Option<f64>,
    /// Seed of --optimize's vertex subsets.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Save the model after --optimize here (a model directory `eval` and `serve` can use).
    #[arg(long)]
    pub save_model: Option<PathBuf>,
    /// Largest accepted mesh.
    #[arg(long, default_value_t = heatcorr::mesh::io::ReadOptions::default().max_vertices)]
    pub max_vertices: usize,
}

/// The checks that need no input file: where the map goes and in which format, and what `--view` draws.
fn check_args(args: &MatchArgs) -> Result<MapFormat, String> {
    for out in [&args.out, &args.view].into_iter().flatten() {
        heatcorr::fsutil::check_writable(out)?;
    }
    if let Some(dir) = &args.save_model {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let format = MapFormat::resolve(args.format, args.out.as_deref());
    if args.out.is_none() && args.json && args.format.is_some() {
        return Err(
            "--format without --out writes the map to standard output, where --json writes its \
             report: give --out FILE"
                .into(),
        );
    }
    if args.out.is_none()
        && format == MapFormat::Npy
        && std::io::IsTerminal::is_terminal(&std::io::stdout())
    {
        return Err(
            "--format npy writes binary data: give --out FILE.npy or redirect standard output"
                .into(),
        );
    }
    if args.view.is_some() {
        for p in [&args.source, &args.target] {
            if data::is_shape_file(p) {
                return Err(format!(
                    "--view draws the meshes: {} is a shape file, give the mesh it was made from",
                    p.display()
                ));
            }
        }
    }
    Ok(format)
}

/// `--optimize N`: the model fine-tuned on the pair (saved with `--save-model`) and its report.
fn optimize(
    args: &MatchArgs,
    model: &heatcorr::fmnet::FmNetModel,
    src: &heatcorr::shape::Shape,
    tgt: &heatcorr::shape::Shape,
) -> Result<(heatcorr::fmnet::FmNetModel, serde_json::Value), String> {
    let t2 = std::time::Instant::now();
    let ts = |name: &str, s: &heatcorr::shape::Shape| {
        TrainingShape::for_model(name, s, model).map_err(|e| format!("{name}: {e}"))
    };
    let (x, y) = (ts("source", src)?, ts("target", tgt)?);
    let popts = PairOptimization {
        steps: args.optimize,
        lr: args.optimize_lr,
        t: args.optimize_t,
        seed: args.seed,
        ..Default::default()
    };
    let bar = super::progress::bar(popts.steps as u64);
    let cancel = std::sync::atomic::AtomicBool::new(false);
    let (tuned, losses) = optimize_pair(
        model,
        &x,
        &y,
        &popts,
        |p| {
            bar.set_position(p.iteration as u64);
            bar.set_message(format!("optimize: loss {:.3e} t {}", p.loss, p.t));
        },
        &cancel,
    )
    .map_err(|e| e.to_string())?;
    bar.finish_and_clear();
    let finite: Vec<f64> = losses.iter().copied().filter(|l| l.is_finite()).collect();
    let head = finite.iter().take(5).sum::<f64>() / finite.len().clamp(1, 5) as f64;
    let tail = finite.iter().rev().take(5).sum::<f64>() / finite.len().clamp(1, 5) as f64;
    let report = serde_json::json!({
        "steps": args.optimize,
        "lr": args.optimize_lr,
        "t": tuned.train.as_ref().map(|c| c.schedule.first_t()),
        "loss_first5_mean": head,
        "loss_last5_mean": tail,
        "ms": t2.elapsed().as_secs_f64() * 1e3,
    });
    if let Some(dir) = &args.save_model {
        save_model(dir, &tuned).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    Ok((tuned, report))
}

/// `--view FILE`: the viewer page of the map between the two meshes.
fn write_view(args: &MatchArgs, view: &std::path::Path, map: &[u32]) -> Result<(), String> {
    let read =
        |p: &PathBuf| std::fs::read(p).map_err(|e| format!("cannot read {}: {e}", p.display()));
    let name = |p: &PathBuf| {
        p.file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    };
    let title = format!("{} \u{2192} {}", name(&args.source), name(&args.target));
    let html = heatcorr::service::engine::viewer_html(
        &read(&args.source)?,
        &read(&args.target)?,
        map,
        &title,
    )
    .map_err(|e| format!("--view: {e}"))?;
    heatcorr::fsutil::write_atomic(view, html.as_bytes())
        .map_err(|e| format!("{}: {e}", view.display()))
}

pub fn run(args: MatchArgs) -> Result<(), String> {
    let t0 = std::time::Instant::now();
    let format = check_args(&args)?;
    let source = args.model.resolve()?;
    let model_error = |e: heatcorr::fmnet::FmNetError| format!("model {}: {e}", source.label());
    let (card_params, k_net) = source.card_preprocess_and_k().map_err(model_error)?;
    let mut params = card_params.unwrap_or_else(PreprocessParams::default);
    // Without refinement (and for --optimize, which trains on the network's k) only the eigenpairs
    // the network reads are used: computing the card's larger k for ZoomOut would cost about 80 ms
    // of eigensolver per 6890-vertex shape for nothing. The first k pairs are the same either way.
    if matches!(args.refine, RefineArg::None) {
        params.k = params.k.min(k_net.max(1));
    }
    let limits = heatcorr::mesh::io::ReadOptions {
        max_vertices: args.max_vertices,
    };
    let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;
    // The weights load while the shapes are read or preprocessed, and the two shapes go side by side:
    // on 2 cores each core runs one shape's single-threaded eigensolver, then both share the two
    // SHOT passes (cold match of two FAUST shapes: 1.33 s against 1.41 s one shape after the
    // other). This lost (1.96 s against 1.60 s) while SHOT ran several times slower on a thread that
    // had run the eigensolver (`heatcorr::simd_state`).
    let ((model, load_ms), ((src, tgt), preprocess_ms)) = rayon::join(
        || {
            let t = std::time::Instant::now();
            (source.load(), ms(t))
        },
        || {
            let t = std::time::Instant::now();
            let load = |p: &std::path::Path| data::load_shape(p, &params, &limits, None);
            let pair = if args.partial_source {
                // the part is scaled as the whole it goes into: the target first, then the source
                // at the target's area (`pipeline::preprocess_at_area`)
                match load(&args.target) {
                    Ok(tgt) => {
                        let area = tgt.normalisation.scale.powi(-2);
                        (
                            data::load_partial_shape(&args.source, area, &params, &limits),
                            Ok(tgt),
                        )
                    }
                    // the target's error is the one reported (it is checked first below)
                    Err(e) => (Err(String::new()), Err(e)),
                }
            } else {
                rayon::join(|| load(&args.source), || load(&args.target))
            };
            (pair, ms(t))
        },
    );
    let mut model = model.map_err(model_error)?;
    if let Some(p) = args.precision {
        model.precision = p;
    }
    let (tgt, src) = (tgt?, src?);
    let opts = CorrespondOptions {
        refine: args.refine.refine(),
        zoomout: None,
        fmap_orientation: args.fmap_orientation,
        partial_source: args.partial_source,
        zoomout_slope: None,
        zoomout_samples: None,
        select_margin: args.select_margin,
        cancel: Default::default(),
        solved: None,
    };
    let (model, optimize_json) = if args.optimize > 0 {
        optimize(&args, &model, &src, &tgt)?
    } else {
        if args.save_model.is_some() {
            return Err("--save-model needs --optimize N".into());
        }
        (model, serde_json::Value::Null)
    };
    let c = correspond(&model, &src, &tgt, &opts).map_err(|e| e.to_string())?;
    if let Some(out) = &args.out {
        heatcorr::fsutil::write_atomic(out, &format.encode(&c))
            .map_err(|e| format!("{}: {e}", out.display()))?;
    }
    if let Some(view) = &args.view {
        write_view(&args, view, &c.map)?;
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "model": source.label(),
                "weights_sha256": model.weights_sha256,
                "source_vertices": c.source_vertices,
                "target_vertices": c.target_vertices,
                "timings_ms": {
                    "model_load": load_ms,
                    "preprocess": preprocess_ms,
                    "match": c.timings_ms,
                    "total": t0.elapsed().as_secs_f64() * 1e3,
                },
                "optimize": optimize_json,
                "selection": c.selection,
                "fmap_orientation": c.fmap_orientation,
                "fmap_iterations": c.fmap_iterations,
                // whether each shape's network features were read from its shape file
                // (`preprocess --model`) instead of computed
                "features_stored": {"source": c.features_stored[0], "target": c.features_stored[1]},
                "precision": model.precision.name(),
                "amx_tiles": model.precision == heatcorr::fmnet::host_net::Precision::Bf16
                    && heatcorr::fmnet::bf16_product::uses_tiles(),
                "bf16_kernel": (model.precision == heatcorr::fmnet::host_net::Precision::Bf16)
                    .then(|| heatcorr::fmnet::bf16_product::Bf16Kernel::best().name()),
                "mean_confidence": c.confidence.iter().map(|&x| x as f64).sum::<f64>() / c.confidence.len().max(1) as f64,
            })
        );
    } else if args.out.is_none() {
        let mut stdout = std::io::stdout().lock();
        stdout
            .write_all(&format.encode(&c))
            .and_then(|_| stdout.flush())
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}
