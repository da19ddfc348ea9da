//! The route table: the router is built from it and the OpenAPI test compares it with `openapi.yaml`.

pub mod body;
pub mod correspondences;
pub mod meshes;
pub mod models;
pub mod ops;
pub mod page;
pub mod training;

use super::queue::JobRunner;
use super::state::AppState;
use axum::routing::{delete, get, post, MethodRouter};
use std::collections::HashMap;
use std::sync::Arc;

pub struct Route {
    pub method: &'static str,
    pub path: &'static str,
    pub handler: MethodRouter<AppState>,
}

fn r(method: &'static str, path: &'static str, handler: MethodRouter<AppState>) -> Route {
    Route {
        method,
        path,
        handler,
    }
}

/// Every route the service answers (path syntax as in OpenAPI: `{id}`).
pub fn table() -> Vec<Route> {
    vec![
        r("get", "/healthz", get(ops::healthz)),
        r("get", "/readyz", get(ops::readyz)),
        r("get", "/metrics", get(ops::metrics)),
        r("get", "/openapi.yaml", get(ops::openapi)),
        r("post", "/v1/meshes", post(meshes::create)),
        r("get", "/v1/meshes", get(meshes::list)),
        r("get", "/v1/meshes/{id}", get(meshes::get_one)),
        r("delete", "/v1/meshes/{id}", delete(meshes::remove)),
        r("post", "/v1/correspondences", post(correspondences::create)),
        r(
            "get",
            "/v1/correspondences/{id}",
            get(correspondences::get_one),
        ),
        r(
            "delete",
            "/v1/correspondences/{id}",
            delete(correspondences::remove),
        ),
        r(
            "get",
            "/v1/correspondences/{id}/visualization.glb",
            get(correspondences::visualization),
        ),
        r(
            "get",
            "/v1/correspondences/{id}/view",
            get(correspondences::view),
        ),
        r("post", "/v1/training-jobs", post(training::create)),
        r("get", "/v1/training-jobs", get(training::list)),
        r("get", "/v1/training-jobs/{id}", get(training::get_one)),
        r(
            "get",
            "/v1/training-jobs/{id}/events",
            get(training::events),
        ),
        r(
            "post",
            "/v1/training-jobs/{id}/cancel",
            post(training::cancel),
        ),
        r("get", "/v1/models", get(models::list)),
        r("get", "/v1/models/{id}", get(models::get_one)),
        r("delete", "/v1/models/{id}", delete(models::remove)),
        r(
            "post",
            "/v1/models/{id}/default",
            post(models::make_default),
        ),
    ]
}

/// `(method, path)` of every route, for the OpenAPI consistency test.
pub fn route_list() -> Vec<(String, String)> {
    table()
        .into_iter()
        .map(|r| (r.method.to_string(), r.path.to_string()))
        .collect()
}

/// Job runners available in this build, by job kind.
pub fn runners(
    store: &Arc<crate::service::store::Store>,
    cache: &Arc<crate::service::cache::MatchCache>,
) -> HashMap<String, Arc<dyn JobRunner>> {
    use crate::service::runners::{CorrespondenceRunner, FmNetTrainer};
    let mut m: HashMap<String, Arc<dyn JobRunner>> = HashMap::new();
    m.insert(
        training::KIND.to_string(),
        Arc::new(FmNetTrainer {
            store: store.clone(),
        }),
    );
    m.insert(
        correspondences::KIND.to_string(),
        Arc::new(CorrespondenceRunner {
            store: store.clone(),
            cache: cache.clone(),
        }),
    );
    m
}
