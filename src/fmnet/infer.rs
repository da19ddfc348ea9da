//! Inference: learned features and the functional map C_XY at full resolution (no subset).

use super::columns::Batch;
use super::data::TrainingShape;
use super::fmap_layer::{functional_map_host, LaplacianReg};
use super::host_net::HostNet;
use super::model_file::FmNetModel;
use super::FmNetError;
use crate::shape::Shape;
use faer::{Mat, MatRef, Par};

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
    Ok(to_f64(&features_batch(model, shape, par)?))
}

/// [`features_par`] as the network computes them: f32, column-major ([`Batch`]), without the f64
/// copy (19 MB of fresh memory for a 6890-vertex shape) that only [`features_par`]'s callers need.
pub fn features_batch(model: &FmNetModel, shape: &Shape, par: Par) -> Result<Batch, FmNetError> {
    check(model, shape)?;
    let n = shape.mass.len();
    if n == 0 || !shape.shot.len().is_multiple_of(n) {
        return Err(FmNetError::InvalidShape(format!(
            "descriptor length {} for {n} vertices",
            shape.shot.len()
        )));
    }
    if shape.shot.iter().any(|d| !d.is_finite()) {
        return Err(FmNetError::InvalidShape("non-finite descriptor".into()));
    }
    let width = shape.shot.len() / n;
    match model.input_diffusion {
        None => descriptor_features(model, &shape.shot, n, width, par),
        Some(d) => {
            let input = shape.diffused_shot(model.k, d).ok_or_else(|| {
                FmNetError::InvalidShape(format!(
                    "the model's input diffusion needs k = {} eigenpairs",
                    model.k
                ))
            })?;
            descriptor_features(model, &input, n, width, par)
        }
    }
}

/// [`features`] for a [`TrainingShape`].
pub fn features_of(model: &FmNetModel, s: &TrainingShape) -> Result<Mat<f64>, FmNetError> {
    Ok(to_f64(&descriptor_features(
        model,
        &s.desc,
        s.n(),
        s.width,
        Par::rayon(0),
    )?))
}

/// The f64 copy of network features (exact: every f32 is an f64).
fn to_f64(f: &Batch) -> Mat<f64> {
    Mat::from_fn(f.n, f.w, |i, j| f.v[j * f.n + i] as f64)
}

/// The network on row-major descriptors (n x width).
fn descriptor_features(
    model: &FmNetModel,
    desc: &[f32],
    n: usize,
    width: usize,
    par: Par,
) -> Result<Batch, FmNetError> {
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
    host.forward_rows(desc, n, par, model.precision)
}

/// Rows of the features per step of [`spectral_coefficients`]: the step's f64 rows (512 x 352) and
/// scaled basis rows (512 x 120) stay in the L2 cache.
const COEFFICIENT_ROWS: usize = 512;

/// Spectral coefficients at full resolution, `A = Phi_k^T M F` (k x width, f64), of network features
/// `f` (n x width) in the first `k` columns of `evecs` (n x >= k) with lumped masses `mass`.
///
/// Summed over blocks of [`COEFFICIENT_ROWS`] rows, each block's features and mass-scaled basis rows
/// copied to f64 in cache-sized buffers: the same f64 products as one n-long product of full f64
/// copies, without those copies (27 MB of fresh memory for a 6890-vertex shape, whose page faults
/// cost as much as the product). Only the order of the sum over vertices differs (by blocks).
pub fn spectral_coefficients(
    evecs: MatRef<'_, f64>,
    mass: &[f64],
    k: usize,
    f: &Batch,
) -> Mat<f64> {
    let (n, w) = (f.n, f.w);
    debug_assert!(evecs.nrows() == n && mass.len() == n && evecs.ncols() >= k);
    let mut a = Mat::<f64>::zeros(k, w);
    let rows = COEFFICIENT_ROWS.min(n.max(1));
    let mut pm = Mat::<f64>::zeros(rows, k);
    let mut fb = Mat::<f64>::zeros(rows, w);
    for i0 in (0..n).step_by(rows) {
        let r = rows.min(n - i0);
        for c in 0..k {
            let phi = evecs.col(c).subrows(i0, r);
            let scaled = pm.col_as_slice_mut(c).iter_mut().zip(phi.iter());
            for ((p, &v), &m) in scaled.zip(&mass[i0..i0 + r]) {
                *p = v * m;
            }
        }
        for j in 0..w {
            let src = &f.v[j * n + i0..j * n + i0 + r];
            for (d, &v) in fb.col_as_slice_mut(j).iter_mut().zip(src) {
                *d = v as f64;
            }
        }
        faer::linalg::matmul::matmul(
            a.as_mut(),
            faer::Accum::Add,
            pm.as_ref().subrows(0, r).transpose(),
            fb.as_ref().subrows(0, r),
            1.0,
            Par::Seq,
        );
    }
    a
}

/// The functional map `C_XY` (k x k, maps X-coefficients to Y-coefficients) predicted by the model,
/// from all vertices of both shapes (no subset), solved in f64 exactly as in training.
pub fn functional_map(model: &FmNetModel, x: &Shape, y: &Shape) -> Result<Mat<f64>, FmNetError> {
    check(model, x)?;
    check(model, y)?;
    let tx = TrainingShape::for_model("x", x, model)?;
    let ty = TrainingShape::for_model("y", y, model)?;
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
    let coefficients = |s: &TrainingShape| -> Result<Mat<f64>, FmNetError> {
        let f = descriptor_features(model, &s.desc, s.n(), s.width, Par::rayon(0))?;
        Ok(spectral_coefficients(s.evecs.as_ref(), &s.mass, s.k(), &f))
    };
    let (a, b) = (coefficients(x)?, coefficients(y)?);
    let lam = model.fmap_lambda();
    let reg = (lam > 0.0).then_some(LaplacianReg {
        lambda: lam,
        evals_x: &x.evals,
        evals_y: &y.evals,
    });
    Ok(functional_map_host(a.as_ref(), b.as_ref(), reg)?.c)
}
