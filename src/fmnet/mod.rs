//! FM-Net (Litany et al. 2017) trained without supervision by heat kernels (Aygün, Lähner, Cremers 2020).
//!
//! `model` (feature network) -> `fmap_layer` (differentiable least-squares functional map)
//! -> `soft_map` (soft correspondence Q; on the CPU's training step also a host form with its backward
//! pass) -> `loss` (heat-kernel, geodesic, supervised, SURFMNet penalties);
//! `schedule` (heat-decay curriculum), `train` (trainer, checkpoints), `infer` (C at full resolution).
//! `data` holds the training shapes' spectral slices and pools; `host_net` runs the network's forward
//! and backward passes on faer products (burn keeps the parameters and Adam); `bf16_product` and
//! `tile_net` are the bf16 inference kernels; `optimize` is the single-pair fine-tune
//! (`match --optimize`); `backend` picks the compute device.

pub mod backend;
pub mod bf16_product;
pub mod columns;
pub mod data;
pub mod fmap_layer;
pub mod host_net;
pub mod loss;
pub mod model;
pub mod optimize;
pub mod soft_map;
pub mod tensor;
#[cfg(target_arch = "x86_64")]
mod tile_net;

pub use backend::ComputeDevice;
pub use data::{GeodesicPool, SpectralSlice, TrainingShape};
pub use model::{Activation, FmNet, FmNetConfig, ModelError, SHOT_DIM};

/// Errors of the FM-Net module.
#[derive(Debug, thiserror::Error)]
pub enum FmNetError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("invalid shape: {0}")]
    InvalidShape(String),
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    #[error(
        "the least-squares system A A^T of the functional map is singular (features of rank < k)"
    )]
    SingularFmap,
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("invalid heat schedule: {0}")]
    Schedule(String),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("model or checkpoint file: {0}")]
    Format(String),
    #[error("training cancelled")]
    Cancelled,
    /// The requested compute device is not available (e.g. a GPU backend this build lacks).
    #[error("{0}")]
    Device(String),
}

pub mod infer;
pub mod model_file;
pub mod schedule;
pub mod train;
pub mod train_config;

pub use model_file::{load_model, load_model_on, save_model, FmNetModel};
pub use optimize::{optimize_pair, PairOptimization};
pub use schedule::{k_eff, HeatSchedule};
pub use train::{
    pair_objective, pair_objective_with, train, DataTerm, Progress, TrainConfig, TrainLoss,
    TrainOptions, TrainOutcome,
};
