//! The HTTP service against a real server on a loopback port with a real HTTP client. The suite runs
//! on SQLite and the data directory, and once more on PostgreSQL and an S3 bucket
//! ([`the_suite_passes_on_postgresql_and_an_object_store`]). This file holds the fixtures every area
//! shares (test servers, settings on either store, the schema check, problem+json, polling); the
//! tests are by area:
//!
//! - [`contract`]: the OpenAPI document and problem+json on every error path;
//! - [`limits`]: timeouts, slow clients, bodies and heads too large, the backlog;
//! - [`access`]: tokens, scopes, tenants, paged lists, the viewer;
//! - [`meshes`]: mesh records, restarts, retries, deletion and retention;
//! - [`training`]: training jobs, events, cancel, fine-tuning, supervision, names;
//! - [`correspondences`]: maps, formats, partial sources, the feature cache, precision.

mod access;
mod contract;
mod correspondences;
mod limits;
mod meshes;
mod training;

use heatcorr::mesh::io::Format;
use heatcorr::service::engine::{self, Capability};
use heatcorr::service::queue::{JobContext, JobRunner, Outcome, Progress};
use heatcorr::service::store::{JobStatus, MeshRow, MeshStatus};
use heatcorr::service::{Server, Settings};
use reqwest::blocking::{Client, Response};
use serde_json::{json, Value};
use std::collections::BTreeSet;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

struct TestServer {
    rt: tokio::runtime::Runtime,
    server: Option<Server>,
    base: String,
}

impl TestServer {
    fn start(settings: Settings) -> TestServer {
        TestServer::start_with_runners(settings, HashMap::new())
    }
    /// With stand-in job runners by kind (beside the real ones for the other kinds).
    fn start_with_runners(
        settings: Settings,
        runners: HashMap<String, Arc<dyn JobRunner>>,
    ) -> TestServer {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let server = rt
            .block_on(Server::start_with_runners(settings, runners))
            .expect("server starts");
        let base = format!("http://{}", server.addr());
        TestServer {
            rt,
            server: Some(server),
            base,
        }
    }
    fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }
    fn stop(mut self) {
        let s = self.server.take().unwrap();
        self.rt.block_on(s.shutdown()).expect("graceful shutdown");
    }
}

/// A fresh folder under the system's temporary directory, removed when dropped, so a failing test
/// (a panic unwinds through it) leaves no uploads or models behind.
struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!(
        "heatcorr-it-{tag}-{}",
        uuid::Uuid::new_v4().simple()
    ));
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

fn settings(data: &Path, models: &Path) -> Settings {
    let mut s = settings_on(data);
    s.models_dir = models.to_path_buf();
    s.max_body_bytes = 64 * 1024;
    s.job_workers = 1;
    s.preprocess.k = 20;
    s
}

// ---- the stores under the suite: SQLite and the data directory, or PostgreSQL and an S3 bucket ----

/// Set to `shared` in the child process that runs this suite again on PostgreSQL and an S3 bucket
/// ([`the_suite_passes_on_postgresql_and_an_object_store`]); absent, SQLite and the data directory.
const STORES: &str = "HEATCORR_TEST_STORES";

fn shared_stores() -> bool {
    std::env::var(STORES).as_deref() == Ok("shared")
}

/// Under shared stores, the database URL and the object-store URL of the servers on data directory
/// `data`: one pair a directory, made on first use, so that a server restarted on it finds what the
/// first one left.
fn stores_of(data: &Path) -> Option<(String, String)> {
    if !shared_stores() {
        return None;
    }
    static BY_DIR: std::sync::Mutex<std::collections::BTreeMap<PathBuf, (String, String)>> =
        std::sync::Mutex::new(std::collections::BTreeMap::new());
    let mut by_dir = BY_DIR.lock().unwrap();
    let pair = by_dir.entry(data.to_path_buf()).or_insert_with(|| {
        let pg = crate::common::postgres().expect("PostgreSQL under shared stores");
        let s3 = crate::common::s3().expect("an S3 server under shared stores");
        (pg.database("svc"), s3.url(&s3.bucket("svc")))
    });
    Some(pair.clone())
}

/// The defaults on data directory `data`, with the suite's stores.
fn settings_on(data: &Path) -> Settings {
    let mut s = Settings::for_data_dir(data);
    if let Some((database, objects)) = stores_of(data) {
        s.database_url = Some(database);
        s.object_store = Some(objects);
    }
    s
}

