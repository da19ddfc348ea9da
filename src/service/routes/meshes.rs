//! `/v1/meshes`: uploads (raw body or multipart `file`), content-derived ids, a bounded preprocessing
//! pool, and the cached shapes on disk.

use crate::service::access::Principal;
use crate::service::blobs::keys;
use crate::service::engine::{self, Capability, EngineError};
use crate::service::problem::Problem;
use crate::service::state::{valid_id, AppState};
use crate::service::store::{now_rfc3339, MeshRow, MeshStatus};
use crate::shape::PreprocessParams;
use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use serde::Serialize;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use std::time::Instant;
use tracing::Instrument;

/// Hex SHA-256 of the uploaded bytes (the library's, which keys the preprocessing cache too).
pub use crate::pipeline::content_hash;

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The mesh id: the first 128 bits of SHA-256(content hash, the canonical JSON of the preprocessing
/// parameters, the tenant when it has a name). The same file with the same parameters always gets the
/// same id within a tenant; two tenants uploading one file get two records, so an upload never tells
/// a tenant what another one uploaded.
pub fn mesh_id(content_hash: &str, params: &PreprocessParams, tenant: &str) -> String {
    let mut h = Sha256::new();
    h.update(content_hash.as_bytes());
    h.update([0u8]);
    h.update(serde_json::to_vec(params).unwrap_or_default());
    if !tenant.is_empty() {
        h.update([0u8]);
        h.update(tenant.as_bytes());
    }
    hex(&h.finalize()[..16])
}

/// A mesh as the API shows it (OpenAPI `Mesh`).
#[derive(Debug, Serialize)]
pub struct MeshView {
    pub id: String,
    pub status: MeshStatus,
    pub vertices: i64,
    pub faces: i64,
    pub warnings: Value,
    pub format: Option<String>,
    pub bytes: i64,
    pub content_hash: String,
    pub error: Option<String>,
    pub created_at: String,
    pub updated_at: String,
    /// The preprocessing report (null before it ends), on one mesh's GET only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub report: Option<Option<Value>>,
}

/// A page of meshes (OpenAPI `MeshList`).
#[derive(Debug, Serialize)]
pub struct MeshList {
    pub meshes: Vec<MeshView>,
    pub next_cursor: Option<String>,
}

pub fn view(m: &MeshRow) -> MeshView {
    MeshView {
        id: m.id.clone(),
        status: m.status,
        vertices: m.vertices,
        faces: m.faces,
        warnings: m.warnings.clone(),
        format: m.format.clone(),
        bytes: m.bytes,
        content_hash: m.content_hash.clone(),
        error: m.error.clone(),
        created_at: m.created_at.clone(),
        updated_at: m.updated_at.clone(),
        report: None,
    }
}

/// One uploaded file: bytes, the name it came with and its declared content type.
pub struct UploadedFile {
    pub bytes: Bytes,
    pub file_name: Option<String>,
    pub content_type: Option<String>,
}

pub fn is_multipart(req: &Request) -> bool {
    req.headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.to_ascii_lowercase().starts_with("multipart/form-data"))
}

/// Read the body: multipart parts by name (files and text fields), or the raw body as the part `raw`.
pub async fn read_parts(
    req: Request,
    app: &AppState,
) -> Result<Vec<(String, UploadedFile)>, Response> {
    if is_multipart(&req) {
        let mut mp = Multipart::from_request(req, app)
            .await
            .map_err(IntoResponse::into_response)?;
        let mut parts = Vec::new();
        loop {
            match mp.next_field().await {
                Ok(Some(field)) => {
                    let name = field.name().unwrap_or("").to_string();
                    let file_name = field.file_name().map(str::to_string);
                    let content_type = field.content_type().map(str::to_string);
                    let bytes = field.bytes().await.map_err(IntoResponse::into_response)?;
                    parts.push((
                        name,
                        UploadedFile {
                            bytes,
                            file_name,
                            content_type,
                        },
                    ));
                }
                Ok(None) => break,
                Err(e) => return Err(e.into_response()),
            }
        }
        Ok(parts)
    } else {
        let content_type = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let bytes = Bytes::from_request(req, app)
            .await
            .map_err(IntoResponse::into_response)?;
        Ok(vec![(
            "raw".to_string(),
            UploadedFile {
                bytes,
                file_name: None,
                content_type,
            },
        )])
    }
}

pub fn engine_problem(e: EngineError) -> Problem {
    match e {
        EngineError::Unavailable(what) => Problem::unavailable_in_build(what),
        EngineError::Invalid { kind, message } => Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            &format!("mesh-{kind}"),
            message,
        )
        .title("Invalid mesh"),
        EngineError::Failed(m) => Problem::internal(m),
        // only a caller that stopped waiting sees this (a request past its timeout gets the
        // timeout layer's 503)
        EngineError::Cancelled => Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "timeout",
            "the request timed out and its computation was stopped",
        ),
    }
}

