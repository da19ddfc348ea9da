//! `heatcorr preprocess MESH`: the pipeline on one file, with a JSON report and a shape file.

use clap::{Args, ValueEnum};
use heatcorr::mesh::io::ReadOptions;
use heatcorr::pipeline;
use heatcorr::shape::PreprocessParams;
use heatcorr::spectral::{LaplacianKind, MassKind};
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
pub enum LaplacianArg {
    /// Cotangent, or robust when validation finds non-manifold elements or the cotangent
    /// eigenbasis is refused (badly shaped triangles).
    Auto,
    /// Cotangent only: retries the eigensolver, then fails.
    Cotan,
    Robust,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum MassArg {
    Barycentric,
    Voronoi,
}

/// Preprocessing parameters shared by every subcommand that preprocesses meshes.
#[derive(Args, Clone)]
pub struct ParamArgs {
    /// Number of Laplace-Beltrami eigenpairs.
    #[arg(long, default_value_t = PreprocessParams::default().k)]
    pub k: usize,
    /// Refuse meshes with more vertices than this (checked before allocating).
    #[arg(long, default_value_t = ReadOptions::default().max_vertices)]
    pub max_vertices: usize,
    /// Simplify meshes with more vertices than this; answers are lifted back to every vertex.
    #[arg(long, default_value_t = PreprocessParams::default().vertex_budget)]
    pub vertex_budget: usize,
    /// SHOT support radius as a fraction of sqrt(surface area).
    #[arg(long, default_value_t = PreprocessParams::default().shot_radius)]
    pub shot_radius: f64,
    #[arg(long, value_enum, default_value_t = LaplacianArg::Auto)]
    pub laplacian: LaplacianArg,
    #[arg(long, value_enum, default_value_t = MassArg::Barycentric)]
    pub mass: MassArg,
}

impl ParamArgs {
    pub fn params(&self) -> PreprocessParams {
        PreprocessParams {
            k: self.k,
            vertex_budget: self.vertex_budget,
            shot_radius: self.shot_radius,
            laplacian: match self.laplacian {
                LaplacianArg::Auto => None,
                LaplacianArg::Cotan => Some(LaplacianKind::Cotan),
                LaplacianArg::Robust => Some(LaplacianKind::Robust),
            },
            mass: match self.mass {
                MassArg::Barycentric => MassKind::Barycentric,
                MassArg::Voronoi => MassKind::Voronoi,
            },
        }
    }
    pub fn limits(&self) -> ReadOptions {
        ReadOptions {
            max_vertices: self.max_vertices,
        }
    }
}

#[derive(Args)]
pub struct PreprocessArgs {
    /// Mesh file (OBJ, glTF/GLB, PLY or OFF; the format is read from the content).
    pub mesh: PathBuf,
    #[command(flatten)]
    pub params: ParamArgs,
    /// Print one JSON object with counts, warnings, eigenvalues, accuracy figures and timings.
    #[arg(long)]
    pub json: bool,
    /// Write the preprocessed shape (versioned binary format) to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// With --out: also compute the shape's orientation-aware operators in its first K
    /// eigenfunctions and keep them in the file, where a model with functional maps of size K
    /// that solves with them (the shipped default) reads them instead of computing them at every
    /// `match` (about 50 ms a 6890-vertex shape). 0: none. Default: the shipped models' K (120)
    /// when --k is at least that, else none.
    #[arg(long)]
    pub orientation_k: Option<usize>,
    /// With --out: the model whose network features are kept in the file (about 0.3 MB for
    /// k = 120), so that `match` with the same model (the same weights, card and precision) reads
    /// them instead of running the network on this shape (FM-Net is Siamese: the network is per
    /// shape). With another model `match` ignores them and runs its own. A name in the models
    /// directory or a model directory, as for `match`; default: the model `match` uses by default
    /// ($HEATCORR_MODEL, else `default`). A model that cannot be used, or does not fit the shape
    /// (a smaller --k), is an error: --no-features writes the shape without.
    #[arg(long, value_name = "NAME|DIR")]
    pub model: Option<String>,
    /// Where model names are looked up, as for `match` and `serve`.
    #[arg(long, env = "HEATCORR_MODELS_DIR", default_value = heatcorr::models::DEFAULT_MODELS_DIR)]
    pub models_dir: PathBuf,
    /// With --out: keep no network features (`match` then runs the network on this shape).
    #[arg(long, conflicts_with = "model")]
    pub no_features: bool,
    /// Write the stiffness (W.mtx) and lumped mass (M.mtx) of the processing mesh in Matrix Market
    /// format into this directory, for external tools.
    #[arg(long)]
    pub export_mm: Option<PathBuf>,
    /// Write the processing mesh (repaired, simplified to the vertex budget, centred and scaled to
    /// unit area: the mesh the eigenbasis and SHOT were computed on) to this file, in the format
    /// its extension names (obj, ply, off, gltf, glb). Preprocessing the written file again under
    /// a vertex budget at least its vertex count gives the same mesh.
    #[arg(long)]
    pub export_mesh: Option<PathBuf>,
    /// MESH is a part of this shape (a mesh, or a shape file preprocessed with the same
    /// parameters): normalise MESH to its area instead of MESH's own unit area, as `match
    /// --partial-source` does, so that the shape file written can be matched into it with
    /// `match --partial-source`.
    #[arg(long, value_name = "WHOLE")]
    pub part_of: Option<PathBuf>,
}

/// The functional-map size of the shipped models (`k` in `models/*/card.json`).
pub const DEFAULT_ORIENTATION_K: usize = 120;

/// A spinner naming the phase on standard error when it is a terminal (nothing otherwise), cleared
/// when dropped, so that an error or the report starts on a clean line.
struct Phases(indicatif::ProgressBar);

impl Phases {
    fn start() -> Phases {
        Phases(super::progress::spinner())
    }
    fn phase(&self, what: &str) {
        self.0.set_message(what.to_string());
    }
}

impl Drop for Phases {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

pub fn run(args: PreprocessArgs) -> Result<(), String> {
    if let Some(out) = &args.out {
        heatcorr::fsutil::check_writable(out)?;
    }
    if args.model.is_some() && args.out.is_none() {
        return Err(
            "--model keeps the network's features in the shape file: it needs --out".into(),
        );
    }
    // refused before the work, not after it: the model whose features --out keeps (the one `match`
    // uses by default unless named), and the exported mesh's format
    let feature_model = if args.out.is_some() && !args.no_features {
        let value = match &args.model {
            Some(m) => m.clone(),
            None => std::env::var("HEATCORR_MODEL")
                .ok()
                .filter(|m| !m.is_empty())
                .unwrap_or_else(|| heatcorr::models::DEFAULT_MODEL.to_string()),
        };
        Some(
            heatcorr::models::resolve(&value, &args.models_dir).map_err(|e| {
                format!("{e} (--no-features writes the shape without the network's features)")
            })?,
        )
    } else {
        None
    };
    let export_format = match &args.export_mesh {
        Some(p) => Some(heatcorr::mesh::io::format_from_extension(p).ok_or_else(|| {
            format!(
                "--export-mesh {}: name the format by the extension (obj, ply, off, gltf, glb)",
                p.display()
            )
        })?),
        None => None,
    };
    let spin = Phases::start();
    spin.phase("reading the mesh");
    let bytes = std::fs::read(&args.mesh)
        .map_err(|e| format!("cannot read {}: {e}", args.mesh.display()))?;
    let hint = heatcorr::mesh::io::format_from_extension(&args.mesh);
    let (params, limits) = (args.params.params(), args.params.limits());
    let reference_area = match &args.part_of {
        Some(whole) => {
            spin.phase("preprocessing the whole (--part-of)");
            let w = super::data::load_shape(whole, &params, &limits, None)?;
            Some(w.normalisation.scale.powi(-2))
        }
        None => None,
    };
    spin.phase("preprocessing: Laplacian, eigenbasis, descriptors");
    let (mut shape, report) =
        pipeline::preprocess_at_area(&bytes, hint, &params, &limits, reference_area)
            .map_err(|e| format!("{}: {e}", args.mesh.display()))?;
    let mut features = None;
    if let Some(out) = &args.out {
        let orientation_k = match args.orientation_k {
            Some(k) => k,
            None if shape.k() >= DEFAULT_ORIENTATION_K => DEFAULT_ORIENTATION_K,
            None => 0,
        };
        if orientation_k > 0 {
            let k = orientation_k;
            if k > shape.k() {
                return Err(format!(
                    "--orientation-k {k} is more than the {} eigenpairs computed (--k)",
                    shape.k()
                ));
            }
            spin.phase("orientation operators");
            heatcorr::correspond::attach_orientation_operators(&mut shape, k)
                .map_err(|e| format!("{}: {e}", args.mesh.display()))?;
        }
        if let Some(source) = &feature_model {
            spin.phase("network features");
            shape = with_network_features(&shape, source).map_err(|e| {
                format!(
                    "{}: {e} (--no-features writes the shape without the network's features)",
                    args.mesh.display()
                )
            })?;
            features = Some(source.label());
        }
        spin.phase("writing the shape file");
        heatcorr::fsutil::write_atomic(out, &shape.to_bytes())
            .map_err(|e| format!("cannot write {}: {e}", out.display()))?;
    }
    drop(spin);
    if let Some(dir) = &args.export_mm {
        export_matrices(&shape, dir)?;
    }
    if let (Some(path), Some(format)) = (&args.export_mesh, export_format) {
        let bytes = heatcorr::mesh::io::write_mesh(&shape.mesh, format);
        heatcorr::fsutil::write_atomic(path, &bytes)
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    }
    if args.json {
        let mut j = serde_json::to_value(&report).map_err(|e| e.to_string())?;
        j["network_features"] = serde_json::json!(features);
        println!("{j}");
    } else {
        println!(
            "{}: {} vertices, {} faces -> {} processing vertices; {} eigenpairs (lambda_max {:.1}), residual {:.1e}, orthonormality {:.1e}; {} invalid SHOT; {:.0} ms",
            args.mesh.display(),
            report.input_vertices,
            report.input_faces,
            report.processing_vertices,
            report.eigenvalues.len(),
            report.eigenvalues.last().copied().unwrap_or(0.0),
            report.eigen_residual_max,
            report.orthonormality_max,
            report.shot_invalid,
            report.timings_ms.total
        );
        for w in &report.warnings {
            println!("warning: {}", serde_json::to_string(w).unwrap_or_default());
        }
        if let Some(d) = features {
            println!("network features of model {d} kept");
        }
    }
    Ok(())
}

/// The shape with the spectral features of the model `source` kept, and the orientation operators
/// that model's solve reads in its own basis (so that `match` computes neither).
fn with_network_features(
    shape: &heatcorr::shape::Shape,
    source: &heatcorr::models::ModelSource,
) -> Result<heatcorr::shape::Shape, String> {
    let dir = source.label();
    let model = source.load().map_err(|e| format!("model {dir}: {e}"))?;
    let mut s = shape.clone();
    let has_ops = s.orientation.as_ref().is_some_and(|o| o.k == model.k);
    if model.fmap_orientation() > 0.0 && !has_ops {
        heatcorr::correspond::attach_orientation_operators(&mut s, model.k)
            .map_err(|e| format!("with model {dir}: {e}"))?;
    }
    heatcorr::correspond::attach_network_features(&model, &mut s)
        .map_err(|e| format!("with model {dir}: {e}"))?;
    Ok(s)
}

/// W and M of the shape's processing mesh (the operator its eigenbasis solves) as Matrix Market files.
fn export_matrices(shape: &heatcorr::shape::Shape, dir: &std::path::Path) -> Result<(), String> {
    use heatcorr::spectral::{export, laplacian, tufted, LaplacianKind};
    let m = &shape.mesh;
    let w = match shape.laplacian {
        LaplacianKind::Cotan => laplacian::cotan_stiffness(&m.positions, &m.faces),
        LaplacianKind::Robust => {
            tufted::robust_laplacian(&m.positions, &m.faces, 1e-5).map(|(w, _)| w)
        }
    }
    .map_err(|e| e.to_string())?;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    for (name, bytes) in [
        ("W.mtx", export::matrix_market(&w)),
        ("M.mtx", export::diagonal_matrix_market(&shape.mass)),
    ] {
        let p = dir.join(name);
        heatcorr::fsutil::write_atomic(&p, &bytes).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(())
}
