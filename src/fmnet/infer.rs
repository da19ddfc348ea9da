//! Inference: learned features and the functional map C_XY at full resolution (no subset).

use super::data::TrainingShape;
use super::fmap_layer::{functional_map_host, LaplacianReg};
use super::host_net::HostNet;
use super::model_file::FmNetModel;
use super::FmNetError;
use crate::shape::Shape;
use faer::{Mat, Par};

fn check(model: &FmNetModel, shape: &Shape) -> Result<(), FmNetError> {
    if let Some(p) = &model.preprocess {
        if !shape.params.network_compatible(p) {
            return Err(FmNetError::Config(
                "the shape was preprocessed with other parameters than the model was trained with"
                    .into(),
            ));
        }
    }
    Ok(())
}

/// Learned per-vertex features `F = net(SHOT)` (n x width) of a shape, by the network's host passes
/// (`host_net`) at the model's [`FmNetModel::precision`]. Needs only the descriptors: no eigenbasis
/// copy.
pub fn features(model: &FmNetModel, shape: &Shape) -> Result<Mat<f64>, FmNetError> {
    features_par(model, shape, Par::rayon(0))
}

/// [`features`] with the products' parallelism given (`Par::Seq`: one shape per core).
pub fn features_par(model: &FmNetModel, shape: &Shape, par: Par) -> Result<Mat<f64>, FmNetError> {
    check(model, shape)?;
    let n = shape.mass.len();
    if n == 0 || shape.shot.len() % n != 0 {
        return Err(FmNetError::InvalidShape(format!(
            "descriptor length {} for {n} vertices",
            shape.shot.len()
        )));
    }
    if shape.shot.iter().any(|d| !d.is_finite()) {
        return Err(FmNetError::InvalidShape("non-finite descriptor".into()));
    }
    descriptor_features(model, &shape.shot, n, shape.shot.len() / n, par)
}

/// [`features`] for a [`TrainingShape`].
pub fn features_of(model: &FmNetModel, s: &TrainingShape) -> Result<Mat<f64>, FmNetError> {
    descriptor_features(model, &s.desc, s.n(), s.width, Par::rayon(0))
}

/// The network on row-major descriptors (n x width).
fn descriptor_features(
    model: &FmNetModel,
    desc: &[f32],
    n: usize,
    width: usize,
    par: Par,
) -> Result<Mat<f64>, FmNetError> {
    let w = model.config.width;
    if width != w {
        return Err(super::ModelError::InputWidth {
            got: width,
            expected: w,
        }
        .into());
    }
    // the network's passes on faer (host_net), a copy of the model's weights, at the model's
    // inference precision
    let host = HostNet::from_net(&model.net, &model.config);
    let f = host.forward_rows(desc, n, par, model.precision)?;
    Ok(Mat::from_fn(n, w, |i, j| f.v[j * n + i] as f64))
}

/// Spectral coefficients at full resolution: `A = Phi^T M F` (k x width), in f64.
fn coefficients(s: &TrainingShape, f: &Mat<f64>) -> Mat<f64> {
    let k = s.k();
    let mut phit_m = Mat::zeros(k, s.n());
    for i in 0..s.n() {
        for c in 0..k {
            phit_m[(c, i)] = s.evecs[(i, c)] * s.mass[i];
        }
    }
    phit_m * f
}

/// The functional map `C_XY` (k x k, maps X-coefficients to Y-coefficients) predicted by the model,
/// from all vertices of both shapes (no subset), solved in f64 exactly as in training.
pub fn functional_map(model: &FmNetModel, x: &Shape, y: &Shape) -> Result<Mat<f64>, FmNetError> {
    check(model, x)?;
    check(model, y)?;
    let tx = TrainingShape::from_shape("x", x, model.k)?;
    let ty = TrainingShape::from_shape("y", y, model.k)?;
    functional_map_of(model, &tx, &ty)
}

/// [`functional_map`] for [`TrainingShape`]s.
pub fn functional_map_of(
    model: &FmNetModel,
    x: &TrainingShape,
    y: &TrainingShape,
) -> Result<Mat<f64>, FmNetError> {
    if x.k() < model.k || y.k() < model.k {
        return Err(FmNetError::InvalidShape(format!(
            "the model needs k = {} eigenpairs",
            model.k
        )));
    }
    let a = coefficients(x, &features_of(model, x)?);
    let b = coefficients(y, &features_of(model, y)?);
    let lam = model.fmap_lambda();
    let reg = (lam > 0.0).then_some(LaplacianReg {
        lambda: lam,
        evals_x: &x.evals,
        evals_y: &y.evals,
    });
    Ok(functional_map_host(a.as_ref(), b.as_ref(), reg)?.c)
}
