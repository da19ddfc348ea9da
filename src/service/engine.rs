//! The seam between the service and the numerical modules. Every call the service makes into mesh IO,
//! preprocessing, FM-Net and matching goes through here, so that the routes stay thin and the wiring of a
//! newly landed module is a few lines in one place.
//!
//! A capability whose module is not in this build reports itself unavailable ([`available`]); its routes
//! answer problem+json 501 "not available in this build" instead of a result.

use super::blobs::Blobs;
use super::cache::{MatchCache, Obtained};
use crate::mesh::io::{self, Format};
use crate::mesh::{MeshError, TriMesh};
use crate::shape::PreprocessParams;
use serde_json::Value;

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The module providing this is not part of this build.
    #[error("{0} is not available in this build")]
    Unavailable(&'static str),
    /// The input is invalid (HTTP 422): `kind` is a stable machine-readable name.
    #[error("{message}")]
    Invalid { kind: &'static str, message: String },
    /// The computation failed on valid input.
    #[error("{0}")]
    Failed(String),
    /// The caller stopped waiting ([`MatchOptions::cancel`]).
    #[error("cancelled: the request stopped waiting for the result")]
    Cancelled,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Capability {
    /// `mesh::io::read_mesh`: vertex/face counts and validation at upload time.
    ReadMesh,
    /// `pipeline::preprocess` and the `Shape` file format.
    Preprocess,
    /// `fmnet` inference + `matching` (point map, ZoomOut, confidence).
    Match,
    /// `fmnet` training with progress, cancel and checkpoints.
    Train,
    /// `mesh::io::write_glb_scene`.
    Visualize,
    /// `fmnet` model loading (readiness of the default model).
    LoadModel,
}

impl Capability {
    pub fn describe(self) -> &'static str {
        match self {
            Capability::ReadMesh => "mesh reading (heatcorr::mesh::io)",
            Capability::Preprocess => "preprocessing (heatcorr::pipeline)",
            Capability::Match => {
                "correspondence (heatcorr::fmnet inference and heatcorr::matching)"
            }
            Capability::Train => "training (heatcorr::fmnet trainer)",
            Capability::Visualize => "GLB visualization (heatcorr::mesh::io::write_glb_scene)",
            Capability::LoadModel => "model loading (heatcorr::fmnet)",
        }
    }
}

/// Whether the module behind `c` is in this build.
pub fn available(c: Capability) -> bool {
    match c {
        Capability::ReadMesh => true,
        Capability::Preprocess => true,
        Capability::Match => true,
        Capability::Train => true,
        Capability::Visualize => true,
        Capability::LoadModel => true,
    }
}

/// The format named by a content type or a file name extension (a hint only; content decides).
pub fn format_hint(content_type: Option<&str>, file_name: Option<&str>) -> Option<Format> {
    let ct = content_type.map(|c| {
        c.split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase()
    });
    let by_type = match ct.as_deref() {
        Some("model/obj") | Some("text/x-obj") | Some("application/x-tgif") => Some(Format::Obj),
        Some("model/gltf-binary") => Some(Format::Glb),
        Some("model/gltf+json") => Some(Format::Gltf),
        Some("application/ply") | Some("model/ply") | Some("text/x-ply") => Some(Format::Ply),
        Some("model/off") | Some("text/x-off") => Some(Format::Off),
        _ => None,
    };
    by_type.or_else(|| {
        let ext = file_name?.rsplit('.').next()?.to_ascii_lowercase();
        match ext.as_str() {
            "obj" => Some(Format::Obj),
            "glb" => Some(Format::Glb),
            "gltf" => Some(Format::Gltf),
            "ply" => Some(Format::Ply),
            "off" => Some(Format::Off),
            _ => None,
        }
    })
}

/// What reading an upload tells before preprocessing.
#[derive(Debug, Clone)]
pub struct Inspected {
    pub format: Option<Format>,
    pub vertices: usize,
    pub faces: usize,
}

/// Read the upload (validating it and the vertex limit) without preprocessing.
pub fn inspect(
    bytes: &[u8],
    hint: Option<Format>,
    max_vertices: usize,
) -> Result<Inspected, EngineError> {
    let mesh = read_upload(bytes, hint, max_vertices)?;
    Ok(Inspected {
        format: io::detect_format(bytes).or(hint),
        vertices: mesh.n_vertices(),
        faces: mesh.n_faces(),
    })
}

fn read_upload(
    bytes: &[u8],
    hint: Option<Format>,
    max_vertices: usize,
) -> Result<TriMesh, EngineError> {
    io::read_mesh(bytes, hint, &io::ReadOptions { max_vertices }).map_err(mesh_error)
}

/// An invalid upload: HTTP 422 with the error's stable kind.
pub fn mesh_error(e: MeshError) -> EngineError {
    EngineError::Invalid {
        kind: e.kind(),
        message: e.to_string(),
    }
}

/// A preprocessing failure: the mesh's own errors are the upload's fault (422), the rest the server's.
fn preprocess_error(e: crate::pipeline::PreprocessError) -> EngineError {
    match e {
        crate::pipeline::PreprocessError::Mesh(m) => mesh_error(m),
        other => EngineError::Failed(other.to_string()),
    }
}

/// A preprocessed upload: the serialised `Shape` and what the mesh record shows of it.
#[derive(Debug, Clone)]
pub struct Preprocessed {
    pub shape_bytes: Vec<u8>,
    pub warnings: Value,
    pub report: Value,
}

/// Preprocess an upload into a `Shape` (repair, normalise, simplify, eigenbasis, SHOT) with
/// [`crate::pipeline::preprocess`]; the shape serialised with its versioned file format.
pub fn preprocess(
    bytes: &[u8],
    hint: Option<Format>,
    params: &PreprocessParams,
    max_vertices: usize,
) -> Result<Preprocessed, EngineError> {
    let (shape, report) =
        crate::pipeline::preprocess(bytes, hint, params, &io::ReadOptions { max_vertices })
            .map_err(preprocess_error)?;
    let json =
        |v: Result<Value, serde_json::Error>| v.map_err(|e| EngineError::Failed(e.to_string()));
    Ok(Preprocessed {
        shape_bytes: shape.to_bytes(),
        warnings: json(serde_json::to_value(&shape.warnings))?,
        report: json(serde_json::to_value(&report))?,
    })
}

/// The largest accepted `fmap_orientation`: weights up to 10000 were measured (docs/RESULTS.md "Orientation
/// in the solve"); far beyond, the solve's conjugate gradients need ever more iterations.
pub const MAX_FMAP_ORIENTATION: f64 = 1e4;

/// Options of one correspondence computation.
#[derive(Debug, Clone)]
pub struct MatchOptions {
    pub refine: String,
    pub reverse: bool,
    /// Weight of the orientation-aware term in the functional-map solve (0: plain least squares;
    /// `None`: the solve the model was trained with).
    pub fmap_orientation: Option<f64>,
    /// The source is a part of the target (a scan with holes or a cut): preprocess the source's
    /// upload again at the target's area and solve for the pullback
    /// ([`crate::correspond::CorrespondOptions::partial_source`]). Not with `reverse`.
    pub partial_source: Option<PartialUpload>,
    /// Set when the request stopped waiting (its timeout): the computation stops between steps.
    pub cancel: crate::cancel::Cancel,
}

/// The stored upload of a partial source, to preprocess at the whole's area.
#[derive(Debug, Clone)]
pub struct PartialUpload {
    /// The upload's key in the service's [`Blobs`].
    pub key: String,
    pub hint: Option<Format>,
}

/// A computed correspondence in the vertex order of the uploads.
#[derive(Debug, Clone)]
pub struct Matched {
    pub map: Vec<u32>,
    pub confidence: Vec<f32>,
    pub timings_ms: Value,
    /// `"hit"`: the network features of both shapes came from the cache (no network pass);
    /// `"miss"`: at least one was computed by this request; `"shared"`: none was computed here, but at
    /// least one was being computed by a concurrent request, whose result this one waited for.
    pub feature_cache: &'static str,
    /// The weight of the orientation-aware term the solve used.
    pub fmap_orientation: f64,
    /// The precision of the network's products (`"f32"` or `"bf16"`).
    pub precision: &'static str,
    /// With refine `zoomout-select`: both starts' orientation scores and the one kept.
    pub selection: Option<crate::correspond::Selection>,
}

fn correspond_error(e: crate::correspond::CorrespondError) -> EngineError {
    use crate::correspond::CorrespondError;
    match e {
        CorrespondError::Incompatible(m) => EngineError::Invalid {
            kind: "preprocessing-mismatch",
            message: format!("the shapes were preprocessed differently from the model ({m})"),
        },
        // a property of the input shapes (descriptors of too low rank), not a server fault
        CorrespondError::Network(crate::fmnet::FmNetError::SingularFmap) => EngineError::Invalid {
            kind: "degenerate-features",
            message: crate::fmnet::FmNetError::SingularFmap.to_string(),
        },
        CorrespondError::Cancelled(_) => EngineError::Cancelled,
        e => EngineError::Failed(e.to_string()),
    }
}

fn correspond_options(opts: &MatchOptions) -> crate::correspond::CorrespondOptions {
    use crate::correspond::Refine;
    crate::correspond::CorrespondOptions {
        refine: Refine::from_name(&opts.refine).unwrap_or(Refine::None),
        zoomout: None,
        fmap_orientation: opts.fmap_orientation,
        partial_source: opts.partial_source.is_some(),
        zoomout_slope: None,
        zoomout_samples: None,
        select_margin: None,
        cancel: opts.cancel.clone(),
        solved: None,
    }
}

/// Compute the dense map from the source shape to the target shape with a model, with the crate's
/// [`crate::correspond::correspond`] (network C, point map, optional ZoomOut, lift to upload order).
/// `reverse` swaps source and target. Loads and computes everything afresh (no cache).
pub fn correspond(
    model_dir: &std::path::Path,
    source_shape: &[u8],
    target_shape: &[u8],
    opts: &MatchOptions,
) -> Result<Matched, EngineError> {
    use crate::shape::Shape;
    if opts.partial_source.is_some() {
        return Err(EngineError::Failed(
            "partial sources need the cached path (correspond_cached)".into(),
        ));
    }
    let t0 = std::time::Instant::now();
    let model = crate::fmnet::load_model(model_dir)
        .map_err(|e| EngineError::Failed(format!("loading the model: {e}")))?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let read = |b: &[u8], what: &str| {
        Shape::from_bytes(b)
            .map_err(|e| EngineError::Failed(format!("the cached {what} shape: {e}")))
    };
    let (x, y) = (read(source_shape, "source")?, read(target_shape, "target")?);
    let (x, y) = if opts.reverse { (y, x) } else { (x, y) };
    let c = crate::correspond::correspond(&model, &x, &y, &correspond_options(opts))
        .map_err(correspond_error)?;
    let mut timings = serde_json::to_value(&c.timings_ms).unwrap_or(Value::Null);
    if let Some(o) = timings.as_object_mut() {
        o.insert("load_model".into(), serde_json::json!(load_ms));
    }
    Ok(Matched {
        map: c.map,
        confidence: c.confidence,
        timings_ms: timings,
        feature_cache: "miss",
        fmap_orientation: c.fmap_orientation,
        precision: model.precision.name(),
        selection: c.selection,
    })
}

/// A cached mesh's shape: its id (the cache key; mesh ids are content digests) and the key of its
/// `.shape` file in the service's [`Blobs`].
#[derive(Debug, Clone)]
pub struct ShapeRef {
    pub mesh_id: String,
    pub key: String,
}

/// A model: its id (the cache key), its generation (so that a model deleted and registered again
/// under one name, through any server, is never answered from the cache of the one before) and its
/// directory in the service's [`Blobs`].
#[derive(Debug, Clone)]
pub struct ModelRef {
    pub id: String,
    pub prefix: String,
    pub generation: String,
}

impl ModelRef {
    /// The model's directory as a local directory (fetched once per generation from an object store).
    pub fn local_dir(&self, blobs: &Blobs) -> Result<std::path::PathBuf, EngineError> {
        blobs
            .local_dir(&self.prefix, &self.generation)
            .map_err(|e| EngineError::Failed(format!("the model's files: {e}")))
    }
}

/// [`correspond`] through the server's [`MatchCache`]: the model, both shapes, both shapes'
/// network features and the pair's functional map are taken from the cache when present, computed
/// (and stored) otherwise; the point map, refinement and lift run on every call
/// ([`crate::correspond::correspond_with_features`]). The map is the same as [`correspond`]'s.
///
/// `timings_ms`: `load_model` and `load_shapes` (reading from disk; ~0 when cached), `network`
/// (~0 on a feature-cache hit), `fmap`, `point_map`, `refine`, `lift`, and `total` over all of them.
pub fn correspond_cached(
    cache: &MatchCache,
    blobs: &Blobs,
    model: &ModelRef,
    source: &ShapeRef,
    target: &ShapeRef,
    opts: &MatchOptions,
) -> Result<Matched, EngineError> {
    use crate::shape::Shape;
    use std::sync::Arc;
    use std::time::Instant;
    let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
    let t_total = Instant::now();
    cache.see_model_generation(&model.id, &model.generation);
    let epoch = cache.epoch();
    let t = Instant::now();
    // every value through the cache's single flight: concurrent requests needing the same model,
    // shape or features wait for one computation of it instead of repeating it
    let (m, _) = cache.get_or_load_model(epoch, &model.id, || {
        let mut m = crate::fmnet::load_model(&model.local_dir(blobs)?)
            .map_err(|e| EngineError::Failed(format!("loading the model: {e}")))?;
        if let Some(p) = cache.inference_precision() {
            m.precision = p;
        }
        Ok(m)
    })?;
    let load_model_ms = ms(t);
    let t = Instant::now();
    let shape = |r: &ShapeRef, what: &str| -> Result<Arc<Shape>, EngineError> {
        let (s, _) = cache.get_or_load_shape(epoch, &r.mesh_id, || {
            let bytes = blobs
                .get(&r.key)
                .map_err(|e| EngineError::Failed(format!("{what} shape: {e}")))?
                .ok_or_else(|| {
                    EngineError::Failed(format!("the {what} shape is gone (deleted?)"))
                })?;
            Shape::from_bytes(&bytes)
                .map_err(|e| EngineError::Failed(format!("the cached {what} shape: {e}")))
        })?;
        Ok(s)
    };
    // The two shapes, then their features, side by side on two threads. Plain threads, not rayon's:
    // a value another request is computing is waited for (the cache's single flight), and a rayon
    // worker blocked that way can hold up the very computation it waits for.
    let (sx, sy) = both(|| shape(source, "source"), || shape(target, "target"))?;
    let load_shapes_ms = ms(t);
    // a partial source: its upload preprocessed at the target's area (with the parameters of its own
    // preprocessing), cached under its own key beside the two meshes'
    let t = Instant::now();
    let partial_key = super::cache::partial_key(&source.mesh_id, &target.mesh_id);
    let sx = match &opts.partial_source {
        None => sx,
        // refused by the request's validation; a guard for other callers
        Some(_) if opts.reverse => {
            return Err(EngineError::Failed(
                "a partial source maps the part into the whole: not with reverse".into(),
            ))
        }
        Some(upload) => {
            let (s, _) = cache.get_or_load_shape(epoch, &partial_key, || {
                partial_shape(blobs, upload, &sx, &sy)
            })?;
            s
        }
    };
    let preprocess_partial_ms = ms(t);
    let source_key = if opts.partial_source.is_some() {
        partial_key.as_str()
    } else {
        source.mesh_id.as_str()
    };
    let ((x, xk), (y, yk)) = if opts.reverse {
        ((sy, target.mesh_id.as_str()), (sx, source_key))
    } else {
        ((sx, source_key), (sy, target.mesh_id.as_str()))
    };
    let t = Instant::now();
    // one core per shape when there are two, as `correspond` runs them
    let par = if rayon::current_num_threads() >= 2 {
        faer::Par::Seq
    } else {
        faer::Par::rayon(0)
    };
    let features = |s: &Shape, key: &str| {
        cache.get_or_compute_features(epoch, key, &model.id, || {
            crate::correspond::spectral_features_par(&m, s, par).map_err(correspond_error)
        })
    };
    let ((fx, how_x), (fy, how_y)) = both(|| features(&x, xk), || features(&y, yk))?;
    let obtained = [how_x, how_y];
    let network_ms = ms(t);
    let t = Instant::now();
    let mut copts = correspond_options(opts);
    let weight = copts
        .fmap_orientation
        .unwrap_or_else(|| m.fmap_orientation());
    let key = (
        xk.to_string(),
        yk.to_string(),
        model.id.clone(),
        weight.to_bits(),
    );
    let (solved, _) = cache.get_or_compute_solve(epoch, key, || {
        crate::correspond::solve_functional_map(&m, (&x, &fx), (&y, &fy), &copts)
            .map_err(correspond_error)
    })?;
    let fmap_ms = ms(t);
    copts.solved = Some(solved);
    let mut c = crate::correspond::correspond_with_features(&m, &x, &fx, &y, &fy, &copts)
        .map_err(correspond_error)?;
    c.timings_ms.network = network_ms;
    c.timings_ms.fmap += fmap_ms;
    c.timings_ms.total = ms(t_total);
    let mut timings = serde_json::to_value(&c.timings_ms).unwrap_or(Value::Null);
    if let Some(o) = timings.as_object_mut() {
        o.insert("load_model".into(), serde_json::json!(load_model_ms));
        o.insert("load_shapes".into(), serde_json::json!(load_shapes_ms));
        if opts.partial_source.is_some() {
            o.insert(
                "preprocess_partial".into(),
                serde_json::json!(preprocess_partial_ms),
            );
        }
    }
    Ok(Matched {
        map: c.map,
        confidence: c.confidence,
        timings_ms: timings,
        fmap_orientation: c.fmap_orientation,
        precision: m.precision.name(),
        selection: c.selection,
        feature_cache: if obtained.contains(&Obtained::Computed) {
            "miss"
        } else if obtained.contains(&Obtained::Shared) {
            "shared"
        } else {
            "hit"
        },
    })
}

/// The part's upload preprocessed as its own shape was (`part`'s parameters), but normalised to the
/// area of `whole` instead of unit area, so SHOT's support and the eigenbasis's scale are the whole's
/// ([`crate::pipeline::preprocess_at_area`]; docs/RESULTS.md "Partial sources at the whole's scale,
/// solved as the pullback").
fn partial_shape(
    blobs: &Blobs,
    upload: &PartialUpload,
    part: &crate::shape::Shape,
    whole: &crate::shape::Shape,
) -> Result<crate::shape::Shape, EngineError> {
    let bytes = blobs
        .get(&upload.key)
        .map_err(|e| EngineError::Failed(format!("the source's upload: {e}")))?
        .ok_or_else(|| EngineError::Failed("the source's upload is gone (deleted?)".into()))?;
    // the whole's area before its normalisation (scaled by `scale` to unit area)
    let area = whole.normalisation.scale.powi(-2);
    // the upload was read under the server's vertex limit when it was registered
    let limits = io::ReadOptions {
        max_vertices: usize::MAX,
    };
    crate::pipeline::preprocess_at_area(&bytes, upload.hint, &part.params, &limits, Some(area))
        .map(|(s, _)| s)
        .map_err(preprocess_error)
}

/// `a` on this thread and `b` on a scoped thread beside it; both results or the first error.
fn both<A: Send, B: Send, E: Send>(
    a: impl FnOnce() -> Result<A, E>,
    b: impl FnOnce() -> Result<B, E> + Send,
) -> Result<(A, B), E> {
    std::thread::scope(|scope| {
        let b = scope.spawn(b);
        let a = a();
        let b = match b.join() {
            Ok(b) => b,
            Err(panic) => std::panic::resume_unwind(panic),
        };
        Ok((a?, b?))
    })
}

/// Source and target uploads as one scene with matching vertex colours, as the GLB and the viewer
/// show it.
///
/// The map sends source vertex i to target vertex `map[i]`, so the colours live on the target and are
/// pulled back: each target vertex is coloured by its position in the target's bounding box (x, y, z ->
/// r, g, b) and source vertex i takes the colour of its match `map[i]`, so corresponding regions share
/// colours (every source vertex has one match; a target vertex may have several or none). The target
/// is placed beside the source (shifted along x by 1.25 times the source's width).
pub fn visualization_scene(
    source_upload: &[u8],
    target_upload: &[u8],
    map: &[u32],
) -> Result<(TriMesh, TriMesh), EngineError> {
    let no_limit = usize::MAX;
    let mut source = read_upload(source_upload, None, no_limit)?;
    let mut target = read_upload(target_upload, None, no_limit)?;
    if map.len() != source.n_vertices() {
        return Err(EngineError::Failed(format!(
            "the map has {} entries but the source has {} vertices",
            map.len(),
            source.n_vertices()
        )));
    }
    if let Some(&bad) = map.iter().find(|&&j| j as usize >= target.n_vertices()) {
        return Err(EngineError::Failed(format!(
            "the map names target vertex {bad} of {}",
            target.n_vertices()
        )));
    }
    let (tmin, tmax) = bounds(&target.positions);
    let colours: Vec<[f32; 3]> = target
        .positions
        .iter()
        .map(|p| {
            let c = |a: usize| {
                let w = tmax[a] - tmin[a];
                if w > 0.0 {
                    ((p[a] - tmin[a]) / w) as f32
                } else {
                    0.5
                }
            };
            [c(0), c(1), c(2)]
        })
        .collect();
    source.colors = Some(map.iter().map(|&j| colours[j as usize]).collect());
    target.colors = Some(colours);
    let (smin, smax) = bounds(&source.positions);
    let shift = smax[0] + 0.25 * (smax[0] - smin[0]) - tmin[0];
    for p in target.positions.iter_mut() {
        p[0] += shift;
    }
    Ok((source, target))
}

/// [`visualization_scene`] as one GLB (`GET /v1/correspondences/{id}/visualization.glb`).
pub fn visualization_glb(
    source_upload: &[u8],
    target_upload: &[u8],
    map: &[u32],
) -> Result<Vec<u8>, EngineError> {
    let (source, target) = visualization_scene(source_upload, target_upload, map)?;
    Ok(io::write_glb_scene(&[&source, &target]))
}

/// [`visualization_scene`] as the self-contained viewer page ([`crate::service::viewer`]).
pub fn viewer_html(
    source_upload: &[u8],
    target_upload: &[u8],
    map: &[u32],
    title: &str,
) -> Result<String, EngineError> {
    let (source, target) = visualization_scene(source_upload, target_upload, map)?;
    Ok(crate::service::viewer::page(&source, &target, title))
}

fn bounds(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Load a model (weights and card), checking it can serve.
pub fn load_model(blobs: &Blobs, model: &ModelRef) -> Result<(), EngineError> {
    crate::fmnet::load_model(&model.local_dir(blobs)?)
        .map(|_| ())
        .map_err(|e| EngineError::Failed(e.to_string()))
}

/// The map as a NumPy `.npy` file (1-D little-endian uint32).
pub fn npy_u32(values: &[u32]) -> Vec<u8> {
    crate::npy::write_npy_u32(&[values.len()], values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn visualization_colours_follow_the_map() {
        let m = crate::mesh::generate::icosphere(1);
        let bytes = io::write_mesh(&m, Format::Off);
        let n = m.n_vertices() as u32;
        let map: Vec<u32> = (0..n).map(|i| (i * 7 + 3) % n).collect();
        let glb = visualization_glb(&bytes, &bytes, &map).unwrap();
        assert_eq!(&glb[..4], b"glTF");
        // bad maps are errors, not panics
        assert!(visualization_glb(&bytes, &bytes, &map[1..]).is_err());
        let mut bad = map.clone();
        bad[0] = n;
        assert!(visualization_glb(&bytes, &bytes, &bad).is_err());
        assert!(matches!(
            inspect(b"garbage", None, 100),
            Err(EngineError::Invalid { .. })
        ));
        let too_many = inspect(&bytes, None, 10).unwrap_err();
        assert!(
            matches!(
                too_many,
                EngineError::Invalid {
                    kind: "too-many-vertices",
                    ..
                }
            ),
            "{too_many}"
        );
        let ok = inspect(&bytes, None, 1000).unwrap();
        assert_eq!(
            (ok.vertices, ok.faces, ok.format),
            (42, 80, Some(Format::Off))
        );
    }

    #[test]
    fn hints_from_type_then_extension() {
        assert_eq!(
            format_hint(Some("model/gltf-binary"), Some("x.obj")),
            Some(Format::Glb)
        );
        assert_eq!(
            format_hint(Some("application/octet-stream"), Some("a.PLY")),
            Some(Format::Ply)
        );
        assert_eq!(format_hint(None, Some("noext")), None);
    }
}
