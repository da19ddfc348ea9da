//! Operational endpoints: liveness, readiness, metrics, the OpenAPI document.

use crate::service::blobs::BlobError;
use crate::service::problem::Problem;
use crate::service::state::{AppState, ModelLoad};
use crate::service::store::JobStatus;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

pub const OPENAPI_YAML: &str = include_str!("../../../openapi.yaml");

/// Liveness (OpenAPI `Health`): the process answers.
#[derive(Debug, serde::Serialize)]
pub struct Health {
    pub status: &'static str,
}

pub async fn healthz() -> Json<Health> {
    Json(Health { status: "ok" })
}

/// Ready when the database and the file store answer and the default model is loaded.
pub async fn readyz(State(app): State<AppState>) -> Response {
    let a = app.clone();
    let files = tokio::task::spawn_blocking(move || a.blobs.ping())
        .await
        .unwrap_or_else(|_| Err(BlobError::Object("the check panicked".into())));
    if let Err(e) = files {
        return Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "not-ready",
            format!("files: {e}"),
        )
        .title("Not ready")
        .into_response();
    }
    let db = app.store.ping();
    // The default may have changed (switch, or a training job registering the first model).
    let current = app.store.default_model().ok().flatten().map(|m| m.id);
    let loaded_for = match &*app.default_model.read().unwrap_or_else(|p| p.into_inner()) {
        ModelLoad::NoDefault => None,
        ModelLoad::Loaded(id) => Some(id.clone()),
        ModelLoad::Failed { id, .. } => Some(id.clone()),
    };
    if db.is_ok() && current != loaded_for {
        let a = app.clone();
        let _ = tokio::task::spawn_blocking(move || a.reload_default_model()).await;
    }
    let model = app
        .default_model
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    match (db, model) {
        (Ok(()), ModelLoad::Loaded(id)) => {
            Json(json!({"status": "ready", "database": "ok", "default_model": id})).into_response()
        }
        (Err(e), _) => Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "not-ready",
            format!("database: {e}"),
        )
        .title("Not ready")
        .into_response(),
        (Ok(()), ModelLoad::NoDefault) => Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "not-ready",
            "no default model is registered (ship one in the models directory or train one)",
        )
        .title("Not ready")
        .into_response(),
        (Ok(()), ModelLoad::Failed { id, reason }) => Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "not-ready",
            format!("the default model '{id}' is not loaded: {reason}"),
        )
        .title("Not ready")
        .with("default_model", json!(id))
        .into_response(),
    }
}

pub async fn metrics(State(app): State<AppState>) -> Response {
    for status in [JobStatus::Queued, JobStatus::Running] {
        if let Ok(n) = app.store.count_jobs(status) {
            metrics::gauge!("heatcorr_queue_depth", "status" => status.as_str()).set(n as f64);
        }
    }
    metrics::gauge!("heatcorr_jobs_running_here").set(app.queue.running_here() as f64);
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        app.metrics.render(),
    )
        .into_response()
}

pub async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML).into_response()
}
