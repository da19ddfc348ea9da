//! The trainer: random pairs of training shapes, an independent random vertex subset of each per step,
//! Adam, the heat-decay schedule, a validation loss, checkpoints and resume (Aygün et al. 2020, sec. 4).

use super::backend::ComputeDevice;
use super::columns::Batch;
use super::data::{twin_distances, ConnectivityTwin, SpectralSlice, TrainingShape};
use super::fmap_layer::{
    functional_map, functional_map_oriented_diff, spectral_coefficients, LaplacianReg,
};
use super::host_net::HostNet;
use super::loss::{
    bijectivity_penalty, geodesic_matrix_loss, heat_kernel_loss, heat_kernel_loss_host,
    heat_kernel_restricted, heat_weights, laplacian_commutativity_penalty, orientation_penalty,
    orthogonality_penalty, supervised_soft_error_loss, supervised_soft_error_loss_host,
    LossWeights, ORIENTATION_DESCRIPTORS,
};
use super::model::{FmNet, FmNetConfig};
use super::model_file::{net_from_safetensors, net_to_safetensors, FmNetModel};
use super::schedule::k_eff;
use super::soft_map::{soft_correspondence, SoftMapHost};
use super::tensor::{mat_to_tensor, tensor_to_mat, tensor_values};
use super::FmNetError;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use faer::Mat;
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

pub use super::train_config::{BaseModel, TrainConfig, TrainLoss};

/// Progress of a run, reported after every step.
#[derive(Clone, Debug, Serialize)]
pub struct Progress {
    /// Iterations completed.
    pub iteration: usize,
    pub iterations: usize,
    pub loss: f64,
    pub t: f64,
    pub iters_per_second: f64,
    pub eta_seconds: f64,
    /// Set on the steps where a validation ran.
    pub validation_loss: Option<f64>,
    /// Steps skipped so far because their pair's least-squares system was degenerate.
    pub skipped_steps: usize,
    /// The step's twin-term value (its share of `loss`), when the run has the term and the
    /// step's twin pair was not degenerate.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub twin_loss: Option<f64>,
}

/// Where checkpoints go and whether to resume from one.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Checkpoint file (written atomically every `checkpoint_every` iterations and on cancel).
    pub checkpoint: Option<PathBuf>,
    /// Resume from this checkpoint file.
    pub resume: Option<PathBuf>,
    /// Start from these weights (safetensors of a model with the run's network configuration)
    /// instead of the seeded initialisation: fine-tuning, e.g. `match --optimize`.
    pub base_weights: Option<Vec<u8>>,
    /// Where the network trains (CPU by default; a GPU needs the `wgpu` or `cuda` feature).
    pub device: ComputeDevice,
}

/// Result of a run.
pub struct TrainOutcome {
    pub model: FmNetModel,
    /// Training loss of every iteration since iteration 0 (resumed runs include the earlier part).
    pub losses: Vec<f64>,
    /// `(iteration, validation loss)`.
    pub validation: Vec<(usize, f64)>,
    /// Iterations completed.
    pub iteration: usize,
    pub cancelled: bool,
}

/// The terms of one pair's objective (host values).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct LossParts {
    pub total: f64,
    pub heat: f64,
    pub bijectivity: f64,
    pub orthogonality: f64,
    pub laplacian: f64,
    #[serde(default)]
    pub orientation: f64,
}

/// Learned features of both shapes with shared weights (Siamese). Without batch normalisation the two
/// descriptor sets go through the network as one batch (same result, one pass); with it, separately,
/// since its statistics are per shape.
pub fn siamese_features(
    net: &FmNet,
    cfg: &FmNetConfig,
    dx: Tensor<2>,
    dy: Tensor<2>,
) -> (Tensor<2>, Tensor<2>) {
    if cfg.batch_norm {
        (
            net.forward(dx, cfg.activation),
            net.forward(dy, cfg.activation),
        )
    } else {
        let mx = dx.dims()[0];
        let my = dy.dims()[0];
        let f = net.forward(Tensor::cat(vec![dx, dy], 0), cfg.activation);
        (f.clone().narrow(0, 0, mx), f.narrow(0, mx, my))
    }
}

/// What supervises one pair: heat kernels at a diffusion time, or geodesic distance matrices of the
/// two subsets.
#[allow(
    clippy::large_enum_variant,
    reason = "one value a step, moved into the objective: boxing the tensors would buy nothing"
)]
pub enum DataTerm {
    /// Heat-kernel loss `||H_X - Q^T H_Y Q||^2 / n_X^2` at diffusion time t (unit-area shapes).
    Heat { t: f64 },
    /// Geodesic-matrix loss `||D_X - Q^T D_Y Q||^2 / n_X^2` (m_X x m_X and m_Y x m_Y).
    Geodesic { d_x: Tensor<2>, d_y: Tensor<2> },
    /// Supervised soft error: entry (y, x) of `d_y_to_gt` (m_Y x m_X) is `d_Y(y, gt(x))`.
    Supervised { d_y_to_gt: Tensor<2> },
}

/// The training objective of one pair (X, Y) at diffusion time t: the heat-kernel loss
/// `||H_X - Q^T H_Y Q||^2 / n_X^2` plus the weighted SURFMNet penalties. Differentiable in the network
/// weights and in the descriptors of both slices.
pub fn pair_objective(
    net: &FmNet,
    cfg: &FmNetConfig,
    x: &SpectralSlice,
    y: &SpectralSlice,
    t: f64,
    w: &LossWeights,
) -> Result<(Tensor<1>, LossParts), FmNetError> {
    pair_objective_with(net, cfg, x, y, DataTerm::Heat { t }, w)
}

/// [`pair_objective`] with any [`DataTerm`]; `LossParts::heat` holds the data term's value.
pub fn pair_objective_with(
    net: &FmNet,
    cfg: &FmNetConfig,
    x: &SpectralSlice,
    y: &SpectralSlice,
    term: DataTerm,
    w: &LossWeights,
) -> Result<(Tensor<1>, LossParts), FmNetError> {
    let (fx, fy) = siamese_features(net, cfg, x.desc.clone(), y.desc.clone());
    objective_of_features(fx, fy, x, y, term, w)
}