/// The files of the servers on `data`, opened as they open them.
fn blobs_of(data: &Path) -> Arc<heatcorr::service::blobs::Blobs> {
    heatcorr::service::blobs::open(stores_of(data).map(|s| s.1).as_deref(), data).unwrap()
}

/// The records of the servers on `data`, opened as they open them.
fn records_of(data: &Path) -> Arc<heatcorr::service::store::Store> {
    heatcorr::service::store::open(stores_of(data).map(|s| s.0).as_deref(), data).unwrap()
}

/// The bytes the servers on `data` keep under `key` (see `heatcorr::service::blobs::keys`).
fn stored(data: &Path, key: &str) -> Vec<u8> {
    blobs_of(data)
        .get(key)
        .unwrap()
        .unwrap_or_else(|| panic!("nothing stored under {key}"))
}

/// Where the servers on `data` keep model `id`'s files (its record says: an object store publishes
/// each model under a name of its writer's own).
fn model_key(data: &Path, id: &str) -> String {
    records_of(data)
        .get_model(id)
        .unwrap()
        .unwrap_or_else(|| panic!("no model {id}"))
        .dir
}

/// The model `id` the servers on `data` keep, as a local directory.
fn stored_model(data: &Path, id: &str) -> PathBuf {
    blobs_of(data)
        .local_dir(
            &model_key(data, id),
            &uuid::Uuid::new_v4().simple().to_string(),
        )
        .unwrap()
}

fn client() -> Client {
    Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .unwrap()
}

// ---- a minimal JSON-schema check against openapi.yaml (type, required, properties, items, enum, oneOf) ----

fn spec() -> Value {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
    let y: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text).unwrap();
    serde_json::to_value(y).unwrap()
}

fn resolve<'a>(spec: &'a Value, v: &'a Value) -> &'a Value {
    match v.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let mut cur = spec;
            for part in r.trim_start_matches("#/").split('/') {
                cur = &cur[part];
            }
            assert!(!cur.is_null(), "unresolved $ref {r}");
            resolve(spec, cur)
        }
        None => v,
    }
}

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_i64() || v.is_u64(),
        "number" => v.is_number(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        _ => panic!("unknown type {t}"),
    }
}

fn validate(spec: &Value, schema: &Value, v: &Value, at: &str) -> Result<(), String> {
    let schema = resolve(spec, schema);
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let ok = alts
            .iter()
            .filter(|s| validate(spec, s, v, at).is_ok())
            .count();
        return if ok >= 1 {
            Ok(())
        } else {
            Err(format!("{at}: matches none of oneOf"))
        };
    }
    match schema.get("type") {
        Some(Value::String(t)) if !type_ok(t, v) => {
            return Err(format!("{at}: expected {t}, got {v}"))
        }
        Some(Value::Array(ts)) if !ts.iter().any(|t| type_ok(t.as_str().unwrap(), v)) => {
            return Err(format!("{at}: expected one of {ts:?}, got {v}"))
        }
        _ => {}
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(v) {
            return Err(format!("{at}: {v} not in {e:?}"));
        }
    }
    if let (Some(req), Some(obj)) = (
        schema.get("required").and_then(Value::as_array),
        v.as_object(),
    ) {
        for r in req {
            if !obj.contains_key(r.as_str().unwrap()) {
                return Err(format!("{at}: missing required '{r}'"));
            }
        }
    }
    if let (Some(props), Some(obj)) = (
        schema.get("properties").and_then(Value::as_object),
        v.as_object(),
    ) {
        for (k, s) in props {
            if let Some(x) = obj.get(k) {
                validate(spec, s, x, &format!("{at}.{k}"))?;
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), v.as_array()) {
        for (i, x) in arr.iter().enumerate() {
            validate(spec, items, x, &format!("{at}[{i}]"))?;
        }
    }
    Ok(())
}

fn check_schema(name: &str, v: &Value) {
    let spec = spec();
    let schema = json!({"$ref": format!("#/components/schemas/{name}")});
    if let Err(e) = validate(&spec, &schema, v, name) {
        panic!("response does not match schema {name}: {e}\n{v:#}");
    }
}

