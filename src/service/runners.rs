//! The job runners backed by FM-Net: training (`fmnet::train` with checkpoints, resume and cancel; the
//! result saved and registered as a model) and asynchronous correspondences.

use super::engine::{self, MatchOptions};
use super::queue::{JobContext, JobRunner, Outcome, Progress};
use super::routes::training::TrainingRequest;
use super::store::{now_rfc3339, write_atomic, ModelRow, Store};
use crate::fmnet::{self, FmNetModel, HeatSchedule, TrainConfig, TrainOptions, TrainingShape};
use crate::shape::{PreprocessParams, Shape};
use serde_json::{json, Value};
use std::path::Path;
use std::sync::Arc;

/// Iterations between checkpoints of a service training job.
pub const CHECKPOINT_EVERY: usize = 25;

pub struct FmNetTrainer {
    pub store: Arc<Store>,
}

fn load_shape(data_dir: &Path, mesh_id: &str) -> Result<Shape, String> {
    let bytes = std::fs::read(data_dir.join("shapes").join(format!("{mesh_id}.shape")))
        .map_err(|e| format!("mesh '{mesh_id}' has no cached shape (deleted?): {e}"))?;
    Shape::from_bytes(&bytes).map_err(|e| format!("mesh '{mesh_id}': {e}"))
}

/// Vertices per shape with precomputed geodesics for the geodesic loss (as `heatcorr train`).
const GEODESIC_POOL: usize = 2000;

/// The trainer configuration of a job: the request's values over the trainer's defaults. From scratch,
/// k is the largest the shapes and the network allow; fine-tuning from `base`, the network
/// configuration and k are the base model's (its weights only fit its architecture, and its
/// functional map was learned on its k eigenfunctions), as `heatcorr train --init` does.
pub fn train_config(
    req: &TrainingRequest,
    min_k: usize,
    base: Option<&FmNetModel>,
) -> Result<TrainConfig, String> {
    let mut cfg = TrainConfig {
        iterations: req.iterations as usize,
        subset_size: req.vertices_per_step,
        lr: req.learning_rate,
        seed: req.seed,
        ..TrainConfig::default()
    };
    match base {
        Some(b) => {
            cfg.model = b.config.clone();
            cfg.k = b.k;
        }
        None => {
            cfg.k = cfg
                .k
                .min(min_k)
                .min(cfg.model.width)
                .min(req.vertices_per_step);
        }
    }
    cfg.schedule = HeatSchedule::new(
        req.schedule
            .iter()
            .map(|s| (s.from_iteration as usize, s.t))
            .collect(),
    )
    .map_err(|e| e.to_string())?;
    cfg.loss = match req.loss {
        super::routes::training::Loss::Heat => fmnet::TrainLoss::Heat,
        super::routes::training::Loss::Geodesic => fmnet::TrainLoss::Geodesic,
        super::routes::training::Loss::Supervised => {
            return Err("the supervised loss needs ground truth, which uploads do not carry".into())
        }
    };
    cfg.validation_pairs = 0;
    cfg.validate_every = 0;
    cfg.checkpoint_every = CHECKPOINT_EVERY;
    cfg.validate().map_err(|e| e.to_string())?;
    Ok(cfg)
}

/// Load a registered model to fine-tune from (`base_model` of a training request).
pub fn load_base_model(store: &Store, data_dir: &Path, id: &str) -> Result<FmNetModel, String> {
    let row = store
        .get_model(id)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("unknown base_model '{id}'"))?;
    fmnet::load_model(&data_dir.join(&row.dir))
        .map_err(|e| format!("base_model '{id}' cannot be loaded: {e}"))
}

/// Whether `meshes` (id and preprocessing parameters) can fine-tune the base model `id`: they must be
/// preprocessed exactly as the base model's training shapes were (its weights map those SHOT
/// descriptors; other parameters give other inputs), have at least its k eigenpairs, and a step must
/// draw at least k vertices.
pub fn check_base_model(
    id: &str,
    base: &FmNetModel,
    meshes: &[(&str, &PreprocessParams)],
    vertices_per_step: usize,
) -> Result<(), String> {
    for (mesh, p) in meshes {
        if let Some(bp) = &base.preprocess {
            if bp != *p {
                let js = |v: &PreprocessParams| serde_json::to_string(v).unwrap_or_default();
                return Err(format!(
                    "base_model '{id}' was trained on shapes preprocessed with {}, but mesh '{mesh}' was preprocessed with {}: fine-tuning needs meshes preprocessed like the base model",
                    js(bp),
                    js(p)
                ));
            }
        }
        if base.k > p.k {
            return Err(format!(
                "base_model '{id}' uses k = {} eigenpairs, but mesh '{mesh}' has only {}",
                base.k, p.k
            ));
        }
    }
    if vertices_per_step < base.k {
        return Err(format!(
            "vertices_per_step ({vertices_per_step}) must be at least the base model's k ({})",
            base.k
        ));
    }
    Ok(())
}

