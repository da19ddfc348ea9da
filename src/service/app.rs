//! Application state, the router with its layers, start-up (data directory, database, model registry,
//! recovery) and graceful shutdown.

use super::access::{Principal, Refusal, Tokens};
use super::blobs::{keys, Blobs};
use super::config::Settings;
use super::problem::{kind_for_status, Problem, PROBLEM_JSON};
use super::queue::{JobRunner, Queue};
use super::store::{now_rfc3339, ModelRow, Store};
use super::{routes, ServiceError};
use axum::body::Body;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::Router;
use metrics_exporter_prometheus::PrometheusHandle;
use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, OnceLock, RwLock};
use std::time::Instant;
use tokio::sync::Semaphore;
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::timeout::TimeoutLayer;
use tracing::Instrument;

use super::state::REQUEST_ID;
pub use super::state::{valid_id, App, AppState, ModelLoad, RequestId, DATA_DIR_LOCK};

/// One process-wide Prometheus recorder (several servers in one test process share it).
fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let buckets = [
                0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0,
            ];
            let recorder = metrics_exporter_prometheus::PrometheusBuilder::new()
                .set_buckets(&buckets)
                .expect("non-empty buckets")
                .build_recorder();
            let handle = recorder.handle();
            // If another recorder is already installed, metrics go there; /metrics then shows only ours.
            let _ = metrics::set_global_recorder(recorder);
            handle
        })
        .clone()
}

/// The router: every route of [`routes::table`], the fallback, and the layers.
pub fn router(app: AppState) -> Router {
    let mut r: Router<AppState> = Router::new();
    for route in routes::table() {
        r = r.route(route.path, route.handler);
    }
    let timeout = app.settings.request_timeout;
    let max_body = app.settings.max_body_bytes;
    r.fallback(fallback)
        .layer(middleware::from_fn_with_state(app.clone(), body_budget))
        .layer(middleware::from_fn_with_state(app.clone(), auth))
        .layer(DefaultBodyLimit::disable())
        .layer(RequestBodyLimitLayer::new(max_body))
        .layer(TimeoutLayer::with_status_code(
            StatusCode::SERVICE_UNAVAILABLE,
            timeout,
        ))
        .layer(middleware::from_fn(edge))
        .with_state(app)
}

async fn fallback(method: Method, uri: axum::http::Uri) -> Problem {
    Problem::new(
        StatusCode::NOT_FOUND,
        "not-found",
        format!("no route for {method} {}", uri.path()),
    )
}

/// Tokens ([`access`](super::access)): the caller of every request as a [`Principal`] extension
/// (the open principal when no token is configured), or 401 / 403 problem+json.
async fn auth(State(app): State<AppState>, mut req: Request, next: Next) -> Response {
    let authorization = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match app
        .tokens
        .authorize(req.method().as_str(), req.uri().path(), authorization)
    {
        Ok(p) => {
            req.extensions_mut()
                .insert(p.unwrap_or_else(Principal::open));
            next.run(req).await
        }
        Err(Refusal::Unauthenticated) => Problem::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "this request needs an API token: Authorization: Bearer <token>",
        )
        .into_response(),
        Err(Refusal::Forbidden(needed)) => Problem::new(
            StatusCode::FORBIDDEN,
            "forbidden",
            format!("this request needs a token with the '{needed}' scope"),
        )
        .into_response(),
    }
}

/// A bound on request-body bytes in flight: a request with a body reserves its `Content-Length` (or,
/// without one, the largest body allowed) until it is answered; past the bound, 503 with Retry-After,
/// so that concurrent uploads cannot take memory without limit.
async fn body_budget(State(app): State<AppState>, req: Request, next: Next) -> Response {
    let has_body = matches!(*req.method(), Method::POST | Method::PUT | Method::PATCH);
    if !has_body {
        return next.run(req).await;
    }
    let max = app.settings.max_body_bytes;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    let bytes = declared.unwrap_or(max).min(max);
    let kib = u32::try_from(bytes.div_ceil(1024)).unwrap_or(u32::MAX);
    let Ok(_reserved) = app.body_bytes.clone().try_acquire_many_owned(kib) else {
        return Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "busy",
            "too many request bodies are being received at once; retry shortly",
        )
        .retry_after(1)
        .into_response();
    };
    next.run(req).await
}

