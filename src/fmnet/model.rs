//! The FM-Net feature network: a Siamese stack of residual blocks over per-vertex SHOT descriptors.
//!
//! Litany et al. 2017 (FMNet), as used by Aygün, Lähner, Cremers 2020: each block is
//! `x -> Linear(w,w) -> act -> Linear(w,w) -> (+x) -> act` with act = ELU (the paper) or ReLU (the
//! reference code); the reference code inserts batch normalisation after each Linear and runs it on the
//! statistics of the current batch also at test time (per-shape feature standardisation), which is what
//! [`BatchStatNorm`] does. Weights are shared between X and Y (Siamese: one [`FmNet`] applied to both).
//! Initialisation: Glorot/Xavier uniform, drawn from a ChaCha RNG so that a seed fixes the network.

use burn::module::{Module, Param, ParamId};
use burn::nn::Linear;
use burn::tensor::{activation, Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// SHOT descriptor width (Tombari et al. 2010): 32 volumes x 11 cosine bins.
pub const SHOT_DIM: usize = 352;

/// Non-linearity of the residual blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// ELU with alpha = 1 (the paper).
    #[default]
    Elu,
    /// ReLU (the reference code).
    Relu,
}

/// Architecture of the feature network; stored with every model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FmNetConfig {
    /// Feature width (input and output); 352 for SHOT.
    pub width: usize,
    /// Number of residual blocks (the paper: 5-7).
    pub blocks: usize,
    pub activation: Activation,
    /// Batch normalisation after each Linear, always on the current shape's statistics.
    pub batch_norm: bool,
    /// Seed of the Glorot initialisation.
    pub init_seed: u64,
}

impl Default for FmNetConfig {
    fn default() -> Self {
        Self {
            width: SHOT_DIM,
            blocks: 7,
            activation: Activation::Elu,
            batch_norm: false,
            init_seed: 0,
        }
    }
}

/// Errors of the network configuration.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ModelError {
    #[error("invalid network configuration: {0}")]
    InvalidConfig(String),
    #[error("input has {got} features per vertex, the network expects {expected}")]
    InputWidth { got: usize, expected: usize },
}

impl FmNetConfig {
    pub fn validate(&self) -> Result<(), ModelError> {
        if self.width == 0 {
            return Err(ModelError::InvalidConfig("width must be positive".into()));
        }
        if self.blocks == 0 || self.blocks > 64 {
            return Err(ModelError::InvalidConfig(format!(
                "blocks must be in 1..=64, got {}",
                self.blocks
            )));
        }
        Ok(())
    }
}

/// Batch normalisation that always uses the statistics of its input (one shape's vertices):
/// `y = gamma * (x - mean_rows(x)) / sqrt(var_rows(x) + eps) + beta`. There are no running statistics,
/// so training and inference compute the same function (the reference FMNet code's behaviour).
#[derive(Module, Debug)]
pub struct BatchStatNorm {
    pub gamma: Param<Tensor<1>>,
    pub beta: Param<Tensor<1>>,
}

const BN_EPS: f64 = 1e-5;

impl BatchStatNorm {
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let (var, mean) = x.clone().var_mean_bias(0);
        let xn = (x - mean).div(var.add_scalar(BN_EPS).sqrt());
        xn * self.gamma.val().unsqueeze_dim(0) + self.beta.val().unsqueeze_dim(0)
    }
}

/// One residual block: `x -> Linear -> [BN] -> act -> Linear -> [BN] -> (+x) -> act`.
#[derive(Module, Debug)]
pub struct ResBlock {
    pub lin1: Linear,
    pub lin2: Linear,
    pub bn1: Option<BatchStatNorm>,
    pub bn2: Option<BatchStatNorm>,
}

/// The feature network: residual blocks of constant width. Applied to X and to Y with the same
/// weights (Siamese).
#[derive(Module, Debug)]
pub struct FmNet {
    pub blocks: Vec<ResBlock>,
}

/// ELU with alpha = 1 (Clevert et al. 2016): `x` for x > 0, `exp(x) - 1` otherwise, written as
/// `max(x, 0) + exp(min(x, 0)) - 1` with `max(x, 0) = (x + |x|) / 2` and `min(x, 0) = (x - |x|) / 2`:
/// bit for bit the values of burn's `elu` ((x - |x|)/2 is exactly x for x <= 0 and 0 for x > 0), from
/// element-wise ops whose backward passes need no masks (burn's `elu` goes through `mask_where` and
/// clamps through `mask_fill`, which took 17-24 % of a training step on the CPU; the step went from
/// 0.87 to 0.54 s, `heatcorr bench train-step`).
pub fn elu(x: Tensor<2>) -> Tensor<2> {
    let a = x.clone().abs();
    let pos = (x.clone() + a.clone()).mul_scalar(0.5);
    let neg = (x - a).mul_scalar(0.5);
    pos + neg.exp().sub_scalar(1.0)
}

