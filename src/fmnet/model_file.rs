//! Model files: a directory with the weights (`model.safetensors`, written by burn-store) and a JSON
//! card (`card.json`: architecture, k, preprocessing and training parameters, the SHA-256 and the
//! CRC-32C of the weights).
//!
//! Loading checks the weights against the card's CRC-32C when it has one, else against its SHA-256
//! (cards written before the CRC). WHY: the check is there to refuse a corrupt, truncated or
//! mismatched weights file, which a 32-bit CRC catches too (every burst of up to 32 flipped bits;
//! other damage but for a chance of 2^-32); anyone able to replace the weights could replace the
//! card as well, so neither digest guards against an adversary. And the SHA-256 of the 7 MB weights is a real share of `match` on CPUs without SHA
//! instructions (measured in docs/RESULTS.md). The SHA-256 stays in the card as the weights' name.

use super::host_net::Precision;
use super::model::{FmNet, FmNetConfig};
use super::train_config::TrainConfig;
use super::FmNetError;
use crate::descriptors::diffusion::DescriptorDiffusion;
use crate::fsutil::write_atomic;
use crate::shape::PreprocessParams;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

/// A trained network with everything needed to use it correctly.
#[derive(Debug)]
pub struct FmNetModel {
    pub config: FmNetConfig,
    /// Eigenpairs used by the functional map.
    pub k: usize,
    /// Preprocessing the model was trained with (shapes must match it).
    pub preprocess: Option<PreprocessParams>,
    pub net: FmNet,
    /// The training run, when known.
    pub train: Option<TrainConfig>,
    /// The precision of the network's products at inference (the card's `inference_precision`;
    /// f32 when the card has none). Training is always f32.
    pub precision: Precision,
    /// The network's input: SHOT as it is (None) or heat-diffused in the first `k` eigenpairs
    /// (`descriptors::diffusion`; the card's `input_diffusion`).
    pub input_diffusion: Option<DescriptorDiffusion>,
    /// The SHA-256 that its card names for the weights file it was loaded from (None: a model made
    /// in memory, e.g. just trained). Serialising the weights again need not give the same bytes
    /// (burn-store's metadata order varies), so this is the only way to name a loaded model's weights.
    pub weights_sha256: Option<String>,
}

impl FmNetModel {
    /// Laplacian regulariser of the solve used in training (0: plain least squares).
    pub fn fmap_lambda(&self) -> f64 {
        self.train
            .as_ref()
            .map(|t| t.weights.fmap_lambda)
            .unwrap_or(0.0)
    }

    /// What a run that starts from this model records of it ([`TrainConfig::init`]): its weights'
    /// digest and its own training run. None for a model made in memory, whose weights are in no
    /// file and so have no name.
    pub fn as_base(&self) -> Option<super::train_config::BaseModel> {
        Some(super::train_config::BaseModel {
            weights_sha256: self.weights_sha256.clone()?,
            train: self.train.clone(),
        })
    }

    /// Names what this model's network pass computes, for features kept with a shape
    /// ([`crate::shape::NetworkFeatures`]): the SHA-256 of its weights' digest, every card field the
    /// pass reads (architecture, k, input diffusion) and the inference precision, with the bf16
    /// kernel this machine runs (the kernels round differently). Features under another key are not
    /// this model's. None for a model made in memory, whose weights have no name.
    pub fn feature_key(&self) -> Option<String> {
        let bf16_kernel = (self.precision == Precision::Bf16)
            .then(|| super::bf16_product::Bf16Kernel::best().name());
        let what = serde_json::json!({
            "weights_sha256": self.weights_sha256.as_ref()?,
            "config": self.config,
            "k": self.k,
            "input_diffusion": self.input_diffusion,
            "precision": self.precision.name(),
            "bf16_kernel": bf16_kernel,
        });
        Some(sha256_hex(what.to_string().as_bytes()))
    }

