//! `/v1/correspondences`: dense maps between uploaded meshes (JSON naming mesh ids, or a multipart
//! one-shot with `source` and `target` files), `.npy` output, large requests as jobs, GLB visualization.

use super::body::{JsonOrMultipart, Parts};
use super::meshes;
use crate::cancel::Cancel;
use crate::service::access::Principal;
use crate::service::blobs::keys;
use crate::service::engine::{self, Capability, MatchOptions};
use crate::service::problem::Problem;
use crate::service::state::model_ref;
use crate::service::state::{valid_id, AppState};
use crate::service::store::{Enqueued, JobStatus, MeshRow, MeshStatus, ModelRow, NewJob};
use axum::extract::{FromRequestParts, Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use serde::Deserialize;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

pub const KIND: &str = "correspondence";

/// The JSON body of `POST /v1/correspondences`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorrespondenceRequest {
    pub source: String,
    pub target: String,
    #[serde(default)]
    pub model: Option<String>,
    #[serde(default)]
    pub refine: Option<String>,
    #[serde(default)]
    pub direction: Option<String>,
    #[serde(default)]
    pub format: Option<String>,
    /// Weight of the orientation-aware term in the functional-map solve (0: plain least squares).
    #[serde(default)]
    pub fmap_orientation: Option<f64>,
    /// The source is a part of the target (a scan with holes or a cut); see [`check_partial_source`].
    #[serde(default)]
    pub partial_source: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Checked {
    pub refine: String,
    pub reverse: bool,
    pub npy: bool,
    /// See [`check_fmap_orientation`]; `None` (the model's own solve) unless the request gives it.
    pub fmap_orientation: Option<f64>,
    /// See [`check_partial_source`]; `false` unless the request gives it.
    pub partial_source: bool,
}

pub use crate::service::engine::MAX_FMAP_ORIENTATION;

/// Validate the orientation-aware solve's weight (absent: the solve the model was trained with).
pub fn check_fmap_orientation(w: Option<f64>) -> Result<Option<f64>, Problem> {
    match w {
        None => Ok(None),
        Some(w) if (0.0..=MAX_FMAP_ORIENTATION).contains(&w) => Ok(Some(w)),
        Some(w) => Err(Problem::validation(format!(
            "fmap_orientation must be a number from 0 to {MAX_FMAP_ORIENTATION} (got {w})"
        ))),
    }
}

/// A partial source is mapped into the whole it is a part of: its upload is preprocessed again at the
/// target's area and the functional map solved as the pullback (docs/RESULTS.md "Partial sources at
/// the whole's scale, solved as the pullback"). Only in the direction source-to-target: the whole has
/// no map into a part of it.
pub fn check_partial_source(partial: bool, reverse: bool) -> Result<bool, Problem> {
    if partial && reverse {
        return Err(Problem::validation(
            "partial_source maps the source (a part) into the target (the whole): direction must \
             be 'source-to-target'",
        ));
    }
    Ok(partial)
}

/// A multipart boolean field: `true` or `false`.
fn parse_bool(name: &str, text: Option<&str>) -> Result<bool, Problem> {
    match text {
        None | Some("false") => Ok(false),
        Some("true") => Ok(true),
        Some(t) => Err(Problem::validation(format!(
            "{name} must be 'true' or 'false' (got '{t}')"
        ))),
    }
}

/// The representations of a map: JSON (the whole record) or NumPy's `.npy` (the map alone, 1-D uint32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapFormat {
    Json,
    Npy,
}

pub const NPY: &str = "application/x-npy";
pub const JSON: &str = "application/json";

impl MapFormat {
    pub fn media_type(self) -> &'static str {
        match self {
            MapFormat::Json => JSON,
            MapFormat::Npy => NPY,
        }
    }
}

/// An explicit `format` (the request's field or `?format=`): `json` or `npy`.
pub fn parse_format(format: &str) -> Result<MapFormat, Problem> {
    match format {
        "json" => Ok(MapFormat::Json),
        "npy" => Ok(MapFormat::Npy),
        f => Err(Problem::validation(format!(
            "format must be 'json' or 'npy' (got '{f}')"
        ))),
    }
}

/// What an `Accept` header (RFC 9110 section 12.5.1) allows of the map's two media types: for each, the
/// weight and the specificity (3 `type/subtype`, 2 `type/*`, 1 `*/*`) of the most specific media range
/// that matches it. A type no range matches has weight 0 (not acceptable); so has one whose most
/// specific range says `q=0`, whatever less specific ranges say (`application/json;q=0, */*` allows
/// only .npy). Media-type parameters other than `q` are ignored; elements that are not a media range
/// (`garbage`, `text`) or carry a malformed weight are skipped. No header, or an empty one, allows
/// everything.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Acceptable {
    json: (f32, u8),
    npy: (f32, u8),
}