/// The objective of [`pair_objective_with`] from the learned features `fx` (m_X x width) and `fy`
/// (m_Y x width) of the two slices: everything after the network.
pub fn objective_of_features(
    fx: Tensor<2>,
    fy: Tensor<2>,
    x: &SpectralSlice,
    y: &SpectralSlice,
    term: DataTerm,
    w: &LossWeights,
) -> Result<(Tensor<1>, LossParts), FmNetError> {
    let a = spectral_coefficients(x.phi_t_mass.clone(), fx);
    let b = spectral_coefficients(y.phi_t_mass.clone(), fy);
    if w.fmap_orientation > 0.0 {
        return oriented_objective(a, b, x, y, term, w);
    }
    let reg_xy = (w.fmap_lambda > 0.0).then_some(LaplacianReg {
        lambda: w.fmap_lambda,
        evals_x: &x.evals,
        evals_y: &y.evals,
    });
    let c_xy = functional_map(a.clone(), b.clone(), reg_xy)?;
    let c_yx = if w.bijectivity > 0.0 {
        let reg_yx = (w.fmap_lambda > 0.0).then_some(LaplacianReg {
            lambda: w.fmap_lambda,
            evals_x: &y.evals,
            evals_y: &x.evals,
        });
        Some(functional_map(b, a, reg_yx)?)
    } else {
        None
    };
    objective_of_maps(c_xy, c_yx, x, y, term, w)
}

/// [`objective_of_features`] with the orientation-aware term in the solve
/// ([`functional_map_oriented_diff`]): when the features are tracked, the rest of the objective is
/// differentiated with C as a leaf and the result pulled back through the solve's adjoint.
fn oriented_objective(
    a: Tensor<2>,
    b: Tensor<2>,
    x: &SpectralSlice,
    y: &SpectralSlice,
    term: DataTerm,
    w: &LossWeights,
) -> Result<(Tensor<1>, LossParts), FmNetError> {
    if w.bijectivity > 0.0 || w.fmap_lambda > 0.0 {
        return Err(FmNetError::Config(
            "the orientation-aware solve does not combine with the bijectivity term or the Laplacian regulariser"
                .into(),
        ));
    }
    let (Some(ox), Some(oy)) = (&x.orientation_ops_host, &y.orientation_ops_host) else {
        return Err(FmNetError::Config(
            "the orientation-aware solve needs orientation operators on both shapes".into(),
        ));
    };
    let fmap = functional_map_oriented_diff(&a, &b, ox, oy, w.fmap_orientation)?;
    let device = a.device();
    if !a.is_require_grad() && !b.is_require_grad() && !a.is_tracked() && !b.is_tracked() {
        return objective_of_maps(fmap.c(&device), None, x, y, term, w);
    }
    let c_leaf = fmap.c(&device).require_grad();
    let (rest, parts) = objective_of_maps(c_leaf.clone(), None, x, y, term, w)?;
    if !parts.total.is_finite() {
        return Ok((rest, parts));
    }
    let g = rest.backward();
    let grad_c = c_leaf
        .grad(&g)
        .map(|t| tensor_to_mat(&t))
        .unwrap_or_else(|| Mat::zeros(fmap.c_host().nrows(), fmap.c_host().ncols()));
    let pulled = fmap.pullback(a, b, &grad_c)?;
    let value = Tensor::<1>::from_data(TensorData::new(vec![parts.total as f32], [1]), &device);
    Ok((pulled + value, parts))
}

/// Whether a tensor lives on burn's CPU backend (where the heat-kernel and soft-error terms run on
/// the host).
fn on_cpu(t: &Tensor<2>) -> bool {
    t.device().inner() == Device::flex()
}