/// The outermost layer: request id (echoed), a tracing span, request metrics, and problem+json for
/// every error answer not produced by our handlers (fallbacks, 405, extractor rejections, 413, timeouts).
/// The request id is this layer's, not tower-http's `SetRequestId`, which keeps whatever a client sent:
/// here a client's id is echoed only when it is 1-200 printable ASCII bytes, else a UUID replaces it.
async fn edge(mut req: Request, next: Next) -> Response {
    let start = Instant::now();
    let id = req
        .headers()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 200 && v.bytes().all(|b| b.is_ascii_graphic()))
        .map(str::to_string)
        .unwrap_or_else(|| uuid::Uuid::new_v4().to_string());
    req.extensions_mut().insert(RequestId(id.clone()));
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let span = tracing::info_span!("request", request_id = %id, method = %method, path = %path);
    let rid = id.clone();
    let res = async move {
        let id = rid;
        let route = req
            .extensions()
            .get::<MatchedPath>()
            .map(|m| m.as_str().to_string());
        let mut res = match head_too_large(&req) {
            Some(p) => p.into_response(),
            None => next.run(req).await,
        };
        let route = route
            .or_else(|| {
                res.extensions()
                    .get::<MatchedPath>()
                    .map(|m| m.as_str().to_string())
            })
            .unwrap_or_else(|| "unmatched".to_string());
        if res.status().as_u16() >= 400 {
            res = ensure_problem(res, &method, &path, &id).await;
        }
        let status = res.status().as_u16().to_string();
        let elapsed = start.elapsed().as_secs_f64();
        let labels = [
            ("method", method.to_string()),
            ("route", route),
            ("status", status),
        ];
        metrics::counter!("heatcorr_http_requests_total", &labels).increment(1);
        metrics::histogram!("heatcorr_http_request_duration_seconds", &labels).record(elapsed);
        tracing::info!(
            status = res.status().as_u16(),
            latency_ms = elapsed * 1e3,
            "request"
        );
        res
    }
    .instrument(span)
    .await;
    let mut res = res;
    if let Ok(v) = HeaderValue::from_str(&id) {
        res.headers_mut().insert(REQUEST_ID, v);
    }
    res
}

/// A listening socket on `addr` whose listen backlog holds `backlog` pending connections (the
/// kernel caps it at its `somaxconn`): with the default 128, a burst of new connections beyond it
/// loses SYNs, and those clients retry after a second.
fn bind(addr: SocketAddr, backlog: usize) -> std::io::Result<tokio::net::TcpListener> {
    let socket = if addr.is_ipv4() {
        tokio::net::TcpSocket::new_v4()?
    } else {
        tokio::net::TcpSocket::new_v6()?
    };
    socket.set_reuseaddr(true)?;
    socket.bind(addr)?;
    socket.listen(backlog.clamp(128, u32::MAX as usize) as u32)
}

/// The longest request target (path and query) served; longer ones answer 414.
pub const MAX_URI_BYTES: usize = 8 * 1024;
/// The most header fields in a request; more answer 431 (the HTTP parser accepts more,
/// [`super::listener::PARSER_MAX_HEADER_FIELDS`], so that these are answered with problem+json).
pub const MAX_HEADER_FIELDS: usize = 100;
/// The most bytes of header names and values in a request; more answer 431.
pub const MAX_HEADER_BYTES: usize = 32 * 1024;