impl Acceptable {
    pub fn parse(accept: Option<&str>) -> Acceptable {
        let Some(text) = accept.filter(|a| !a.trim().is_empty()) else {
            return Acceptable {
                json: (1.0, 0),
                npy: (1.0, 0),
            };
        };
        let mut json = (0.0f32, 0u8);
        let mut npy = (0.0f32, 0u8);
        for element in text.split(',') {
            let mut params = element.split(';');
            let range = params.next().unwrap_or("").trim().to_ascii_lowercase();
            let Some((ty, sub)) = range.split_once('/') else {
                continue;
            };
            let (ty, sub) = (ty.trim(), sub.trim());
            if ty.is_empty() || sub.is_empty() || (ty == "*" && sub != "*") {
                continue;
            }
            let mut q = Some(1.0f32);
            for p in params {
                if let Some((k, v)) = p.split_once('=') {
                    if k.trim().eq_ignore_ascii_case("q") {
                        q = parse_qvalue(v.trim());
                        // the weight ends the media type's parameters (accept-ext follows)
                        break;
                    }
                }
            }
            let Some(q) = q else { continue };
            for (media, slot) in [(JSON, &mut json), (NPY, &mut npy)] {
                let (mt, ms) = media.split_once('/').expect("a media type");
                let specificity = if ty == "*" {
                    1
                } else if ty == mt && sub == "*" {
                    2
                } else if ty == mt && sub == ms {
                    3
                } else {
                    continue;
                };
                // the most specific range decides; among equally specific ones, the highest weight
                if specificity > slot.1 || (specificity == slot.1 && q > slot.0) {
                    *slot = (q, specificity);
                }
            }
        }
        Acceptable { json, npy }
    }

    fn of(&self, f: MapFormat) -> (f32, u8) {
        match f {
            MapFormat::Json => self.json,
            MapFormat::Npy => self.npy,
        }
    }

    pub fn allows(&self, f: MapFormat) -> bool {
        self.of(f).0 > 0.0
    }

    /// The acceptable format among `offered` with the highest weight; on a tie the one named more
    /// specifically, then the first offered.
    pub fn choose(&self, offered: &[MapFormat]) -> Option<MapFormat> {
        let mut best: Option<(MapFormat, (f32, u8))> = None;
        for &f in offered {
            let w = self.of(f);
            if w.0 <= 0.0 {
                continue;
            }
            if best.is_none_or(|(_, b)| w.0 > b.0 || (w.0 == b.0 && w.1 > b.1)) {
                best = Some((f, w));
            }
        }
        best.map(|(f, _)| f)
    }
}

/// A qvalue: `0` to `1` with at most three decimals (RFC 9110 section 12.4.2); `None` if malformed.
fn parse_qvalue(v: &str) -> Option<f32> {
    let (int, frac) = v.split_once('.').unwrap_or((v, ""));
    let ok = matches!(int, "0" | "1")
        && frac.len() <= 3
        && frac.bytes().all(|b| b.is_ascii_digit())
        && (int == "0" || frac.bytes().all(|b| b == b'0'));
    ok.then(|| v.parse::<f32>().ok()).flatten()
}

/// 406 for an Accept header that allows neither of the map's media types.
pub fn not_acceptable(accept: Option<&str>) -> Problem {
    Problem::new(
        StatusCode::NOT_ACCEPTABLE,
        "not-acceptable",
        format!(
            "Accept '{}' allows neither {JSON} nor {NPY}: a correspondence is answered as one of \
             these (or name one with format=json or format=npy)",
            accept.unwrap_or("")
        ),
    )
    .with("acceptable", json!([JSON, NPY]))
}

/// The format of a map's answer: an explicit `format` wins; else the one Accept weighs highest (JSON on
/// a tie); 406 when Accept allows neither.
pub fn map_format(format: Option<&str>, accept: Option<&str>) -> Result<MapFormat, Problem> {
    if let Some(f) = format {
        return parse_format(f);
    }
    Acceptable::parse(accept)
        .choose(&[MapFormat::Json, MapFormat::Npy])
        .ok_or_else(|| not_acceptable(accept))
}

/// The request's Accept header, all its lines joined (a list may be split over several); not UTF-8 is
/// read lossily (what is left names no media type of ours, so it ends in a 406).
pub fn accept_header(headers: &HeaderMap) -> Option<String> {
    let lines: Vec<String> = headers
        .get_all(header::ACCEPT)
        .iter()
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
        .collect();
    (!lines.is_empty()).then(|| lines.join(", "))
}

/// `?format=` of a request's query as an extractor (see [`query_format`]).
pub struct FormatQuery(pub Option<String>);

impl<S: Send + Sync> FromRequestParts<S> for FormatQuery {
    type Rejection = Problem;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        _: &S,
    ) -> Result<Self, Problem> {
        query_format(&parts.uri).map(FormatQuery)
    }
}