/// A data term of the soft map computed on the host ([`SoftMapHost`]; `term(Q, with_grad)` gives
/// the value and dL/dQ): a scalar tensor with the term's value whose gradient in `c_xy` is dL/dC
/// (the value plus `<C - C.detach(), dL/dC>`, which is zero). The same terms as the tensor forms
/// up to f32 rounding (tests `host_heat_term_matches_the_definitions_and_finite_differences`,
/// `host_supervised_term_matches_the_definitions_and_finite_differences`).
fn soft_map_term_on_host(
    c_xy: &Tensor<2>,
    x: &SpectralSlice,
    y: &SpectralSlice,
    term: impl FnOnce(faer::MatRef<'_, f32>, bool) -> (f64, Option<Vec<f32>>),
) -> Tensor<1> {
    let c = tensor_to_mat(c_xy);
    let tracked = c_xy.is_require_grad() || c_xy.is_tracked();
    let phi_y = y.phi_host.as_ref();
    let soft = SoftMapHost::new(phi_y, c.as_ref(), x.phi_host.as_ref());
    let (value, dq) = term(soft.q(), tracked);
    let device = c_xy.device();
    let value = Tensor::<1>::from_data(TensorData::new(vec![value as f32], [1]), &device);
    match dq {
        Some(dq) => {
            let grad = mat_to_tensor(soft.pullback(dq, phi_y).as_ref(), &device);
            value + ((c_xy.clone() - c_xy.clone().detach()) * grad).sum()
        }
        None => value,
    }
}

/// Everything after the solve: the soft map, the data term and the penalties on `c_xy` (and on
/// `c_yx` when the bijectivity term is on).
fn objective_of_maps(
    c_xy: Tensor<2>,
    c_yx: Option<Tensor<2>>,
    x: &SpectralSlice,
    y: &SpectralSlice,
    term: DataTerm,
    w: &LossWeights,
) -> Result<(Tensor<1>, LossParts), FmNetError> {
    let soft = || soft_correspondence(y.phi.clone(), c_xy.clone(), x.phi.clone());
    let heat = match term {
        DataTerm::Heat { t } if on_cpu(&c_xy) => {
            soft_map_term_on_host(&c_xy, x, y, |q, with_grad| {
                let (px, py) = (x.phi_host.as_ref(), y.phi_host.as_ref());
                heat_kernel_loss_host(q, (px, &x.evals), (py, &y.evals), t, with_grad)
            })
        }
        DataTerm::Heat { t } => {
            let h_x = heat_kernel_restricted(x.phi.clone(), &x.evals, t);
            heat_kernel_loss(soft(), h_x, heat_weights(y.phi.clone(), &y.evals, t))
        }
        DataTerm::Geodesic { d_x, d_y } => geodesic_matrix_loss(soft(), d_x, d_y),
        DataTerm::Supervised { d_y_to_gt } if on_cpu(&c_xy) => {
            // m_Y x m_X row-major in the tensor; the host term reads it column-major
            let (m_y, m_x) = (d_y_to_gt.dims()[0], d_y_to_gt.dims()[1]);
            let rows = tensor_values(&d_y_to_gt);
            let cols: Vec<f32> = (0..m_x * m_y)
                .map(|i| rows[(i % m_y) * m_x + i / m_y])
                .collect();
            soft_map_term_on_host(&c_xy, x, y, |q, with_grad| {
                supervised_soft_error_loss_host(q, &cols, with_grad)
            })
        }
        DataTerm::Supervised { d_y_to_gt } => supervised_soft_error_loss(soft(), d_y_to_gt),
    };
    let mut parts = LossParts::default();
    let scalar = |v: &Tensor<1>| tensor_values(v).first().copied().unwrap_or(f32::NAN) as f64;
    parts.heat = scalar(&heat);
    let mut total = heat.mul_scalar(w.heat);
    if let Some(c_yx) = &c_yx {
        let bij = bijectivity_penalty(c_xy.clone(), c_yx.clone())
            + bijectivity_penalty(c_yx.clone(), c_xy.clone());
        parts.bijectivity = scalar(&bij);
        total = total + bij.mul_scalar(w.bijectivity);
    }
    if w.orthogonality > 0.0 {
        let mut o = orthogonality_penalty(c_xy.clone());
        if let Some(c_yx) = &c_yx {
            o = o + orthogonality_penalty(c_yx.clone());
        }
        parts.orthogonality = scalar(&o);
        total = total + o.mul_scalar(w.orthogonality);
    }
    if w.orientation > 0.0 {
        if x.orientation_ops.is_empty() || x.orientation_ops.len() != y.orientation_ops.len() {
            return Err(FmNetError::Config(
                "the orientation term needs orientation operators on both shapes".into(),
            ));
        }
        let mut o = orientation_penalty(c_xy.clone(), &x.orientation_ops, &y.orientation_ops);
        if let Some(c_yx) = &c_yx {
            o = o + orientation_penalty(c_yx.clone(), &y.orientation_ops, &x.orientation_ops);
        }
        parts.orientation = scalar(&o);
        total = total + o.mul_scalar(w.orientation);
    }
    if w.laplacian > 0.0 {
        let mut l = laplacian_commutativity_penalty(c_xy.clone(), &x.evals, &y.evals);
        if let Some(c_yx) = &c_yx {
            l = l + laplacian_commutativity_penalty(c_yx.clone(), &y.evals, &x.evals);
        }
        parts.laplacian = scalar(&l);
        total = total + l.mul_scalar(w.laplacian);
    }
    parts.total = scalar(&total);
    Ok((total, parts))
}

/// Two shapes' vertex subsets as slices and the data term that supervises their map: what one
/// training step, or its twin term, is computed on.
pub struct SlicePair {
    pub x: SpectralSlice,
    pub y: SpectralSlice,
    pub term: DataTerm,
}

/// One training step's gradients with the network's passes on the host ([`HostNet`], faer products):
/// the features of both slices by the host forward pass enter burn's autodiff graph as leaves, burn
/// differentiates everything after the network ([`objective_of_features`]; on the CPU its heat-kernel
/// and soft-error terms are host ops with their own backward pass, [`SoftMapHost`]), and the host
/// backward pass carries dL/dF_X and dL/dF_Y through the network (Siamese: the two shapes' parameter
/// gradients add).
/// The same gradients as `pair_objective_with(..).backward()` up to f32 rounding (test
/// `host_step_gradients_match_burn_autodiff`).
pub fn host_step_gradients(
    host: &HostNet,
    net: &FmNet,
    pair: SlicePair,
    w: &LossWeights,
    device: &Device,
) -> Result<(Option<GradientsParams>, Tensor<1>, LossParts), FmNetError> {
    let mut grads = host.zero_grads();
    let (loss, parts) = host_pair_gradients_into(host, pair, w, device, &mut grads)?;
    if !parts.total.is_finite() {
        return Ok((None, loss, parts));
    }
    Ok((Some(grads.to_params(net, &Device::flex())), loss, parts))
}

/// [`host_step_gradients`] for one pair, adding its parameter gradients to `grads` (nothing is
/// added when the objective is not finite): a step over several pairs sums them.
fn host_pair_gradients_into(
    host: &HostNet,
    SlicePair { x, y, term }: SlicePair,
    w: &LossWeights,
    device: &Device,
    grads: &mut super::host_net::HostGrads,
) -> Result<(Tensor<1>, LossParts), FmNetError> {
    let (x, y) = (&x, &y);
    let width = x.desc.dims()[1];
    let (mx, my) = (x.m(), y.m());
    let (fx_h, tape_x) = host.forward_taped(&Batch::from_rows(&x.desc_rows, mx, width))?;
    let (fy_h, tape_y) = host.forward_taped(&Batch::from_rows(&y.desc_rows, my, width))?;
    let leaf = |b: &Batch, m: usize| {
        Tensor::<2>::from_data(TensorData::new(b.to_rows(), [m, width]), device).require_grad()
    };
    let (fx, fy) = (leaf(&fx_h, mx), leaf(&fy_h, my));
    let (loss, parts) = objective_of_features(fx.clone(), fy.clone(), x, y, term, w)?;
    if !parts.total.is_finite() {
        return Ok((loss, parts));
    }
    let g = loss.clone().backward();
    let grad_of = |f: &Tensor<2>, m: usize| -> Result<Batch, FmNetError> {
        let gf = f
            .grad(&g)
            .ok_or_else(|| FmNetError::Config("the loss does not depend on the features".into()))?;
        Ok(Batch::from_rows(&tensor_values(&gf), m, width))
    };
    let (gx, gy) = (grad_of(&fx, mx)?, grad_of(&fy, my)?);
    host.backward_params(tape_x, &gx, grads)?;
    host.backward_params(tape_y, &gy, grads)?;
    Ok((loss, parts))
}

/// An independent random subset of `m` vertices (all of them, in random order, if m >= n).
fn draw_subset(rng: &mut ChaCha8Rng, n: usize, m: usize) -> Vec<usize> {
    sample(rng, n, m.min(n)).into_vec()
}

/// A random ordered pair of distinct shapes and an independent vertex subset of each. If both lists
/// came out identical (same vertex count, a tiny chance unless m >= n) Y's subset is redrawn, so that
/// shapes sharing a template never see the identity correspondence through the index lists; when
/// m >= n for both shapes the lists are full permutations in independent random orders.
fn draw_pair(
    rng: &mut ChaCha8Rng,
    shapes: &[TrainingShape],
    m: usize,
) -> (usize, usize, Vec<usize>, Vec<usize>) {
    let i = rng.random_range(0..shapes.len());
    let mut j = rng.random_range(0..shapes.len() - 1);
    if j >= i {
        j += 1;
    }
    let sx = draw_subset(rng, shapes[i].n(), m);
    let mut sy = draw_subset(rng, shapes[j].n(), m);
    for _ in 0..8 {
        if sy != sx {
            break;
        }
        sy = draw_subset(rng, shapes[j].n(), m);
    }
    (i, j, sx, sy)
}

/// A pair for the twin term: a shape among `twinned` (indices of shapes with a twin), which of the
/// two is X (either order, with equal odds), and an independent vertex subset of each.
fn draw_twin_pair(
    rng: &mut ChaCha8Rng,
    twinned: &[usize],
    shapes: &[TrainingShape],
    m: usize,
) -> (usize, bool, Vec<usize>, Vec<usize>) {
    let i = twinned[rng.random_range(0..twinned.len())];
    let shape_first = rng.random_bool(0.5);
    let (n_own, n_twin) = (
        shapes[i].n(),
        shapes[i].twin.as_ref().map_or(0, |t| t.shape.n()),
    );
    let (nx, ny) = if shape_first {
        (n_own, n_twin)
    } else {
        (n_twin, n_own)
    };
    let sx = draw_subset(rng, nx, m);
    let sy = draw_subset(rng, ny, m);
    (i, shape_first, sx, sy)
}

/// The twin term's pair for `draw_twin_pair`'s draw: the two slices and the soft-error term with
/// the scaled Euclidean distances between them.
fn twin_pair(
    shape: &TrainingShape,
    shape_first: bool,
    sx: &[usize],
    sy: &[usize],
    scale: f64,
    device: &Device,
) -> Result<SlicePair, FmNetError> {
    let missing = || FmNetError::Config(format!("{}: the twin term needs the mesh", shape.name));
    let twin = shape.twin.as_deref().ok_or_else(missing)?;
    let own = shape.positions().ok_or_else(missing)?;
    let (xs, ys, xp, yp) = if shape_first {
        (shape, &twin.shape, own, twin.positions.as_slice())
    } else {
        (&twin.shape, shape, twin.positions.as_slice(), own)
    };
    let x = SpectralSlice::subset(xs, sx, device)?;
    let y = SpectralSlice::subset(ys, sy, device)?;
    let d_y_to_gt = twin_distances(xp, sx, yp, sy, scale, device);
    let term = DataTerm::Supervised { d_y_to_gt };
    Ok(SlicePair { x, y, term })
}

/// A pair for the geodesic loss: subsets drawn from each shape's geodesic pool. Returns the shapes,
/// the vertex subsets and the pool-index subsets.
#[allow(
    clippy::type_complexity,
    reason = "the six index lists are named where the one caller destructures them"
)]
fn draw_pool_pair(
    rng: &mut ChaCha8Rng,
    shapes: &[TrainingShape],
    m: usize,
) -> Result<(usize, usize, Vec<usize>, Vec<usize>, Vec<usize>, Vec<usize>), FmNetError> {
    let i = rng.random_range(0..shapes.len());
    let mut j = rng.random_range(0..shapes.len() - 1);
    if j >= i {
        j += 1;
    }
    let pool = |s: &TrainingShape| {
        s.geodesics.clone().ok_or_else(|| {
            FmNetError::Config(format!(
                "{}: the geodesic loss needs a geodesic pool for every training shape",
                s.name
            ))
        })
    };
    let (px, py) = (pool(&shapes[i])?, pool(&shapes[j])?);
    let ix = draw_subset(rng, px.len(), m);
    let iy = draw_subset(rng, py.len(), m);
    let sx = ix.iter().map(|&a| px.vertices[a]).collect();
    let sy = iy.iter().map(|&a| py.vertices[a]).collect();
    Ok((i, j, sx, sy, ix, iy))
}

