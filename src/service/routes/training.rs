//! `/v1/training-jobs`: FM-Net training through the job queue, with heat-decay schedules, progress
//! (rows and server-sent events) and cancel.

use crate::service::access::Principal;
use crate::service::engine::Capability;
use crate::service::problem::Problem;
use crate::service::runners;
use crate::service::state::{model_ref, valid_id, AppState};
use crate::service::store::{Enqueued, JobRow, JobStatus, MeshStatus, NewJob};
use crate::shape::PreprocessParams;
use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use serde::Serialize;
use serde_json::Value;
use std::time::Duration;

pub const KIND: &str = "training";

pub use crate::service::training_request::{
    schedule_t, GroundTruth, Loss, ScheduleStep, TrainingRequest, MAX_ITERATIONS,
};

/// A job as lists and progress events show it: the loss as a bounded summary (`loss_summary`: the
/// last values and a downsampled curve), never the whole history, which grows with the run.
/// A training job as the API shows it (OpenAPI `TrainingJob`).
#[derive(Debug, Serialize)]
pub struct JobView {
    pub id: String,
    pub status: JobStatus,
    pub iteration: i64,
    pub iterations: i64,
    pub t: Option<f64>,
    pub loss_summary: Value,
    pub iterations_per_second: Option<f64>,
    pub eta_seconds: Option<f64>,
    pub model: Option<String>,
    pub base_model: Value,
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub attempts: i64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub spec: Value,
    /// The whole loss history, in [`view_full`] only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loss_history: Option<Value>,
}

/// A page of training jobs (OpenAPI `TrainingJobList`).
#[derive(Debug, Serialize)]
pub struct JobList {
    pub jobs: Vec<JobView>,
    pub next_cursor: Option<String>,
}

pub fn view(j: &JobRow) -> JobView {
    let summary = if j.loss_summary.is_null() {
        // before the first progress row (and rows written before the summary existed)
        match &j.loss_history {
            Value::Array(h) => crate::service::queue::loss_summary(h),
            _ => crate::service::queue::loss_summary(&[]),
        }
    } else {
        j.loss_summary.clone()
    };
    JobView {
        id: j.id.clone(),
        status: j.status,
        iteration: j.iteration,
        iterations: j.iterations,
        t: j.t,
        loss_summary: summary,
        iterations_per_second: j.iterations_per_second,
        eta_seconds: j.eta_seconds,
        model: j.model.clone(),
        base_model: j.spec.get("base_model").cloned().unwrap_or(Value::Null),
        error: j.error.clone(),
        cancel_requested: j.cancel_requested,
        attempts: j.attempts,
        created_at: j.created_at.clone(),
        started_at: j.started_at.clone(),
        finished_at: j.finished_at.clone(),
        spec: j.spec.clone(),
        loss_history: None,
    }
}

/// A job with its whole loss history (`loss_history`) besides the summary: one job's GET, the answer to
/// a cancel, and events asked for with `?history=full`.
pub fn view_full(j: &JobRow) -> JobView {
    JobView {
        loss_history: Some(j.loss_history.clone()),
        ..view(j)
    }
}

/// The training job `id` as `who` may see it: another tenant's job is 404.
fn lookup(app: &AppState, who: &Principal, id: &str) -> Result<JobRow, Problem> {
    let not_found = || Problem::not_found("training job", id);
    if !valid_id(id) {
        return Err(not_found());
    }
    match app.store.get_job(id).map_err(Problem::from_error)? {
        Some(j) if j.kind == KIND && who.sees(&j.tenant) => Ok(j),
        _ => Err(not_found()),
    }
}

/// Fine-tuning from `base_model`: the model must exist and load, and the meshes must fit it
/// (preprocessing, k; [`runners::check_base_model`]); otherwise 422.
async fn check_base_model(
    app: &AppState,
    who: &Principal,
    id: &str,
    req: &TrainingRequest,
    mesh_params: Vec<Value>,
) -> Result<(), Problem> {
    let unknown = || Problem::validation(format!("unknown base_model '{id}'"));
    if !valid_id(id) {
        return Err(unknown());
    }
    let row = app
        .store
        .get_model(id)
        .map_err(Problem::from_error)?
        .filter(|m| who.sees_model(&m.tenant))
        .ok_or_else(unknown)?;
    let (blobs, model) = (app.blobs.clone(), model_ref(&row));
    let base = tokio::task::spawn_blocking(move || {
        crate::fmnet::load_model(&model.local_dir(&*blobs).map_err(|e| e.to_string())?)
            .map_err(|e| e.to_string())
    })
    .await
    .map_err(|_| Problem::internal("loading the base model failed unexpectedly"))?
    .map_err(|e| Problem::validation(format!("base_model '{id}' cannot be loaded: {e}")))?;
    let params: Vec<PreprocessParams> = mesh_params
        .into_iter()
        .zip(&req.meshes)
        .map(|(p, m)| {
            serde_json::from_value(p).map_err(|e| {
                Problem::internal(format!(
                    "mesh '{m}' has unreadable preprocessing parameters: {e}"
                ))
            })
        })
        .collect::<Result<_, _>>()?;
    let meshes: Vec<(&str, &PreprocessParams)> = req
        .meshes
        .iter()
        .map(String::as_str)
        .zip(params.iter())
        .collect();
    runners::check_base_model(id, &base, &meshes, req.vertices_per_step)
        .map_err(Problem::validation)
}

