//! The job runners backed by FM-Net: training (`fmnet::train` with checkpoints, resume and cancel; the
//! result saved and registered as a model) and asynchronous correspondences.

use super::blobs::{keys, BlobError, Blobs};
use super::engine::{self, MatchOptions};
use super::queue::{JobContext, JobRunner, Outcome, Progress};
use super::state::model_ref;
use super::store::{now_rfc3339, Lease, ModelRow, Store};
use super::training_request::TrainingRequest;
use crate::fmnet::{self, FmNetModel, HeatSchedule, TrainConfig, TrainOptions, TrainingShape};
use crate::fsutil::write_atomic;
use crate::shape::{PreprocessParams, Shape};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A training job's checkpoint kept where any server finds it: the latest earlier run's (this
/// server's or another's) is fetched from the shared store over any local copy, which may be older;
/// each one written is pushed there under this run's fencing token. Nothing to do where the store is
/// this data directory, which holds the file itself.
struct SharedCheckpoint<'a> {
    blobs: &'a Blobs,
    key: String,
    local: PathBuf,
    remote: bool,
}

impl<'a> SharedCheckpoint<'a> {
    fn new(ctx: &'a JobContext, local: &Path) -> Result<SharedCheckpoint<'a>, String> {
        let (job, fence) = (&ctx.job.id, ctx.job.fence);
        let remote = ctx.blobs.local_path(&keys::checkpoint(job)).as_deref() != Some(local);
        if remote {
            let runs = ctx
                .blobs
                .list(&keys::checkpoints(job))
                .map_err(|e| format!("listing the job's checkpoints: {e}"))?;
            let latest = runs
                .iter()
                .filter_map(|k| {
                    k.strip_prefix("trainer.")?
                        .strip_suffix(".ckpt")?
                        .parse::<i64>()
                        .ok()
                })
                .filter(|&f| f < fence)
                .max();
            if let Some(f) = latest {
                let bytes = ctx
                    .blobs
                    .get(&keys::fenced_checkpoint(job, f))
                    .map_err(|e| format!("reading the job's checkpoint: {e}"))?
                    .ok_or("the job's checkpoint vanished while it was read")?;
                write_atomic(local, &bytes).map_err(|e| format!("the job's checkpoint: {e}"))?;
                tracing::info!(from_run = f, "resuming from another server's checkpoint");
            }
        }
        Ok(SharedCheckpoint {
            blobs: &*ctx.blobs,
            key: keys::fenced_checkpoint(job, fence),
            local: local.to_path_buf(),
            remote,
        })
    }

    /// Push the checkpoint file; a failure is logged and the next checkpoint tries again (the job
    /// goes on: at worst a resumption starts from an older checkpoint).
    fn push(&self) {
        if !self.remote {
            return;
        }
        let r = std::fs::read(&self.local)
            .map_err(|e| e.to_string())
            .and_then(|b| self.blobs.put(&self.key, &b).map_err(|e| e.to_string()));
        if let Err(e) = r {
            tracing::warn!(error = %e, "pushing the checkpoint to the shared store failed");
        }
    }
}

/// Iterations between checkpoints of a service training job.
pub const CHECKPOINT_EVERY: usize = 25;

pub struct FmNetTrainer {
    pub store: Arc<Store>,
}

pub(crate) fn load_shape(blobs: &Blobs, mesh_id: &str) -> Result<Shape, String> {
    let bytes = blobs
        .get(&keys::shape(mesh_id))
        .map_err(|e| format!("mesh '{mesh_id}': reading its shape: {e}"))?
        .ok_or_else(|| format!("mesh '{mesh_id}' has no cached shape (deleted?)"))?;
    Shape::from_bytes(&bytes).map_err(|e| format!("mesh '{mesh_id}': {e}"))
}

/// Vertices per shape with precomputed geodesics for the geodesic loss (as `heatcorr train`).
const GEODESIC_POOL: usize = 2000;

/// Whether preprocessing kept the uploaded vertices of `mesh_id` in their order: the processing mesh
/// has exactly the uploaded vertices, processing vertex i is uploaded vertex i and uploaded vertex i
/// lies at processing vertex i. Only then does "vertex i is the same body point on every mesh" (the
/// identity ground truth) still hold on the processing meshes the network trains on; welding,
/// removal or simplification changes the index map.
pub fn check_vertex_order_kept(mesh_id: &str, s: &Shape) -> Result<(), String> {
    let n = s.n_vertices();
    let breaks = |why: String| {
        Err(format!(
            "ground_truth 'identity' needs meshes whose preprocessing kept the uploaded vertices in their order, but mesh '{mesh_id}' {why}"
        ))
    };
    if n != s.upload_vertices || s.upload_lift.len() != s.upload_vertices {
        return breaks(format!(
            "has {n} processing vertices from {} uploaded ones (repair or simplification changed them)",
            s.upload_vertices
        ));
    }
    if let Some(i) = (0..n).find(|&i| {
        s.processing_to_upload.get(i).copied() != Some(i as u32)
            || s.upload_lift[i].nearest != i as u32
    }) {
        return breaks(format!(
            "has processing vertex {i} that is not its uploaded vertex {i} (repair reordered the vertices)"
        ));
    }
    Ok(())
}

/// The identity ground truth over the shapes of a job (mesh id, shape): one number of uploaded
/// vertices on every mesh, each preprocessed with the vertex order kept ([`check_vertex_order_kept`]).
/// Returns that number of vertices.
pub fn check_identity_ground_truth(meshes: &[(&str, &Shape)]) -> Result<usize, String> {
    let Some((first, s0)) = meshes.first() else {
        return Err("no meshes".into());
    };
    let n = s0.upload_vertices;
    for (id, s) in meshes {
        if s.upload_vertices != n {
            return Err(format!(
                "ground_truth 'identity' needs one vertex count on every mesh: mesh '{id}' has {} uploaded vertices, mesh '{first}' has {n}",
                s.upload_vertices
            ));
        }
        check_vertex_order_kept(id, s)?;
    }
    Ok(n)
}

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
    cfg.weights.orientation = req.orientation_weight;
    // a fine-tuned model keeps its base's solve unless the request says otherwise
    cfg.weights.fmap_orientation = req
        .fmap_orientation_weight
        .unwrap_or_else(|| base.map(|b| b.fmap_orientation()).unwrap_or(0.0));
    match base {
        Some(b) => {
            cfg.model = b.config.clone();
            cfg.k = b.k;
            // and the card records where the run started
            cfg.init = b.as_base().map(Box::new);
            // and its input (heat-diffused descriptors or SHOT as it is)
            cfg.input_diffusion = b.input_diffusion;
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
        super::training_request::Loss::Heat => fmnet::TrainLoss::Heat,
        super::training_request::Loss::Geodesic => fmnet::TrainLoss::Geodesic,
        super::training_request::Loss::Supervised => match req.ground_truth {
            Some(super::training_request::GroundTruth::Identity) => fmnet::TrainLoss::Supervised,
            None => return Err("the supervised loss needs a ground_truth".into()),
        },
    };
    cfg.validation_pairs = 0;
    cfg.validate_every = 0;
    cfg.checkpoint_every = CHECKPOINT_EVERY;
    cfg.validate().map_err(|e| e.to_string())?;
    Ok(cfg)
}

/// Load a registered model to fine-tune from (`base_model` of a training request).
pub fn load_base_model(store: &Store, blobs: &Blobs, id: &str) -> Result<FmNetModel, String> {
    let row = store
        .get_model(id)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("unknown base_model '{id}'"))?;
    let dir = model_ref(&row)
        .local_dir(blobs)
        .map_err(|e| format!("base_model '{id}': {e}"))?;
    fmnet::load_model(&dir).map_err(|e| format!("base_model '{id}' cannot be loaded: {e}"))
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

/// The job's preprocessed shapes, which must all have been preprocessed with one set of parameters.
fn job_shapes(blobs: &Blobs, req: &TrainingRequest) -> Result<Vec<Shape>, String> {
    let shapes: Vec<Shape> = req
        .meshes
        .iter()
        .map(|id| load_shape(blobs, id))
        .collect::<Result<_, _>>()?;
    let params = shapes[0].params.clone();
    if let Some((i, _)) = shapes.iter().enumerate().find(|(_, s)| s.params != params) {
        return Err(format!(
            "mesh '{}' was preprocessed with other parameters than '{}'",
            req.meshes[i], req.meshes[0]
        ));
    }
    Ok(shapes)
}

/// The training shapes of the run: at its k, with geodesic pools for the geodesic and supervised
/// losses (from the seed, so that a resumed job rebuilds the same pools; supervised: the same body
/// points on every shape).
fn training_shapes(
    req: &TrainingRequest,
    shapes: &[Shape],
    cfg: &fmnet::TrainConfig,
) -> Result<Vec<TrainingShape>, String> {
    let body_points = match cfg.loss {
        fmnet::TrainLoss::Supervised => {
            let named: Vec<(&str, &Shape)> =
                req.meshes.iter().map(String::as_str).zip(shapes).collect();
            let n = check_identity_ground_truth(&named)?;
            let size = GEODESIC_POOL.max(cfg.subset_size).min(n);
            // body point k is uploaded vertex k, which is processing vertex k (the order is kept)
            Some(fmnet::GeodesicPool::supervised_body_points(
                n, size, cfg.seed,
            ))
        }
        _ => None,
    };
    shapes
        .iter()
        .zip(&req.meshes)
        .enumerate()
        .map(|(i, (s, id))| {
            let t = TrainingShape::with_input(id, s, cfg.k, cfg.input_diffusion)?;
            let pool = match (cfg.loss, &body_points) {
                (fmnet::TrainLoss::Heat, _) => return Ok(t),
                // the order is kept: uploaded vertex v is processing vertex v
                (fmnet::TrainLoss::Supervised, Some(points)) => {
                    fmnet::GeodesicPool::at(&s.mesh, points.clone())?
                }
                _ => {
                    let size = GEODESIC_POOL.max(cfg.subset_size).min(s.n_vertices());
                    fmnet::GeodesicPool::drawn(&s.mesh, size, cfg.seed, i)?
                }
            };
            t.with_geodesics(pool)
        })
        .collect::<Result<_, fmnet::FmNetError>>()
        .map_err(|e| e.to_string())
}

impl FmNetTrainer {
    /// The base model of a fine-tuning job (it fixes the architecture and k: checked at submission,
    /// and again here against the shapes themselves).
    fn base_model(
        &self,
        ctx: &JobContext,
        req: &TrainingRequest,
        shapes: &[Shape],
    ) -> Result<Option<FmNetModel>, String> {
        Ok(match &req.base_model {
            Some(id) => {
                let b = load_base_model(&*self.store, &*ctx.blobs, id)?;
                let meshes: Vec<(&str, &PreprocessParams)> = shapes
                    .iter()
                    .zip(&req.meshes)
                    .map(|(s, id)| (id.as_str(), &s.params))
                    .collect();
                check_base_model(id, &b, &meshes, req.vertices_per_step)?;
                Some(b)
            }
            None => None,
        })
    }