#[derive(Serialize, Deserialize)]
struct RngState {
    seed: Vec<u8>,
    stream: u64,
    word_pos: String,
}

impl RngState {
    fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed().to_vec(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }
    fn restore(&self) -> Result<ChaCha8Rng, FmNetError> {
        let seed: [u8; 32] = self
            .seed
            .clone()
            .try_into()
            .map_err(|_| FmNetError::Format("bad RNG seed in checkpoint".into()))?;
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| FmNetError::Format("bad RNG position in checkpoint".into()))?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

#[derive(Serialize, Deserialize)]
struct CheckpointHeader {
    format: String,
    iteration: usize,
    config: TrainConfig,
    rng: RngState,
    /// The twin term's pairs come from a stream of their own, so that a run with the term draws
    /// the same heat-kernel pairs as one without (older checkpoints: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    twin_rng: Option<RngState>,
    /// The losses as numbers for a reader (a skipped step's NaN as null); a resume reads
    /// `loss_bits` where present, since JSON numbers do not keep every f64 bit through serde_json.
    losses: Vec<Option<f64>>,
    validation: Vec<(usize, Option<f64>)>,
    /// The exact bits of `losses` and `validation` (older checkpoints: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    loss_bits: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    validation_bits: Option<Vec<(usize, u64)>>,
}

/// The seed of the twin term's pair stream, from the run's seed.
fn twin_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x5457_494e_5041_4952)
}

const CKPT_MAGIC: &[u8; 8] = b"HCFMCK01";

fn push_section(out: &mut Vec<u8>, bytes: &[u8]) {
    out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    out.extend_from_slice(bytes);
}

fn read_section<'a>(data: &'a [u8], pos: &mut usize) -> Result<&'a [u8], FmNetError> {
    let bad = || FmNetError::Format("truncated checkpoint".into());
    let len_bytes: [u8; 8] = data
        .get(*pos..*pos + 8)
        .ok_or_else(bad)?
        .try_into()
        .map_err(|_| bad())?;
    let len = u64::from_le_bytes(len_bytes) as usize;
    *pos += 8;
    let s = data
        .get(*pos..pos.checked_add(len).ok_or_else(bad)?)
        .ok_or_else(bad)?;
    *pos += len;
    Ok(s)
}

/// The fields of a run that a checkpoint must match to be resumed (everything but the length of the
/// run and the bookkeeping intervals).
fn resumable(a: &TrainConfig, b: &TrainConfig) -> bool {
    let strip = |c: &TrainConfig| TrainConfig {
        iterations: 0,
        validate_every: 0,
        checkpoint_every: 0,
        ..c.clone()
    };
    strip(a) == strip(b)
}