/// `"ground_truth": "identity"`: every listed mesh must have the first one's number of uploaded
/// vertices (from the rows), and its preprocessing must have kept the uploaded vertices in their order
/// (from the cached shapes, [`runners::check_identity_ground_truth`]); otherwise 422 naming the mesh.
async fn check_identity_ground_truth(
    app: &AppState,
    req: &TrainingRequest,
    upload_vertices: &[i64],
) -> Result<(), Problem> {
    if let Some(i) = upload_vertices
        .iter()
        .position(|&v| v != upload_vertices[0])
    {
        return Err(Problem::validation(format!(
            "ground_truth 'identity' needs one vertex count on every mesh: mesh '{}' has {} uploaded vertices, mesh '{}' has {}",
            req.meshes[i], upload_vertices[i], req.meshes[0], upload_vertices[0]
        )));
    }
    let blobs = app.blobs.clone();
    let meshes = req.meshes.clone();
    tokio::task::spawn_blocking(move || -> Result<(), String> {
        let shapes: Vec<_> = meshes
            .iter()
            .map(|id| runners::load_shape(&*blobs, id))
            .collect::<Result<_, _>>()?;
        let named: Vec<(&str, &crate::shape::Shape)> = meshes
            .iter()
            .map(String::as_str)
            .zip(shapes.iter())
            .collect();
        runners::check_identity_ground_truth(&named).map(|_| ())
    })
    .await
    .map_err(|_| Problem::internal("checking the ground truth failed unexpectedly"))?
    .map_err(Problem::validation)
}

/// A model name no job may publish under.
pub const RESERVED_MODEL_NAME: &str = "default";

pub async fn create(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Json(req): Json<TrainingRequest>,
) -> Result<Response, Problem> {
    req.validate().map_err(Problem::validation)?;
    let mut mesh_params = Vec::with_capacity(req.meshes.len());
    let mut upload_vertices = Vec::with_capacity(req.meshes.len());
    for id in &req.meshes {
        let m = super::meshes::lookup(&app, &who, id)
            .map_err(|_| Problem::validation(format!("unknown mesh '{id}'")))?;
        if m.status != MeshStatus::Ready {
            return Err(Problem::conflict(format!(
                "mesh '{id}' is {}, not ready",
                m.status
            )));
        }
        mesh_params.push(m.params);
        upload_vertices.push(m.vertices);
    }
    if req.ground_truth == Some(GroundTruth::Identity) {
        check_identity_ground_truth(&app, &req, &upload_vertices).await?;
    }
    if let Some(b) = &req.base_model {
        check_base_model(&app, &who, b, &req, mesh_params).await?;
    }
    if !app.queue.has_runner(KIND) {
        return Err(Problem::unavailable_in_build(Capability::Train.describe()));
    }
    let id = uuid::Uuid::new_v4().simple().to_string();
    let spec = serde_json::to_value(&req).map_err(Problem::from_error)?;
    if let Some(name) = &req.name {
        // "default" names the shipped default wherever a model is named, with or without its files
        if name == RESERVED_MODEL_NAME || app.settings.models_dir.join(name).exists() {
            return Err(Problem::conflict(format!(
                "'{name}' is the name of a shipped model; choose another name"
            )));
        }
    }
    let enqueued = app
        .store
        .enqueue(
            &NewJob {
                id: &id,
                kind: KIND,
                spec: &spec,
                iterations: req.iterations as i64,
                tenant: &who.tenant,
                model_name: req.name.as_deref(),
            },
            app.settings.max_queued_jobs,
        )
        .map_err(Problem::from_error)?;
    let row = match enqueued {
        Enqueued::Queued(row) => row,
        Enqueued::NameTaken(reason) => return Err(Problem::conflict(reason)),
        Enqueued::QueueFull => {
            return Err(Problem::new(
                StatusCode::TOO_MANY_REQUESTS,
                "too-many-requests",
                format!(
                    "{} jobs are already queued; try again later",
                    app.settings.max_queued_jobs
                ),
            )
            .retry_after(30))
        }
    };
    app.queue.notify_enqueued();
    let location = format!("/v1/training-jobs/{id}");
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(view_full(&row)),
    )
        .into_response())
}