/// Assert a problem+json answer with `status` and return its body.
fn problem(r: Response, status: u16) -> Value {
    assert_eq!(r.status().as_u16(), status, "status of {}", r.url());
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    assert!(
        ct.starts_with("application/problem+json"),
        "content type {ct} for {}",
        r.url()
    );
    assert!(r.headers().contains_key("x-request-id"));
    let v: Value = r.json().unwrap();
    check_schema("Problem", &v);
    assert_eq!(v["status"], status);
    assert!(v["type"]
        .as_str()
        .unwrap()
        .starts_with("urn:heatcorr:problem:"));
    assert!(!v["detail"].as_str().unwrap().is_empty());
    v
}

fn ok_json(r: Response, status: u16, schema: &str) -> Value {
    let (got, url) = (r.status().as_u16(), r.url().to_string());
    let text = r.text().unwrap();
    assert_eq!(got, status, "status of {url}: {text}");
    let v: Value = serde_json::from_str(&text).unwrap();
    check_schema(schema, &v);
    v
}

/// `POST /v1/training-jobs` with `body`: 202 and a TrainingJob, returned.
fn submit_training(c: &Client, srv: &TestServer, body: &Value) -> Value {
    ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(body)
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    )
}

/// A shipped model directory: a model card and a weights file.
fn shipped_model(models: &Path, id: &str) {
    let d = models.join(id);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(
        d.join("card.json"),
        json!({"name": id, "loss": "heat"}).to_string(),
    )
    .unwrap();
    std::fs::write(d.join("weights.safetensors"), b"not real weights").unwrap();
}

/// Upload a mesh not uploaded before (201, a `Mesh`) and wait until it is preprocessed; its id.
fn upload_new(c: &Client, srv: &TestServer, bytes: Vec<u8>) -> String {
    let m = ok_json(
        c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap(),
        201,
        "Mesh",
    );
    let id = m["id"].as_str().unwrap().to_string();
    assert_eq!(wait_mesh(c, srv, &id)["status"], "ready");
    id
}

fn wait_mesh(c: &Client, srv: &TestServer, id: &str) -> Value {
    let start = Instant::now();
    loop {
        let m = ok_json(
            c.get(srv.url(&format!("/v1/meshes/{id}"))).send().unwrap(),
            200,
            "Mesh",
        );
        if m["status"] != "preprocessing" {
            return m;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "preprocessing took too long: {m}"
        );
        std::thread::sleep(Duration::from_millis(25));
    }
}

/// Send raw bytes, read the answer: (status, whole response text).
fn raw_http(srv: &TestServer, request: &[u8]) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(srv.base.trim_start_matches("http://")).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request).unwrap();
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (status, text)
}

fn icosphere_off(levels: u32) -> String {
    let m = heatcorr::mesh::generate::icosphere(levels);
    let mut s = format!("OFF\n{} {} 0\n", m.n_vertices(), m.n_faces());
    for p in &m.positions {
        s.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
    }
    for f in &m.faces {
        s.push_str(&format!("3 {} {} {}\n", f[0], f[1], f[2]));
    }
    s
}

/// A stand-in for the FM-Net trainer (which is not in this build yet): it counts iterations with the
/// job's heat schedule, checkpoints every 10 iterations, resumes from its checkpoint and honours
/// cancel. It exercises the queue's HTTP surface (202, Location, SSE, cancel, 429, restart/resume); it
/// trains nothing and produces no model.
struct CountingRunner;

impl JobRunner for CountingRunner {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
        let n = ctx.job.spec["iterations"].as_u64().unwrap();
        let schedule = ctx.job.spec["schedule"].as_array().unwrap().clone();
        let ck = ctx.checkpoint_dir.join("count");
        let mut i: u64 = std::fs::read_to_string(&ck)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0);
        let start = Instant::now();
        let first = i;
        while i < n {
            if ctx.cancel.load(Ordering::SeqCst) {
                std::fs::write(&ck, i.to_string()).unwrap();
                return Ok(Outcome::Stopped);
            }
            std::thread::sleep(Duration::from_millis(2));
            i += 1;
            let t = schedule
                .iter()
                .rfind(|s| s["from_iteration"].as_u64().unwrap() <= i)
                .map(|s| s["t"].as_f64().unwrap());
            let checkpoint = i.is_multiple_of(10).then(|| {
                std::fs::write(&ck, i.to_string()).unwrap();
                format!("checkpoints/{}/count", ctx.job.id)
            });
            let ips = (i - first) as f64 / start.elapsed().as_secs_f64();
            (ctx.progress)(Progress {
                iteration: i,
                t,
                loss: Some(1.0 / i as f64),
                iterations_per_second: Some(ips),
                eta_seconds: Some((n - i) as f64 / ips),
                checkpoint,
            });
        }
        Ok(Outcome::Succeeded {
            model: None,
            result: None,
        })
    }
}