struct State {
    net: FmNet,
    optim: burn::optim::ModuleOptimizer,
    rng: ChaCha8Rng,
    twin_rng: ChaCha8Rng,
    iteration: usize,
    losses: Vec<f64>,
    validation: Vec<(usize, f64)>,
}

fn save_checkpoint(path: &Path, cfg: &TrainConfig, st: &State) -> Result<(), FmNetError> {
    let header = CheckpointHeader {
        format: "heatcorr-fmnet-checkpoint-1".into(),
        iteration: st.iteration,
        config: cfg.clone(),
        rng: RngState::of(&st.rng),
        twin_rng: Some(RngState::of(&st.twin_rng)),
        losses: st
            .losses
            .iter()
            .map(|l| l.is_finite().then_some(*l))
            .collect(),
        validation: st
            .validation
            .iter()
            .map(|(i, v)| (*i, v.is_finite().then_some(*v)))
            .collect(),
        loss_bits: Some(st.losses.iter().map(|l| l.to_bits()).collect()),
        validation_bits: Some(
            st.validation
                .iter()
                .map(|(i, v)| (*i, v.to_bits()))
                .collect(),
        ),
    };
    let json = serde_json::to_vec(&header).map_err(|e| FmNetError::Format(e.to_string()))?;
    let weights = net_to_safetensors(&st.net)?;
    let optim = st
        .optim
        .into_bytes()
        .map_err(|e| FmNetError::Format(format!("optimiser state: {e:?}")))?;
    let mut out = Vec::with_capacity(json.len() + weights.len() + optim.len() + 32);
    out.extend_from_slice(CKPT_MAGIC);
    push_section(&mut out, &json);
    push_section(&mut out, &weights);
    push_section(&mut out, &optim);
    Ok(crate::fsutil::write_atomic(path, &out)?)
}

fn load_checkpoint(path: &Path, cfg: &TrainConfig, device: &Device) -> Result<State, FmNetError> {
    let data = std::fs::read(path)?;
    if data.get(..8) != Some(CKPT_MAGIC.as_slice()) {
        return Err(FmNetError::Format(format!(
            "{} is not an FM-Net checkpoint",
            path.display()
        )));
    }
    let mut pos = 8;
    let header: CheckpointHeader = serde_json::from_slice(read_section(&data, &mut pos)?)
        .map_err(|e| FmNetError::Format(format!("checkpoint header: {e}")))?;
    if !resumable(&header.config, cfg) {
        return Err(FmNetError::Config(
            "the checkpoint was written by a run with another configuration".into(),
        ));
    }
    let net = net_from_safetensors(&cfg.model, read_section(&data, &mut pos)?, device)?;
    let optim_bytes = read_section(&data, &mut pos)?;
    let optim = AdamConfig::new()
        .init()
        .from_bytes(Bytes::from_bytes_vec(optim_bytes.to_vec()))
        .map_err(|e| FmNetError::Format(format!("optimiser state: {e:?}")))?;
    Ok(State {
        net,
        optim,
        rng: header.rng.restore()?,
        twin_rng: match &header.twin_rng {
            Some(r) => r.restore()?,
            None => twin_rng(cfg.seed),
        },
        iteration: header.iteration,
        losses: match header.loss_bits {
            Some(bits) => bits.into_iter().map(f64::from_bits).collect(),
            None => header
                .losses
                .into_iter()
                .map(|l| l.unwrap_or(f64::NAN))
                .collect(),
        },
        validation: match header.validation_bits {
            Some(bits) => bits
                .into_iter()
                .map(|(i, v)| (i, f64::from_bits(v)))
                .collect(),
            None => header
                .validation
                .into_iter()
                .map(|(i, v)| (i, v.unwrap_or(f64::NAN)))
                .collect(),
        },
    })
}

/// Validation pairs: drawn once from the seed among the held-out shapes, with fixed subsets.
fn validation_set(
    val: &[TrainingShape],
    cfg: &TrainConfig,
    device: &Device,
) -> Result<Vec<(SpectralSlice, SpectralSlice)>, FmNetError> {
    if val.len() < 2 || cfg.validation_pairs == 0 {
        return Ok(Vec::new());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5641_4c49_4441_5445);
    (0..cfg.validation_pairs)
        .map(|_| {
            let (i, j, sx, sy) = draw_pair(&mut rng, val, cfg.subset_size);
            Ok((
                SpectralSlice::subset(&val[i], &sx, device)?,
                SpectralSlice::subset(&val[j], &sy, device)?,
            ))
        })
        .collect()
}

/// The validation loss is always the heat-kernel loss at the schedule's first t, also for runs trained
/// with the geodesic loss: held-out shapes need no geodesics, and the arms of an experiment share one
/// yardstick (the test-set geodesic error is the figure that decides between them).
fn validation_loss(
    net: &FmNet,
    cfg: &TrainConfig,
    pairs: &[(SpectralSlice, SpectralSlice)],
    host_passes: bool,
) -> Result<Option<f64>, FmNetError> {
    if pairs.is_empty() {
        return Ok(None);
    }
    let t = cfg.schedule.first_t();
    let mut sum = 0.0;
    if host_passes {
        // No autodiff graph for validation: the host forward pass, the rest on the plain device.
        let host = HostNet::from_net(net, &cfg.model);
        let device = Device::flex();
        let features = |s: &SpectralSlice| -> Result<Tensor<2>, FmNetError> {
            let width = s.desc.dims()[1];
            let f = host.forward(&Batch::from_rows(&s.desc_rows, s.m(), width))?;
            Ok(Tensor::from_data(
                TensorData::new(f.to_rows(), [s.m(), width]),
                &device,
            ))
        };
        for (x, y) in pairs {
            let term = DataTerm::Heat { t };
            sum += objective_of_features(features(x)?, features(y)?, x, y, term, &cfg.weights)?
                .1
                .total;
        }
    } else {
        // the plain-device copy of the network (a GPU's)
        let net = burn::module::Module::valid(net);
        for (x, y) in pairs {
            sum += pair_objective(&net, &cfg.model, x, y, t, &cfg.weights)?
                .1
                .total;
        }
    }
    Ok(Some(sum / pairs.len() as f64))
}

