//! A dense correspondence between two preprocessed shapes, in the vertex order of the files as
//! uploaded: network -> functional map C -> spectral nearest neighbour (-> ZoomOut) -> lift.
//! The command line (`heatcorr match`) and the service both call [`correspond`].

use crate::fmnet::infer;
use crate::fmnet::model_file::FmNetModel;
use crate::matching::{self, ZoomOutInit, ZoomOutParams};
use crate::shape::Shape;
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
}

/// Options of [`correspond`].
#[derive(Clone, Debug, Default)]
pub struct CorrespondOptions {
    pub refine: Refine,
    /// ZoomOut's k range; `None`: from 20 to the shapes' k in steps of 5.
    pub zoomout: Option<ZoomOutParams>,
}

/// Wall-clock milliseconds per phase.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CorrespondTimings {
    pub network: f64,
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
    Matching(#[from] crate::matching::MatchingError),
}

/// Map every uploaded vertex of `source` to an uploaded vertex of `target` with `model`.
///
/// Source vertices removed or merged by repair and simplification answer through their lift point's
/// nearest processing vertex; every processing vertex of the target is one of its uploaded vertices.
pub fn correspond(
    model: &FmNetModel,
    source: &Shape,
    target: &Shape,
    opts: &CorrespondOptions,
) -> Result<Correspondence, CorrespondError> {
    let t_total = Instant::now();
    let mut timings = CorrespondTimings::default();
    for (name, s) in [("source", source), ("target", target)] {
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
    }
    let t = Instant::now();
    let c_xy = infer::functional_map(model, source, target)?;
    timings.network = ms(t);

    let k = model.k;
    let phi_x = source.eigenvectors.as_ref();
    let phi_y = target.eigenvectors.as_ref();
    let t = Instant::now();
    let (mut map, residuals) =
        matching::point_map_from_fmap_with_residuals(phi_x, phi_y, c_xy.as_ref())?;
    timings.point_map = ms(t);

    let mut confidence_override = None;
    if opts.refine == Refine::Zoomout {
        let t = Instant::now();
        let k_end = source.k().min(target.k());
        let params = opts.zoomout.unwrap_or(ZoomOutParams {
            k_start: 20.min(k),
            k_end,
            step: 5,
        });
        let r = matching::zoomout(
            phi_x,
            phi_y,
            &source.mass,
            ZoomOutInit::Fmap(c_xy.as_ref()),
            &params,
        )?;
        // ZoomOut's map is the nearest-neighbour map of its final C: its confidence comes from the
        // residuals under that C, without a second nearest-neighbour search.
        confidence_override = Some(matching::map_confidence(
            phi_x,
            phi_y,
            r.c_xy.as_ref(),
            &r.map_xy,
        )?);
        map = r.map_xy;
        timings.refine = ms(t);
    }

    let t = Instant::now();
    let conf = match confidence_override {
        Some(c) => c,
        None => matching::confidence_from_residuals(&residuals)?,
    };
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
    timings.lift = ms(t);
    timings.total = ms(t_total);
    Ok(Correspondence {
        map: upload_map,
        confidence,
        source_vertices: source.upload_vertices,
        target_vertices: target.upload_vertices,
        processing_map: map,
        timings_ms: timings,
    })
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