pub async fn list(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    uri: axum::http::Uri,
) -> Result<Json<JobList>, Problem> {
    let rows = app.store.list_jobs(KIND).map_err(Problem::from_error)?;
    let page = super::page::paginate(
        "training-jobs",
        rows.into_iter().filter(|j| who.sees(&j.tenant)),
        |j| j.seq,
        &uri,
    )?;
    Ok(Json(JobList {
        jobs: page.rows.iter().map(view).collect(),
        next_cursor: page.next_cursor,
    }))
}

pub async fn get_one(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, Problem> {
    Ok(Json(view_full(&lookup(&app, &who, &id)?)))
}

pub async fn cancel(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, Problem> {
    let job = lookup(&app, &who, &id)?;
    if matches!(job.status, JobStatus::Succeeded | JobStatus::Failed) {
        return Err(Problem::conflict(format!(
            "job '{id}' already {}",
            job.status
        )));
    }
    let job = app
        .store
        .request_cancel(&id)
        .map_err(Problem::from_error)?
        .ok_or_else(|| Problem::not_found("training job", &id))?;
    app.queue.signal_cancel(&id);
    Ok(Json(view_full(&job)))
}

/// The SSE event id of a job state: changes whenever the progress or the status does.
fn event_id(j: &JobRow) -> String {
    format!("{}-{}", j.iteration, j.status)
}

/// How often an event stream re-reads its job even without a change notification from the queue.
const EVENTS_POLL: Duration = Duration::from_millis(500);

struct EventStream {
    app: AppState,
    id: String,
    last: Option<String>,
    changes: Option<tokio::sync::watch::Receiver<u64>>,
    shutting_down: tokio::sync::watch::Receiver<bool>,
    first: bool,
    done: bool,
    /// `?history=full`: each event carries the whole loss history, not only the summary
    full: bool,
}

impl EventStream {
    /// The next event: the job's state as soon as it differs from the last one sent (a change
    /// notification from the queue, or at the latest the next poll). `None` ends the stream: after the
    /// terminal event, when the job is gone, or when the server shuts down.
    async fn next(&mut self) -> Option<Event> {
        if self.done {
            return None;
        }
        loop {
            if *self.shutting_down.borrow() {
                return None;
            }
            // the caller's right to see it was checked when the stream opened
            let job = lookup(&self.app, &Principal::open(), &self.id).ok()?;
            let eid = event_id(&job);
            if self.last.as_deref() != Some(eid.as_str()) {
                self.done = job.status.has_ended();
                self.last = Some(eid.clone());
                let mut ev = Event::default()
                    .id(eid)
                    .event(if self.done { "end" } else { "progress" })
                    .data(
                        serde_json::to_string(&if self.full {
                            view_full(&job)
                        } else {
                            view(&job)
                        })
                        .unwrap_or_default(),
                    );
                if std::mem::take(&mut self.first) {
                    ev = ev.retry(Duration::from_millis(1000));
                }
                return Some(ev);
            }
            let (changes, shutting_down) = (&mut self.changes, &mut self.shutting_down);
            let changed = async {
                match changes.as_mut() {
                    Some(c) => {
                        if c.changed().await.is_err() {
                            // the queue is gone: polling alone from now on
                            *changes = None;
                        }
                    }
                    None => std::future::pending::<()>().await,
                }
            };
            tokio::select! {
                _ = changed => {}
                _ = tokio::time::sleep(EVENTS_POLL) => {}
                r = shutting_down.changed() => {
                    if r.is_err() {
                        return None;
                    }
                }
            }
        }
    }
}

/// `?history=` of an events request: `summary` (the default) or `full`; 422 for anything else.
fn history_param(uri: &axum::http::Uri) -> Result<bool, Problem> {
    let axum::extract::Query(pairs) =
        axum::extract::Query::<Vec<(String, String)>>::try_from_uri(uri).map_err(|e| {
            Problem::bad_request(format!("unreadable query string: {}", e.body_text()))
        })?;
    match pairs
        .iter()
        .filter(|(k, _)| k == "history")
        .map(|(_, v)| v.as_str())
        .next_back()
    {
        None | Some("summary") => Ok(false),
        Some("full") => Ok(true),
        Some(other) => {
            let mut shown = other.to_string();
            shown.truncate(64);
            Err(Problem::validation(format!(
                "history must be 'summary' or 'full' (got '{shown}')"
            ))
            .with("parameter", "history".into()))
        }
    }
}

/// `GET /v1/training-jobs/{id}/events`: a continuous stream of server-sent events carrying the job view.
///
/// The first event is the job's current state; then one `progress` event whenever its iteration or
/// status changes (the queue notifies every recorded progress row, and the stream re-reads the job at
/// least every 500 ms), a keep-alive comment every 10 s (`Settings::events_keep_alive`) while nothing changes, and one final `end`
/// event once the job is succeeded, failed or cancelled, after which the stream closes. Event ids are
/// `<iteration>-<status>`: a client reconnecting with `Last-Event-ID` gets only newer states, and one
/// that already saw the terminal state gets 204 (which tells EventSource to stop).
pub async fn events(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
    headers: HeaderMap,
    uri: axum::http::Uri,
) -> Result<Response, Problem> {
    let full = history_param(&uri)?;
    let last = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let job = lookup(&app, &who, &id)?;
    if job.status.has_ended() && last.as_deref() == Some(event_id(&job).as_str()) {
        return Ok(StatusCode::NO_CONTENT.into_response());
    }
    let keep_alive = app.settings.events_keep_alive;
    let state = EventStream {
        changes: Some(app.queue.subscribe()),
        shutting_down: app.shutting_down.subscribe(),
        app,
        id,
        last,
        first: true,
        done: false,
        full,
    };
    let stream = futures_util::stream::unfold(state, |mut st| async move {
        let ev = st.next().await?;
        Some((Ok::<Event, std::convert::Infallible>(ev), st))
    });
    let sse = Sse::new(stream).keep_alive(KeepAlive::new().interval(keep_alive).text("keep-alive"));
    Ok(([(header::CACHE_CONTROL, "no-cache")], sse).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn req(body: Value) -> Result<TrainingRequest, String> {
        let r: TrainingRequest = serde_json::from_value(body).map_err(|e| e.to_string())?;
        r.validate().map(|_| r)
    }

    #[test]
    fn issue_example_is_valid_and_schedule_lookup() {
        let r = req(
            json!({"meshes": ["a", "b"], "loss": "heat", "iterations": 10000,
            "schedule": [{"from_iteration": 0, "t": 0.1}, {"from_iteration": 5000, "t": 0.01}],
            "vertices_per_step": 1500, "learning_rate": 0.001, "seed": 1}),
        )
        .unwrap();
        assert_eq!(schedule_t(&r.schedule, 0), Some(0.1));
        assert_eq!(schedule_t(&r.schedule, 4999), Some(0.1));
        assert_eq!(schedule_t(&r.schedule, 5000), Some(0.01));
        assert_eq!(schedule_t(&r.schedule, 9999), Some(0.01));
    }

    #[test]
    fn bad_requests_are_refused_with_a_reason() {
        let base = json!({"meshes": ["a", "b"], "iterations": 100});
        assert!(req(base.clone()).is_ok());
        let cases = [
            (json!({"meshes": ["a"], "iterations": 100}), "two meshes"),
            (json!({"meshes": ["a", "b"], "iterations": 0}), "iterations"),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "schedule": [{"from_iteration": 5, "t": 0.1}]}),
                "from_iteration 0",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "schedule": [{"from_iteration": 0, "t": 0.1}, {"from_iteration": 0, "t": 0.01}]}),
                "increasing",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "schedule": [{"from_iteration": 0, "t": -1.0}]}),
                "positive",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "schedule": [{"from_iteration": 0, "t": 0.1}, {"from_iteration": 100, "t": 0.01}]}),
                "below iterations",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "learning_rate": 0.0}),
                "learning_rate",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "loss": "l2"}),
                "unknown variant",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "bogus": 1}),
                "unknown field",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "name": "../x"}),
                "name",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "loss": "supervised"}),
                "\"ground_truth\": \"identity\"",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "loss": "geodesic", "ground_truth": "identity"}),
                "only used by loss 'supervised'",
            ),
            (
                json!({"meshes": ["a", "b"], "iterations": 100, "loss": "supervised", "ground_truth": "vts"}),
                "unknown variant",
            ),
        ];
        let sup = req(
            json!({"meshes": ["a", "b"], "iterations": 100, "loss": "supervised",
            "ground_truth": "identity"}),
        )
        .unwrap();
        assert_eq!(sup.ground_truth, Some(GroundTruth::Identity));
        // the stored spec of a job without it reads back (old rows) and writes no field
        let heat = req(json!({"meshes": ["a", "b"], "iterations": 100})).unwrap();
        assert!(serde_json::to_value(&heat)
            .unwrap()
            .get("ground_truth")
            .is_none());
        for (body, needle) in cases {
            let e = req(body.clone()).unwrap_err();
            assert!(e.contains(needle), "{body}: {e}");
        }
    }
}
