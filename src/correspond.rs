//! A dense correspondence between two preprocessed shapes, in the vertex order of the files as
//! uploaded: network -> functional map C -> spectral nearest neighbour (-> ZoomOut) -> lift.
//! The command line (`heatcorr match`) calls [`correspond`]; the service computes each shape's network
//! features once ([`spectral_features`]), caches them and calls [`correspond_with_features`].

use crate::fmnet::fmap_layer::{functional_map_host, LaplacianReg};
use crate::fmnet::infer;
use crate::fmnet::model_file::FmNetModel;
use crate::matching::{self, OrientationScore, ZoomOutInit, ZoomOutParams};
use crate::shape::Shape;
use faer::{Mat, Par};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// How the functional map is turned into a vertex map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Refine {
    /// Spectral nearest neighbour from the network's C alone.
    #[default]
    None,
    /// ZoomOut (Melzi et al. 2019) from the network's C.
    Zoomout,
    /// ZoomOut from three starts, the network's C, the SHOT nearest-neighbour map (no network) and
    /// the nearest-neighbour map in the network's learned per-vertex features, keeping the answer
    /// whose orientation score (`matching::orientation_score`) is highest. The starts fail on
    /// different pairs, by converging to a map with part of the body swapped left for right, which
    /// every intrinsic measure (ZoomOut's included) scores as good as the true map; orientation
    /// tells them apart. Costs two more ZoomOuts and two descriptor searches; [`correspond`] keeps
    /// the network's per-vertex features of its one pass for the third start, while
    /// [`correspond_with_features`] (the service's cached path, which keeps only their spectral
    /// coefficients) runs the network a second time on both shapes.
    #[serde(rename = "zoomout-select")]
    ZoomoutSelect,
}

/// The refinement `match` and the service use unless told otherwise: the lowest mean error on the
/// 90 FAUST validation pairs, at about 2.6 times ZoomOut's matching time (docs/RESULTS.md "One
/// refinement default").
pub const DEFAULT_REFINE: Refine = Refine::ZoomoutSelect;

impl Refine {
    /// Every refinement, in the order the command line and the API list them.
    pub const ALL: [Refine; 3] = [Refine::None, Refine::Zoomout, Refine::ZoomoutSelect];

    /// The name the command line and the API use.
    pub fn name(self) -> &'static str {
        match self {
            Refine::None => "none",
            Refine::Zoomout => "zoomout",
            Refine::ZoomoutSelect => "zoomout-select",
        }
    }

    /// The refinement named `name` ([`Refine::name`]).
    pub fn from_name(name: &str) -> Option<Refine> {
        Refine::ALL.into_iter().find(|r| r.name() == name)
    }
}

/// Ring neighbourhood of the orientation score (3 rings: about 35 vertices, a patch of about 0.07
/// sqrt(area) on FAUST).
pub const ORIENTATION_RINGS: usize = 3;

/// How much higher another start's orientation score must be than the network's for
/// [`Refine::ZoomoutSelect`] to keep that start's answer instead (see
/// [`CorrespondOptions::select_margin`]). The score counts source vertices whose map keeps
/// orientation (a lead of 0.01 is about 34 of 6890), so a small lead looked like noise; but on the
/// 40 training pairs the starts chosen by small leads were still the better maps on the whole, and
/// of the margins 0 to 0.08 the lowest error was at 0 (docs/RESULTS.md "The selection's margin"):
/// the highest score wins.
pub const SELECT_MARGIN: f64 = 0.0;

/// How many vertices of each shape ZoomOut's rounds run on ([`matching::zoomout_sampled`]) unless
/// [`CorrespondOptions::zoomout_samples`] says otherwise; shapes with no more vertices run on all
/// of theirs (docs/RESULTS.md "ZoomOut on a sample").
pub const ZOOMOUT_SAMPLES: usize = 3000;

/// What [`Refine::ZoomoutSelect`] compared: the orientation score of each start's ZoomOut answer.
#[derive(Clone, Debug, Serialize)]
pub struct Selection {
    /// ZoomOut from the network's functional map.
    pub network: OrientationScore,
    /// ZoomOut from the SHOT nearest-neighbour map.
    pub descriptors: OrientationScore,
    /// ZoomOut from the nearest-neighbour map in the network's per-vertex features.
    pub features: OrientationScore,
    /// `"network"`, `"descriptors"` or `"features"`.
    pub chosen: &'static str,
    /// The margin another start had to beat the network's score by
    /// ([`CorrespondOptions::select_margin`], by default [`SELECT_MARGIN`]).
    pub margin: f64,
}