/// `s` at the run's k, its mesh and geodesic pool kept (the orientation operators are made again
/// later, in the run's basis).
fn at_run_k(s: &TrainingShape, cfg: &TrainConfig) -> Result<TrainingShape, FmNetError> {
    if s.k() < cfg.k || s.width != cfg.model.width {
        return Err(FmNetError::InvalidShape(format!(
            "{}: k = {}, width {} (need k >= {}, width {})",
            s.name,
            s.k(),
            s.width,
            cfg.k,
            cfg.model.width
        )));
    }
    let mut t = TrainingShape::new(
        &s.name,
        (s.evecs.as_ref(), &s.evals),
        s.mass.clone(),
        (s.desc.clone(), s.width),
        cfg.k,
    )?;
    t.geodesics = s.geodesics.clone();
    t.mesh = s.mesh.clone();
    Ok(t)
}

/// `s` (and its twin) at the run's k; a training shape (`needs_pool`) of the geodesic or supervised
/// loss needs a geodesic pool at least as large as the subsets.
fn checked_shape(
    s: &TrainingShape,
    cfg: &TrainConfig,
    needs_pool: bool,
) -> Result<TrainingShape, FmNetError> {
    let mut t = at_run_k(s, cfg)?;
    if let Some(tw) = &s.twin {
        t.twin = Some(std::sync::Arc::new(ConnectivityTwin {
            shape: at_run_k(&tw.shape, cfg)?,
            positions: tw.positions.clone(),
        }));
    }
    if needs_pool && cfg.loss != TrainLoss::Heat {
        match &t.geodesics {
            Some(p) if p.len() >= cfg.subset_size.min(t.n()) => {}
            Some(p) => {
                return Err(FmNetError::Config(format!(
                    "{}: geodesic pool of {} vertices is smaller than the subset size {}",
                    s.name,
                    p.len(),
                    cfg.subset_size
                )))
            }
            None => {
                return Err(FmNetError::Config(format!(
                    "{}: the geodesic loss needs a geodesic pool for every training shape",
                    s.name
                )))
            }
        }
    }
    Ok(t)
}

/// The training and validation shapes as the run uses them (checked, at the run's k, with the
/// orientation operators when a term needs them), and which training shapes have twins.
#[allow(
    clippy::type_complexity,
    reason = "three values the one caller destructures at once"
)]
fn prepare_shapes(
    shapes: &[TrainingShape],
    val: &[TrainingShape],
    cfg: &TrainConfig,
) -> Result<(Vec<TrainingShape>, Vec<TrainingShape>, Vec<usize>), FmNetError> {
    // validation is always the heat-kernel loss: held-out shapes need no pools
    let shapes: Vec<TrainingShape> = shapes
        .iter()
        .map(|s| checked_shape(s, cfg, true))
        .collect::<Result<_, _>>()?;
    if cfg.loss == TrainLoss::Supervised {
        let lens: Vec<usize> = shapes
            .iter()
            .filter_map(|s| s.geodesics.as_ref().map(|p| p.len()))
            .collect();
        if lens.windows(2).any(|w| w[0] != w[1]) {
            return Err(FmNetError::Config(
                "the supervised loss needs pools of corresponding vertices, of one length on every shape"
                    .into(),
            ));
        }
    }
    let val: Vec<TrainingShape> = val
        .iter()
        .map(|s| checked_shape(s, cfg, false))
        .collect::<Result<_, _>>()?;
    // the orientation term's operators, once per shape, in the training basis (k = cfg.k)
    let with_ops = |v: Vec<TrainingShape>| -> Result<Vec<TrainingShape>, FmNetError> {
        use rayon::prelude::*;
        if cfg.weights.orientation > 0.0 || cfg.weights.fmap_orientation > 0.0 {
            v.into_par_iter()
                .map(|t| t.with_orientation_operators(ORIENTATION_DESCRIPTORS))
                .collect()
        } else {
            Ok(v)
        }
    };
    let (shapes, val) = (with_ops(shapes)?, with_ops(val)?);
    let twinned: Vec<usize> = (0..shapes.len())
        .filter(|&i| shapes[i].twin.is_some())
        .collect();
    if cfg.weights.twin > 0.0 {
        if twinned.is_empty() {
            return Err(FmNetError::Config(
                "the twin term needs training shapes with connectivity twins".into(),
            ));
        }
        if let Some(&i) = twinned.iter().find(|&&i| shapes[i].positions().is_none()) {
            return Err(FmNetError::Config(format!(
                "{}: the twin term needs the mesh",
                shapes[i].name
            )));
        }
    }
    Ok((shapes, val, twinned))
}

/// The run's starting state: a checkpoint's (`opts.resume`), or a new network (seeded, or the base
/// weights) with fresh Adam moments and the seeded streams.
fn initial_state(
    cfg: &TrainConfig,
    opts: &TrainOptions,
    device: &Device,
) -> Result<State, FmNetError> {
    Ok(match &opts.resume {
        Some(p) => load_checkpoint(p, cfg, device)?,
        None => State {
            net: match &opts.base_weights {
                Some(w) => net_from_safetensors(&cfg.model, w, device)?,
                None => FmNet::init(&cfg.model, device)?,
            },
            optim: AdamConfig::new().init(),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            twin_rng: twin_rng(cfg.seed),
            iteration: 0,
            losses: Vec::new(),
            validation: Vec::new(),
        },
    })
}

/// The step's two shapes, their vertex subsets as slices and the data term, drawn from the run's
/// stream.
fn draw_step(
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
    shapes: &[TrainingShape],
    device: &Device,
    t: f64,
) -> Result<(usize, usize, SlicePair), FmNetError> {
    Ok(match cfg.loss {
        TrainLoss::Heat => {
            let (i, j, sx, sy) = draw_pair(rng, shapes, cfg.subset_size);
            let x = SpectralSlice::subset(&shapes[i], &sx, device)?;
            let y = SpectralSlice::subset(&shapes[j], &sy, device)?;
            (
                i,
                j,
                SlicePair {
                    x,
                    y,
                    term: DataTerm::Heat { t },
                },
            )
        }
        TrainLoss::Geodesic => {
            let (i, j, sx, sy, ix, iy) = draw_pool_pair(rng, shapes, cfg.subset_size)?;
            let x = SpectralSlice::subset(&shapes[i], &sx, device)?;
            let y = SpectralSlice::subset(&shapes[j], &sy, device)?;
            let pool = |s: &TrainingShape| s.geodesics.clone().expect("checked above");
            let d_x = pool(&shapes[i]).submatrix(&ix, device);
            let d_y = pool(&shapes[j]).submatrix(&iy, device);
            (
                i,
                j,
                SlicePair {
                    x,
                    y,
                    term: DataTerm::Geodesic { d_x, d_y },
                },
            )
        }
        TrainLoss::Supervised => {
            let (i, j, sx, sy, ix, iy) = draw_pool_pair(rng, shapes, cfg.subset_size)?;
            let x = SpectralSlice::subset(&shapes[i], &sx, device)?;
            let y = SpectralSlice::subset(&shapes[j], &sy, device)?;
            // pool member a of X corresponds to pool member a of Y
            let pool_y = shapes[j].geodesics.clone().expect("checked above");
            let d_y_to_gt = pool_y.block(&iy, &ix, device);
            (
                i,
                j,
                SlicePair {
                    x,
                    y,
                    term: DataTerm::Supervised { d_y_to_gt },
                },
            )
        }
    })
}

