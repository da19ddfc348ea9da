//! Loading meshes or preprocessed shape files for the commands, with an on-disk shape cache.

use heatcorr::eval::degrade::{self, Degradation};
use heatcorr::mesh::io::{self, ReadOptions};
use heatcorr::pipeline::{self, content_hash};
use heatcorr::shape::{PreprocessParams, Shape};
use std::path::{Path, PathBuf};

/// File extension of preprocessed shape files.
pub const SHAPE_EXT: &str = "hcs";

/// Expand directories into the mesh and shape files they hold (sorted, not recursive).
pub fn expand(paths: &[PathBuf]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| format!("cannot list {}: {e}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.extension()
                        .and_then(|e| e.to_str())
                        .is_some_and(|e| e == SHAPE_EXT || io::format_from_extension(f).is_some())
                })
                .collect();
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Whether `path` holds a preprocessed shape file, which [`load_shape`] reads without
/// preprocessing: told by its content (the shape file's magic), as mesh formats are, so a shape
/// file saved under another name is still one, and a mesh named `.hcs` is still a mesh.
pub fn is_shape_file(path: &Path) -> bool {
    use std::io::Read;
    let mut prefix = [0u8; 8];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut prefix))
        .is_ok_and(|()| heatcorr::shape::is_shape_prefix(&prefix))
}

