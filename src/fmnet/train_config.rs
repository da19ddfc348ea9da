//! What decides a training run's result ([`TrainConfig`]: network, k, subset size, heat-decay
//! schedule, objective and its weights), as the trainer takes it and a model card records it.

use super::loss::LossWeights;
use super::model::FmNetConfig;
use super::schedule::HeatSchedule;
use super::FmNetError;
use serde::{Deserialize, Serialize};

/// The unsupervised objective a run minimises.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainLoss {
    /// Heat-kernel loss at the schedule's t (Aygün et al. 2020).
    #[default]
    Heat,
    /// Geodesic-matrix loss (Halimi et al. 2019) on each shape's [`GeodesicPool`](super::data::GeodesicPool)
    /// (subsets drawn from the pool).
    Geodesic,
    /// Supervised soft-error loss (Litany et al. 2017) on pools built at corresponding vertices
    /// (pool member i is the same point on every shape: the ground truth).
    Supervised,
}

/// Everything that decides a training run's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub model: FmNetConfig,
    /// Number of eigenpairs used (k of the functional map).
    pub k: usize,
    pub iterations: usize,
    /// Vertices drawn per shape and step (the paper: 1500-3000).
    pub subset_size: usize,
    /// Adam learning rate (the paper: 1e-3).
    pub lr: f64,
    pub seed: u64,
    pub schedule: HeatSchedule,
    /// The data term (older configs without the field are heat-kernel runs).
    #[serde(default)]
    pub loss: TrainLoss,
    pub weights: LossWeights,
    /// Validation pairs drawn (once, from the seed) among the held-out shapes.
    pub validation_pairs: usize,
    /// Validate every this many iterations (0: only at the end).
    pub validate_every: usize,
    /// Write a checkpoint every this many iterations (0: never).
    pub checkpoint_every: usize,
    /// The network's input, recorded for the model card (None: SHOT as it is). The caller gives
    /// [`train`](super::train::train) shapes whose descriptors are already diffused so
    /// ([`super::data::TrainingShape::diffuse_input`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_diffusion: Option<crate::descriptors::diffusion::DescriptorDiffusion>,
    /// The model the run started from (`train --init`, a service fine-tune), so that a card tells
    /// the whole history of its weights, not only their last run. None: a fresh Glorot
    /// initialisation from `model.init_seed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<Box<BaseModel>>,
}

/// The starting point of a run that continued another model's training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaseModel {
    /// SHA-256 of the base model's weights file, as its card names them.
    pub weights_sha256: String,
    /// The base model's own training run, as its card records it (None: its card has none).
    pub train: Option<TrainConfig>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            model: FmNetConfig::default(),
            k: 120,
            iterations: 10_000,
            subset_size: 1500,
            lr: 1e-3,
            seed: 0,
            schedule: HeatSchedule::new(vec![(0, 0.1), (5000, 0.01)])
                .expect("valid default schedule"),
            loss: TrainLoss::Heat,
            weights: LossWeights::default(),
            validation_pairs: 8,
            validate_every: 500,
            checkpoint_every: 500,
            input_diffusion: None,
            init: None,
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), FmNetError> {
        self.model.validate()?;
        let bad = |m: &str| Err(FmNetError::Config(m.to_string()));
        if self.k == 0 || self.k > self.model.width {
            return bad("k must be in 1..=width (A A^T is singular for k > feature width)");
        }
        if self.subset_size < self.k {
            return bad("subset_size must be at least k");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr must be positive");
        }
        let w = &self.weights;
        if [
            w.heat,
            w.bijectivity,
            w.orthogonality,
            w.laplacian,
            w.fmap_lambda,
            w.orientation,
            w.fmap_orientation,
            w.twin,
        ]
        .iter()
        .any(|v| !(v.is_finite() && *v >= 0.0))
        {
            return bad("loss weights must be finite and non-negative");
        }
        Ok(())
    }
}