    /// The trained model published under its name (`name`, else `trained-<job>`): written in the
    /// job's own directory, renamed into place only if nothing has that name, registered, and made
    /// the default when there is none.
    fn publish(
        &self,
        ctx: &JobContext,
        req: &TrainingRequest,
        model: &FmNetModel,
        outcome_iteration: usize,
        final_loss: Option<f64>,
    ) -> Result<String, String> {
        let model_id = match &req.name {
            Some(n) => n.clone(),
            None => format!("trained-{}", ctx.job.id),
        };
        // the job writes into its own directory, published under the model's name (in the data
        // directory by one rename, refused when the name is taken; in an object store under a
        // name of the job's own), and only if nothing has that name (checked at submission too):
        // published models are never touched
        let rel = ctx.blobs.fresh_prefix(
            &keys::model(&model_id),
            &format!("{}-{}", ctx.job.id, ctx.job.fence),
        );
        let staging = ctx.checkpoint_dir.join("model");
        let _ = std::fs::remove_dir_all(&staging);
        fmnet::save_model(&staging, model).map_err(|e| e.to_string())?;
        let mut card: Value = std::fs::read(staging.join("card.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_else(|| json!({}));
        card["name"] = json!(model_id);
        card["training"] = json!({"job": ctx.job.id, "meshes": req.meshes, "loss": req.loss,
            "iterations": outcome_iteration, "final_loss": final_loss,
            "base_model": req.base_model, "ground_truth": req.ground_truth});
        // the model it was fine-tuned from (null: trained from scratch)
        card["base_model"] = json!(req.base_model);
        let row = ModelRow {
            id: model_id.clone(),
            card,
            dir: rel.clone(),
            source: "trained".into(),
            job: Some(ctx.job.id.clone()),
            is_default: false,
            created_at: now_rfc3339(),
            tenant: ctx.job.tenant.clone(),
        };
        if self
            .store
            .get_model(&model_id)
            .map_err(|e| e.to_string())?
            .is_some()
        {
            return Err(format!("a model named '{model_id}' already exists"));
        }
        ctx.blobs.publish_dir(&staging, &rel).map_err(|e| match e {
            BlobError::Exists(_) => format!("a model named '{model_id}' already exists"),
            e => format!("publishing the model: {e}"),
        })?;
        // a server that lost the job (stalled past its lease) registers nothing: the run that took
        // the job over does
        let lease = self
            .store
            .renew_lease(&ctx.job.id, ctx.job.fence, ctx.lease.as_millis() as i64)
            .map_err(|e| e.to_string())?;
        if lease == Lease::Lost {
            let _ = ctx.blobs.delete_prefix(&rel);
            return Err("the job's lease was lost to another server".into());
        }
        if !self.store.insert_model(&row).map_err(|e| e.to_string())? {
            // another writer registered the name between the check and the publishing: the files
            // published just now are this job's own, so they go
            let _ = ctx.blobs.delete_prefix(&rel);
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
        Ok(model_id)
    }
}

impl JobRunner for FmNetTrainer {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
        let req: TrainingRequest =
            serde_json::from_value(ctx.job.spec.clone()).map_err(|e| e.to_string())?;
        let shapes = job_shapes(&*ctx.blobs, &req)?;
        let params = shapes[0].params.clone();
        let min_k = shapes.iter().map(|s| s.k()).min().unwrap_or(0);
        let base = self.base_model(ctx, &req, &shapes)?;
        let cfg = train_config(&req, min_k, base.as_ref())?;
        let training = training_shapes(&req, &shapes, &cfg)?;
        drop(shapes);
        let ckpt = ctx.checkpoint_dir.join("trainer.ckpt");
        let shared = SharedCheckpoint::new(ctx, &ckpt)?;
        // a resumed job continues from its checkpoint (weights, optimiser state, RNG), from another
        // replica's included; the base model's weights only start a fresh one
        let resume = ckpt.is_file().then(|| ckpt.clone());
        let base_weights = match (&resume, &base) {
            (None, Some(b)) => {
                Some(fmnet::model_file::net_to_safetensors(&b.net).map_err(|e| e.to_string())?)
            }
            _ => None,
        };
        drop(base);
        #[allow(
            clippy::needless_update,
            reason = "fields the trainer may add keep their defaults"
        )]
        let opts = TrainOptions {
            checkpoint: Some(ckpt.clone()),
            resume,
            base_weights,
            ..Default::default()
        };
        let rel_ckpt = keys::checkpoint(&ctx.job.id);
        let outcome = fmnet::train(
            &training,
            &[],
            &cfg,
            &opts,
            |p: &fmnet::Progress| {
                let at_checkpoint = p.iteration.is_multiple_of(CHECKPOINT_EVERY);
                if at_checkpoint {
                    shared.push();
                }
                (ctx.progress)(Progress {
                    iteration: p.iteration as u64,
                    t: Some(p.t),
                    loss: Some(p.loss),
                    iterations_per_second: Some(p.iters_per_second),
                    eta_seconds: Some(p.eta_seconds),
                    checkpoint: at_checkpoint.then(|| rel_ckpt.clone()),
                })
            },
            ctx.cancel,
        )
        .map_err(|e| e.to_string())?;
        if outcome.cancelled {
            // stopped (cancel or shutdown) with a checkpoint written: the replica that resumes it
            // finds it in the shared store
            shared.push();
            return Ok(Outcome::Stopped);
        }
        let mut model = outcome.model;
        model.preprocess = Some(params);
        let model_id = self.publish(
            ctx,
            &req,
            &model,
            outcome.iteration,
            outcome.losses.last().copied(),
        )?;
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
            key: keys::shape(id),
        };
        // absent (jobs queued before the option existed): a whole source
        let partial_source = if spec["partial_source"].as_bool().unwrap_or(false) {
            let row = self
                .store
                .get_mesh(&source)
                .map_err(|e| e.to_string())?
                .ok_or(format!("mesh '{source}' was deleted"))?;
            Some(engine::PartialUpload {
                key: keys::upload(&source),
                hint: crate::service::store::format_of(&row),
            })
        } else {
            None
        };
        let opts = MatchOptions {
            refine: field("refine")?,
            reverse: spec["reverse"].as_bool().unwrap_or(false),
            // none (also in jobs queued before the option existed): the model's own solve
            fmap_orientation: spec["fmap_orientation"].as_f64(),
            partial_source,
            cancel: Default::default(),
        };
        let m = engine::correspond_cached(
            &self.cache,
            &*ctx.blobs,
            &model_ref(&model_row),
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
        let mut body = json!({
            "id": ctx.job.id, "status": "succeeded", "map": m.map, "confidence": m.confidence,
            "source": source, "target": target, "source_vertices": sv, "target_vertices": tv,
            "direction": if opts.reverse { "target-to-source" } else { "source-to-target" },
            "refine": opts.refine, "fmap_orientation": m.fmap_orientation,
            "partial_source": opts.partial_source.is_some(), "model": model, "timings_ms": m.timings_ms,
            "feature_cache": m.feature_cache, "precision": m.precision,
        });
        if let Some(sel) = &m.selection {
            body["selection"] = json!(sel);
        }
        // a correspondence deleted while it was computed leaves no result behind
        let recorded = |store: &Store| store.correspondence_owner(&ctx.job.id).map(|o| o.is_some());
        if !recorded(&*self.store).map_err(|e| e.to_string())? {
            return Err("the correspondence was deleted".into());
        }
        let key = keys::correspondence(&ctx.job.id);
        ctx.blobs
            .put(&key, body.to_string().as_bytes())
            .map_err(|e| format!("storing the result: {e}"))?;
        if !recorded(&*self.store).map_err(|e| e.to_string())? {
            let _ = ctx.blobs.delete(&key);
            return Err("the correspondence was deleted".into());
        }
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
        let mut sup = request("supervised");
        sup.ground_truth = Some(super::super::training_request::GroundTruth::Identity);
        assert_eq!(
            train_config(&sup, 150, None).unwrap().loss,
            fmnet::TrainLoss::Supervised
        );
    }