fn act(x: Tensor<2>, a: Activation) -> Tensor<2> {
    match a {
        Activation::Elu => elu(x),
        Activation::Relu => activation::relu(x),
    }
}

impl ResBlock {
    fn forward(&self, x: Tensor<2>, a: Activation) -> Tensor<2> {
        let mut h = self.lin1.forward(x.clone());
        if let Some(bn) = &self.bn1 {
            h = bn.forward(h);
        }
        h = act(h, a);
        h = self.lin2.forward(h);
        if let Some(bn) = &self.bn2 {
            h = bn.forward(h);
        }
        act(h + x, a)
    }
}

/// Glorot/Xavier uniform initialisation (Glorot & Bengio 2010): `W ~ U(-a, a)`,
/// `a = sqrt(6 / (fan_in + fan_out))`, keeps activation variance roughly constant across layers.
fn glorot_uniform(rng: &mut ChaCha8Rng, fan_in: usize, fan_out: usize) -> Vec<f32> {
    let a = (6.0 / (fan_in + fan_out) as f64).sqrt();
    (0..fan_in * fan_out)
        .map(|_| rng.random_range(-a..a) as f32)
        .collect()
}

/// Deterministic parameter ids: optimiser state is keyed by `ParamId`, so a model rebuilt from a
/// checkpoint must carry the same ids as the one that was trained.
fn pid(counter: &mut u64) -> ParamId {
    *counter += 1;
    ParamId::from(0x464d_4e00_0000_0000u64 + *counter)
}

/// A trainable parameter with a given id.
fn param<const D: usize>(id: ParamId, t: Tensor<D>) -> Param<Tensor<D>> {
    Param::initialized(id, t).set_require_grad(true)
}

impl FmNet {
    /// A freshly initialised network (Glorot uniform weights, zero biases, BN gamma 1, beta 0).
    pub fn init(config: &FmNetConfig, device: &Device) -> Result<Self, ModelError> {
        config.validate()?;
        let w = config.width;
        let mut rng = ChaCha8Rng::seed_from_u64(config.init_seed);
        let mut weights = Vec::new();
        for _ in 0..config.blocks * 2 {
            weights.push(glorot_uniform(&mut rng, w, w));
        }
        Ok(Self::from_parts(config, &weights, None, device))
    }

    /// A network of the given shape with every weight 0 (biases 0, BN gamma 1, beta 0), to be
    /// overwritten by loaded weights: the same parameter ids as [`FmNet::init`], without drawing
    /// 1.7 M random numbers that the load replaces (about 20 ms of each model load).
    pub fn placeholder(config: &FmNetConfig, device: &Device) -> Result<Self, ModelError> {
        config.validate()?;
        let w = config.width;
        let weights = vec![vec![0.0f32; w * w]; config.blocks * 2];
        Ok(Self::from_parts(config, &weights, None, device))
    }