/// Options of [`correspond`].
#[derive(Clone, Debug, Default)]
pub struct CorrespondOptions {
    pub refine: Refine,
    /// ZoomOut's k range; `None`: from 20 to the shapes' k in steps of 5.
    pub zoomout: Option<ZoomOutParams>,
    /// How many farthest-point samples of each shape ZoomOut's rounds run on (its last rounds and
    /// the final map run on every vertex, [`matching::zoomout_sampled`]); 0: every round on every
    /// vertex; `None`: [`ZOOMOUT_SAMPLES`].
    pub zoomout_samples: Option<usize>,
    /// Weight of the orientation-aware term in the functional-map solve itself
    /// ([`crate::fmnet::fmap_layer::functional_map_oriented`]); 0: the network's plain least squares;
    /// `None`: the solve the model was trained with ([`FmNetModel::fmap_orientation`]).
    pub fmap_orientation: Option<f64>,
    /// The source is a part of the target (a scan with a region missing): solve the map's pullback
    /// C_YX from `A ~= C_YX B` instead of C_XY from `C_XY A ~= B`, and use C_YX^T where C_XY
    /// stands. Functions on the whole target restrict to the part (`f o T` is defined on every
    /// source vertex), but functions on the part do not extend to the whole, so only the
    /// pullback's equations hold for a partial source (Rodola et al. 2017, "Partial functional
    /// correspondence"); for two complete isometric shapes the two solves agree (C orthogonal).
    /// The orientation-aware term swaps its roles the same way (`C_YX D^Y = D^X C_YX`).
    pub partial_source: bool,
    /// The slope of the maps: the source's basis size over the target's, in ZoomOut
    /// ([`matching::zoomout_slanted`]) and in the network's point map (from the first
    /// round(k slope) columns of its C). `None`: with `partial_source` the part's area over the
    /// whole's ([`partial_slope`]), else 1 (square maps).
    pub zoomout_slope: Option<f64>,
    /// With [`Refine::ZoomoutSelect`]: the descriptors' or features' answer replaces the network's
    /// only if its orientation score is higher by more than this (in [0, 2]); `None`:
    /// [`SELECT_MARGIN`].
    pub select_margin: Option<f64>,
    /// Stops the computation between its steps once set ([`CorrespondError::Cancelled`]); the
    /// default is never set.
    pub cancel: crate::cancel::Cancel,
    /// The functional map, solved before for the same model, features and options
    /// ([`solve_functional_map`]; the service's cache); `None`: solved here.
    pub solved: Option<std::sync::Arc<SolvedFmap>>,
}

/// The maps' slope for a partial source ([`CorrespondOptions::zoomout_slope`]): its area over the
/// target's (the sums of the lumped masses; the part is preprocessed at the whole's scale), at
/// most 1.
pub fn partial_slope(source: &Shape, target: &Shape) -> f64 {
    let area = |s: &Shape| s.mass.iter().sum::<f64>();
    (area(source) / area(target)).min(1.0)
}

/// Wall-clock milliseconds per phase.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CorrespondTimings {
    /// The network on both shapes and their spectral coefficients (0 when they were given).
    pub network: f64,
    /// The least-squares solve of C_XY from the coefficients.
    pub fmap: f64,
    pub point_map: f64,
    pub refine: f64,
    pub lift: f64,
    pub total: f64,
}

/// The answer: for every uploaded source vertex i, `map[i]` is an uploaded target vertex.
#[derive(Clone, Debug, Serialize)]
pub struct Correspondence {
    pub map: Vec<u32>,
    /// Per uploaded source vertex, in (0, 1]: exp(-ln 2 r / median r) of the spectral residual r of
    /// its match (see `matching::confidence`); low where the target has no counterpart.
    pub confidence: Vec<f32>,
    pub source_vertices: usize,
    pub target_vertices: usize,
    /// The same map on the processing meshes (for evaluation and visualisation).
    #[serde(skip)]
    pub processing_map: Vec<u32>,
    /// With [`Refine::ZoomoutSelect`]: both answers' orientation scores and which was kept.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub selection: Option<Selection>,
    /// The weight of the orientation-aware term the solve used (see
    /// [`CorrespondOptions::fmap_orientation`]).
    pub fmap_orientation: f64,
    /// Conjugate-gradient iterations of the orientation-aware solve, its f32 inner ones included
    /// ([`crate::fmnet::fmap_layer::OrientedSystem::solve`]; 0 for the plain solve).
    pub fmap_iterations: usize,
    /// Whether the source's and the target's network features were read from the shapes
    /// ([`stored_features`]) rather than computed by [`correspond`]'s network pass (`[false; 2]`
    /// from [`correspond_with_features`], whose caller brings the features).
    #[serde(skip)]
    pub features_stored: [bool; 2],
    pub timings_ms: CorrespondTimings,
}

