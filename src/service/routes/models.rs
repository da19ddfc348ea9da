//! `/v1/models`: the registry of shipped and trained models, the default switch.

use crate::service::access::Principal;
use crate::service::problem::Problem;
use crate::service::state::{valid_id, AppState};
use crate::service::store::{DeleteModel, ModelRow};
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::{Extension, Json};
use serde::Serialize;
use serde_json::Value;

/// A registered model as the API shows it (OpenAPI `Model`).
#[derive(Debug, Serialize)]
pub struct ModelView {
    pub id: String,
    pub default: bool,
    pub source: String,
    pub job: Option<String>,
    pub created_at: String,
    /// The model it was fine-tuned from (null: trained from scratch, or shipped).
    pub base_model: Value,
    pub card: Value,
}

/// A page of models and the default's id (OpenAPI `ModelList`).
#[derive(Debug, Serialize)]
pub struct ModelList {
    pub models: Vec<ModelView>,
    pub default: Option<String>,
    pub next_cursor: Option<String>,
}

pub fn view(m: &ModelRow) -> ModelView {
    ModelView {
        id: m.id.clone(),
        default: m.is_default,
        source: m.source.clone(),
        job: m.job.clone(),
        created_at: m.created_at.clone(),
        base_model: m.card.get("base_model").cloned().unwrap_or(Value::Null),
        card: m.card.clone(),
    }
}

/// The model `id` as `who` may see it ([`Principal::sees_model`]); otherwise 404.
fn lookup(app: &AppState, who: &Principal, id: &str) -> Result<ModelRow, Problem> {
    if !valid_id(id) {
        return Err(Problem::not_found("model", id));
    }
    app.store
        .get_model(id)
        .map_err(Problem::from_error)?
        .filter(|m| who.sees_model(&m.tenant))
        .ok_or_else(|| Problem::not_found("model", id))
}

pub async fn list(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    uri: axum::http::Uri,
) -> Result<Json<ModelList>, Problem> {
    let rows = app.store.list_models().map_err(Problem::from_error)?;
    let default = rows.iter().find(|m| m.is_default).map(|m| m.id.clone());
    let page = super::page::paginate(
        "models",
        rows.into_iter()
            .filter(|m| m.is_default || who.sees_model(&m.tenant)),
        |m| (m.created_at.clone(), m.id.clone()),
        &uri,
    )?;
    Ok(Json(ModelList {
        models: page.rows.iter().map(view).collect(),
        default,
        next_cursor: page.next_cursor,
    }))
}

pub async fn get_one(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Json<ModelView>, Problem> {
    Ok(Json(view(&lookup(&app, &who, &id)?)))
}

/// Switching the default needs the admin scope (checked by the auth layer).
pub async fn make_default(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Json<ModelView>, Problem> {
    lookup(&app, &who, &id)?;
    if !app
        .store
        .set_default_model(&id)
        .map_err(Problem::from_error)?
    {
        return Err(Problem::not_found("model", &id));
    }
    let a = app.clone();
    let _ = tokio::task::spawn_blocking(move || a.reload_default_model()).await;
    Ok(Json(view(&lookup(&app, &who, &id)?)))
}

/// Delete a model: its tenant's own trained models, or any with the admin scope (shipped ones
/// included).
pub async fn remove(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<StatusCode, Problem> {
    let m = lookup(&app, &who, &id)?;
    if !who.changes_model(&m.tenant) {
        return Err(Problem::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            format!("model '{id}' is shared by every tenant; deleting it needs the 'admin' scope"),
        ));
    }
    // a queued or running job fine-tuning from it still needs it (a resumed job reads its
    // architecture and k)
    let jobs = app
        .store
        .list_jobs(super::training::KIND)
        .map_err(Problem::from_error)?;
    if let Some(j) = jobs.iter().find(|j| {
        j.status.is_active()
            && j.spec.get("base_model").and_then(Value::as_str) == Some(id.as_str())
    }) {
        return Err(Problem::conflict(format!(
            "model '{id}' is the base model of training job '{}' ({}); cancel it or let it finish first",
            j.id, j.status
        )));
    }
    match app.store.delete_model(&id).map_err(Problem::from_error)? {
        DeleteModel::NotFound => Err(Problem::not_found("model", &id)),
        DeleteModel::IsDefault => Err(Problem::conflict(format!(
            "model '{id}' is the default; make another model the default before deleting it"
        ))),
        DeleteModel::Deleted(row) => {
            app.match_cache.invalidate_model(&id);
            if row.dir.starts_with("models/") && valid_id(&row.dir["models/".len()..]) {
                if let Err(e) = app.blobs.delete_prefix(&row.dir) {
                    tracing::warn!(model = %id, error = %e, "the deleted model's files stay behind");
                }
            }
            Ok(StatusCode::NO_CONTENT)
        }
    }
}