/// `?format=` of a request's query (the last one given); 400 for a query that cannot be read.
pub fn query_format(uri: &axum::http::Uri) -> Result<Option<String>, Problem> {
    let Query(pairs) = Query::<Vec<(String, String)>>::try_from_uri(uri)
        .map_err(|e| Problem::bad_request(format!("unreadable query string: {}", e.body_text())))?;
    Ok(pairs
        .into_iter()
        .filter(|(k, _)| k == "format")
        .map(|(_, v)| v)
        .next_back())
}

/// The body's `format` field and the query's `?format=`: either, or both when they agree.
fn explicit_format(body: Option<&str>, query: Option<&str>) -> Result<Option<String>, Problem> {
    match (body, query) {
        (Some(b), Some(q)) if b != q => Err(Problem::validation(format!(
            "the body's format '{b}' and the query's format '{q}' disagree"
        ))),
        (b, q) => Ok(b.or(q).map(str::to_string)),
    }
}

/// Validate the options; `format` is the explicit one (body field or query), `accept` the Accept header.
pub fn check_options(
    refine: Option<&str>,
    direction: Option<&str>,
    format: Option<&str>,
    accept: Option<&str>,
) -> Result<Checked, Problem> {
    // the same default as `match` (docs/RESULTS.md "One refinement default")
    let refine = refine.unwrap_or(crate::correspond::DEFAULT_REFINE.name());
    if crate::correspond::Refine::from_name(refine).is_none() {
        return Err(Problem::validation(format!(
            "refine must be 'none', 'zoomout' or 'zoomout-select' (got '{refine}')"
        )));
    }
    let reverse = match direction.unwrap_or("source-to-target") {
        "source-to-target" => false,
        "target-to-source" => true,
        d => {
            return Err(Problem::validation(format!(
                "direction must be 'source-to-target' or 'target-to-source' (got '{d}')"
            )))
        }
    };
    let npy = map_format(format, accept)? == MapFormat::Npy;
    Ok(Checked {
        refine: refine.to_string(),
        reverse,
        npy,
        fmap_orientation: None,
        partial_source: false,
    })
}

/// `POST /v1/correspondences`: a JSON body naming two ready meshes, or a multipart one-shot with the
/// two mesh files (the query's `?format=` is read, and refused, before the body).
pub async fn create(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    headers: HeaderMap,
    FormatQuery(query): FormatQuery,
    body: JsonOrMultipart<CorrespondenceRequest>,
) -> Result<Response, Problem> {
    let accept = accept_header(&headers);
    let (accept, query) = (accept.as_deref(), query.as_deref());
    let asked = match body {
        JsonOrMultipart::Multipart(parts) => {
            read_multipart(&app, &who, parts, accept, query).await?
        }
        JsonOrMultipart::Json(body) => read_json(&app, &who, body, accept, query)?,
    };
    let model = pick_model(&app, &who, asked.model.clone())?;
    if !engine::available(Capability::Match) {
        return Err(Problem::unavailable_in_build(Capability::Match.describe()));
    }
    let total = (asked.source.vertices + asked.target.vertices) as usize;
    if total > app.settings.sync_budget_vertices {
        return enqueue_correspondence(&app, &who, &asked, &model);
    }
    let matched = compute(&app, &asked, &model).await?;
    store_and_answer(&app, &who, &asked, &model, matched).await
}

/// A correspondence request's two ready meshes, the model it names and its checked options: from a
/// multipart body (two mesh files, uploaded and preprocessed first) or a JSON body (two mesh ids).
struct Asked {
    source: MeshRow,
    target: MeshRow,
    model: Option<String>,
    checked: Checked,
}

async fn read_multipart(
    app: &AppState,
    who: &Principal,
    mut parts: Parts,
    accept: Option<&str>,
    query: Option<&str>,
) -> Result<Asked, Problem> {
    let mut checked = check_options(
        parts.text("refine").as_deref(),
        parts.text("direction").as_deref(),
        explicit_format(parts.text("format").as_deref(), query)?.as_deref(),
        accept,
    )?;
    checked.fmap_orientation = check_fmap_orientation(
        parts
            .text("fmap_orientation")
            .map(|t| {
                t.parse::<f64>().map_err(|_| {
                    Problem::validation(format!("fmap_orientation must be a number (got '{t}')"))
                })
            })
            .transpose()?,
    )?;
    checked.partial_source = check_partial_source(
        parse_bool("partial_source", parts.text("partial_source").as_deref())?,
        checked.reverse,
    )?;
    let model = parts.text("model");
    let (Some(s), Some(t)) = (parts.take("source"), parts.take("target")) else {
        return Err(Problem::validation(
            "the multipart body needs the parts 'source' and 'target' (mesh files)",
        ));
    };
    let (s, _) = meshes::register_upload(app, &who.tenant, s).await?;
    let (t, _) = meshes::register_upload(app, &who.tenant, t).await?;
    Ok(Asked {
        source: wait_ready(app, who, &s.id).await?,
        target: wait_ready(app, who, &t.id).await?,
        model,
        checked,
    })
}