/// Why a correspondence could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum CorrespondError {
    #[error("the shapes were preprocessed differently from the model ({0})")]
    Incompatible(String),
    #[error("network: {0}")]
    Network(#[from] crate::fmnet::FmNetError),
    #[error("matching: {0}")]
    Matching(crate::matching::MatchingError),
    #[error(transparent)]
    Cancelled(#[from] crate::cancel::Cancelled),
}

impl From<crate::matching::MatchingError> for CorrespondError {
    /// A cancelled ZoomOut is a cancelled correspondence, not a matching failure.
    fn from(e: crate::matching::MatchingError) -> Self {
        match e {
            crate::matching::MatchingError::Cancelled(c) => CorrespondError::Cancelled(c),
            e => CorrespondError::Matching(e),
        }
    }
}

/// The network's learned features of one shape, in the only form the functional map needs them:
/// the spectral coefficients `A = Phi_k^T M F` (k x width) of the per-vertex features `F = net(SHOT)`,
/// with the shape's first k eigenvalues (for the Laplacian regulariser of the solve).
///
/// FM-Net is Siamese (Litany et al. 2017): F depends only on the shape and the model, never on the pair,
/// so these can be computed once per (shape, model) and reused for every pair the shape takes part in.
#[derive(Clone, Debug)]
pub struct SpectralFeatures {
    /// `A = Phi_k^T M F`, `model.k` x `model.config.width`.
    pub coefficients: Mat<f64>,
    /// The first `model.k` eigenvalues of the shape.
    pub evals: Vec<f64>,
    /// The shape's orientation-aware operators in the model's basis, when the model's solve uses
    /// them ([`FmNetModel::fmap_orientation`] > 0): computed with the features, so that a cache of
    /// features holds them too.
    pub orientation_ops: Option<Vec<Mat<f64>>>,
}

impl SpectralFeatures {
    /// Bytes held (for cache accounting).
    pub fn bytes(&self) -> usize {
        let ops: usize = self
            .orientation_ops
            .iter()
            .flatten()
            .map(|o| o.nrows() * o.ncols())
            .sum();
        8 * (self.coefficients.nrows() * self.coefficients.ncols() + self.evals.len() + ops)
    }
}

/// The orientation-aware operators of `s` in the model's basis (its first `model.k` eigenpairs):
/// the shape's own when it carries them for that basis ([`Shape::orientation`]), else computed.
fn orientation_operators(model: &FmNetModel, s: &Shape) -> Result<Vec<Mat<f64>>, CorrespondError> {
    match &s.orientation {
        Some(o) if o.k == model.k && o.ops.len() == crate::fmnet::loss::ORIENTATION_DESCRIPTORS => {
            Ok(o.ops.clone())
        }
        _ => compute_orientation_operators(s, model.k),
    }
}

/// The orientation-aware operators of `s` in its first `k` eigenpairs, computed
/// ([`crate::fmnet::data::wks_orientation_operators`] with the loss's descriptor count).
fn compute_orientation_operators(s: &Shape, k: usize) -> Result<Vec<Mat<f64>>, CorrespondError> {
    crate::fmnet::data::wks_orientation_operators(
        &s.mesh,
        &s.eigenvalues[..k],
        s.eigenvectors.as_ref().subcols(0, k),
        crate::fmnet::loss::ORIENTATION_DESCRIPTORS,
    )
    .map_err(|e| CorrespondError::Incompatible(format!("orientation operators: {e}")))
}

/// Computes the shape's orientation-aware operators in its first `k` eigenpairs and keeps them with
/// it ([`Shape::orientation`]), so that a model with functional maps of size `k` and the
/// orientation-aware solve reads them instead of computing them for every correspondence: they
/// depend on the shape alone (about 50 ms for a 6890-vertex shape at k = 120).
pub fn attach_orientation_operators(s: &mut Shape, k: usize) -> Result<(), CorrespondError> {
    if k == 0 || k > s.k() {
        return Err(CorrespondError::Incompatible(format!(
            "orientation operators in {k} eigenfunctions of a shape with {}",
            s.k()
        )));
    }
    let ops = compute_orientation_operators(s, k)?;
    s.orientation = Some(crate::shape::OrientationOperators { k, ops });
    Ok(())
}

/// Whether `shape` was preprocessed compatibly with `model` (enough eigenpairs, the same SHOT radius).
fn check_compatible(model: &FmNetModel, name: &str, s: &Shape) -> Result<(), CorrespondError> {
    if s.k() < model.k {
        return Err(CorrespondError::Incompatible(format!(
            "the {name} has {} eigenpairs, the model needs {}",
            s.k(),
            model.k
        )));
    }
    if let Some(p) = &model.preprocess {
        if (p.shot_radius - s.params.shot_radius).abs() > 1e-12 {
            return Err(CorrespondError::Incompatible(format!(
                "the {name}'s SHOT radius is {}, the model was trained with {}",
                s.params.shot_radius, p.shot_radius
            )));
        }
    }
    Ok(())
}

/// The learned features of `shape` under `model` ([`SpectralFeatures`]): one network forward pass
/// over all vertices, then `A = Phi_k^T M F`, exactly as [`crate::fmnet::infer::functional_map`]
/// computes them.
pub fn spectral_features(
    model: &FmNetModel,
    shape: &Shape,
) -> Result<SpectralFeatures, CorrespondError> {
    spectral_features_par(model, shape, Par::rayon(0))
}

/// [`spectral_features`] with the products' parallelism given (`Par::Seq`: one shape per core, as
/// [`correspond`] runs the two shapes). The same values either way.
pub fn spectral_features_par(
    model: &FmNetModel,
    shape: &Shape,
    par: Par,
) -> Result<SpectralFeatures, CorrespondError> {
    spectral_features_and_rows(model, shape, par, false).map(|(f, _)| f)
}

/// [`spectral_features_par`], also returning the per-vertex features themselves (row-major f32, as
/// [`feature_rows`] gives them) when `keep_rows`: [`correspond`] starts `zoomout-select`'s third
/// ZoomOut from them instead of running the network again.
fn spectral_features_and_rows(
    model: &FmNetModel,
    shape: &Shape,
    par: Par,
    keep_rows: bool,
) -> Result<(SpectralFeatures, Option<Vec<f32>>), CorrespondError> {
    check_compatible(model, "shape", shape)?;
    let k = model.k;
    let (coefficients, rows) = match stored_features(model, shape) {
        Some(c) if !keep_rows => (c.clone(), None),
        _ => {
            let f = infer::features_batch(model, shape, par)?;
            let coefficients =
                infer::spectral_coefficients(shape.eigenvectors.as_ref(), &shape.mass, k, &f);
            (coefficients, keep_rows.then(|| f.to_rows()))
        }
    };
    let orientation_ops = if model.fmap_orientation() > 0.0 {
        Some(orientation_operators(model, shape)?)
    } else {
        None
    };
    Ok((
        SpectralFeatures {
            coefficients,
            evals: shape.eigenvalues[..k].to_vec(),
            orientation_ops,
        },
        rows,
    ))
}

/// The shape's network features kept with it ([`Shape::network_features`]) when `model` computed
/// them: the same key ([`FmNetModel::feature_key`]) and size. None otherwise (other features are
/// ignored, never used).
pub fn stored_features<'s>(model: &FmNetModel, shape: &'s Shape) -> Option<&'s Mat<f64>> {
    let f = shape.network_features.as_ref()?;
    let fits = f.coefficients.nrows() == model.k && f.coefficients.ncols() == model.config.width;
    (fits && Some(&f.model_key) == model.feature_key().as_ref()).then_some(&f.coefficients)
}