fn start_with_counting(s: Settings) -> TestServer {
    let mut runners: HashMap<String, Arc<dyn JobRunner>> = HashMap::new();
    runners.insert("training".into(), Arc::new(CountingRunner));
    TestServer::start_with_runners(s, runners)
}

/// Put a ready mesh row in the database (preprocessing is not needed by the stand-in runner).
fn ready_mesh_row(srv: &TestServer, id: &str) {
    let store = &srv.server.as_ref().unwrap().app().store;
    let now = heatcorr::service::store::now_rfc3339();
    let row = MeshRow {
        id: id.into(),
        content_hash: "0".repeat(64),
        params: json!({}),
        status: MeshStatus::Preprocessing,
        format: Some("off".into()),
        vertices: 42,
        faces: 80,
        bytes: 1,
        warnings: json!([]),
        report: None,
        error: None,
        created_at: now.clone(),
        updated_at: now,
        tenant: String::new(),
    };
    store.insert_mesh_if_absent(&row).unwrap();
    store.finish_mesh(id, Ok((json!([]), json!({})))).unwrap();
}

/// One server-sent event as read off the wire.
#[derive(Debug)]
struct SseEvent {
    id: String,
    event: String,
    data: Value,
    retry: Option<u64>,
}

/// An open event stream read incrementally, line by line, from the real client's response body.
struct SseReader {
    lines: std::io::Lines<std::io::BufReader<Response>>,
    /// Comment lines (keep-alives) seen so far.
    comments: usize,
}

impl SseReader {
    /// The next event, or None when the server closed the stream.
    fn next_event(&mut self) -> Option<SseEvent> {
        let (mut id, mut event, mut data, mut retry): (
            Option<String>,
            Option<String>,
            Option<String>,
            Option<u64>,
        ) = (None, None, None, None);
        loop {
            let line = match self.lines.next() {
                None => {
                    assert!(
                        id.is_none() && data.is_none(),
                        "the stream ended inside an event"
                    );
                    return None;
                }
                Some(l) => l.expect("readable event stream"),
            };
            if line.is_empty() {
                if data.is_none() && event.is_none() {
                    continue;
                }
                let data: Value = serde_json::from_str(&data.expect("an event with data")).unwrap();
                check_schema("TrainingJob", &data);
                return Some(SseEvent {
                    id: id.expect("every event has an id"),
                    event: event.expect("every event is named"),
                    data,
                    retry,
                });
            }
            if line.starts_with(':') {
                self.comments += 1;
                continue;
            }
            let (field, value) = line.split_once(':').unwrap_or((line.as_str(), ""));
            let value = value.strip_prefix(' ').unwrap_or(value).to_string();
            match field {
                "id" => id = Some(value),
                "event" => event = Some(value),
                "data" => data = Some(value),
                "retry" => retry = value.parse().ok(),
                other => panic!("unexpected SSE field {other}"),
            }
        }
    }
}

/// Open the event stream of a training job (None for 204).
fn sse_open(c: &Client, srv: &TestServer, id: &str, last: Option<&str>) -> Option<SseReader> {
    let mut req = c.get(srv.url(&format!("/v1/training-jobs/{id}/events")));
    if let Some(l) = last {
        req = req.header("last-event-id", l);
    }
    let r = req.send().unwrap();
    if r.status() == 204 {
        return None;
    }
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    use std::io::BufRead as _;
    Some(SseReader {
        lines: std::io::BufReader::new(r).lines(),
        comments: 0,
    })
}

/// Follow a job's event stream on one connection to its end: every event in order.
fn sse_follow(c: &Client, srv: &TestServer, id: &str) -> Vec<SseEvent> {
    let mut r = sse_open(c, srv, id, None).expect("a stream");
    let mut events = Vec::new();
    while let Some(e) = r.next_event() {
        events.push(e);
        assert!(events.len() < 5000);
    }
    events
}

fn off_text(m: &heatcorr::mesh::TriMesh) -> Vec<u8> {
    heatcorr::mesh::io::write_mesh(m, Format::Off)
}