/// 414 or 431 problem+json for a request head over the limits above.
fn head_too_large(req: &Request) -> Option<Problem> {
    let uri = req
        .uri()
        .path_and_query()
        .map_or(req.uri().path().len(), |pq| pq.as_str().len());
    if uri > MAX_URI_BYTES {
        return Some(Problem::new(
            StatusCode::URI_TOO_LONG,
            "uri-too-long",
            format!("the request target is {uri} bytes, more than {MAX_URI_BYTES}"),
        ));
    }
    let fields = req.headers().len();
    let bytes: usize = req
        .headers()
        .iter()
        .map(|(n, v)| n.as_str().len() + v.len())
        .sum();
    if fields > MAX_HEADER_FIELDS || bytes > MAX_HEADER_BYTES {
        return Some(Problem::new(
            StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
            "header-fields-too-large",
            format!(
                "the request has {fields} header fields of {bytes} bytes; at most \
                 {MAX_HEADER_FIELDS} fields and {MAX_HEADER_BYTES} bytes are accepted"
            ),
        ));
    }
    None
}

async fn ensure_problem(res: Response, method: &Method, path: &str, request_id: &str) -> Response {
    let is_problem = res
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with(PROBLEM_JSON));
    let (mut parts, body) = res.into_parts();
    let bytes = axum::body::to_bytes(body, 1 << 20)
        .await
        .unwrap_or_default();
    let mut value: serde_json::Value = if is_problem {
        serde_json::from_slice(&bytes).unwrap_or_else(|_| serde_json::json!({}))
    } else {
        let status = parts.status;
        let text = String::from_utf8_lossy(&bytes).trim().to_string();
        let detail = match status {
            StatusCode::METHOD_NOT_ALLOWED => {
                let allow = parts
                    .headers
                    .get(header::ALLOW)
                    .and_then(|v| v.to_str().ok())
                    .unwrap_or("");
                format!("{method} is not allowed on {path}; allowed: {allow}")
            }
            StatusCode::NOT_FOUND if text.is_empty() => format!("no route for {method} {path}"),
            StatusCode::PAYLOAD_TOO_LARGE => {
                "the request body is larger than the configured limit".to_string()
            }
            StatusCode::SERVICE_UNAVAILABLE if text.is_empty() => {
                "the request timed out".to_string()
            }
            _ if text.is_empty() => status.canonical_reason().unwrap_or("error").to_string(),
            _ => text,
        };
        Problem::new(status, kind_for_status(status), detail).body()
    };
    if let Some(obj) = value.as_object_mut() {
        obj.insert(
            "instance".into(),
            serde_json::Value::String(path.to_string()),
        );
        obj.insert(
            "request_id".into(),
            serde_json::Value::String(request_id.to_string()),
        );
    }
    let body = serde_json::to_vec(&value).unwrap_or_default();
    parts
        .headers
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    parts.headers.remove(header::CONTENT_LENGTH);
    Response::from_parts(parts, Body::from(body))
}