    /// The orientation weight reaches the trainer; a negative or non-finite one is refused.
    #[test]
    fn train_config_carries_the_orientation_weight() {
        let mut r = request("heat");
        assert_eq!(
            train_config(&r, 150, None).unwrap().weights.orientation,
            0.0
        );
        r.orientation_weight = 1000.0;
        assert!(r.validate().is_ok());
        assert_eq!(
            train_config(&r, 150, None).unwrap().weights.orientation,
            1000.0
        );
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            r.orientation_weight = bad;
            assert!(r.validate().unwrap_err().contains("orientation_weight"));
        }
    }

    /// The solve's weight: the request's, else the base model's, else 0; out of range is refused.
    #[test]
    fn train_config_carries_the_solve_weight_or_the_base_models() {
        let solve = |r: &TrainingRequest, b: Option<&FmNetModel>| {
            train_config(r, 150, b).unwrap().weights.fmap_orientation
        };
        let mut r = request("heat");
        assert_eq!(solve(&r, None), 0.0);
        let mut b = base(30);
        b.train = Some(TrainConfig {
            weights: fmnet::loss::LossWeights {
                fmap_orientation: 100.0,
                ..Default::default()
            },
            ..Default::default()
        });
        assert_eq!(solve(&r, Some(&b)), 100.0);
        r.fmap_orientation_weight = Some(0.0);
        assert!(r.validate().is_ok());
        assert_eq!(solve(&r, Some(&b)), 0.0);
        r.fmap_orientation_weight = Some(10.0);
        assert_eq!(solve(&r, None), 10.0);
        for bad in [-1.0, f64::NAN, 1e5] {
            r.fmap_orientation_weight = Some(bad);
            assert!(r
                .validate()
                .unwrap_err()
                .contains("fmap_orientation_weight"));
        }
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
            precision: Default::default(),
            input_diffusion: None,
            weights_sha256: None,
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
        assert_eq!((cfg.input_diffusion, scratch.input_diffusion), (None, None));
        // a fine-tune keeps the base model's input (heat-diffused descriptors here)
        let mut diffused = base(30);
        let d = crate::descriptors::diffusion::DescriptorDiffusion {
            t: 0.003,
            beta: 0.5,
        };
        diffused.input_diffusion = Some(d);
        let cfg = train_config(&request("heat"), 150, Some(&diffused)).unwrap();
        assert_eq!(cfg.input_diffusion, Some(d));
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

    /// A real preprocessed shape of `mesh` (small k, so it is quick).
    fn preprocessed(mesh: &crate::mesh::TriMesh) -> Shape {
        let bytes = crate::mesh::io::write_mesh(mesh, crate::mesh::io::Format::Off);
        let params = PreprocessParams {
            k: 5,
            ..PreprocessParams::default()
        };
        crate::pipeline::preprocess(&bytes, None, &params, &Default::default())
            .unwrap()
            .0
    }

    #[test]
    fn identity_ground_truth_needs_one_vertex_count_and_the_upload_order() {
        let a = crate::mesh::generate::icosphere(2);
        let (sa, sb) = (
            preprocessed(&a),
            preprocessed(&crate::mesh::generate::bend(&a, 0.5)),
        );
        assert_eq!(
            check_identity_ground_truth(&[("a", &sa), ("b", &sb)]).unwrap(),
            a.n_vertices()
        );
        // another vertex count
        let sc = preprocessed(&crate::mesh::generate::icosphere(1));
        let e = check_identity_ground_truth(&[("a", &sa), ("c", &sc)]).unwrap_err();
        assert!(
            e.contains("mesh 'c'") && e.contains("one vertex count"),
            "{e}"
        );
        // an unreferenced vertex is removed by repair: the processing mesh lost one
        let mut extra = a.clone();
        extra.positions.push([5.0, 5.0, 5.0]);
        let se = preprocessed(&extra);
        assert_eq!(se.upload_vertices, a.n_vertices() + 1);
        let e = check_vertex_order_kept("e", &se).unwrap_err();
        assert!(
            e.contains("mesh 'e'") && e.contains("processing vertices"),
            "{e}"
        );
        // same count but a reordered index map
        let mut swapped = sa.clone();
        swapped.processing_to_upload.swap(3, 7);
        let e = check_vertex_order_kept("s", &swapped).unwrap_err();
        assert!(e.contains("mesh 's'") && e.contains("vertex 3"), "{e}");
        let mut lifted = sa.clone();
        lifted.upload_lift[4].nearest = 5;
        let e = check_identity_ground_truth(&[("a", &sa), ("l", &lifted)]).unwrap_err();
        assert!(e.contains("mesh 'l'") && e.contains("vertex 4"), "{e}");
    }
}