fn read_json(
    app: &AppState,
    who: &Principal,
    body: CorrespondenceRequest,
    accept: Option<&str>,
    query: Option<&str>,
) -> Result<Asked, Problem> {
    let mut checked = check_options(
        body.refine.as_deref(),
        body.direction.as_deref(),
        explicit_format(body.format.as_deref(), query)?.as_deref(),
        accept,
    )?;
    checked.fmap_orientation = check_fmap_orientation(body.fmap_orientation)?;
    checked.partial_source = check_partial_source(body.partial_source, checked.reverse)?;
    Ok(Asked {
        source: ready_mesh(app, who, &body.source)?,
        target: ready_mesh(app, who, &body.target)?,
        model: body.model,
        checked,
    })
}

/// The model a request names (one its tenant may use), or the default.
fn pick_model(app: &AppState, who: &Principal, model: Option<String>) -> Result<ModelRow, Problem> {
    match model {
        Some(m) => {
            if !valid_id(&m) {
                return Err(Problem::validation(format!("unknown model '{m}'")));
            }
            app.store
                .get_model(&m)
                .map_err(Problem::from_error)?
                .filter(|row| who.sees_model(&row.tenant))
                .ok_or_else(|| Problem::validation(format!("unknown model '{m}'")))
        }
        None => app
            .store
            .default_model()
            .map_err(Problem::from_error)?
            .ok_or_else(|| {
                Problem::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "no-default-model",
                    "no default model is registered",
                )
            }),
    }
}

/// Over the synchronous budget: the correspondence as a job to poll at `/v1/correspondences/{id}`
/// (202 with its location).
fn enqueue_correspondence(
    app: &AppState,
    who: &Principal,
    asked: &Asked,
    model: &ModelRow,
) -> Result<Response, Problem> {
    let (source, target, checked) = (&asked.source, &asked.target, &asked.checked);
    if !app.queue.has_runner(KIND) {
        return Err(Problem::unavailable_in_build("asynchronous correspondence"));
    }
    let id = uuid::Uuid::new_v4().simple().to_string();
    let spec = json!({"source": source.id, "target": target.id, "model": model.id,
                          "refine": checked.refine, "reverse": checked.reverse,
                          "fmap_orientation": checked.fmap_orientation,
                          "partial_source": checked.partial_source,
                          "source_vertices": source.vertices, "target_vertices": target.vertices});
    let job = NewJob {
        id: &id,
        kind: KIND,
        spec: &spec,
        iterations: 0,
        tenant: &who.tenant,
        model_name: None,
    };
    let enqueued = app
        .store
        .enqueue(&job, app.settings.max_queued_jobs)
        .map_err(Problem::from_error)?;
    let Enqueued::Queued(row) = enqueued else {
        return Err(Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            "too-many-requests",
            "the job queue is full",
        )
        .retry_after(30));
    };
    app.store
        .insert_correspondence(&id, &who.tenant)
        .map_err(Problem::from_error)?;
    app.queue.notify_enqueued();
    let loc = format!("/v1/correspondences/{id}");
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, loc)],
        Json(json!({"id": row.id, "status": row.status})),
    )
        .into_response())
}

/// The map, computed on a correspondence slot off the async workers (503 when none frees up in
/// time); stopped at its next step when the request is dropped.
async fn compute(
    app: &AppState,
    asked: &Asked,
    model: &ModelRow,
) -> Result<engine::Matched, Problem> {
    let (source, target, checked) = (&asked.source, &asked.target, &asked.checked);
    let permit = tokio::time::timeout(
        app.settings.match_wait,
        app.match_slots.clone().acquire_owned(),
    )
    .await
    .map_err(|_| {
        Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "busy",
            "all correspondence slots are busy; retry shortly",
        )
        .retry_after(app.settings.match_wait.as_secs().max(1))
    })?
    .map_err(|_| Problem::internal("shutting down"))?;
    let source_ref = engine::ShapeRef {
        mesh_id: source.id.clone(),
        key: keys::shape(&source.id),
    };
    let target_ref = engine::ShapeRef {
        mesh_id: target.id.clone(),
        key: keys::shape(&target.id),
    };
    let model_ref = model_ref(model);
    let cache = app.match_cache.clone();
    let blobs = app.blobs.clone();
    let opts = MatchOptions {
        refine: checked.refine.clone(),
        reverse: checked.reverse,
        fmap_orientation: checked.fmap_orientation,
        partial_source: checked.partial_source.then(|| engine::PartialUpload {
            key: keys::upload(&source.id),
            hint: meshes::format_of(source),
        }),
        cancel: Cancel::new(),
    };
    let span = tracing::info_span!("matching", source = %source.id, target = %target.id, model = %model.id);
    let start = Instant::now();
    // The slot goes with the computation, not with this request, so the concurrency limit holds for
    // work actually running. When the request times out (the timeout layer drops this future) or
    // its client goes away, `stop` is dropped and the computation stops at its next step; what it
    // finished for the cache (shapes, features: shared with other requests) stays there.
    let stop = opts.cancel.on_drop();
    let matched = tokio::task::spawn_blocking(move || {
        let _slot = permit;
        let _e = span.enter();
        let r =
            engine::correspond_cached(&cache, &*blobs, &model_ref, &source_ref, &target_ref, &opts);
        if matches!(r, Err(engine::EngineError::Cancelled)) {
            metrics::counter!("heatcorr_correspondences_cancelled_total").increment(1);
        }
        r
    })
    .await
    .map_err(|_| Problem::internal("matching failed unexpectedly"))?
    .map_err(meshes::engine_problem)?;
    stop.disarm();
    metrics::histogram!("heatcorr_match_duration_seconds").record(start.elapsed().as_secs_f64());
    Ok(matched)
}