    /// Weight of the orientation-aware term in the solve used in training (0: plain least
    /// squares): the solve inference uses unless told otherwise.
    pub fn fmap_orientation(&self) -> f64 {
        self.train
            .as_ref()
            .map(|t| t.weights.fmap_orientation)
            .unwrap_or(0.0)
    }
}

#[derive(Serialize, Deserialize)]
struct ModelCard {
    format: String,
    config: FmNetConfig,
    k: usize,
    preprocess: Option<PreprocessParams>,
    train: Option<TrainConfig>,
    weights_file: String,
    weights_sha256: String,
    /// CRC-32C (Castagnoli) of the weights file; what a load checks when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weights_crc32c: Option<u32>,
    #[serde(default, skip_serializing_if = "is_f32")]
    inference_precision: Precision,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    input_diffusion: Option<DescriptorDiffusion>,
    /// Every term of the training objective with its weight ([`card_objective`]); informational,
    /// derived from `train`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    objective: Vec<super::loss::ObjectiveTerm>,
}

/// The objective a card states for a training run: [`super::loss::LossWeights::objective`] with the
/// run's data term.
pub fn card_objective(train: &TrainConfig) -> Vec<super::loss::ObjectiveTerm> {
    use super::train_config::TrainLoss;
    let data = match train.loss {
        TrainLoss::Heat => "heat",
        TrainLoss::Geodesic => "geodesic",
        TrainLoss::Supervised => "supervised",
    };
    train.weights.objective(data)
}

/// The `objective` a card file states, and the one its `train` section implies (to check that
/// they agree).
pub fn card_objectives(
    card: &[u8],
) -> Result<
    (
        Vec<super::loss::ObjectiveTerm>,
        Vec<super::loss::ObjectiveTerm>,
    ),
    FmNetError,
> {
    let c = parse_card(card)?;
    let implied = c.train.as_ref().map(card_objective).unwrap_or_default();
    Ok((c.objective, implied))
}

fn is_f32(p: &Precision) -> bool {
    *p == Precision::F32
}

const CARD_FORMAT: &str = "heatcorr-fmnet-model-1";
const WEIGHTS: &str = "model.safetensors";
const CARD: &str = "card.json";