/// The shape's network features under `model` computed and kept with it, for
/// [`Shape::network_features`] (`heatcorr preprocess --model`): a later [`correspond`] with the
/// same model reads them instead of running the network.
pub fn attach_network_features(model: &FmNetModel, s: &mut Shape) -> Result<(), CorrespondError> {
    let model_key = model.feature_key().ok_or_else(|| {
        CorrespondError::Incompatible(
            "a model made in memory has no name to keep features under".into(),
        )
    })?;
    s.network_features = None;
    let f = spectral_features(model, s)?;
    s.network_features = Some(crate::shape::NetworkFeatures {
        model_key,
        coefficients: f.coefficients,
    });
    Ok(())
}

/// Map every uploaded vertex of `source` to an uploaded vertex of `target` with `model`.
///
/// Source vertices removed or merged by repair and simplification answer through their lift point's
/// nearest processing vertex; every processing vertex of the target is one of its uploaded vertices.
/// Runs the network on both shapes ([`spectral_features`]; a shape that carries the model's features,
/// [`stored_features`], is not run again, but for `zoomout-select`, which needs the per-vertex
/// features themselves), then [`correspond_with_features`].
pub fn correspond(
    model: &FmNetModel,
    source: &Shape,
    target: &Shape,
    opts: &CorrespondOptions,
) -> Result<Correspondence, CorrespondError> {
    let t_total = Instant::now();
    check_compatible(model, "source", source)?;
    check_compatible(model, "target", target)?;
    let t = Instant::now();
    let keep_rows = opts.refine == Refine::ZoomoutSelect;
    let stored = |s: &Shape| !keep_rows && stored_features(model, s).is_some();
    let features_stored = [stored(source), stored(target)];
    // the two shapes side by side, one core each: the products then need no synchronisation
    // between cores (the same values as one after the other); one network pass (the other
    // shape's features kept with it) has every core
    let ((fx, rows_x), (fy, rows_y)) =
        if rayon::current_num_threads() >= 2 && features_stored == [false, false] {
            let (fx, fy) = rayon::join(
                || spectral_features_and_rows(model, source, Par::Seq, keep_rows),
                || spectral_features_and_rows(model, target, Par::Seq, keep_rows),
            );
            (fx?, fy?)
        } else {
            let par = Par::rayon(0);
            (
                spectral_features_and_rows(model, source, par, keep_rows)?,
                spectral_features_and_rows(model, target, par, keep_rows)?,
            )
        };
    let network = ms(t);
    let (rows_x, rows_y) = match (&rows_x, &rows_y) {
        (Some(x), Some(y)) => (Some(x.as_slice()), Some(y.as_slice())),
        _ => (None, None),
    };
    let source = Featured {
        shape: source,
        features: &fx,
        rows: rows_x,
    };
    let target = Featured {
        shape: target,
        features: &fy,
        rows: rows_y,
    };
    let mut c = correspond_from_features(model, &source, &target, opts)?;
    c.timings_ms.network = network;
    c.timings_ms.total = ms(t_total);
    c.features_stored = features_stored;
    Ok(c)
}