/// A started server: the listener is bound, workers run.
pub struct Server {
    app: AppState,
    addr: SocketAddr,
    stop: tokio::sync::watch::Sender<bool>,
    serve: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl Server {
    /// Create the data directory and database if needed, register shipped models, recover jobs and
    /// unfinished preprocessing, bind and start serving.
    pub async fn start(settings: Settings) -> Result<Server, ServiceError> {
        Server::start_with_runners(settings, HashMap::new()).await
    }

    /// [`Server::start`] with extra job runners by kind (they replace the built-in runner of that kind).
    pub async fn start_with_runners(
        settings: Settings,
        extra_runners: HashMap<String, Arc<dyn JobRunner>>,
    ) -> Result<Server, ServiceError> {
        let app = tokio::task::spawn_blocking(move || build_app(settings, extra_runners))
            .await
            .map_err(|e| ServiceError::Config(format!("start-up panicked: {e}")))??;
        let listener = bind(app.settings.addr, app.settings.max_connections).map_err(|source| {
            ServiceError::Bind {
                addr: app.settings.addr,
                source,
            }
        })?;
        let addr = listener.local_addr().map_err(ServiceError::Serve)?;
        routes::meshes::resume_preprocessing(&app);
        if let Some(ttl) = app.settings.retention {
            tokio::spawn(retention_sweeper(app.clone(), ttl));
        }
        let (stop, stopped) = tokio::sync::watch::channel(false);
        let router = router(app.clone());
        let limits = super::listener::ConnectionLimits {
            max_connections: app.settings.max_connections,
            header_read_timeout: app.settings.header_read_timeout,
        };
        let serve = tokio::spawn(super::listener::serve(listener, router, limits, stopped));
        Ok(Server {
            app,
            addr,
            stop,
            serve,
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn app(&self) -> &AppState {
        &self.app
    }

    /// Graceful shutdown: stop accepting and finish requests in flight, stop the job workers (running
    /// jobs checkpoint and go back to the queue), wait for preprocessing in flight.
    pub async fn shutdown(self) -> Result<(), ServiceError> {
        let _ = self.app.shutting_down.send(true);
        let _ = self.stop.send(true);
        // requests in flight get the grace period; past it their connections are dropped (a slow
        // upload or a long computation must not hold the process past what an orchestrator allows)
        let mut serve = self.serve;
        let grace = self.app.settings.shutdown_grace;
        let served = match tokio::time::timeout(grace, &mut serve).await {
            Ok(r) => r,
            Err(_) => {
                tracing::warn!(
                    grace_s = grace.as_secs_f64(),
                    "requests still in flight after the shutdown grace period: closing their connections"
                );
                serve.abort();
                Ok(Ok(()))
            }
        };
        let queue = self.app.queue.clone();
        let _ = tokio::task::spawn_blocking(move || queue.shutdown()).await;
        let n = self.app.settings.preprocess_workers as u32;
        let _ = self.app.preprocess_slots.acquire_many(n).await;
        // the directory is free for the next server once this one's work has stopped
        drop(
            self.app
                .data_dir_lock
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .take(),
        );
        match served {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(ServiceError::Serve(e)),
            Err(e) => Err(ServiceError::Serve(std::io::Error::other(e.to_string()))),
        }
    }
}

/// Retention: every `min(ttl / 2, 60 s)`, delete the uploads (meshes) and correspondence results older
/// than `ttl`, files included, until shutdown.
async fn retention_sweeper(app: AppState, ttl: std::time::Duration) {
    let every = (ttl / 2).clamp(
        std::time::Duration::from_millis(100),
        std::time::Duration::from_secs(60),
    );
    let mut stopping = app.shutting_down.subscribe();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(every) => {}
            _ = stopping.wait_for(|s| *s) => return,
        }
        let a = app.clone();
        let swept = tokio::task::spawn_blocking(move || sweep_expired(&a, ttl)).await;
        match swept {
            Ok(Ok((m, c))) if m + c > 0 => {
                tracing::info!(
                    meshes = m,
                    correspondences = c,
                    "retention: deleted expired data"
                )
            }
            Ok(Err(e)) => tracing::error!(error = %e, "retention sweep failed"),
            _ => {}
        }
    }
}

/// Delete what is older than `ttl`; how many meshes and correspondences went.
pub fn sweep_expired(
    app: &AppState,
    ttl: std::time::Duration,
) -> Result<(usize, usize), super::store::StoreError> {
    let cutoff = std::time::SystemTime::now()
        .checked_sub(ttl)
        .unwrap_or(std::time::UNIX_EPOCH);
    let (meshes, correspondences) = app.store.expired(&super::store::rfc3339(cutoff))?;
    for id in &meshes {
        routes::meshes::delete_mesh(app, id)?;
    }
    for id in &correspondences {
        routes::correspondences::delete_correspondence(app, id)?;
    }
    Ok((meshes.len(), correspondences.len()))
}

fn build_app(
    settings: Settings,
    extra_runners: HashMap<String, Arc<dyn JobRunner>>,
) -> Result<AppState, ServiceError> {
    let data_dir = settings.data_dir.clone();
    for sub in [
        "",
        "uploads",
        "shapes",
        "models",
        "checkpoints",
        "correspondences",
    ] {
        let p = data_dir.join(sub);
        std::fs::create_dir_all(&p).map_err(|source| ServiceError::DataDir {
            path: p.display().to_string(),
            source,
        })?;
    }
    // one server a data directory: a second one would re-queue the first one's running jobs and run
    // them twice; the lock is taken before the database is opened or any job recovered
    let lock_path = data_dir.join(DATA_DIR_LOCK);
    let lock = crate::fsutil::DirLock::try_acquire(&lock_path)
        .map_err(|source| ServiceError::DataDir {
            path: lock_path.display().to_string(),
            source,
        })?
        .ok_or_else(|| {
            ServiceError::Config(format!(
                "the data directory {} is in use by another heatcorr server (it holds {})",
                data_dir.display(),
                lock_path.display()
            ))
        })?;
    // a server started before its database or object store waits for them (a deployment starts
    // them in any order); what cannot pass by waiting (a bad URL, a refused login) fails at once
    let store = wait_for(
        "the database",
        settings.startup_wait,
        store_may_come_up,
        || super::store::open(settings.database_url.as_deref(), &data_dir),
    )?;
    let blobs = super::blobs::open(settings.object_store.as_deref(), &data_dir)
        .map_err(|e| ServiceError::Config(e.to_string()))?;
    wait_for(
        "the object store",
        settings.startup_wait,
        |e| matches!(e, super::blobs::BlobError::Object(_)),
        || blobs.ping(),
    )
    .map_err(|e| ServiceError::Config(format!("{}: {e}", blobs.describe())))?;
    tracing::info!(blobs = %blobs.describe(), "stored files");
    let recovery = store.recover_jobs()?;
    if recovery.requeued + recovery.cancelled > 0 {
        tracing::info!(
            requeued = recovery.requeued,
            cancelled = recovery.cancelled,
            "recovered jobs"
        );
    }
    register_shipped_models(&*store, &*blobs, &settings.models_dir, &data_dir)?;
    let match_cache = Arc::new(
        super::cache::MatchCache::new(settings.feature_cache, settings.shape_cache)
            .with_inference_precision(settings.inference_precision),
    );
    let mut runners: HashMap<String, Arc<dyn JobRunner>> = routes::runners(&store, &match_cache);
    runners.extend(extra_runners);
    let queue = Queue::new(
        store.clone(),
        blobs.clone(),
        data_dir.clone(),
        runners,
        settings.job_lease,
    );
    let app = Arc::new(App {
        preprocess_slots: Arc::new(Semaphore::new(settings.preprocess_workers)),
        mesh_finished: tokio::sync::Notify::new(),
        match_slots: Arc::new(Semaphore::new(settings.max_concurrent_matches)),
        match_cache,
        metrics: metrics_handle(),
        default_model: RwLock::new(ModelLoad::NoDefault),
        shutting_down: tokio::sync::watch::channel(false).0,
        data_dir_lock: std::sync::Mutex::new(Some(lock)),
        body_bytes: Arc::new(Semaphore::new(
            (settings.max_body_bytes_in_flight / 1024).max(1),
        )),
        tokens: Tokens::new(
            &settings.api_tokens,
            &settings.tokens,
            settings.metrics_token.as_deref(),
        ),
        queue: queue.clone(),
        store,
        blobs,
        data_dir,
        settings,
    });
    app.reload_default_model();
    queue.start(app.settings.job_workers);
    Ok(app)
}

/// Whether opening the database failed in a way that can pass: PostgreSQL not reachable yet (an
/// error of the connection, not one the server answered with, such as a refused login).
fn store_may_come_up(e: &super::store::StoreError) -> bool {
    use super::store::StoreError;
    matches!(e, StoreError::Postgres(pe) | StoreError::Connect(pe) if pe.as_db_error().is_none())
}

/// `open()`, tried again while it fails with an error that `may_pass`, for up to `wait`.
fn wait_for<T, E: std::fmt::Display>(
    what: &str,
    wait: std::time::Duration,
    may_pass: impl Fn(&E) -> bool,
    mut open: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let start = Instant::now();
    let mut pause = std::time::Duration::from_millis(250);
    loop {
        match open() {
            Err(e) if may_pass(&e) && start.elapsed() < wait => {
                tracing::warn!(error = %e, "waiting for {what}");
                std::thread::sleep(pause);
                pause = (pause * 2).min(std::time::Duration::from_secs(5));
            }
            other => return other,
        }
    }
}

/// The model card file every model directory holds.
pub const MODEL_CARD: &str = crate::models::MODEL_CARD;

/// Register each shipped model (`crate::models::shipped`: each `models_dir/<id>/` holding a
/// `card.json`, or the built-in default when there is no `models_dir`), copied into the data
/// directory or the object store, so the service reads nothing outside it afterwards. The first one
/// registered becomes the default when there is none. Already registered ids are left alone; of
/// several replicas registering one at once, one record is inserted and the others' files removed.
fn register_shipped_models(
    store: &Store,
    blobs: &Blobs,
    models_dir: &Path,
    data_dir: &Path,
) -> Result<(), ServiceError> {
    if !models_dir.is_dir() {
        tracing::warn!(dir = %models_dir.display(), "no shipped models directory; the built-in default model is registered");
    }
    for (id, source) in crate::models::shipped(models_dir) {
        if !valid_id(&id) {
            continue;
        }
        if store.get_model(&id)?.is_some() {
            continue;
        }
        let card_bytes = match &source {
            crate::models::ModelSource::Dir(dir) => std::fs::read(dir.join(MODEL_CARD)),
            crate::models::ModelSource::Embedded => {
                Ok(crate::models::EMBEDDED_DEFAULT[0].1.to_vec())
            }
        };
        let card: serde_json::Value = match card_bytes.map(|b| serde_json::from_slice(&b)) {
            Ok(Ok(v)) => v,
            _ => {
                tracing::warn!(model = %id, "unreadable model card; skipped");
                continue;
            }
        };
        let rel = match blobs.local_path(&keys::model(&id)) {
            // the data directory: written in place, as a half-written copy left by a crash is
            // written again
            Some(target) => {
                source
                    .write_to(&target)
                    .map_err(|source| ServiceError::DataDir {
                        path: target.display().to_string(),
                        source,
                    })?;
                keys::model(&id)
            }
            None => {
                let unique = uuid::Uuid::new_v4().simple().to_string();
                let staging = data_dir
                    .join("checkpoints")
                    .join(format!("shipped-{unique}"));
                let rel = blobs.fresh_prefix(&keys::model(&id), &unique);
                source
                    .write_to(&staging)
                    .map_err(|source| ServiceError::DataDir {
                        path: staging.display().to_string(),
                        source,
                    })?;
                blobs
                    .publish_dir(&staging, &rel)
                    .map_err(|e| ServiceError::Config(format!("storing model '{id}': {e}")))?;
                rel
            }
        };
        let inserted = store.insert_model(&ModelRow {
            id: id.clone(),
            card,
            dir: rel.clone(),
            source: "shipped".into(),
            job: None,
            is_default: false,
            created_at: now_rfc3339(),
            tenant: String::new(),
        })?;
        if !inserted {
            // another replica registered it meanwhile: its record stands, and these files go
            if rel != keys::model(&id) {
                let _ = blobs.delete_prefix(&rel);
            }
            continue;
        }
        if store.default_model()?.is_none() {
            store.set_default_model(&id)?;
        }
        tracing::info!(model = %id, "registered shipped model");
    }
    Ok(())
}