/// What an upload did to the mesh's record.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Registered {
    /// A new record, preprocessing scheduled (201).
    New,
    /// The record existed, `preprocessing` or `ready`: nothing to do (200).
    Existing,
    /// The record existed as `failed`: the upload is stored again and preprocessed again (202), so a
    /// failure that was not the mesh's own (a full disk, say) is not permanent.
    Retried,
}

/// Register an upload: a new record in `preprocessing` whose preprocessing has been scheduled, the
/// existing record, or a failed record preprocessed again ([`Registered`]).
pub async fn register_upload(
    app: &AppState,
    tenant: &str,
    file: UploadedFile,
) -> Result<(MeshRow, Registered), Problem> {
    for c in [Capability::ReadMesh, Capability::Preprocess] {
        if !engine::available(c) {
            return Err(Problem::unavailable_in_build(c.describe()));
        }
    }
    if file.bytes.is_empty() {
        return Err(Problem::validation("the mesh file is empty"));
    }
    let params = app.settings.preprocess.clone();
    let hash = content_hash(&file.bytes);
    let id = mesh_id(&hash, &params, tenant);
    if let Some(existing) = app.store.get_mesh(&id).map_err(Problem::from_error)? {
        if existing.status != MeshStatus::Failed {
            return Ok((existing, Registered::Existing));
        }
        return retry_failed(app, existing, &file.bytes).await;
    }
    let hint = engine::format_hint(file.content_type.as_deref(), file.file_name.as_deref());
    let max_vertices = app.settings.max_vertices;
    let bytes = file.bytes.clone();
    let inspected =
        tokio::task::spawn_blocking(move || engine::inspect(&bytes, hint, max_vertices))
            .await
            .map_err(|_| Problem::internal("reading the mesh failed unexpectedly"))?
            .map_err(engine_problem)?;
    put_upload(app, &id, &file.bytes).await?;
    let now = now_rfc3339();
    let format = inspected
        .format
        .or(hint)
        .and_then(|f| serde_json::to_value(f).ok())
        .and_then(|v| v.as_str().map(str::to_string));
    let row = MeshRow {
        id: id.clone(),
        content_hash: hash,
        params: serde_json::to_value(&params).unwrap_or(Value::Null),
        status: MeshStatus::Preprocessing,
        format,
        vertices: inspected.vertices as i64,
        faces: inspected.faces as i64,
        bytes: file.bytes.len() as i64,
        warnings: json!([]),
        report: None,
        error: None,
        created_at: now.clone(),
        updated_at: now,
        tenant: tenant.to_string(),
    };
    let (row, new) = app
        .store
        .insert_mesh_if_absent(&row)
        .map_err(Problem::from_error)?;
    if new {
        spawn_preprocessing(app.clone(), id);
        Ok((row, Registered::New))
    } else {
        Ok((row, Registered::Existing))
    }
}

/// A failed mesh uploaded again: store the upload anew (it may be what failed) and preprocess again.
async fn retry_failed(
    app: &AppState,
    existing: MeshRow,
    bytes: &[u8],
) -> Result<(MeshRow, Registered), Problem> {
    put_upload(app, &existing.id, bytes).await?;
    let retried = app
        .store
        .retry_mesh(&existing.id)
        .map_err(Problem::from_error)?;
    if retried {
        spawn_preprocessing(app.clone(), existing.id.clone());
    }
    let row = app
        .store
        .get_mesh(&existing.id)
        .map_err(Problem::from_error)?
        .ok_or_else(|| Problem::not_found("mesh", &existing.id))?;
    let how = if retried {
        Registered::Retried
    } else {
        Registered::Existing
    };
    Ok((row, how))
}

pub use crate::service::store::format_of;

/// Store an upload (off the async workers: the write is durable, or a request to the object store).
async fn put_upload(app: &AppState, id: &str, bytes: &[u8]) -> Result<(), Problem> {
    let (blobs, key, bytes) = (app.blobs.clone(), keys::upload(id), bytes.to_vec());
    tokio::task::spawn_blocking(move || blobs.put(&key, &bytes))
        .await
        .map_err(|_| Problem::internal("storing the upload failed unexpectedly"))?
        .map_err(|e| Problem::from_blob("storing the upload", &e))
}