/// [`correspond`] from already computed network features of both shapes (for instance cached ones):
/// the functional map C_XY from the features by least squares, then as [`correspond`]. The result is
/// the same as [`correspond`]'s; `timings_ms.network` is 0 (no network ran).
pub fn correspond_with_features(
    model: &FmNetModel,
    source: &Shape,
    source_features: &SpectralFeatures,
    target: &Shape,
    target_features: &SpectralFeatures,
    opts: &CorrespondOptions,
) -> Result<Correspondence, CorrespondError> {
    let side = |shape, features| Featured {
        shape,
        features,
        rows: None,
    };
    correspond_from_features(
        model,
        &side(source, source_features),
        &side(target, target_features),
        opts,
    )
}

/// A shape with the network's features of it, and their per-vertex rows (row-major f32, as the
/// network computes them) when the caller still has them for `zoomout-select`.
struct Featured<'a> {
    shape: &'a Shape,
    features: &'a SpectralFeatures,
    rows: Option<&'a [f32]>,
}

/// The features must be the model's k x width spectral coefficients, with k eigenvalues.
fn check_features(
    model: &FmNetModel,
    source_features: &SpectralFeatures,
    target_features: &SpectralFeatures,
) -> Result<(), CorrespondError> {
    let width = model.config.width;
    for (name, f) in [("source", source_features), ("target", target_features)] {
        let (r, c) = (f.coefficients.nrows(), f.coefficients.ncols());
        if r != model.k || c != width || f.evals.len() != model.k {
            return Err(CorrespondError::Incompatible(format!(
                "the {name}'s features are {r} x {c} with {} eigenvalues, the model needs {} x {width}",
                f.evals.len(),
                model.k
            )));
        }
    }
    Ok(())
}