/// The network's parameters as safetensors bytes (parameter ids are kept, so optimiser state keyed by
/// them stays valid). The same weights give the same bytes: the header's JSON is written with its
/// keys sorted ([`canonical_safetensors`]).
pub fn net_to_safetensors(net: &FmNet) -> Result<Vec<u8>, FmNetError> {
    let mut store = SafetensorsStore::from_bytes(None);
    net.save_into(&mut store)
        .map_err(|e| FmNetError::Format(format!("saving weights: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| FmNetError::Format(format!("saving weights: {e}")))?;
    canonical_safetensors(bytes)
}

/// Safetensors bytes with the header's JSON objects in key order (the tensor data untouched; its
/// offsets are relative to the end of the header). burn's store writes the `__metadata__` map
/// (format, producer, version) from a hash map, in an order that changes from one save to the
/// next, so two saves of the same weights gave different files, and a model file's bytes and hash
/// said nothing about whether two runs had ended with the same weights (issue 29).
pub fn canonical_safetensors(bytes: Vec<u8>) -> Result<Vec<u8>, FmNetError> {
    let bad = |m: &str| FmNetError::Format(format!("safetensors header: {m}"));
    let len_bytes: [u8; 8] = bytes
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(|| bad("truncated"))?;
    let n = usize::try_from(u64::from_le_bytes(len_bytes)).map_err(|_| bad("too long"))?;
    let header = bytes
        .get(8..8usize.checked_add(n).ok_or_else(|| bad("too long"))?)
        .ok_or_else(|| bad("truncated"))?;
    let value: serde_json::Value =
        serde_json::from_slice(header).map_err(|e| bad(&e.to_string()))?;
    // sorted here, not left to serde_json's map: its order changes when any crate in the build
    // turns on its `preserve_order` feature
    fn sorted(v: serde_json::Value) -> serde_json::Value {
        match v {
            serde_json::Value::Object(m) => {
                let mut entries: Vec<(String, serde_json::Value)> = m.into_iter().collect();
                entries.sort_by(|a, b| a.0.cmp(&b.0));
                serde_json::Value::Object(
                    entries.into_iter().map(|(k, v)| (k, sorted(v))).collect(),
                )
            }
            serde_json::Value::Array(a) => {
                serde_json::Value::Array(a.into_iter().map(sorted).collect())
            }
            other => other,
        }
    }
    let mut json = serde_json::to_vec(&sorted(value)).map_err(|e| bad(&e.to_string()))?;
    // the data starts 8-byte aligned, as the safetensors writer pads it (with spaces)
    while json.len() % 8 != 0 {
        json.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + json.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

/// A network of architecture `config` with the parameters in `bytes`; every parameter must be present
/// with the right shape.
pub fn net_from_safetensors(
    config: &FmNetConfig,
    bytes: &[u8],
    device: &Device,
) -> Result<FmNet, FmNetError> {
    let mut net = FmNet::placeholder(config, device)?;
    let mut store = SafetensorsStore::from_bytes(Some(bytes.to_vec()));
    let res = net
        .load_from(&mut store)
        .map_err(|e| FmNetError::Format(format!("loading weights: {e}")))?;
    if !res.errors.is_empty() || !res.missing.is_empty() || !res.unused.is_empty() {
        return Err(FmNetError::Format(format!(
            "weights do not fit the architecture: {} errors, missing {:?}, unused {:?}",
            res.errors.len(),
            res.missing,
            res.unused
        )));
    }
    Ok(net)
}

fn sha256_hex(b: &[u8]) -> String {
    Sha256::digest(b)
        .iter()
        .map(|x| format!("{x:02x}"))
        .collect()
}

/// Saves a model into `dir` (created if needed): weights first, then the card that names their hash;
/// each file is written atomically.
pub fn save_model(dir: &Path, model: &FmNetModel) -> Result<(), FmNetError> {
    std::fs::create_dir_all(dir)?;
    let weights = net_to_safetensors(&model.net)?;
    let card = ModelCard {
        format: CARD_FORMAT.into(),
        config: model.config.clone(),
        k: model.k,
        preprocess: model.preprocess.clone(),
        train: model.train.clone(),
        weights_file: WEIGHTS.into(),
        weights_sha256: sha256_hex(&weights),
        weights_crc32c: Some(crc32c::crc32c(&weights)),
        inference_precision: model.precision,
        input_diffusion: model.input_diffusion,
        objective: model.train.as_ref().map(card_objective).unwrap_or_default(),
    };
    write_atomic(&dir.join(WEIGHTS), &weights)?;
    let json = serde_json::to_vec_pretty(&card).map_err(|e| FmNetError::Format(e.to_string()))?;
    Ok(write_atomic(&dir.join(CARD), &json)?)
}

/// Loads a model saved by [`save_model`] onto the plain (inference) flex device.
pub fn load_model(dir: &Path) -> Result<FmNetModel, FmNetError> {
    load_model_on(dir, &Device::flex())
}

fn read_card(dir: &Path) -> Result<ModelCard, FmNetError> {
    parse_card(&std::fs::read(dir.join(CARD))?)
}

fn parse_card(bytes: &[u8]) -> Result<ModelCard, FmNetError> {
    let card: ModelCard = serde_json::from_slice(bytes)
        .map_err(|e| FmNetError::Format(format!("model card: {e}")))?;
    if card.format != CARD_FORMAT {
        return Err(FmNetError::Format(format!(
            "unknown model format '{}'",
            card.format
        )));
    }
    Ok(card)
}

/// The preprocessing parameters a model was trained with, from its card alone (no weights read), so
/// that shapes can be preprocessed while the weights load.
pub fn model_preprocess_params(dir: &Path) -> Result<Option<PreprocessParams>, FmNetError> {
    Ok(read_card(dir)?.preprocess)
}

/// The number of eigenpairs the network itself reads (`FmNetModel::k`), from the card alone. A map
/// without refinement needs no more than these; ZoomOut uses all that preprocessing computed.
pub fn model_spectral_k(dir: &Path) -> Result<usize, FmNetError> {
    Ok(read_card(dir)?.k)
}

/// [`model_preprocess_params`] and [`model_spectral_k`] of a card given as bytes.
pub fn card_preprocess_and_k(card: &[u8]) -> Result<(Option<PreprocessParams>, usize), FmNetError> {
    let c = parse_card(card)?;
    Ok((c.preprocess, c.k))
}

/// The weights file a card names (a plain name inside the model folder).
pub fn card_weights_file(card: &[u8]) -> Result<String, FmNetError> {
    Ok(parse_card(card)?.weights_file)
}

/// Loads a model onto `device` (use `Device::flex().autodiff()` to continue training).
pub fn load_model_on(dir: &Path, device: &Device) -> Result<FmNetModel, FmNetError> {
    let card = read_card(dir)?;
    check_weights_name(&card)?;
    let weights = std::fs::read(dir.join(&card.weights_file))?;
    model_from_card(card, &weights, device)
}

/// A model from its card's and weights file's bytes (a model built into the binary), checked as
/// [`load_model_on`] checks files.
pub fn load_model_from_bytes(
    card: &[u8],
    weights: &[u8],
    device: &Device,
) -> Result<FmNetModel, FmNetError> {
    let card = parse_card(card)?;
    check_weights_name(&card)?;
    model_from_card(card, weights, device)
}

fn check_weights_name(card: &ModelCard) -> Result<(), FmNetError> {
    if card.weights_file.contains('/')
        || card.weights_file.contains('\\')
        || card.weights_file.contains("..")
    {
        return Err(FmNetError::Format(
            "weights file must be a plain name inside the model folder".into(),
        ));
    }
    Ok(())
}

fn model_from_card(
    card: ModelCard,
    weights: &[u8],
    device: &Device,
) -> Result<FmNetModel, FmNetError> {
    card.config.validate()?;
    let matches = match card.weights_crc32c {
        Some(crc) => crc32c::crc32c(weights) == crc,
        None => sha256_hex(weights) == card.weights_sha256,
    };
    if !matches {
        return Err(FmNetError::Format(
            "weights do not match the hash in the model card".into(),
        ));
    }
    let net = net_from_safetensors(&card.config, weights, device)?;
    Ok(FmNetModel {
        config: card.config,
        k: card.k,
        preprocess: card.preprocess,
        net,
        train: card.train,
        precision: card.inference_precision,
        input_diffusion: card.input_diffusion,
        weights_sha256: Some(card.weights_sha256),
    })
}

#[cfg(test)]
mod card_objective_tests {
    /// Every shipped card states the whole objective its training run used, as
    /// [`super::card_objective`] derives it from the card's `train`: the data term and every
    /// other term with a nonzero weight (the default model's twin and orientation terms among them).
    #[test]
    fn shipped_cards_state_the_objective_their_training_used() {
        let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for m in ["default", "plain", "oriented"] {
            let card = std::fs::read(models.join(m).join(super::CARD)).unwrap();
            let (stated, implied) = super::card_objectives(&card).unwrap();
            assert!(!implied.is_empty(), "{m}: no training run in the card");
            assert_eq!(
                stated, implied,
                "{m}: the card's objective is not its training's"
            );
            assert_eq!(stated[0].term, "heat", "{m}");
        }
        let card = std::fs::read(models.join("default").join(super::CARD)).unwrap();
        let terms: Vec<String> = super::card_objectives(&card)
            .unwrap()
            .0
            .into_iter()
            .map(|t| t.term)
            .collect();
        assert_eq!(terms, ["heat", "orientation", "twin", "fmap_orientation"]);
    }
}