/// Load a shape: a preprocessed shape file as is, a mesh through the pipeline (cached in `cache` by
/// content hash and parameters when given).
pub fn load_shape(
    path: &Path,
    params: &PreprocessParams,
    limits: &ReadOptions,
    cache: Option<&Path>,
) -> Result<Shape, String> {
    if is_shape_file(path) {
        return Shape::read_file(path).map_err(|e| format!("{}: {e}", path.display()));
    }
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let format = io::format_from_extension(path);
    preprocess_cached(&bytes, format, params, limits, cache)
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// A training augmentation: the mesh of `path` degraded by `d` (`eval::degrade`, drawn from the
/// stream of the file's name, so a run is reproducible), preprocessed and cached as [`load_shape`]
/// does, under the degraded mesh's content. Mesh files only.
pub fn load_degraded(
    path: &Path,
    d: Degradation,
    params: &PreprocessParams,
    limits: &ReadOptions,
    cache: Option<&Path>,
) -> Result<Shape, String> {
    let at = |e: String| format!("{} ({d}): {e}", path.display());
    if is_shape_file(path) {
        return Err(at(
            "--augment needs mesh files, not preprocessed shapes".into()
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| at(format!("cannot read: {e}")))?;
    let mesh = io::read_mesh(&bytes, io::format_from_extension(path), limits)
        .map_err(|e| at(e.to_string()))?;
    let degraded = degrade::degrade(&mesh, d, &stem(path)).map_err(|e| at(e.to_string()))?;
    let off = io::write_mesh(degraded.mesh(), io::Format::Off);
    preprocess_cached(&off, Some(io::Format::Off), params, limits, cache).map_err(at)
}

/// Preprocess mesh `bytes`, through `cache` (by content hash and parameters) when given.
fn preprocess_cached(
    bytes: &[u8],
    format: Option<io::Format>,
    params: &PreprocessParams,
    limits: &ReadOptions,
    cache: Option<&Path>,
) -> Result<Shape, String> {
    let key = format!(
        "{}-{}",
        content_hash(bytes),
        &content_hash(serde_json::to_string(params).unwrap().as_bytes())[..16]
    );
    let cached = cache.map(|d| d.join(format!("{key}.{SHAPE_EXT}")));
    if let Some(c) = &cached {
        if let Ok(s) = Shape::read_file(c) {
            return Ok(s);
        }
    }
    let (shape, _) =
        pipeline::preprocess(bytes, format, params, limits).map_err(|e| e.to_string())?;
    if let Some(c) = &cached {
        if let Some(d) = c.parent() {
            std::fs::create_dir_all(d).map_err(|e| format!("cache {}: {e}", d.display()))?;
        }
        heatcorr::fsutil::write_atomic(c, &shape.to_bytes())
            .map_err(|e| format!("cache {}: {e}", c.display()))?;
    }
    Ok(shape)
}

/// A mesh file preprocessed at a reference area instead of its own (`pipeline::preprocess_at_area`):
/// a partial scan scaled as the whole it is matched into. Not cached: the result depends on the
/// whole. A shape file is taken as it is when it was preprocessed at that area (`preprocess
/// --part-of`), refused otherwise.
pub fn load_partial_shape(
    path: &Path,
    reference_area: f64,
    params: &PreprocessParams,
    limits: &ReadOptions,
) -> Result<Shape, String> {
    if is_shape_file(path) {
        let shape = Shape::read_file(path).map_err(|e| format!("{}: {e}", path.display()))?;
        // the scale normalise_by_area gives at `reference_area`, to rounding
        let want = 1.0 / reference_area.sqrt();
        let got = shape.normalisation.scale;
        if (got - want).abs() > 1e-9 * want {
            return Err(format!(
                "{}: a partial source must be preprocessed at the target's scale (preprocess \
                 --part-of TARGET, or give the mesh file); this shape's scale is {got:.6e}, the \
                 target's {want:.6e}",
                path.display()
            ));
        }
        return Ok(shape);
    }
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    pipeline::preprocess_at_area(
        &bytes,
        io::format_from_extension(path),
        params,
        limits,
        Some(reference_area),
    )
    .map(|(s, _)| s)
    .map_err(|e| format!("{}: {e}", path.display()))
}

/// [`heatcorr::pipeline::connectivity_twin`] of `shape` under `budget`, cached in `cache` when given
/// (keyed by the shape's upload hash, its parameters and the budget).
pub fn load_twin(
    shape: &Shape,
    budget: usize,
    cache: Option<&Path>,
) -> Result<(Shape, Vec<[f64; 3]>), String> {
    let key = format!(
        "twin-{}-{}-{budget}",
        shape.content_hash,
        &content_hash(serde_json::to_string(&shape.params).unwrap().as_bytes())[..16]
    );
    let cached = cache.map(|d| d.join(format!("{key}.{SHAPE_EXT}")));
    if let Some(c) = &cached {
        if let Ok(t) = Shape::read_file(c) {
            let positions = pipeline::twin_positions(&t);
            return Ok((t, positions));
        }
    }
    let (twin, positions) =
        pipeline::connectivity_twin(shape, budget).map_err(|e| e.to_string())?;
    if let Some(c) = &cached {
        if let Some(d) = c.parent() {
            std::fs::create_dir_all(d).map_err(|e| format!("cache {}: {e}", d.display()))?;
        }
        heatcorr::fsutil::write_atomic(c, &twin.to_bytes())
            .map_err(|e| format!("cache {}: {e}", c.display()))?;
    }
    Ok((twin, positions))
}

/// A short display name for a path (its file stem).
/// Each input file of `paths` (expanded as [`expand`] does) with the SHA-256 of its bytes, named by
/// its folder and file name (`registrations/tr_reg_000.off`): what a run was trained or validated
/// on, for its record.
pub fn digests(paths: &[PathBuf]) -> Result<Vec<serde_json::Value>, String> {
    expand(paths)?
        .iter()
        .map(|f| {
            let bytes = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
            let hex = heatcorr::pipeline::content_hash(&bytes);
            let folder = f
                .parent()
                .and_then(|p| p.file_name())
                .map(|n| format!("{}/", n.to_string_lossy()))
                .unwrap_or_default();
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default();
            Ok(serde_json::json!({"file": format!("{folder}{name}"), "sha256": hex}))
        })
        .collect()
}

pub fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// A FAUST-style correspondence file: whitespace-separated 1-based vertex indices, returned 0-based.
pub fn read_vts(path: &Path) -> Result<Vec<u32>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    text.split_whitespace()
        .map(|t| {
            t.parse::<u32>()
                .ok()
                .filter(|&v| v >= 1)
                .map(|v| v - 1)
                .ok_or_else(|| format!("{}: bad index '{t}'", path.display()))
        })
        .collect()
}

/// `corres/<stem><suffix>` beside a mesh (the layout of ../shared/data/faust/remeshed_5k).
pub fn vts_path(mesh: &Path, suffix: &str) -> PathBuf {
    let dir = mesh.parent().unwrap_or(Path::new("."));
    dir.join("corres").join(format!("{}{suffix}", stem(mesh)))
}
