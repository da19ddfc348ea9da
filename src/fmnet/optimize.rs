//! Single-pair optimisation (Aygün et al. 2020, Fig. 1): a few unsupervised heat-kernel training steps
//! on one pair of shapes alone, then the map. Starts from a trained model's weights, so the steps
//! specialise it to the pair (a test-time fine-tuning that needs no ground truth).

use super::data::TrainingShape;
use super::loss::LossWeights;
use super::model_file::{net_to_safetensors, FmNetModel};
use super::schedule::HeatSchedule;
use super::train::{train, TrainConfig, TrainOptions};
use super::FmNetError;
use std::sync::atomic::AtomicBool;

/// Parameters of [`optimize_pair`].
#[derive(Clone, Debug)]
pub struct PairOptimization {
    /// Training steps on the pair.
    pub steps: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Diffusion time; `None`: the last t of the model's own schedule (its finest), else 0.001.
    pub t: Option<f64>,
    /// Vertices drawn per shape and step.
    pub subset_size: usize,
    pub seed: u64,
}

impl Default for PairOptimization {
    fn default() -> Self {
        Self {
            steps: 50,
            lr: 1e-3,
            t: None,
            subset_size: 1500,
            seed: 0,
        }
    }
}

/// The model after `opts.steps` heat-kernel steps on the pair (x, y) alone, both orders drawn at
/// random, starting from `model`'s weights; and the loss of every step.
pub fn optimize_pair(
    model: &FmNetModel,
    x: &TrainingShape,
    y: &TrainingShape,
    opts: &PairOptimization,
    on_step: impl FnMut(&super::Progress),
    cancel: &AtomicBool,
) -> Result<(FmNetModel, Vec<f64>), FmNetError> {
    let base = model.train.clone().unwrap_or_default();
    let t = opts.t.unwrap_or_else(|| {
        model
            .train
            .as_ref()
            .and_then(|c| c.schedule.steps().last().map(|s| s.1))
            .unwrap_or(1e-3)
    });
    let base_weights = net_to_safetensors(&model.net)?;
    let cfg = TrainConfig {
        model: model.config.clone(),
        k: model.k,
        iterations: opts.steps,
        subset_size: opts.subset_size.min(x.n()).min(y.n()),
        lr: opts.lr,
        seed: opts.seed,
        schedule: HeatSchedule::constant(t)?,
        loss: super::TrainLoss::Heat,
        // the model's own objective but the twin term, which pairs a training shape with a
        // connectivity twin made for training: a single pair has none (and needs none: the twin
        // term taught the network connectivity, which one pair's steps do not change)
        weights: LossWeights {
            twin: 0.0,
            ..base.weights
        },
        validation_pairs: 0,
        validate_every: 0,
        checkpoint_every: 0,
        // x and y come from `TrainingShape::for_model`: their descriptors are the model's input
        input_diffusion: model.input_diffusion,
        // the base as its card names it (a model made in memory, in no file, is not recorded)
        init: model.as_base().map(Box::new),
    };
    let train_opts = TrainOptions {
        base_weights: Some(base_weights),
        ..Default::default()
    };
    let out = train(
        &[x.clone(), y.clone()],
        &[],
        &cfg,
        &train_opts,
        on_step,
        cancel,
    )?;
    let mut tuned = out.model;
    tuned.preprocess = model.preprocess.clone();
    // inferred as the base model is
    tuned.precision = model.precision;
    Ok((tuned, out.losses))
}