/// A functional map C_XY solved from two shapes' features ([`solve_functional_map`]), with the
/// orientation weight it was solved with and the solve's iterations.
#[derive(Clone, Debug)]
pub struct SolvedFmap {
    pub c_xy: Mat<f64>,
    pub fmap_orientation: f64,
    pub iterations: usize,
}

/// The functional map of [`correspond_with_features`], alone. It depends only on the model, the two
/// shapes' features and `opts`'s `fmap_orientation` and `partial_source`, so a caller may keep it
/// (the service caches it per pair and model) and give it back in [`CorrespondOptions::solved`].
pub fn solve_functional_map(
    model: &FmNetModel,
    source: (&Shape, &SpectralFeatures),
    target: (&Shape, &SpectralFeatures),
    opts: &CorrespondOptions,
) -> Result<SolvedFmap, CorrespondError> {
    check_compatible(model, "source", source.0)?;
    check_compatible(model, "target", target.0)?;
    check_features(model, source.1, target.1)?;
    let (c_xy, fmap_orientation, iterations) = solve_fmap(model, source, target, opts)?;
    Ok(SolvedFmap {
        c_xy,
        fmap_orientation,
        iterations,
    })
}

/// The functional map C_XY from the two shapes' spectral features (METHOD.md 5): the network's
/// least squares (with the model's Laplacian regulariser), or the orientation-aware solve; solved
/// as C_YX and transposed for a partial source. With the orientation weight used and the solve's
/// iteration count.
fn solve_fmap(
    model: &FmNetModel,
    (source, source_features): (&Shape, &SpectralFeatures),
    (target, target_features): (&Shape, &SpectralFeatures),
    opts: &CorrespondOptions,
) -> Result<(Mat<f64>, f64, usize), CorrespondError> {
    let lam = model.fmap_lambda();
    let reg = (lam > 0.0).then_some(LaplacianReg {
        lambda: lam,
        evals_x: &source_features.evals,
        evals_y: &target_features.evals,
    });
    let fmap_orientation = opts
        .fmap_orientation
        .unwrap_or_else(|| model.fmap_orientation());
    if fmap_orientation != 0.0 && reg.is_some() {
        return Err(CorrespondError::Incompatible(
            "the orientation-aware solve does not combine with the model's Laplacian regulariser"
                .into(),
        ));
    }
    // With a partial source the solve runs with the roles swapped and gives C_YX (see
    // `CorrespondOptions::partial_source`); its transpose then stands where C_XY does.
    let (sx, fx, sy, fy) = if opts.partial_source {
        (target, target_features, source, source_features)
    } else {
        (source, source_features, target, target_features)
    };
    let reg = reg.map(|r| {
        if opts.partial_source {
            LaplacianReg {
                lambda: r.lambda,
                evals_x: r.evals_y,
                evals_y: r.evals_x,
            }
        } else {
            r
        }
    });
    let mut fmap_iterations = 0;
    let c_solved = if fmap_orientation != 0.0 {
        // computed with the features when the model's solve uses them, else here
        fn ops<'f>(
            model: &FmNetModel,
            s: &Shape,
            f: &'f SpectralFeatures,
        ) -> Result<std::borrow::Cow<'f, [Mat<f64>]>, CorrespondError> {
            match &f.orientation_ops {
                Some(o) => Ok(std::borrow::Cow::Borrowed(o.as_slice())),
                None => orientation_operators(model, s).map(std::borrow::Cow::Owned),
            }
        }
        let (ox, oy) = rayon::join(|| ops(model, sx, fx), || ops(model, sy, fy));
        let (c, iterations) = crate::fmnet::fmap_layer::functional_map_oriented(
            fx.coefficients.as_ref(),
            fy.coefficients.as_ref(),
            &ox?,
            &oy?,
            fmap_orientation,
        )?;
        fmap_iterations = iterations;
        c
    } else {
        functional_map_host(fx.coefficients.as_ref(), fy.coefficients.as_ref(), reg)?.c
    };
    let c_xy = if opts.partial_source {
        c_solved.transpose().to_owned()
    } else {
        c_solved
    };
    Ok((c_xy, fmap_orientation, fmap_iterations))
}

/// The maps' slope (`CorrespondOptions::zoomout_slope`; for a partial source its area share).
fn map_slope(
    opts: &CorrespondOptions,
    source: &Shape,
    target: &Shape,
) -> Result<f64, CorrespondError> {
    let slope = opts.zoomout_slope.unwrap_or(if opts.partial_source {
        partial_slope(source, target)
    } else {
        1.0
    });
    if !(slope > 0.0 && slope <= 1.0) {
        return Err(crate::matching::MatchingError::InvalidParameter {
            what: format!("the maps' slope must lie in (0, 1] (got {slope})"),
        }
        .into());
    }
    Ok(slope)
}

