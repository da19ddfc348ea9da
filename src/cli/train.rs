//! `heatcorr train`: unsupervised FM-Net training with a heat-decay schedule, with a progress bar.

use super::data;
use super::preprocess::ParamArgs;
use clap::{Args, ValueEnum};
use heatcorr::descriptors::diffusion::DescriptorDiffusion;
use heatcorr::eval::degrade::Degradation;
use heatcorr::fmnet::backend::ComputeDevice;
use heatcorr::fmnet::data::TrainingShape;
use heatcorr::fmnet::model_file::{load_model, save_model};
use heatcorr::fmnet::schedule::{k_eff, HeatSchedule};
use heatcorr::fmnet::train::{train, TrainConfig, TrainOptions};
use heatcorr::fmnet::{GeodesicPool, TrainLoss};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub enum LossArg {
    Heat,
    Geodesic,
    Supervised,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Training meshes or preprocessed shapes (.hcs), or directories of them.
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// Held-out meshes or shapes for the validation loss (at the schedule's first t).
    #[arg(long, num_args = 1..)]
    pub validate: Vec<PathBuf>,
    /// Heat-decay schedule "from_iteration:t,...", t on unit-area shapes.
    #[arg(long, default_value = "0:0.01,5000:0.001")]
    pub schedule: String,
    #[arg(long, default_value_t = 10_000)]
    pub iterations: usize,
    /// Vertices drawn per shape and step.
    #[arg(long, default_value_t = 1500)]
    pub vertices: usize,
    /// heat: the paper's heat-kernel loss; geodesic: Halimi et al.'s geodesic-matrix loss on a pool of
    /// vertices per shape whose geodesics are computed once (see --geodesic-pool).
    #[arg(long, value_enum, default_value_t = LossArg::Heat)]
    pub loss: LossArg,
    /// Vertices per shape with precomputed all-pairs geodesics (geodesic loss); each step's subset is
    /// drawn from them. Memory: pool^2 x 4 bytes per shape.
    #[arg(long, default_value_t = 2000)]
    pub geodesic_pool: usize,
    /// Ground truth for --loss supervised: identity (vertex i is the same point on every training
    /// mesh, e.g. FAUST registrations) or vts (`corres/<name>.vts` beside each mesh, line k the same
    /// point on every shape).
    #[arg(long, value_enum, default_value_t = super::eval::GroundTruth::Identity)]
    pub gt: super::eval::GroundTruth,
    /// Start from this model's weights (same network configuration) instead of a fresh initialisation;
    /// the new card records it (`train.init`: its weights' SHA-256 and its own run).
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Residual blocks.
    #[arg(long, default_value_t = 7)]
    pub blocks: usize,
    /// Batch normalisation after each Linear on the current shape's statistics (the reference code's
    /// choice: per-shape feature standardisation, also at inference).
    #[arg(long)]
    pub batch_norm: bool,
    /// Weight of the orientation-aware commutativity term (Ren et al. 2018; not in the paper):
    /// `||C D^X_i - D^Y_i C||^2` over operators `h -> <n x grad WKS_i, grad h>` that a left/right swap
    /// anticommutes with. 0: the paper's objective.
    #[arg(long, default_value_t = 0.0)]
    pub orientation: f64,
    /// Weight of the orientation-aware term inside the functional-map solve (the solve of
    /// `match --fmap-orientation`, differentiated through its adjoint; not in the paper). The model
    /// records it and `match` uses the same solve by default. 0: plain least squares.
    #[arg(long, default_value_t = 0.0)]
    pub fmap_orientation: f64,
    /// The network's input: SHOT heat-diffused in the functional map's eigenpairs and blended,
    /// "T,BETA": each row normalise((1 - BETA) SHOT + BETA normalise(Phi exp(-T Lambda) Phi^T M SHOT)),
    /// T on the unit-area shape (`descriptors::diffusion`). Default: SHOT as it is (the paper); with
    /// --init, the base model's.
    #[arg(long)]
    pub input_diffusion: Option<DescriptorDiffusion>,
    /// Weight of the twin term (not in the paper; 0: off). Each training shape gets a connectivity
    /// twin, its processing mesh simplified again by quadric collapse (--twin-fractions), and each
    /// step adds a pair of a shape and its twin under the soft-error loss, with the correspondence
    /// the simplification knows (the same surface in one frame: Euclidean distances x WEIGHT). No
    /// annotation is used. At 100 the term reads as the soft error x 100.
    #[arg(long, default_value_t = 0.0)]
    pub twin: f64,
    /// The twins' vertex counts as fractions of their shapes' (training shape i takes entry
    /// i mod the list's length).
    #[arg(long, value_delimiter = ',', default_value = "0.6,0.7,0.8")]
    pub twin_fractions: Vec<f64>,
    /// Augmentations: for each KIND[:LEVEL] (as `eval --degrade`: noise:P, holes:P, topology:P,
    /// pose, resolution:N, uneven:N, caps:P), a degraded copy of every training mesh joins the
    /// training set, drawn from the stream of the file's name. Heat loss only (a copy has vertices of
    /// its own, so it has no ground truth or geodesic pool of its original's); mesh files only.
    #[arg(long, value_delimiter = ',')]
    pub augment: Vec<Degradation>,
    /// Eigenpairs used by the functional map (at most the preprocessing k).
    #[arg(long, default_value_t = 120)]
    pub fmap_k: usize,
    /// Output model directory.
    #[arg(long, default_value = "heatcorr-model")]
    pub out: PathBuf,
    /// Resume from this checkpoint.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: usize,
    /// Cache preprocessed shapes here.
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Where the network trains: cpu, wgpu (wgpu's default GPU adapter) or cuda / cuda:N. A GPU needs
    /// a build with `--features wgpu` or `--features cuda`. Preprocessing, `match` and `eval` always
    /// run on the CPU.
    #[arg(long, default_value = "cpu")]
    pub device: ComputeDevice,
    #[command(flatten)]
    pub params: ParamArgs,
}

/// The model a run continues (`--init`): its network configuration, weights, input and the record
/// its card keeps of it.
struct Base {
    config: heatcorr::fmnet::model::FmNetConfig,
    weights: Vec<u8>,
    input_diffusion: Option<DescriptorDiffusion>,
    record: Option<heatcorr::fmnet::train_config::BaseModel>,
}

fn load_base(args: &TrainArgs) -> Result<Option<Base>, String> {
    let Some(dir) = &args.init else {
        return Ok(None);
    };
    let m = load_model(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let weights =
        heatcorr::fmnet::model_file::net_to_safetensors(&m.net).map_err(|e| e.to_string())?;
    if args.input_diffusion.is_some() && args.input_diffusion != m.input_diffusion {
        return Err(format!(
            "--input-diffusion differs from the input of the --init model {}",
            dir.display()
        ));
    }
    Ok(Some(Base {
        record: m.as_base(),
        config: m.config,
        weights,
        input_diffusion: m.input_diffusion,
    }))
}

/// The argument checks that need no file.
fn check_args(args: &TrainArgs, loss: TrainLoss) -> Result<(), String> {
    if loss != TrainLoss::Heat && args.geodesic_pool < args.vertices {
        return Err(format!(
            "--geodesic-pool ({}) must be at least --vertices ({})",
            args.geodesic_pool, args.vertices
        ));
    }
    if args.twin > 0.0
        && (args.twin_fractions.is_empty()
            || args
                .twin_fractions
                .iter()
                .any(|f| !(f.is_finite() && *f > 0.0 && *f <= 1.0)))
    {
        return Err("--twin-fractions must be fractions in (0, 1]".into());
    }
    if !args.augment.is_empty() && loss != TrainLoss::Heat {
        return Err(
            "--augment takes the heat loss only: a degraded copy has vertices of its own, \
                    with no ground truth or geodesic pool of its original's"
                .into(),
        );
    }
    Ok(())
}

/// How the training shapes are made from the files.
struct ShapeLoader<'a> {
    args: &'a TrainArgs,
    loss: TrainLoss,
    params: heatcorr::shape::PreprocessParams,
    limits: heatcorr::mesh::io::ReadOptions,
    input_diffusion: Option<DescriptorDiffusion>,
}

impl ShapeLoader<'_> {
    /// The shapes of `paths`, with geodesic pools (`pools`) and connectivity twins (`twins`).
    fn load(
        &self,
        paths: &[PathBuf],
        pools: bool,
        twins: bool,
        augment: &[Degradation],
    ) -> Result<Vec<TrainingShape>, String> {
        let args = self.args;
        let files = data::expand(paths)?;
        // supervised: pools at the same body points on every shape (the ground truth)
        let body_points = if pools && self.loss == TrainLoss::Supervised {
            Some(supervised_body_points(
                &files,
                args.gt,
                args.geodesic_pool,
                args.seed,
            )?)
        } else {
            None
        };
        // every file as it is, then every file degraded by each augmentation in turn
        let entries: Vec<(&PathBuf, Option<Degradation>)> = std::iter::once(None)
            .chain(augment.iter().copied().map(Some))
            .flat_map(|d| files.iter().map(move |f| (f, d)))
            .collect();
        let mut out = Vec::with_capacity(entries.len());
        // a bar on a terminal, a line a shape otherwise
        let bar = super::progress::bar(entries.len() as u64);
        for (i, &(f, d)) in entries.iter().enumerate() {
            let what = match d {
                None => f.display().to_string(),
                Some(d) => format!("{} ({d})", f.display()),
            };
            if super::progress::on_terminal() {
                bar.set_message(format!("preprocessing {what}"));
            } else {
                eprintln!("preprocessing {}/{}: {what}", i + 1, entries.len());
            }
            let (cache, params, limits) = (args.cache.as_deref(), &self.params, &self.limits);
            let (s, name) = match d {
                None => (data::load_shape(f, params, limits, cache)?, data::stem(f)),
                Some(d) => (
                    data::load_degraded(f, d, params, limits, cache)?,
                    format!("{}+{d}", data::stem(f)),
                ),
            };
            let mut ts = TrainingShape::with_input(&name, &s, args.fmap_k, self.input_diffusion)
                .map_err(|e| format!("{what}: {e}"))?;
            if pools {
                let pool = self.geodesic_pool(f, &s, i, body_points.as_ref())?;
                ts = ts.with_geodesics(pool).map_err(|e| e.to_string())?;
            }
            if twins {
                ts = self.with_twin(ts, f, &s, i)?;
            }
            out.push(ts);
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(out)
    }

    /// Shape `i`'s geodesic pool: at its body points (supervised) or drawn from the seed.
    fn geodesic_pool(
        &self,
        f: &std::path::Path,
        s: &heatcorr::shape::Shape,
        i: usize,
        body_points: Option<&(usize, Vec<Vec<u32>>)>,
    ) -> Result<GeodesicPool, String> {
        let args = self.args;
        match body_points {
            Some(bp) => {
                if args.gt == super::eval::GroundTruth::Identity && s.upload_vertices != bp.0 {
                    return Err(format!(
                        "--gt identity needs one vertex count on every training mesh ({} differs)",
                        f.display()
                    ));
                }
                // uploaded vertex -> processing vertex
                let verts: Vec<usize> = bp.1[i]
                    .iter()
                    .map(|&u| {
                        s.upload_lift
                            .get(u as usize)
                            .map(|l| l.nearest as usize)
                            .ok_or_else(|| {
                                format!("{}: ground-truth vertex {u} out of range", f.display())
                            })
                    })
                    .collect::<Result<_, _>>()?;
                GeodesicPool::at(&s.mesh, verts)
            }
            None => GeodesicPool::drawn(&s.mesh, args.geodesic_pool, args.seed, i),
        }
        .map_err(|e| format!("{}: {e}", f.display()))
    }

    /// `ts` with its connectivity twin (shape `i` remeshed to its `--twin-fractions` share).
    fn with_twin(
        &self,
        ts: TrainingShape,
        f: &std::path::Path,
        s: &heatcorr::shape::Shape,
        i: usize,
    ) -> Result<TrainingShape, String> {
        let args = self.args;
        let fraction = args.twin_fractions[i % args.twin_fractions.len()];
        let budget = ((fraction * s.n_vertices() as f64).round() as usize).max(100);
        let (twin, positions) = data::load_twin(s, budget, args.cache.as_deref())
            .map_err(|e| format!("{} (twin): {e}", f.display()))?;
        let tw = TrainingShape::with_input(
            &format!("{}~twin{budget}", data::stem(f)),
            &twin,
            args.fmap_k,
            self.input_diffusion,
        )
        .map_err(|e| format!("{} (twin): {e}", f.display()))?;
        ts.with_twin(tw, positions).map_err(|e| e.to_string())
    }
}

/// The run's configuration from the arguments (and the base model's network, when there is one).
fn train_config(
    args: &TrainArgs,
    base: Option<&Base>,
    loss: TrainLoss,
    schedule: HeatSchedule,
    input_diffusion: Option<DescriptorDiffusion>,
) -> TrainConfig {
    TrainConfig {
        model: match base {
            Some(b) => b.config.clone(),
            None => heatcorr::fmnet::model::FmNetConfig {
                blocks: args.blocks,
                batch_norm: args.batch_norm,
                init_seed: args.seed,
                ..Default::default()
            },
        },
        k: args.fmap_k,
        iterations: args.iterations,
        subset_size: args.vertices,
        lr: args.lr,
        seed: args.seed,
        schedule,
        loss,
        checkpoint_every: args.checkpoint_every,
        weights: heatcorr::fmnet::loss::LossWeights {
            orientation: args.orientation,
            fmap_orientation: args.fmap_orientation,
            twin: args.twin,
            ..Default::default()
        },
        input_diffusion,
        init: base.and_then(|b| b.record.clone().map(Box::new)),
        ..TrainConfig::default()
    }
}

/// Each schedule step's t and how many modes it leaves (`k_eff`) on the first shape, on stderr.
fn print_schedule(schedule: &HeatSchedule, shapes: &[TrainingShape]) {
    for &(from, t) in schedule.steps() {
        let k = shapes
            .first()
            .map(|s| k_eff(&s.evals, t))
            .unwrap_or_default();
        eprintln!(
            "schedule: from iteration {from}, t = {t} (k_eff = {k} modes with lambda t < 1 on {})",
            shapes.first().map(|s| s.name.as_str()).unwrap_or("-")
        );
    }
}

pub fn run(args: TrainArgs) -> Result<(), String> {
    // before any preprocessing: a build without the requested backend fails at once
    args.device.device().map_err(|e| e.to_string())?;
    let loss = match args.loss {
        LossArg::Heat => TrainLoss::Heat,
        LossArg::Geodesic => TrainLoss::Geodesic,
        LossArg::Supervised => TrainLoss::Supervised,
    };
    check_args(&args, loss)?;
    // a base model fixes the network configuration; its weights replace the initialisation
    let base = load_base(&args)?;
    let input_diffusion = match &base {
        Some(b) => b.input_diffusion,
        None => args.input_diffusion,
    };
    let params = args.params.params();
    let schedule = HeatSchedule::parse(&args.schedule).map_err(|e| e.to_string())?;
    let loader = ShapeLoader {
        args: &args,
        loss,
        params: params.clone(),
        limits: args.params.limits(),
        input_diffusion,
    };
    // the arguments are good: an output directory that cannot be made fails before the preprocessing
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let shapes = loader.load(
        &args.data,
        loss == TrainLoss::Geodesic,
        args.twin > 0.0,
        &args.augment,
    )?;
    let val = loader.load(&args.validate, false, false, &[])?;
    let cfg = train_config(
        &args,
        base.as_ref(),
        loss,
        schedule.clone(),
        input_diffusion,
    );
    print_schedule(&schedule, &shapes);
    let opts = TrainOptions {
        checkpoint: Some(args.out.join("checkpoint.bin")),
        resume: args.resume.clone(),
        base_weights: base.map(|b| b.weights),
        device: args.device,
    };
    // a progress bar on a terminal, a JSON line every 50 iterations (and at validations) otherwise
    let tty = super::progress::on_terminal();
    let bar = super::progress::bar(args.iterations as u64);
    let cancel = AtomicBool::new(false);
    let started = std::time::Instant::now();
    let mut log = Vec::new();
    let outcome = train(
        &shapes,
        &val,
        &cfg,
        &opts,
        |p| {
            bar.set_position(p.iteration as u64);
            bar.set_message(format!(
                "loss {:.3e} t {} {:.1}it/s{}",
                p.loss,
                p.t,
                p.iters_per_second,
                p.validation_loss
                    .map(|v| format!(" val {v:.3e}"))
                    .unwrap_or_default()
            ));
            if !tty && (p.iteration % 50 == 0 || p.validation_loss.is_some()) {
                eprintln!("{}", serde_json::to_string(p).unwrap());
            }
            log.push(serde_json::to_value(p).unwrap());
        },
        &cancel,
    )
    .map_err(|e| e.to_string());
    // the bar goes, so the summary (standard output, often the same terminal) starts on its own line
    bar.finish_and_clear();
    let outcome = outcome?;
    if tty {
        eprintln!(
            "trained {} iterations in {:.1} s",
            outcome.iteration,
            started.elapsed().as_secs_f64()
        );
    }
    let mut model = outcome.model;
    model.preprocess = Some(params);
    save_model(&args.out, &model).map_err(|e| e.to_string())?;
    let summary = serde_json::json!({
        "iterations": outcome.iteration,
        "training_seconds": started.elapsed().as_secs_f64(),
        "final_loss": outcome.losses.last(),
        "validation": outcome.validation,
        "training_shapes": shapes.len(),
        "augmentations": args.augment.iter().map(|d| d.to_string()).collect::<Vec<_>>(),
        "validation_shapes": val.len(),
        "threads": rayon::current_num_threads(),
        "device": args.device.to_string(),
        "loss": format!("{loss:?}").to_lowercase(),
        // the whole objective (the data term is one of its terms) and what the run saw
        "objective": heatcorr::fmnet::model_file::card_objective(&cfg),
        "training_files": data::digests(&args.data)?,
        "validation_files": data::digests(&args.validate)?,
    });
    heatcorr::fsutil::write_atomic(
        &args.out.join("training.json"),
        serde_json::to_string_pretty(&serde_json::json!({"summary": summary, "progress": log}))
            .unwrap()
            .as_bytes(),
    )
    .map_err(|e| e.to_string())?;
    println!("{summary}");
    Ok(())
}

/// The number of body points and, for each training file, the uploaded vertices of `size` body points drawn from `seed`: body point k
/// is vertex k of every mesh (identity) or line k of every `corres/<name>.vts` (vts).
fn supervised_body_points(
    files: &[PathBuf],
    gt: super::eval::GroundTruth,
    size: usize,
    seed: u64,
) -> Result<(usize, Vec<Vec<u32>>), String> {
    let per_file: Vec<Option<Vec<u32>>> = match gt {
        super::eval::GroundTruth::Identity => vec![None; files.len()],
        super::eval::GroundTruth::Vts => files
            .iter()
            .map(|f| data::read_vts(&data::vts_path(f, ".vts")).map(Some))
            .collect::<Result<_, _>>()?,
    };
    let count = match gt {
        super::eval::GroundTruth::Identity => {
            // the first mesh's vertex count; the loader checks that every mesh has it
            let Some(f) = files.first() else {
                return Err("no training meshes".into());
            };
            let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
            heatcorr::mesh::io::read_mesh(&bytes, None, &Default::default())
                .map_err(|e| format!("{}: {e}", f.display()))?
                .positions
                .len()
        }
        super::eval::GroundTruth::Vts => {
            let lens: Vec<usize> = per_file
                .iter()
                .map(|v| v.as_ref().map_or(0, |v| v.len()))
                .collect();
            if lens.windows(2).any(|w| w[0] != w[1]) {
                return Err("the .vts files of the training meshes have different lengths".into());
            }
            lens.first().copied().unwrap_or(0)
        }
    };
    if count == 0 {
        return Err("no ground-truth points".into());
    }
    let points = GeodesicPool::supervised_body_points(count, size, seed);
    let per_shape = per_file
        .iter()
        .map(|v| match v {
            None => points.iter().map(|&k| k as u32).collect(),
            Some(v) => points.iter().map(|&k| v[k]).collect(),
        })
        .collect();
    Ok((count, per_shape))
}