/// Preprocess a stored upload on the bounded pool (a semaphore in front of `spawn_blocking`).
pub fn spawn_preprocessing(app: AppState, id: String) {
    let span = tracing::info_span!("preprocessing", mesh_id = %id);
    tokio::spawn(
        async move {
            let Ok(_permit) = app.preprocess_slots.clone().acquire_owned().await else {
                return;
            };
            let Some(row) = app.store.get_mesh(&id).ok().flatten() else {
                return;
            };
            let hint = format_of(&row);
            let blobs = app.blobs.clone();
            let params = app.settings.preprocess.clone();
            let max_vertices = app.settings.max_vertices;
            let start = Instant::now();
            let span = tracing::Span::current();
            let id_for_read = id.clone();
            // preprocessed and stored in one blocking task; the duration is the preprocessing's
            let result = tokio::task::spawn_blocking(move || {
                let _e = span.enter();
                let preprocessed = blobs
                    .get(&keys::upload(&id_for_read))
                    .map_err(|e| EngineError::Failed(format!("reading the upload: {e}")))
                    .and_then(|b| {
                        b.ok_or_else(|| EngineError::Failed("the upload is missing".into()))
                    })
                    .and_then(|bytes| engine::preprocess(&bytes, hint, &params, max_vertices));
                let seconds = start.elapsed().as_secs_f64();
                let outcome = match preprocessed {
                    Ok(p) => blobs
                        .put(&keys::shape(&id_for_read), &p.shape_bytes)
                        .map(|()| (p.warnings, p.report))
                        .map_err(|e| format!("storing the shape failed: {e}")),
                    Err(e) => Err(e.to_string()),
                };
                (outcome, seconds)
            })
            .await;
            let (outcome, elapsed) = result.unwrap_or_else(|_| {
                (
                    Err("internal error: preprocessing panicked".to_string()),
                    start.elapsed().as_secs_f64(),
                )
            });
            metrics::histogram!("heatcorr_preprocess_duration_seconds").record(elapsed);
            let ok = outcome.is_ok();
            if let Err(reason) = &outcome {
                tracing::warn!(reason = %reason, "preprocessing failed");
            } else {
                tracing::info!(seconds = elapsed, "preprocessing done");
            }
            match app.store.finish_mesh(&id, outcome) {
                Ok(true) => {}
                Ok(false) => {
                    // deleted meanwhile: do not leave its shape behind
                    if ok {
                        let _ = app.blobs.delete(&keys::shape(&id));
                    }
                }
                Err(e) => tracing::error!(error = %e, "recording preprocessing failed"),
            }
            app.mesh_finished.notify_waiters();
        }
        .instrument(span),
    );
}

/// After a restart: meshes still `preprocessing` are scheduled again.
pub fn resume_preprocessing(app: &AppState) {
    if let Ok(rows) = app.store.meshes_with_status(MeshStatus::Preprocessing) {
        for r in rows {
            if engine::available(Capability::Preprocess) {
                spawn_preprocessing(app.clone(), r.id);
            } else {
                let _ = app.store.finish_mesh(
                    &r.id,
                    Err(Problem::unavailable_in_build(Capability::Preprocess.describe()).detail),
                );
            }
        }
    }
}

pub async fn create(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    req: Request,
) -> Response {
    let multipart = is_multipart(&req);
    let parts = match read_parts(req, &app).await {
        Ok(p) => p,
        Err(r) => return r,
    };
    let wanted = if multipart { "file" } else { "raw" };
    let Some((_, file)) = parts.into_iter().find(|(n, _)| n == wanted) else {
        return Problem::validation(
            "the multipart body needs a part named 'file' holding the mesh",
        )
        .into_response();
    };
    match register_upload(&app, &who.tenant, file).await {
        Ok((row, how)) => {
            let status = match how {
                Registered::New => StatusCode::CREATED,
                Registered::Existing => StatusCode::OK,
                Registered::Retried => StatusCode::ACCEPTED,
            };
            let location = format!("/v1/meshes/{}", row.id);
            (status, [(header::LOCATION, location)], Json(view(&row))).into_response()
        }
        Err(p) => p.into_response(),
    }
}

pub async fn list(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    uri: axum::http::Uri,
) -> Result<Json<MeshList>, Problem> {
    let rows = app.store.list_meshes().map_err(Problem::from_error)?;
    let page = super::page::paginate(
        "meshes",
        rows.into_iter().filter(|m| who.sees(&m.tenant)),
        |m| (m.created_at.clone(), m.id.clone()),
        &uri,
    )?;
    Ok(Json(MeshList {
        meshes: page.rows.iter().map(view).collect(),
        next_cursor: page.next_cursor,
    }))
}

pub async fn get_one(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Json<MeshView>, Problem> {
    let row = lookup(&app, &who, &id)?;
    let mut v = view(&row);
    v.report = Some(row.report.clone());
    Ok(Json(v))
}

/// The mesh `id` as `who` may see it: another tenant's mesh is 404, as if it did not exist.
pub fn lookup(app: &AppState, who: &Principal, id: &str) -> Result<MeshRow, Problem> {
    if !valid_id(id) {
        return Err(Problem::not_found("mesh", id));
    }
    app.store
        .get_mesh(id)
        .map_err(Problem::from_error)?
        .filter(|m| who.sees(&m.tenant))
        .ok_or_else(|| Problem::not_found("mesh", id))
}

pub async fn remove(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<StatusCode, Problem> {
    lookup(&app, &who, &id)?;
    delete_mesh(&app, &id).map_err(Problem::from_error)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Delete a mesh: its record, its upload, its preprocessed shape and what the caches hold of it.
pub fn delete_mesh(app: &AppState, id: &str) -> Result<(), crate::service::store::StoreError> {
    app.store.delete_mesh(id)?;
    let _ = app.blobs.delete(&keys::upload(id));
    let _ = app.blobs.delete(&keys::shape(id));
    app.match_cache.invalidate_mesh(id);
    Ok(())
}