impl JobRunner for FmNetTrainer {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
        let req: TrainingRequest =
            serde_json::from_value(ctx.job.spec.clone()).map_err(|e| e.to_string())?;
        let shapes: Vec<Shape> = req
            .meshes
            .iter()
            .map(|id| load_shape(&ctx.data_dir, id))
            .collect::<Result<_, _>>()?;
        let params = shapes[0].params.clone();
        if let Some((i, _)) = shapes.iter().enumerate().find(|(_, s)| s.params != params) {
            return Err(format!(
                "mesh '{}' was preprocessed with other parameters than '{}'",
                req.meshes[i], req.meshes[0]
            ));
        }
        let min_k = shapes.iter().map(|s| s.k()).min().unwrap_or(0);
        // fine-tuning: the base model fixes the architecture and k (checked at submission; checked
        // again here against the shapes themselves)
        let base = match &req.base_model {
            Some(id) => {
                let b = load_base_model(&self.store, &ctx.data_dir, id)?;
                let meshes: Vec<(&str, &PreprocessParams)> = shapes
                    .iter()
                    .zip(&req.meshes)
                    .map(|(s, id)| (id.as_str(), &s.params))
                    .collect();
                check_base_model(id, &b, &meshes, req.vertices_per_step)?;
                Some(b)
            }
            None => None,
        };
        let cfg = train_config(&req, min_k, base.as_ref())?;
        let training: Vec<TrainingShape> = shapes
            .iter()
            .zip(&req.meshes)
            .enumerate()
            .map(|(i, (s, id))| {
                let t = TrainingShape::from_shape(id, s, cfg.k)?;
                if cfg.loss != fmnet::TrainLoss::Geodesic {
                    return Ok(t);
                }
                // geodesics among a pool of vertices per shape, computed once (from the seed, so a
                // resumed job rebuilds the same pools)
                let size = GEODESIC_POOL.max(cfg.subset_size).min(s.n_vertices());
                let pool = fmnet::GeodesicPool::compute(&s.mesh, size, cfg.seed ^ i as u64)?;
                t.with_geodesics(pool)
            })
            .collect::<Result<_, fmnet::FmNetError>>()
            .map_err(|e| e.to_string())?;
        drop(shapes);
        let ckpt = ctx.checkpoint_dir.join("trainer.ckpt");
        // a resumed job continues from its checkpoint (weights, optimiser state, RNG); the base
        // model's weights only start a fresh one
        let resume = ckpt.is_file().then(|| ckpt.clone());
        let base_weights = match (&resume, &base) {
            (None, Some(b)) => {
                Some(fmnet::model_file::net_to_safetensors(&b.net).map_err(|e| e.to_string())?)
            }
            _ => None,
        };
        drop(base);
        #[allow(clippy::needless_update)] // fields the trainer may add keep their defaults
        let opts = TrainOptions {
            checkpoint: Some(ckpt.clone()),
            resume,
            base_weights,
            ..Default::default()
        };
        let rel_ckpt = format!("checkpoints/{}/trainer.ckpt", ctx.job.id);
        let outcome = fmnet::train(
            &training,
            &[],
            &cfg,
            &opts,
            |p: &fmnet::Progress| {
                (ctx.progress)(Progress {
                    iteration: p.iteration as u64,
                    t: Some(p.t),
                    loss: Some(p.loss),
                    iterations_per_second: Some(p.iters_per_second),
                    eta_seconds: Some(p.eta_seconds),
                    checkpoint: (p.iteration % CHECKPOINT_EVERY == 0).then(|| rel_ckpt.clone()),
                })
            },
            ctx.cancel,
        )
        .map_err(|e| e.to_string())?;
        if outcome.cancelled {
            return Ok(Outcome::Stopped);
        }
        let mut model = outcome.model;
        model.preprocess = Some(params);
        let model_id = match &req.name {
            Some(n) => n.clone(),
            None => format!("trained-{}", ctx.job.id),
        };
        let rel = format!("models/{model_id}");
        let dir = ctx.data_dir.join(&rel);
        fmnet::save_model(&dir, &model).map_err(|e| e.to_string())?;
        let mut card: Value = std::fs::read(dir.join("card.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_else(|| json!({}));
        card["name"] = json!(model_id);
        card["training"] = json!({"job": ctx.job.id, "meshes": req.meshes, "loss": req.loss,
            "iterations": outcome.iteration, "final_loss": outcome.losses.last(),
            "base_model": req.base_model});
        // the model it was fine-tuned from (null: trained from scratch)
        card["base_model"] = json!(req.base_model);
        let row = ModelRow {
            id: model_id.clone(),
            card,
            dir: rel,
            source: "trained".into(),
            job: Some(ctx.job.id.clone()),
            is_default: false,
            created_at: now_rfc3339(),
        };
        if !self.store.insert_model(&row).map_err(|e| e.to_string())? {
            return Err(format!("a model named '{model_id}' already exists"));
        }
        if self
            .store
            .default_model()
            .map_err(|e| e.to_string())?
            .is_none()
        {
            self.store
                .set_default_model(&model_id)
                .map_err(|e| e.to_string())?;
        }
        Ok(Outcome::Succeeded {
            model: Some(model_id),
            result: None,
        })
    }
}

/// Correspondences over the synchronous budget, computed as jobs; the result is stored like a
/// synchronous one (`correspondences/<job id>.json`).
pub struct CorrespondenceRunner {
    pub store: Arc<Store>,
    pub cache: Arc<super::cache::MatchCache>,
}

impl JobRunner for CorrespondenceRunner {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
        let spec = &ctx.job.spec;
        let field = |k: &str| {
            spec[k]
                .as_str()
                .map(str::to_string)
                .ok_or(format!("job spec lacks {k}"))
        };
        let (source, target, model) = (field("source")?, field("target")?, field("model")?);
        let model_row = self
            .store
            .get_model(&model)
            .map_err(|e| e.to_string())?
            .ok_or(format!("model '{model}' was deleted"))?;
        let shape = |id: &str| engine::ShapeRef {
            mesh_id: id.to_string(),
            path: ctx.data_dir.join("shapes").join(format!("{id}.shape")),
        };
        let opts = MatchOptions {
            refine: field("refine")?,
            reverse: spec["reverse"].as_bool().unwrap_or(false),
        };
        let model_ref = engine::ModelRef {
            id: model.clone(),
            dir: ctx.data_dir.join(&model_row.dir),
        };
        let m = engine::correspond_cached(
            &self.cache,
            &model_ref,
            &shape(&source),
            &shape(&target),
            &opts,
        )
        .map_err(|e| e.to_string())?;
        let sv = if opts.reverse {
            spec["target_vertices"].clone()
        } else {
            spec["source_vertices"].clone()
        };
        let tv = if opts.reverse {
            spec["source_vertices"].clone()
        } else {
            spec["target_vertices"].clone()
        };
        let body = json!({
            "id": ctx.job.id, "status": "succeeded", "map": m.map, "confidence": m.confidence,
            "source": source, "target": target, "source_vertices": sv, "target_vertices": tv,
            "direction": if opts.reverse { "target-to-source" } else { "source-to-target" },
            "refine": opts.refine, "model": model, "timings_ms": m.timings_ms,
            "feature_cache": m.feature_cache,
        });
        write_atomic(
            &ctx.data_dir
                .join("correspondences")
                .join(format!("{}.json", ctx.job.id)),
            body.to_string().as_bytes(),
        )
        .map_err(|e| e.to_string())?;
        Ok(Outcome::Succeeded {
            model: None,
            result: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(loss: &str) -> TrainingRequest {
        serde_json::from_value(json!({
            "meshes": ["a", "b"], "loss": loss, "iterations": 10,
            "schedule": [{"from_iteration": 0, "t": 0.01}], "vertices_per_step": 200
        }))
        .unwrap()
    }

    #[test]
    fn train_config_carries_the_loss() {
        assert_eq!(
            train_config(&request("heat"), 150, None).unwrap().loss,
            fmnet::TrainLoss::Heat
        );
        assert_eq!(
            train_config(&request("geodesic"), 150, None).unwrap().loss,
            fmnet::TrainLoss::Geodesic
        );
        assert!(train_config(&request("supervised"), 150, None).is_err());
    }

    fn base(k: usize) -> FmNetModel {
        let config = fmnet::FmNetConfig {
            blocks: 1,
            ..Default::default()
        };
        let net = fmnet::FmNet::init(&config, &burn::tensor::Device::flex()).unwrap();
        FmNetModel {
            config,
            k,
            preprocess: Some(PreprocessParams::default()),
            net,
            train: None,
        }
    }

    #[test]
    fn a_base_model_fixes_architecture_and_k_and_needs_its_preprocessing() {
        let b = base(30);
        let cfg = train_config(&request("heat"), 150, Some(&b)).unwrap();
        assert_eq!(cfg.model, b.config);
        assert_eq!(cfg.k, 30);
        let scratch = train_config(&request("heat"), 150, None).unwrap();
        assert_ne!(scratch.model, b.config);
        let same = PreprocessParams::default();
        assert!(check_base_model("b", &b, &[("m1", &same), ("m2", &same)], 200).is_ok());
        let other = PreprocessParams {
            shot_radius: 0.2,
            ..PreprocessParams::default()
        };
        let e = check_base_model("b", &b, &[("m1", &same), ("m2", &other)], 200).unwrap_err();
        assert!(e.contains("mesh 'm2'") && e.contains("preprocessed"), "{e}");
        // without recorded preprocessing only k is checked
        let mut loose = base(30);
        loose.preprocess = None;
        let few = PreprocessParams {
            k: 20,
            ..PreprocessParams::default()
        };
        assert!(check_base_model("b", &loose, &[("m1", &other)], 200).is_ok());
        let e = check_base_model("b", &loose, &[("m1", &few)], 200).unwrap_err();
        assert!(e.contains("k = 30") && e.contains("only 20"), "{e}");
        let e = check_base_model("b", &b, &[("m1", &same)], 10).unwrap_err();
        assert!(e.contains("vertices_per_step"), "{e}");
    }
}