/// The answer to a computed correspondence: stored (the JSON result and its record), then sent as
/// JSON or `.npy`.
async fn store_and_answer(
    app: &AppState,
    who: &Principal,
    asked: &Asked,
    model: &ModelRow,
    matched: engine::Matched,
) -> Result<Response, Problem> {
    let (source, target, checked) = (&asked.source, &asked.target, &asked.checked);
    let id = uuid::Uuid::new_v4().simple().to_string();
    let (sv, tv) = if checked.reverse {
        (target.vertices, source.vertices)
    } else {
        (source.vertices, target.vertices)
    };
    let npy = checked.npy.then(|| engine::npy_u32(&matched.map));
    let mut body = json!({
        "id": id,
        "map": matched.map,
        "confidence": matched.confidence,
        "source": source.id,
        "target": target.id,
        "source_vertices": sv,
        "target_vertices": tv,
        "direction": if checked.reverse { "target-to-source" } else { "source-to-target" },
        "refine": checked.refine,
        "fmap_orientation": matched.fmap_orientation,
        "partial_source": checked.partial_source,
        "model": model.id,
        "timings_ms": matched.timings_ms,
        "feature_cache": matched.feature_cache,
        "precision": matched.precision,
        "status": "succeeded",
    });
    if let Some(sel) = &matched.selection {
        body["selection"] = json!(sel);
    }
    // One serialisation for the stored result and the answer; the durable write (fsync) off the
    // async workers.
    let key = keys::correspondence(&id);
    let blobs = app.blobs.clone();
    let json_bytes = tokio::task::spawn_blocking(move || {
        let bytes = serde_json::to_vec(&body).map_err(Problem::from_error)?;
        blobs
            .put(&key, &bytes)
            .map_err(|e| Problem::from_blob("storing the result", &e))?;
        Ok::<_, Problem>(bytes)
    })
    .await
    .map_err(|_| Problem::internal("storing the result failed unexpectedly"))??;
    if let Err(e) = app.store.insert_correspondence(&id, &who.tenant) {
        let _ = app.blobs.delete(&keys::correspondence(&id));
        return Err(Problem::from_error(e));
    }
    let loc = format!("/v1/correspondences/{id}");
    let (content_type, bytes) = match npy {
        Some(n) => (NPY, n),
        None => (JSON, json_bytes),
    };
    Ok((
        StatusCode::OK,
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (header::LOCATION, loc),
            (header::VARY, "accept".to_string()),
        ],
        bytes,
    )
        .into_response())
}

fn ready_mesh(app: &AppState, who: &Principal, id: &str) -> Result<MeshRow, Problem> {
    let m = meshes::lookup(app, who, id)
        .map_err(|_| Problem::validation(format!("unknown mesh '{id}'")))?;
    match m.status {
        MeshStatus::Ready => Ok(m),
        MeshStatus::Failed => Err(Problem::validation(format!(
            "mesh '{id}' failed preprocessing: {}",
            m.error.unwrap_or_default()
        ))),
        MeshStatus::Preprocessing => Err(Problem::conflict(format!(
            "mesh '{id}' is preprocessing; retry when it is ready"
        ))
        .retry_after(1)),
    }
}

/// Wait (bounded by the request timeout) for a just-uploaded mesh to finish preprocessing.
/// Woken when any preprocessing ends (a 50 ms poll before added 25 ms to such a request on average);
/// the store is read after the wake-up is registered, so an end in between is not missed.
async fn wait_ready(app: &AppState, who: &Principal, id: &str) -> Result<MeshRow, Problem> {
    loop {
        let finished = app.mesh_finished.notified();
        tokio::pin!(finished);
        finished.as_mut().enable();
        let m = meshes::lookup(app, who, id)?;
        if m.status != MeshStatus::Preprocessing {
            return ready_mesh(app, who, id);
        }
        // the timeout bounds the wait where no end will be announced (a mesh deleted meanwhile)
        let _ = tokio::time::timeout(Duration::from_secs(1), finished).await;
    }
}

