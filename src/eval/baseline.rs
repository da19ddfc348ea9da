//! A descriptor-only baseline, as in pyFM's examples: no network.
//!
//! 1. Initial map X -> Y: for each source vertex, the target vertex with the nearest SHOT descriptor
//!    (Euclidean, 352-d; exact, by the blocked matrix products of `matching::nearest_rows`).
//! 2. Its functional map at a small size k_start (`fmap_from_point_map`), then ZoomOut (Melzi et al.
//!    2019) up to k_end: `matching::zoomout` with a point-map start does exactly these two steps.
//!
//! It tells what the network adds over raw descriptors under the same refinement.

use crate::descriptors::diffusion::DescriptorDiffusion;
use crate::matching::{self, MatchingError, ZoomOutInit, ZoomOutParams};
use crate::shape::Shape;
use std::time::Instant;

/// SHOT length per vertex (the row length of `Shape::shot`).
const SHOT_DIM: usize = 352;

/// The baseline's answer, in the same terms as `correspond::Correspondence`.
#[derive(Clone, Debug)]
pub struct BaselineMap {
    /// For every uploaded source vertex, an uploaded target vertex.
    pub map: Vec<u32>,
    /// Per uploaded source vertex: the confidence of the final map under ZoomOut's last C
    /// (`matching::map_confidence`).
    pub confidence: Vec<f32>,
    /// The map on the processing meshes.
    pub processing_map: Vec<u32>,
    /// The initial descriptor nearest-neighbour map on the processing meshes.
    pub initial_map: Vec<u32>,
    pub nearest_neighbour_ms: f64,
    pub zoomout_ms: f64,
}

/// The map X -> Y on the processing meshes by nearest neighbour in SHOT space:
/// T(x) = argmin_y |SHOT_X(x) - SHOT_Y(y)| (`matching::descriptor_point_map`).
pub fn descriptor_nearest_neighbour(
    source: &Shape,
    target: &Shape,
) -> Result<Vec<u32>, MatchingError> {
    matching::descriptor_point_map(&source.shot, &target.shot, SHOT_DIM)
}

/// The descriptor nearest-neighbour map alone, lifted to the uploaded vertex orders (one target
/// vertex per uploaded source vertex) and on the processing meshes. With `diffusion`, both shapes'
/// SHOT is first heat-diffused and blended in their first `k` eigenpairs
/// (`descriptors::diffusion`): a probe of how much wider context tells points apart.
pub fn descriptor_nearest_neighbour_lifted(
    source: &Shape,
    target: &Shape,
    diffusion: Option<(DescriptorDiffusion, usize)>,
) -> Result<(Vec<u32>, Vec<u32>), MatchingError> {
    let processing_map = match diffusion {
        None => descriptor_nearest_neighbour(source, target)?,
        Some((d, k)) => {
            let diffused = |s: &Shape| -> Result<Vec<f32>, MatchingError> {
                s.diffused_shot(k, d)
                    .ok_or_else(|| MatchingError::DimensionMismatch {
                        what: format!(
                            "diffusion in {k} eigenpairs, the shape has {}",
                            s.eigenvalues.len()
                        ),
                    })
            };
            matching::descriptor_point_map(&diffused(source)?, &diffused(target)?, SHOT_DIM)?
        }
    };
    let map = source
        .upload_lift
        .iter()
        .map(|l| target.processing_to_upload[processing_map[l.nearest as usize] as usize])
        .collect();
    Ok((map, processing_map))
}

/// Descriptor nearest neighbour, then ZoomOut with `params` (k_start: the size of the first functional
/// map, built from the descriptor map), lifted to the uploaded vertex orders like `correspond`.
pub fn descriptor_zoomout(
    source: &Shape,
    target: &Shape,
    params: &ZoomOutParams,
) -> Result<BaselineMap, MatchingError> {
    let t = Instant::now();
    let initial_map = descriptor_nearest_neighbour(source, target)?;
    let nearest_neighbour_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let phi_x = source.eigenvectors.as_ref();
    let phi_y = target.eigenvectors.as_ref();
    let r = matching::zoomout(
        phi_x,
        phi_y,
        &source.mass,
        ZoomOutInit::PointMap(&initial_map),
        params,
    )?;
    let conf = matching::map_confidence(phi_x, phi_y, r.c_xy.as_ref(), &r.map_xy)?;
    let zoomout_ms = t.elapsed().as_secs_f64() * 1e3;
    let lift = |i: usize| source.upload_lift[i].nearest as usize;
    let map = (0..source.upload_lift.len())
        .map(|i| target.processing_to_upload[r.map_xy[lift(i)] as usize])
        .collect();
    let confidence = (0..source.upload_lift.len())
        .map(|i| conf[lift(i)] as f32)
        .collect();
    Ok(BaselineMap {
        map,
        confidence,
        processing_map: r.map_xy,
        initial_map,
        nearest_neighbour_ms,
        zoomout_ms,
    })
}
