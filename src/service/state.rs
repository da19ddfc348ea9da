//! The service's shared state: what every route and job runner reads (settings, store, queue,
//! caches, limits). It sits beneath the routes and the runners, which use it; the router and the
//! server's start-up (`app`) build it.

use super::access::Tokens;
use super::blobs::Blobs;
use super::config::Settings;
use super::engine;
use super::queue::Queue;
use super::store::{ModelRow, Store};
use metrics_exporter_prometheus::PrometheusHandle;
use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use tokio::sync::Semaphore;

pub type AppState = Arc<App>;

/// Whether the default model could be loaded for serving.
#[derive(Debug, Clone)]
pub enum ModelLoad {
    NoDefault,
    Loaded(String),
    Failed { id: String, reason: String },
}

pub struct App {
    pub settings: Settings,
    pub data_dir: PathBuf,
    pub store: Arc<Store>,
    /// Uploads, shapes, results, models and checkpoints (the data directory or an object store).
    pub blobs: Arc<Blobs>,
    pub queue: Arc<Queue>,
    pub preprocess_slots: Arc<Semaphore>,
    /// Woken whenever a mesh's preprocessing ends (succeeded or failed): one-shot correspondence
    /// requests wait on it for their uploads instead of polling the store.
    pub mesh_finished: tokio::sync::Notify,
    pub match_slots: Arc<Semaphore>,
    /// Loaded models, loaded shapes and learned features for correspondences.
    pub match_cache: Arc<super::cache::MatchCache>,
    pub metrics: PrometheusHandle,
    pub default_model: RwLock<ModelLoad>,
    pub shutting_down: tokio::sync::watch::Sender<bool>,
    /// The data directory's lock, held from start-up to the end of shutdown (one server a directory).
    pub data_dir_lock: std::sync::Mutex<Option<crate::fsutil::DirLock>>,
    /// The configured tokens, by digest.
    pub tokens: Tokens,
    /// Request-body bytes in flight, in KiB permits ([`Settings::max_body_bytes_in_flight`]).
    pub body_bytes: Arc<Semaphore>,
}

/// The lock file in the data directory that one server holds while it runs.
pub const DATA_DIR_LOCK: &str = "heatcorr.lock";

/// The request id of the current request (from `x-request-id` or generated).
#[derive(Clone, Debug)]
pub struct RequestId(pub String);

pub(crate) const REQUEST_ID: &str = "x-request-id";

impl App {
    /// Try to load the current default model for serving and record the result.
    pub fn reload_default_model(&self) {
        let state = match self.store.default_model() {
            Ok(None) => ModelLoad::NoDefault,
            Ok(Some(m)) => match engine::load_model(&*self.blobs, &model_ref(&m)) {
                Ok(()) => ModelLoad::Loaded(m.id),
                Err(e) => ModelLoad::Failed {
                    id: m.id,
                    reason: e.to_string(),
                },
            },
            Err(e) => ModelLoad::Failed {
                id: String::new(),
                reason: e.to_string(),
            },
        };
        *self
            .default_model
            .write()
            .unwrap_or_else(|p| p.into_inner()) = state;
    }
}

/// The engine's reference to a registered model: its id, and its creation time as its generation.
pub fn model_ref(row: &ModelRow) -> engine::ModelRef {
    engine::ModelRef {
        id: row.id.clone(),
        prefix: row.dir.clone(),
        generation: row.created_at.clone(),
    }
}

/// Ids the service accepts in paths: 1-128 of `[A-Za-z0-9_.-]`, not starting with a dot. Every file the
/// service opens is named by such an id under the data directory, so no request can name a file outside.
pub fn valid_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && !id.starts_with('.')
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
}