/// What a step's gradients are computed with: the network as it stands, the run's configuration,
/// where the network's passes run (the host's faer products on the CPU, else burn's autodiff) and
/// the autodiff device.
struct StepContext<'a> {
    net: &'a FmNet,
    cfg: &'a TrainConfig,
    host_passes: bool,
    device: &'a Device,
}

/// One step's gradients (`None` when the objective is not finite), the pair's loss parts and the
/// twin pair's loss. A degenerate twin pair drops the twin part of the step only; a degenerate pair
/// is `Err(SingularFmap)`.
#[allow(
    clippy::type_complexity,
    reason = "the step's three results, destructured by its one caller"
)]
fn step_gradients(
    StepContext {
        net,
        cfg,
        host_passes,
        device,
    }: &StepContext,
    pair: SlicePair,
    twin: Option<SlicePair>,
    it: usize,
) -> Result<(Option<GradientsParams>, LossParts, Option<f64>), FmNetError> {
    let (net, cfg, device) = (*net, *cfg, *device);
    let mut twin_loss = None;
    // A degenerate twin pair drops the twin part of the step only.
    let mut twin_outcome = |r: Result<f64, FmNetError>| -> Result<bool, FmNetError> {
        match r {
            Ok(v) => {
                twin_loss = Some(v);
                Ok(v.is_finite())
            }
            Err(FmNetError::SingularFmap) => {
                tracing::warn!(iteration = it, "degenerate twin pair: twin term skipped");
                Ok(true)
            }
            Err(e) => Err(e),
        }
    };
    let step = if *host_passes {
        let host = HostNet::from_net(net, &cfg.model);
        let mut grads = host.zero_grads();
        match host_pair_gradients_into(&host, pair, &cfg.weights, device, &mut grads) {
            Ok((_, parts)) => {
                let mut finite = parts.total.is_finite();
                if let (true, Some(twin)) = (finite, twin) {
                    let r = host_pair_gradients_into(&host, twin, &cfg.weights, device, &mut grads);
                    finite = twin_outcome(r.map(|(_, p)| p.total))?;
                }
                let grads = finite.then(|| grads.to_params(net, &Device::flex()));
                Ok((grads, parts))
            }
            Err(e) => Err(e),
        }
    } else {
        let SlicePair { x, y, term } = pair;
        match pair_objective_with(net, &cfg.model, &x, &y, term, &cfg.weights) {
            Ok((mut loss, parts)) => {
                let mut finite = parts.total.is_finite();
                if let (
                    true,
                    Some(SlicePair {
                        x: tx,
                        y: ty,
                        term: tterm,
                    }),
                ) = (finite, twin)
                {
                    let r = pair_objective_with(net, &cfg.model, &tx, &ty, tterm, &cfg.weights);
                    let r = r.map(|(tl, p)| {
                        loss = loss.clone() + tl;
                        p.total
                    });
                    finite = twin_outcome(r)?;
                }
                let grads =
                    finite.then(|| GradientsParams::from_grads(loss.clone().backward(), net));
                Ok((grads, parts))
            }
            Err(e) => Err(e),
        }
    };
    let (grads, parts) = step?;
    Ok((grads, parts, twin_loss))
}

/// Trains FM-Net on `shapes` (at least two), validating on pairs of `val` (may be empty).
/// Deterministic for a seed: the initialisation, the pairs and the subsets come from ChaCha RNGs, and
/// a run resumed from a checkpoint continues the same trajectory (weights, Adam moments and the RNG
/// position are all restored). `on_progress` is called after every step; `cancel` is checked before
/// every step (a cancelled run writes a checkpoint when one is configured and returns what it has).
pub fn train(
    shapes: &[TrainingShape],
    val: &[TrainingShape],
    cfg: &TrainConfig,
    opts: &TrainOptions,
    mut on_progress: impl FnMut(&Progress),
    cancel: &AtomicBool,
) -> Result<TrainOutcome, FmNetError> {
    let mut run = Run::start(shapes, val, cfg, opts)?;
    let mut cancelled = false;
    while run.st.iteration < cfg.iterations {
        if cancel.load(Ordering::Relaxed) {
            cancelled = true;
            break;
        }
        let it = run.st.iteration;
        let t = cfg.schedule.t_at(it);
        run.announce_schedule(it, t);
        let twin_loss;
        (run, twin_loss) = run.step(it, t)?;
        run.st.iteration += 1;
        let validation_loss = run.validate_and_checkpoint()?;
        on_progress(&run.progress(t, validation_loss, twin_loss));
    }
    run.finish(cancelled)
}

/// A training run in progress: the prepared shapes and validation pairs, the state a checkpoint
/// saves, and the run's bookkeeping. `train` drives it one step at a time.
struct Run<'a> {
    cfg: &'a TrainConfig,
    opts: &'a TrainOptions,
    shapes: Vec<TrainingShape>,
    /// The shapes with a connectivity twin (indices into `shapes`).
    twinned: Vec<usize>,
    val_pairs: Vec<(SpectralSlice, SpectralSlice)>,
    /// The autodiff device the steps run on.
    device: Device,
    /// On the CPU the network's passes run on faer products (`host_net`, faster than burn flex's);
    /// on a GPU, burn's own forward and autodiff.
    host_passes: bool,
    st: State,
    start: Instant,
    start_iter: usize,
    skipped: usize,
}