/// `zoomout-select`: ZoomOut also from the SHOT map and from the learned-feature map, each answer
/// scored by its orientation; the better of the two other starts (ties to SHOT's) replaces the
/// network's answer if it scores higher by more than `margin`.
#[allow(
    clippy::type_complexity,
    reason = "the refinement is passed as a closure over ZoomOut's own types"
)]
fn zoomout_select(
    model: &FmNetModel,
    (source, target): (&Featured, &Featured),
    answer: (Vec<u32>, Vec<f64>),
    zoomout: &dyn Fn(ZoomOutInit<'_>) -> Result<(Vec<u32>, Vec<f64>), CorrespondError>,
    margin: f64,
) -> Result<((Vec<u32>, Vec<f64>), Selection), CorrespondError> {
    let (rows_x, rows_y) = (source.rows, target.rows);
    let (source, target) = (source.shape, target.shape);
    let mut answer = answer;
    let shot_start = matching::descriptor_point_map(
        &source.shot,
        &target.shot,
        crate::descriptors::shot::SHOT_DIM,
    )?;
    let from_shot = zoomout(ZoomOutInit::PointMap(&shot_start))?;
    let feature_start = match (rows_x, rows_y) {
        (Some(fx), Some(fy)) => matching::descriptor_point_map(fx, fy, model.config.width)?,
        _ => {
            let (fx, fy) = rayon::join(
                || feature_rows(model, source),
                || feature_rows(model, target),
            );
            matching::descriptor_point_map(&fx?, &fy?, model.config.width)?
        }
    };
    let from_features = zoomout(ZoomOutInit::PointMap(&feature_start))?;
    let score = |map: &[u32]| {
        matching::orientation_score(&source.mesh, &target.mesh, map, ORIENTATION_RINGS)
    };
    let (network, descriptors, features) = (
        score(&answer.0)?,
        score(&from_shot.0)?,
        score(&from_features.0)?,
    );
    let mut chosen = "network";
    let (other, other_score, other_answer) = if features.score > descriptors.score {
        ("features", features.score, from_features)
    } else {
        ("descriptors", descriptors.score, from_shot)
    };
    if other_score > network.score + margin {
        (chosen, answer) = (other, other_answer);
    }
    let selection = Selection {
        network,
        descriptors,
        features,
        chosen,
        margin,
    };
    Ok((answer, selection))
}

/// The processing map and confidences lifted to the uploaded vertices.
fn lift(source: &Shape, target: &Shape, map: &[u32], conf: &[f64]) -> (Vec<u32>, Vec<f32>) {
    let upload_map: Vec<u32> = source
        .upload_lift
        .iter()
        .map(|l| target.processing_to_upload[map[l.nearest as usize] as usize])
        .collect();
    let confidence = source
        .upload_lift
        .iter()
        .map(|l| conf[l.nearest as usize] as f32)
        .collect();
    (upload_map, confidence)
}

/// [`correspond_with_features`], with the network's per-vertex feature rows of both shapes when the
/// caller still has them (else `zoomout-select` computes them).
fn correspond_from_features(
    model: &FmNetModel,
    featured_source: &Featured,
    featured_target: &Featured,
    opts: &CorrespondOptions,
) -> Result<Correspondence, CorrespondError> {
    let (source, source_features) = (featured_source.shape, featured_source.features);
    let (target, target_features) = (featured_target.shape, featured_target.features);
    let t_total = Instant::now();
    let mut timings = CorrespondTimings::default();
    opts.cancel.check()?;
    check_compatible(model, "source", source)?;
    check_compatible(model, "target", target)?;
    check_features(model, source_features, target_features)?;
    let t = Instant::now();
    let solved_here;
    let solved: &SolvedFmap = match &opts.solved {
        Some(s) if s.c_xy.nrows() == model.k && s.c_xy.ncols() == model.k => s,
        Some(s) => {
            return Err(CorrespondError::Incompatible(format!(
                "the functional map given is {} x {}, the model's is {k} x {k}",
                s.c_xy.nrows(),
                s.c_xy.ncols(),
                k = model.k
            )))
        }
        None => {
            // the checks above are solve_functional_map's
            let (c_xy, fmap_orientation, iterations) = solve_fmap(
                model,
                (source, source_features),
                (target, target_features),
                opts,
            )?;
            solved_here = SolvedFmap {
                c_xy,
                fmap_orientation,
                iterations,
            };
            &solved_here
        }
    };
    let (c_xy, fmap_orientation, fmap_iterations) =
        (&solved.c_xy, solved.fmap_orientation, solved.iterations);
    timings.fmap = ms(t);

    let k = model.k;
    let phi_x = source.eigenvectors.as_ref();
    let phi_y = target.eigenvectors.as_ref();
    let slope = map_slope(opts, source, target)?;
    opts.cancel.check()?;
    let t = Instant::now();
    // with a slope below 1, the point map from the source's first round(k s) functions only (the
    // slanted map's first columns; see `CorrespondOptions::zoomout_slope`)
    let k_source = matching::slanted_k(c_xy.ncols(), slope);
    let (mut map, residuals) = matching::point_map_from_fmap_with_residuals(
        phi_x,
        phi_y,
        c_xy.as_ref().subcols(0, k_source),
    )?;
    timings.point_map = ms(t);

    let margin = opts.select_margin.unwrap_or(SELECT_MARGIN);
    if !(0.0..=2.0).contains(&margin) {
        return Err(crate::matching::MatchingError::InvalidParameter {
            what: format!("the selection's margin must lie in [0, 2] (got {margin})"),
        }
        .into());
    }
    let mut confidence_override = None;
    let mut selection = None;
    if opts.refine != Refine::None {
        opts.cancel.check()?;
        let t = Instant::now();
        let k_end = source.k().min(target.k());
        let params = opts.zoomout.unwrap_or(ZoomOutParams {
            k_start: 20.min(k),
            k_end,
            step: 5,
        });
        let samples = opts.zoomout_samples.unwrap_or(ZOOMOUT_SAMPLES);
        let sample = if samples == 0
            || samples >= source.mesh.positions.len().max(target.mesh.positions.len())
        {
            None
        } else {
            Some(matching::ZoomOutSample::new(
                (phi_x, phi_y),
                &source.mass,
                (&source.mesh.positions, &target.mesh.positions),
                samples,
            )?)
        };
        let zoomout = |init: ZoomOutInit<'_>| -> Result<_, CorrespondError> {
            let r = match &sample {
                Some(sample) => matching::zoomout_sampled(
                    sample,
                    (phi_x, phi_y),
                    init,
                    &params,
                    slope,
                    &opts.cancel,
                )?,
                None => matching::zoomout_slanted_cancellable(
                    (phi_x, phi_y),
                    &source.mass,
                    init,
                    &params,
                    slope,
                    &opts.cancel,
                )?,
            };
            // ZoomOut's map is the nearest-neighbour map of its final C: its confidence comes from
            // the residuals under that C, without a second nearest-neighbour search.
            let conf = matching::map_confidence(phi_x, phi_y, r.c_xy.as_ref(), &r.map_xy)?;
            Ok((r.map_xy, conf))
        };
        let mut answer = zoomout(ZoomOutInit::Fmap(c_xy.as_ref()))?;
        if opts.refine == Refine::ZoomoutSelect {
            let (chosen, sel) = zoomout_select(
                model,
                (featured_source, featured_target),
                answer,
                &zoomout,
                margin,
            )?;
            answer = chosen;
            selection = Some(sel);
        }
        confidence_override = Some(answer.1);
        map = answer.0;
        timings.refine = ms(t);
    }

    let t = Instant::now();
    let conf = match confidence_override {
        Some(c) => c,
        None => matching::confidence_from_residuals(&residuals)?,
    };
    let (upload_map, confidence) = lift(source, target, &map, &conf);
    timings.lift = ms(t);
    timings.total = ms(t_total);
    Ok(Correspondence {
        map: upload_map,
        confidence,
        source_vertices: source.upload_vertices,
        target_vertices: target.upload_vertices,
        processing_map: map,
        selection,
        fmap_orientation,
        fmap_iterations,
        features_stored: [false; 2],
        timings_ms: timings,
    })
}

/// The network's per-vertex features of a shape, row-major f32 (as the network computes them).
fn feature_rows(model: &FmNetModel, shape: &Shape) -> Result<Vec<f32>, CorrespondError> {
    Ok(infer::features_batch(model, shape, Par::Seq)?.to_rows())
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
