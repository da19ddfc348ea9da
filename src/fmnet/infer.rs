//! Inference: learned features and the functional map C_XY at full resolution (no subset).

use super::data::{tensor_values, TrainingShape};
use super::fmap_layer::{functional_map_host, LaplacianReg};
use super::model_file::FmNetModel;
use super::FmNetError;
use crate::shape::Shape;
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use faer::Mat;

fn check(model: &FmNetModel, shape: &Shape) -> Result<(), FmNetError> {
    if let Some(p) = &model.preprocess {
        if p != &shape.params {
            return Err(FmNetError::Config(
                "the shape was preprocessed with other parameters than the model was trained with"
                    .into(),
            ));
        }
    }
    Ok(())
}

/// Learned per-vertex features `F = net(SHOT)` (n x width) of a shape, with the plain (no autodiff)
/// flex backend.
pub fn features(model: &FmNetModel, shape: &Shape) -> Result<Mat<f64>, FmNetError> {
    check(model, shape)?;
    let ts = TrainingShape::from_shape("shape", shape, model.k)?;
    features_of(model, &ts)
}

/// [`features`] for a [`TrainingShape`].
pub fn features_of(model: &FmNetModel, s: &TrainingShape) -> Result<Mat<f64>, FmNetError> {
    let w = model.config.width;
    if s.width != w {
        return Err(super::ModelError::InputWidth {
            got: s.width,
            expected: w,
        }
        .into());
    }
    let net = model.net.valid();
    let device = Device::flex();
    let net = net.to_device(&device);
    let x = Tensor::<2>::from_data(TensorData::new(s.desc.clone(), [s.n(), w]), &device);
    let f = tensor_values(&net.forward(x, model.config.activation));
    Ok(Mat::from_fn(s.n(), w, |i, j| f[i * w + j] as f64))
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