    /// Builds the network from flat parameter values (used by `init` and when loading).
    /// `weights[2b + j]` is the row-major `[w_in, w_out]` matrix of Linear j of block b;
    /// `rest` optionally holds, per block, `[bias1, bias2, gamma1, beta1, gamma2, beta2]` (BN entries
    /// ignored without batch norm).
    pub(crate) fn from_parts(
        config: &FmNetConfig,
        weights: &[Vec<f32>],
        rest: Option<&[[Vec<f32>; 6]]>,
        device: &Device,
    ) -> Self {
        let w = config.width;
        let mut counter = 0u64;
        let vec1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [w]), device);
        let mut blocks = Vec::with_capacity(config.blocks);
        for b in 0..config.blocks {
            let get = |j: usize, default: f32| -> Vec<f32> {
                match rest {
                    Some(r) => r[b][j].clone(),
                    None => vec![default; w],
                }
            };
            let lin = |m: &Vec<f32>, bias: Vec<f32>, counter: &mut u64| Linear {
                weight: param(
                    pid(counter),
                    Tensor::<2>::from_data(TensorData::new(m.clone(), [w, w]), device),
                ),
                bias: Some(param(pid(counter), vec1(bias))),
            };
            let lin1 = lin(&weights[2 * b], get(0, 0.0), &mut counter);
            let lin2 = lin(&weights[2 * b + 1], get(1, 0.0), &mut counter);
            let bn = |g: Vec<f32>, be: Vec<f32>, counter: &mut u64| {
                config.batch_norm.then(|| BatchStatNorm {
                    gamma: param(pid(counter), vec1(g)),
                    beta: param(pid(counter), vec1(be)),
                })
            };
            let bn1 = bn(get(2, 1.0), get(3, 0.0), &mut counter);
            let bn2 = bn(get(4, 1.0), get(5, 0.0), &mut counter);
            blocks.push(ResBlock {
                lin1,
                lin2,
                bn1,
                bn2,
            });
        }
        FmNet { blocks }
    }

    /// Learned per-vertex features `F = net(S)` for descriptors `S` (rows: vertices).
    pub fn forward(&self, x: Tensor<2>, activation: Activation) -> Tensor<2> {
        let mut h = x;
        for b in &self.blocks {
            h = b.forward(h, activation);
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::optim::{AdamConfig, GradientsParams};

    /// The mask-free ELU gives burn's `elu` values bit for bit, and its gradient is 1 for x > 0 and
    /// exp(x) for x < 0.
    #[test]
    fn elu_matches_burn_and_its_derivative() {
        let vals: Vec<f32> = (-300..=300).map(|i| i as f32 * 0.037).collect();
        let n = vals.len();
        let dev = Device::flex();
        let x = Tensor::<2>::from_data(TensorData::new(vals.clone(), [1, n]), &dev);
        let ours = elu(x.clone()).into_data().try_to_vec::<f32>().unwrap();
        let theirs = activation::elu(x, 1.0)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(ours, theirs);
        let ad = Device::flex().autodiff();
        let x = Tensor::<2>::from_data(TensorData::new(vals.clone(), [1, n]), &ad).require_grad();
        let g = elu(x.clone()).sum().backward();
        let grad = x.grad(&g).unwrap().into_data().try_to_vec::<f32>().unwrap();
        for (v, d) in vals.iter().zip(&grad) {
            if *v != 0.0 {
                let want = if *v > 0.0 { 1.0 } else { v.exp() };
                assert!((d - want).abs() < 1e-6, "elu'({v}) = {d}, want {want}");
            }
        }
    }

    /// The smallest end-to-end burn check: Linear + backward + one Adam step on flex autodiff lowers
    /// a quadratic loss.
    #[test]
    fn linear_backward_adam_step_lowers_loss() {
        let device = Device::flex().autodiff();
        let cfg = FmNetConfig {
            width: 8,
            blocks: 1,
            ..Default::default()
        };
        let mut net = FmNet::init(&cfg, &device).unwrap();
        let x = Tensor::<2>::from_data(
            TensorData::new(
                (0..32)
                    .map(|i| (i as f32 * 0.37).sin())
                    .collect::<Vec<f32>>(),
                [4, 8],
            ),
            &device,
        );
        let mut optim = AdamConfig::new().init();
        let loss_of = |net: &FmNet| {
            net.forward(x.clone(), Activation::Elu)
                .powi_scalar(2)
                .mean()
        };
        let l0 = loss_of(&net).into_scalar::<f32>();
        for _ in 0..20 {
            let loss = loss_of(&net);
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(1e-2, net, grads);
        }
        let l1 = loss_of(&net).into_scalar::<f32>();
        assert!(l1 < 0.8 * l0, "Adam did not lower the loss: {l0} -> {l1}");
    }

    #[test]
    fn glorot_bounds_and_determinism() {
        let d = Device::flex();
        let cfg = FmNetConfig::default();
        let a = FmNet::init(&cfg, &d).unwrap();
        let b = FmNet::init(&cfg, &d).unwrap();
        let wa = a.blocks[3]
            .lin2
            .weight
            .val()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        let wb = b.blocks[3]
            .lin2
            .weight
            .val()
            .into_data()
            .try_into_vec_as::<f32>()
            .unwrap();
        assert_eq!(wa, wb);
        let bound = (6.0f32 / 704.0).sqrt();
        assert!(wa.iter().all(|v| v.abs() <= bound));
        let var = wa.iter().map(|v| v * v).sum::<f32>() / wa.len() as f32;
        // Uniform(-a, a) has variance a^2 / 3 = 2 / (fan_in + fan_out).
        assert!((var - 2.0 / 704.0).abs() < 0.02 * 2.0 / 704.0, "var {var}");
        assert!(FmNet::init(&FmNetConfig { blocks: 0, ..cfg }, &d).is_err());
    }
}