/// The owner of correspondence `id`: its record, or for a job its submitter; results stored before
/// owners were recorded belong to the unnamed tenant. `None`: no such correspondence.
fn owner(app: &AppState, id: &str) -> Result<Option<String>, Problem> {
    let internal = Problem::from_error::<crate::service::store::StoreError>;
    if let Some(t) = app.store.correspondence_owner(id).map_err(internal)? {
        return Ok(Some(t));
    }
    if let Some(j) = app.store.get_job(id).map_err(internal)? {
        return Ok((j.kind == KIND).then_some(j.tenant));
    }
    let stored = app
        .blobs
        .get(&keys::correspondence(id))
        .map_err(|e| Problem::from_blob("reading the result", &e))?;
    Ok(stored.map(|_| String::new()))
}

fn stored(app: &AppState, who: &Principal, id: &str) -> Result<Value, Problem> {
    if !valid_id(id) || !owner(app, id)?.is_some_and(|t| who.sees(&t)) {
        return Err(Problem::not_found("correspondence", id));
    }
    let read = || {
        app.blobs
            .get(&keys::correspondence(id))
            .map_err(|e| Problem::from_blob("reading the result", &e))
    };
    if let Some(bytes) = read()? {
        return serde_json::from_slice(&bytes).map_err(Problem::from_error);
    }
    match app.store.get_job(id).map_err(Problem::from_error)? {
        Some(j) if j.kind == KIND => {
            // a job that ended between the two reads stored its result before it ended
            if j.status == JobStatus::Succeeded {
                if let Some(bytes) = read()? {
                    return serde_json::from_slice(&bytes).map_err(Problem::from_error);
                }
            }
            Ok(json!({"id": j.id, "status": j.status, "error": j.error}))
        }
        _ => Err(Problem::not_found("correspondence", id)),
    }
}

/// `GET /v1/correspondences/{id}`: the stored result as JSON or `.npy` (by `?format=`, else by
/// Accept), or, while it is a job, the job's JSON status. A request that allows only `.npy` of a job
/// without a map yet gets 409 (with Retry-After while it is queued or running); one whose Accept
/// allows neither JSON nor `.npy` gets 406.
pub async fn get_one(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
    headers: HeaderMap,
    uri: axum::http::Uri,
) -> Result<Response, Problem> {
    let accept = accept_header(&headers);
    let explicit = query_format(&uri)?
        .as_deref()
        .map(parse_format)
        .transpose()?;
    let acceptable = Acceptable::parse(accept.as_deref());
    let record = stored(&app, &who, &id)?;
    let Some(map) = record["map"].as_array() else {
        // a job: only its JSON status exists yet
        let npy_only = match explicit {
            Some(f) => f == MapFormat::Npy,
            None => !acceptable.allows(MapFormat::Json),
        };
        if !npy_only {
            return Ok(([(header::VARY, "accept")], Json(record)).into_response());
        }
        if explicit.is_none() && !acceptable.allows(MapFormat::Npy) {
            return Err(not_acceptable(accept.as_deref()));
        }
        let status = record["status"].as_str().unwrap_or("").to_string();
        let p = if matches!(status.as_str(), "queued" | "running") {
            Problem::conflict(format!(
                "correspondence '{id}' is {status}: its map is not ready yet (retry, or accept \
                 {JSON} for the job's status)"
            ))
            .retry_after(1)
        } else {
            let why = record["error"].as_str().unwrap_or("no map was stored");
            Problem::conflict(format!(
                "correspondence '{id}' is {status} and has no map: {why}"
            ))
        };
        // `status` is the problem's own (the HTTP status, RFC 9457): the job's is an extension
        return Err(p.with("job_status", json!(status)));
    };
    let format = match explicit {
        Some(f) => f,
        None => acceptable
            .choose(&[MapFormat::Json, MapFormat::Npy])
            .ok_or_else(|| not_acceptable(accept.as_deref()))?,
    };
    match format {
        MapFormat::Json => Ok(([(header::VARY, "accept")], Json(record)).into_response()),
        MapFormat::Npy => {
            let map = map
                .iter()
                .map(|v| {
                    v.as_u64()
                        .and_then(|v| u32::try_from(v).ok())
                        .ok_or_else(|| Problem::internal("corrupt correspondence record"))
                })
                .collect::<Result<Vec<u32>, Problem>>()?;
            Ok((
                [(header::CONTENT_TYPE, NPY), (header::VARY, "accept")],
                engine::npy_u32(&map),
            )
                .into_response())
        }
    }
}