impl<'a> Run<'a> {
    /// Checks the configuration, prepares the shapes at the run's k, starts from scratch, a base
    /// model or a checkpoint, and records the untrained network's validation loss (the reference
    /// for what training gained).
    fn start(
        shapes: &[TrainingShape],
        val: &[TrainingShape],
        cfg: &'a TrainConfig,
        opts: &'a TrainOptions,
    ) -> Result<Self, FmNetError> {
        cfg.validate()?;
        if shapes.len() < 2 {
            return Err(FmNetError::Config(
                "training needs at least two shapes".into(),
            ));
        }
        let (shapes, val, twinned) = prepare_shapes(shapes, val, cfg)?;
        let plain_device = opts.device.device()?;
        let device = plain_device.clone().autodiff();
        let host_passes = opts.device.is_cpu();
        let mut st = initial_state(cfg, opts, &device)?;
        let val_pairs = validation_set(&val, cfg, &plain_device)?;
        if st.iteration == 0 && st.validation.is_empty() {
            if let Some(v) = validation_loss(&st.net, cfg, &val_pairs, host_passes)? {
                st.validation.push((0, v));
            }
        }
        let start_iter = st.iteration;
        Ok(Run {
            cfg,
            opts,
            shapes,
            twinned,
            val_pairs,
            device,
            host_passes,
            st,
            start: Instant::now(),
            start_iter,
            skipped: 0,
        })
    }

    /// Logs the t in force where the schedule switches (and where the run starts or resumes).
    fn announce_schedule(&self, it: usize, t: f64) {
        if !(self.cfg.schedule.is_switch(it) || it == self.start_iter) {
            return;
        }
        let ks: Vec<usize> = self.shapes.iter().map(|s| k_eff(&s.evals, t)).collect();
        tracing::info!(
            iteration = it,
            t,
            k_eff_min = ks.iter().min().copied().unwrap_or(0),
            k_eff_max = ks.iter().max().copied().unwrap_or(0),
            k = self.cfg.k,
            "heat schedule: t in force (k_eff = #eigenvalues with lambda t < 1)"
        );
    }

    /// The twin term's pair, from its own stream (drawn every step, used or not).
    fn draw_twin(&mut self) -> Result<Option<SlicePair>, FmNetError> {
        if self.cfg.weights.twin <= 0.0 {
            return Ok(None);
        }
        let (ti, shape_first, tx, ty) = draw_twin_pair(
            &mut self.st.twin_rng,
            &self.twinned,
            &self.shapes,
            self.cfg.subset_size,
        );
        let pair = twin_pair(
            &self.shapes[ti],
            shape_first,
            &tx,
            &ty,
            self.cfg.weights.twin,
            &self.device,
        )?;
        Ok(Some(pair))
    }

    /// One optimiser step at iteration `it` and diffusion time `t`; its loss is appended to the
    /// run's losses (NaN for a skipped step). Returns the run and the twin term's loss (the run is
    /// moved through, so that the optimiser updates the network it owns in place).
    fn step(mut self, it: usize, t: f64) -> Result<(Self, Option<f64>), FmNetError> {
        let (i, j, pair) = draw_step(self.cfg, &mut self.st.rng, &self.shapes, &self.device, t)?;
        let twin = self.draw_twin()?;
        let context = StepContext {
            net: &self.st.net,
            cfg: self.cfg,
            host_passes: self.host_passes,
            device: &self.device,
        };
        match step_gradients(&context, pair, twin, it) {
            Ok((grads, parts, twin_loss)) => {
                let total = parts.total + twin_loss.unwrap_or(0.0);
                let Some(grads) = grads.filter(|_| total.is_finite()) else {
                    return Err(FmNetError::Config(format!(
                        "training diverged: loss {total} at iteration {it}"
                    )));
                };
                self.st.net = self.st.optim.step(self.cfg.lr, self.st.net, grads);
                self.st.losses.push(total);
                Ok((self, twin_loss))
            }
            // A pair whose subsets give a degenerate least-squares system carries no gradient
            // information: skip the update (deterministically) instead of ending the run.
            Err(FmNetError::SingularFmap) => {
                self.skipped += 1;
                tracing::warn!(iteration = it, shapes = ?(i, j), "degenerate functional-map system: step skipped");
                self.st.losses.push(f64::NAN);
                Ok((self, None))
            }
            Err(e) => Err(e),
        }
    }

    /// After a step: the validation loss where it is due (every `validate_every` steps and at the
    /// end), and a checkpoint where one is due.
    fn validate_and_checkpoint(&mut self) -> Result<Option<f64>, FmNetError> {
        let (cfg, done) = (self.cfg, self.st.iteration);
        let due =
            (cfg.validate_every > 0 && done % cfg.validate_every == 0) || done == cfg.iterations;
        let mut v = None;
        if due {
            v = validation_loss(&self.st.net, cfg, &self.val_pairs, self.host_passes)?;
            if let Some(v) = v {
                self.st.validation.push((done, v));
            }
        }
        if let Some(p) = &self.opts.checkpoint {
            if cfg.checkpoint_every > 0 && done % cfg.checkpoint_every == 0 {
                save_checkpoint(p, cfg, &self.st)?;
            }
        }
        Ok(v)
    }

    /// What `on_progress` is told after a step.
    fn progress(&self, t: f64, validation_loss: Option<f64>, twin_loss: Option<f64>) -> Progress {
        let (done, iterations) = (self.st.iteration, self.cfg.iterations);
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let ips = (done - self.start_iter) as f64 / secs;
        Progress {
            iteration: done,
            iterations,
            loss: *self.st.losses.last().unwrap_or(&f64::NAN),
            t,
            iters_per_second: ips,
            eta_seconds: (iterations - done) as f64 / ips.max(1e-12),
            validation_loss,
            skipped_steps: self.skipped,
            twin_loss,
        }
    }

    /// The trained model and the run's record; a cancelled run first writes its checkpoint.
    fn finish(self, cancelled: bool) -> Result<TrainOutcome, FmNetError> {
        let cfg = self.cfg;
        if cancelled {
            if let Some(p) = &self.opts.checkpoint {
                save_checkpoint(p, cfg, &self.st)?;
            }
        }
        let st = self.st;
        Ok(TrainOutcome {
            model: FmNetModel {
                config: cfg.model.clone(),
                k: cfg.k,
                preprocess: None,
                net: st.net,
                train: Some(cfg.clone()),
                precision: Default::default(),
                input_diffusion: cfg.input_diffusion,
                weights_sha256: None,
            },
            losses: st.losses,
            validation: st.validation,
            iteration: st.iteration,
            cancelled,
        })
    }
}