/// An asymmetric test shape with local detail (SHOT needs it): an ellipsoid (axes 1, 0.8, 0.6) with
/// deterministic radial bumps, twisted about its y axis.
fn lumpy(levels: u32) -> heatcorr::mesh::TriMesh {
    let mut m = heatcorr::mesh::generate::icosphere(levels);
    for (i, p) in m.positions.iter_mut().enumerate() {
        let h = ((i as u64).wrapping_mul(2654435761) % 1000) as f64 / 1000.0;
        let r =
            1.0 + 0.08 * (7.0 * p[0]).sin() * (5.0 * p[1]).sin() * (6.0 * p[2]).cos() + 0.03 * h;
        *p = [r * p[0], 0.8 * r * p[1], 0.6 * r * p[2]];
    }
    heatcorr::mesh::generate::bend(&m, 0.6)
}

struct Flow {
    srv: TestServer,
    c: Client,
    sid: String,
    tid: String,
    perm: Vec<u32>,
    n: usize,
    src: heatcorr::mesh::TriMesh,
    tgt: heatcorr::mesh::TriMesh,
    dirs: (TempDir, TempDir),
    t0: Instant,
}

/// Upload a shape and a vertex-permuted copy, train a model on them through the queue (followed by
/// SSE), check it is registered as the default and the service becomes ready.
fn train_flow() -> Flow {
    let (data, models) = (temp_dir("flow-data"), temp_dir("flow-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 4 << 20;
    s.sync_budget_vertices = 2000;
    // coarse test meshes: a SHOT support that holds enough neighbours
    s.preprocess.shot_radius = 0.25;
    s.preprocess.k = 10;
    s.max_concurrent_matches = 1;
    s.match_wait = Duration::from_millis(100);
    let srv = TestServer::start(s);
    let c = client();

    // source and a vertex-permuted copy: the ground truth is the permutation
    let src = lumpy(3);
    let n = src.n_vertices();
    let perm: Vec<u32> = (0..n as u32).map(|i| (i * 37 + 11) % n as u32).collect();
    assert_eq!(
        perm.iter().collect::<BTreeSet<_>>().len(),
        n,
        "a permutation"
    );
    let faces: Vec<usize> = (0..src.n_faces()).rev().collect();
    let tgt = heatcorr::mesh::generate::permuted(&src, &perm, &faces);
    let upload = |bytes: Vec<u8>| upload_new(&c, &srv, bytes);
    let t0 = Instant::now();
    let (sid, tid) = (upload(off_text(&src)), upload(off_text(&tgt)));
    eprintln!(
        "[{:.1}s] uploaded and preprocessed {n} + {n} vertices",
        t0.elapsed().as_secs_f64()
    );

    // no model yet: not ready, and correspondences have no default model
    problem(c.get(srv.url("/readyz")).send().unwrap(), 503);
    problem(
        c.post(srv.url("/v1/correspondences"))
            .json(&json!({"source": sid, "target": tid}))
            .send()
            .unwrap(),
        503,
    );

    // a short training job to succeeded, followed by SSE
    let body = json!({"meshes": [sid, tid], "loss": "heat", "iterations": 30,
        "schedule": [{"from_iteration": 0, "t": 0.1}, {"from_iteration": 15, "t": 0.05}],
        "vertices_per_step": 120, "learning_rate": 0.001, "seed": 1, "name": "flow-model"});
    let job = submit_training(&c, &srv, &body);
    let jid = job["id"].as_str().unwrap().to_string();
    let followed = sse_follow(&c, &srv, &jid);
    let events = followed.len();
    let last = followed.last().expect("events");
    assert_eq!(last.event, "end");
    let end = last.data.clone();
    eprintln!("[{:.1}s] training done: {end}", t0.elapsed().as_secs_f64());
    assert_eq!(end["status"], "succeeded", "{end}");
    assert_eq!(end["model"], "flow-model");
    assert!(events >= 2);
    // an ended job is not resumed: the checkpoint it wrote (at iteration 25) goes, here and in a
    // shared store
    let row = records_of(&data).get_job(&jid).unwrap().unwrap();
    assert!(row.checkpoint.is_some(), "the job wrote a checkpoint");
    let blobs = blobs_of(&data);
    let kept = || {
        data.join("checkpoints").join(&jid).exists()
            || !blobs
                .list(&format!("checkpoints/{jid}"))
                .unwrap()
                .is_empty()
    };
    let since = Instant::now();
    while kept() {
        assert!(
            since.elapsed() < Duration::from_secs(10),
            "the ended job's checkpoints are kept"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let m = ok_json(
        c.get(srv.url("/v1/models/flow-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["source"], "trained");
    assert_eq!(m["default"], true, "the first model becomes the default");
    ok_json(c.get(srv.url("/readyz")).send().unwrap(), 200, "Ready");

    Flow {
        srv,
        c,
        sid,
        tid,
        perm,
        n,
        src,
        tgt,
        dirs: (data, models),
        t0,
    }
}

// ---- the shipped default model: fine-tuning, single-flight feature cache, request timeout ----

/// A server with the shipped models and the default preprocessing (the shipped default model's).
fn default_model_server(
    data: &Path,
    models: &Path,
    edit: impl FnOnce(&mut Settings),
) -> TestServer {
    let mut s = settings_on(data);
    s.models_dir = models.to_path_buf();
    s.max_body_bytes = 4 << 20;
    s.job_workers = 1;
    edit(&mut s);
    let card: Value =
        serde_json::from_slice(&std::fs::read(models.join("default").join("card.json")).unwrap())
            .unwrap();
    assert_eq!(
        card["preprocess"],
        serde_json::to_value(&s.preprocess).unwrap(),
        "the test server preprocesses like the shipped default model"
    );
    TestServer::start(s)
}

/// A lumpy sphere and a bent copy of it (the same vertices in the same order) uploaded and ready:
/// their ids, and the copy (to upload again).
fn upload_lumpy_and_bent(
    c: &Client,
    srv: &TestServer,
) -> (String, String, heatcorr::mesh::TriMesh) {
    let a = lumpy(3);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(c, srv, off_text(&a)),
        upload_ready(c, srv, off_text(&b)),
    );
    (ma, mb, b)
}

fn upload_ready(c: &Client, srv: &TestServer, bytes: Vec<u8>) -> String {
    let m = c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap();
    let status = m.status().as_u16();
    assert!(status == 201 || status == 200, "upload: {status}");
    let m: Value = m.json().unwrap();
    let id = m["id"].as_str().unwrap().to_string();
    assert_eq!(wait_mesh(c, srv, &id)["status"], "ready");
    id
}

/// A server whose tokens are: `root` (admin, unnamed tenant), `acme-r` / `acme-w` (tenant acme, read /
/// write), `beta-w` (tenant beta, write), and the metrics token `m`.
fn tenant_settings(s: &mut Settings) {
    use heatcorr::service::access::{Scope, TokenGrant};
    let grant = |token: &str, tenant: &str, scope| TokenGrant {
        token: Some(token.into()),
        sha256: None,
        tenant: tenant.into(),
        scope,
    };
    s.api_tokens = vec!["root".into()];
    s.tokens = vec![
        grant("acme-r", "acme", Scope::Read),
        grant("acme-w", "acme", Scope::Write),
        grant("beta-w", "beta", Scope::Write),
    ];
    s.metrics_token = Some("m".into());
}

/// The whole suite again, on PostgreSQL and an S3 bucket (each data directory's servers on a database
/// and a bucket of their own) instead of SQLite and files: this binary run once more in a child with
/// [`STORES`] set, on this process's PostgreSQL and moto servers.
#[test]
fn the_suite_passes_on_postgresql_and_an_object_store() {
    if shared_stores() {
        return;
    }
    let (Some(pg), Some(s3)) = (crate::common::postgres(), crate::common::s3()) else {
        return;
    };
    let mut env = vec![(STORES, "shared".to_string())];
    env.extend(s3.credentials());
    let me = "service::the_suite_passes_on_postgresql_and_an_object_store";
    match crate::common::child_suite("service::", me, &env, pg, s3) {
        Ok(summary) => {
            let passed: usize = summary
                .split_whitespace()
                .skip_while(|w| *w != "ok.")
                .nth(1)
                .and_then(|n| n.parse().ok())
                .unwrap_or(0);
            assert!(passed >= 56, "the suite ran only {passed} tests: {summary}");
            crate::common::note(&format!("on PostgreSQL and S3: {summary}"));
        }
        Err(output) => panic!("the suite on PostgreSQL and S3 failed:\n{output}"),
    }
}