/// `DELETE /v1/correspondences/{id}`: the result file, its record and, for an asynchronous one, its
/// job (a queued one is cancelled; a running one is refused with 409 until it ends).
pub async fn remove(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<StatusCode, Problem> {
    let c = stored(&app, &who, &id)?;
    if c["status"] == "running" {
        return Err(Problem::conflict(format!(
            "correspondence '{id}' is being computed; delete it when it has ended"
        ))
        .retry_after(5));
    }
    delete_correspondence(&app, &id).map_err(Problem::from_error)?;
    Ok(StatusCode::NO_CONTENT)
}

/// Delete a correspondence: result file, record, job.
pub fn delete_correspondence(
    app: &AppState,
    id: &str,
) -> Result<(), crate::service::store::StoreError> {
    if let Some(j) = app.store.get_job(id)? {
        if j.kind == KIND {
            // a queued job is cancelled at once; the runner of one that started meanwhile finds the
            // record gone and stores nothing
            app.store.request_cancel(id)?;
            app.store.delete_finished_job(id)?;
        }
    }
    app.store.delete_correspondence(id)?;
    let _ = app.blobs.delete(&keys::correspondence(id));
    Ok(())
}

/// The source and target uploads (in the map's direction), the map, and the page's title.
type SceneInputs = (Vec<u8>, Vec<u8>, Vec<u32>, String);

/// What the visualization and the viewer draw: source and target uploads (in the map's direction)
/// and the map, after the same tenancy check as every correspondence route.
fn scene_inputs(app: &AppState, who: &Principal, id: &str) -> Result<SceneInputs, Problem> {
    let c = stored(app, who, id)?;
    let Some(map) = c["map"].as_array() else {
        return Err(Problem::conflict(format!(
            "correspondence '{id}' has no result yet"
        )));
    };
    let map: Vec<u32> = map
        .iter()
        .filter_map(|v| v.as_u64())
        .map(|v| v as u32)
        .collect();
    let (s, t) = (
        c["source"].as_str().unwrap_or(""),
        c["target"].as_str().unwrap_or(""),
    );
    let (s, t) = if c["direction"] == "target-to-source" {
        (t, s)
    } else {
        (s, t)
    };
    if !valid_id(s) || !valid_id(t) {
        return Err(Problem::internal("corrupt correspondence record"));
    }
    let upload = |m: &str, what: &str| {
        app.blobs
            .get(&keys::upload(m))
            .map_err(|e| Problem::from_blob("reading the upload", &e))?
            .ok_or_else(|| Problem::conflict(format!("the {what} mesh was deleted")))
    };
    let (su, tu) = (upload(s, "source")?, upload(t, "target")?);
    let title = format!("correspondence {id}: mesh {s} \u{2192} mesh {t}");
    Ok((su, tu, map, title))
}

pub async fn visualization(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let (su, tu, map, _) = scene_inputs(&app, &who, &id)?;
    let glb = tokio::task::spawn_blocking(move || engine::visualization_glb(&su, &tu, &map))
        .await
        .map_err(|_| Problem::internal("visualization failed unexpectedly"))?
        .map_err(meshes::engine_problem)?;
    Ok(([(header::CONTENT_TYPE, "model/gltf-binary")], glb).into_response())
}

/// `GET /v1/correspondences/{id}/view`: the viewer page (`crate::service::viewer`), source and target
/// side by side coloured by the map, everything inlined: the page makes no further request, so it
/// works where bearer tokens are required (a browser would not send the header for sub-requests).
pub async fn view(
    State(app): State<AppState>,
    Extension(who): Extension<Principal>,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let (su, tu, map, title) = scene_inputs(&app, &who, &id)?;
    let html = tokio::task::spawn_blocking(move || engine::viewer_html(&su, &tu, &map, &title))
        .await
        .map_err(|_| Problem::internal("the viewer failed unexpectedly"))?
        .map_err(meshes::engine_problem)?;
    Ok((
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (
                header::CONTENT_SECURITY_POLICY,
                crate::service::viewer::CONTENT_SECURITY_POLICY,
            ),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        html,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_default_and_refuse() {
        let c = check_options(None, None, None, None).unwrap();
        assert_eq!(
            c,
            Checked {
                refine: crate::correspond::DEFAULT_REFINE.name().into(),
                reverse: false,
                npy: false,
                fmap_orientation: None,
                partial_source: false,
            }
        );
        assert!(
            check_options(None, None, None, Some("application/x-npy"))
                .unwrap()
                .npy
        );
        assert!(
            !check_options(None, None, Some("json"), Some("application/x-npy"))
                .unwrap()
                .npy
        );
        assert!(
            check_options(None, Some("target-to-source"), None, None)
                .unwrap()
                .reverse
        );
        assert_eq!(
            check_options(Some("icp"), None, None, None)
                .unwrap_err()
                .status,
            StatusCode::UNPROCESSABLE_ENTITY
        );
        assert!(check_options(None, Some("sideways"), None, None).is_err());
        assert!(check_options(None, None, Some("csv"), None).is_err());
        assert_eq!(check_fmap_orientation(None).unwrap(), None);
        assert_eq!(check_fmap_orientation(Some(100.0)).unwrap(), Some(100.0));
        for bad in [-1.0, f64::NAN, f64::INFINITY, 2e4] {
            assert_eq!(
                check_fmap_orientation(Some(bad)).unwrap_err().status,
                StatusCode::UNPROCESSABLE_ENTITY,
                "{bad}"
            );
        }
        assert!(check_partial_source(true, false).unwrap());
        assert!(!check_partial_source(false, true).unwrap());
        let p = check_partial_source(true, true).unwrap_err();
        assert_eq!(p.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(!parse_bool("p", None).unwrap());
        assert!(parse_bool("p", Some("true")).unwrap());
        assert!(parse_bool("p", Some("yes")).is_err());
    }

    #[test]
    fn accept_is_negotiated_with_weights_and_wildcards() {
        use MapFormat::{Json, Npy};
        let pick = |a: Option<&str>| map_format(None, a).map_err(|p| p.status.as_u16());
        // no header, an empty one, wildcards: JSON, the default
        for a in [
            None,
            Some(""),
            Some("*/*"),
            Some("application/*"),
            Some("application/json"),
        ] {
            assert_eq!(pick(a), Ok(Json), "{a:?}");
        }
        for a in [
            "application/x-npy",
            "APPLICATION/X-NPY",
            "application/x-npy;q=0.9",
            "application/x-npy, */*;q=0.1",
            "application/x-npy, application/*",
            "application/json;q=0.5, application/x-npy",
            "application/json; charset=utf-8; q=0.2, application/x-npy; q=0.3",
            // the most specific range decides: json excluded, npy allowed by */*
            "application/json;q=0, */*",
            "text/html, application/x-npy;q=0.001",
        ] {
            assert_eq!(pick(Some(a)), Ok(Npy), "{a}");
        }
        // equal weights, equally specific: JSON; ranges over several header lines are joined
        assert_eq!(pick(Some("application/x-npy, application/json")), Ok(Json));
        assert_eq!(
            pick(Some("application/x-npy;q=0.5, application/*;q=0.5")),
            Ok(Npy)
        );
        // nothing acceptable: 406
        for a in [
            "text/html",
            "application/problem+json",
            "image/*",
            "application/json;q=0, application/x-npy;q=0",
            "*/*;q=0",
            "application/*;q=0, */*",
            "garbage",
            "application/json;q=2",
            "application/json;q=0.5000",
            "*/json",
        ] {
            assert_eq!(pick(Some(a)), Err(406), "{a}");
        }
        let p = not_acceptable(Some("text/html"));
        assert_eq!(p.kind, "not-acceptable");
        assert!(p.detail.contains("text/html"), "{}", p.detail);
        // an explicit format wins over Accept, and is checked
        assert_eq!(map_format(Some("npy"), Some("text/html")).unwrap(), Npy);
        assert_eq!(
            map_format(Some("json"), Some("application/x-npy")).unwrap(),
            Json
        );
        assert_eq!(
            map_format(Some("csv"), None).unwrap_err().status,
            StatusCode::UNPROCESSABLE_ENTITY
        );
        assert!(check_options(None, None, None, Some("text/html")).is_err());
        assert!(explicit_format(Some("npy"), Some("json")).is_err());
        assert_eq!(
            explicit_format(Some("npy"), Some("npy"))
                .unwrap()
                .as_deref(),
            Some("npy")
        );
        assert_eq!(
            explicit_format(None, Some("npy")).unwrap().as_deref(),
            Some("npy")
        );
        // qvalues
        for (v, q) in [
            ("1", Some(1.0)),
            ("1.000", Some(1.0)),
            ("0.125", Some(0.125)),
            ("0", Some(0.0)),
        ] {
            assert_eq!(parse_qvalue(v), q, "{v}");
        }
        for v in ["1.5", "-0.1", "0.1234", "", ".5", "0.x", "2"] {
            assert_eq!(parse_qvalue(v), None, "{v}");
        }
        // the query's format
        let uri = |s: &str| s.parse::<axum::http::Uri>().unwrap();
        assert_eq!(query_format(&uri("/v1/correspondences/x")).unwrap(), None);
        assert_eq!(
            query_format(&uri("/x?a=1&format=npy")).unwrap().as_deref(),
            Some("npy")
        );
        assert_eq!(
            query_format(&uri("/x?format=json&format=npy"))
                .unwrap()
                .as_deref(),
            Some("npy")
        );
    }
}
