//! The HTTP service against a real server on a loopback port with a real HTTP client: error paths and
//! problem+json, the OpenAPI document against the router and the response bodies, uploads, the model
//! registry, restart on the same data directory. The suite runs on SQLite and the data directory, and
//! once more on PostgreSQL and an S3 bucket ([`the_suite_passes_on_postgresql_and_an_object_store`]).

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

/// Whether the servers on `data` keep anything under `key`.
fn is_stored(data: &Path, key: &str) -> bool {
    blobs_of(data).get(key).unwrap().is_some()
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

/// Whether any of model `id`'s files are left in the servers' store on `data`.
fn model_files_left(data: &Path, id: &str) -> bool {
    blobs_of(data)
        .list("models")
        .unwrap()
        .iter()
        .any(|k| k.starts_with(&format!("{id}/")) || k.starts_with(&format!("{id}.")))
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

/// Polls a training job until it leaves queued/running; its final view.
fn wait_for_job_end(c: &Client, srv: &TestServer, id: &str, limit: Duration) -> Value {
    poll_job(c, srv, id, "the job's end", limit, |j| {
        j["status"] != "queued" && j["status"] != "running"
    })
}

/// Polls a training job until `pred` holds of its view, for at most `limit`.
fn poll_job(
    c: &Client,
    srv: &TestServer,
    id: &str,
    what: &str,
    limit: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        let j = ok_json(
            c.get(srv.url(&format!("/v1/training-jobs/{id}")))
                .send()
                .unwrap(),
            200,
            "TrainingJob",
        );
        if pred(&j) {
            return j;
        }
        assert!(start.elapsed() < limit, "timed out waiting for {what}: {j}");
        std::thread::sleep(Duration::from_millis(20));
    }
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

/// `POST /v1/correspondences` with a JSON body, expecting 200 and a `Correspondence`.
fn post_correspondence(c: &Client, srv: &TestServer, body: &Value) -> Value {
    ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(body)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    )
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

/// Poll an asynchronous correspondence at `loc` until it succeeds or fails (at most 120 s).
fn poll_correspondence(c: &Client, srv: &TestServer, loc: &str) -> Value {
    let start = Instant::now();
    loop {
        let v: Value = c.get(srv.url(loc)).send().unwrap().json().unwrap();
        if v["status"] == "succeeded" || v["status"] == "failed" {
            return v;
        }
        assert!(start.elapsed() < Duration::from_secs(120));
        std::thread::sleep(Duration::from_millis(50));
    }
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

#[test]
fn openapi_describes_exactly_the_router() {
    let spec = spec();
    assert_eq!(spec["openapi"], "3.1.0");
    let mut in_spec = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            if method == "parameters" {
                continue;
            }
            let responses = op["responses"]
                .as_object()
                .unwrap_or_else(|| panic!("{method} {path} has no responses"));
            for r in responses.values() {
                resolve(&spec, r);
            }
            in_spec.insert((method.clone(), path.clone()));
        }
    }
    let in_router: BTreeSet<(String, String)> = heatcorr::service::routes::route_list()
        .into_iter()
        .collect();
    let missing: Vec<_> = in_router.difference(&in_spec).collect();
    let extra: Vec<_> = in_spec.difference(&in_router).collect();
    assert!(missing.is_empty(), "routes the spec lacks: {missing:?}");
    assert!(extra.is_empty(), "spec paths the router lacks: {extra:?}");
}

#[test]
fn every_error_path_is_problem_json() {
    let (data, models) = (temp_dir("err-data"), temp_dir("err-models"));
    shipped_model(&models, "shipped-v1");
    let mut s = settings(&data, &models);
    s.max_vertices = 100;
    let srv = TestServer::start(s);
    let c = client();

    // liveness, request ids, metrics, the spec
    let r = c
        .get(srv.url("/healthz"))
        .header("x-request-id", "abc-123")
        .send()
        .unwrap();
    assert_eq!(r.headers()["x-request-id"], "abc-123");
    ok_json(r, 200, "Health");
    let r = c.get(srv.url("/healthz")).send().unwrap();
    assert_eq!(r.headers()["x-request-id"].len(), 36, "generated uuid");
    let spec_text = c
        .get(srv.url("/openapi.yaml"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    assert!(spec_text.starts_with("openapi: 3.1.0"));

    // 404: unknown route, unknown ids, ids that try to leave the data directory
    let p = problem(c.get(srv.url("/v2/nothing")).send().unwrap(), 404);
    assert_eq!(p["instance"], "/v2/nothing");
    problem(
        c.get(srv.url("/v1/meshes/0123456789abcdef"))
            .send()
            .unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/meshes/..%2F..%2Fheatcorr.sqlite3"))
            .send()
            .unwrap(),
        404,
    );
    problem(c.get(srv.url("/v1/meshes/.hidden")).send().unwrap(), 404);
    problem(c.delete(srv.url("/v1/meshes/nope")).send().unwrap(), 404);
    problem(
        c.get(srv.url("/v1/training-jobs/nope")).send().unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/training-jobs/nope/events"))
            .send()
            .unwrap(),
        404,
    );
    problem(
        c.post(srv.url("/v1/training-jobs/nope/cancel"))
            .send()
            .unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/correspondences/nope")).send().unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/correspondences/nope/visualization.glb"))
            .send()
            .unwrap(),
        404,
    );
    problem(c.get(srv.url("/v1/models/nope")).send().unwrap(), 404);
    problem(
        c.post(srv.url("/v1/models/nope/default")).send().unwrap(),
        404,
    );
    problem(c.delete(srv.url("/v1/models/nope")).send().unwrap(), 404);

    // 405 with Allow
    let r = c.delete(srv.url("/healthz")).send().unwrap();
    assert!(r.headers()["allow"].to_str().unwrap().contains("GET"));
    let p = problem(r, 405);
    assert!(p["detail"].as_str().unwrap().contains("DELETE"));
    problem(c.put(srv.url("/v1/meshes")).send().unwrap(), 405);

    // 415 / 400 / 422 on JSON bodies
    let tj = srv.url("/v1/training-jobs");
    problem(
        c.post(&tj)
            .header("content-type", "text/plain")
            .body("{}")
            .send()
            .unwrap(),
        415,
    );
    problem(
        c.post(&tj)
            .header("content-type", "application/json")
            .body("{not json")
            .send()
            .unwrap(),
        400,
    );
    let p = problem(
        c.post(&tj)
            .json(&json!({"meshes": ["a", "b"]}))
            .send()
            .unwrap(),
        422,
    );
    assert!(p["detail"].as_str().unwrap().contains("iterations"), "{p}");
    let p = problem(c.post(&tj).json(&json!({"meshes": ["a", "b"], "iterations": 10, "schedule": [{"from_iteration": 3, "t": 0.1}]})).send().unwrap(), 422);
    assert!(
        p["detail"].as_str().unwrap().contains("from_iteration 0"),
        "{p}"
    );
    let p = problem(
        c.post(&tj)
            .json(&json!({"meshes": ["aaaa", "bbbb"], "iterations": 10}))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("unknown mesh 'aaaa'"),
        "{p}"
    );
    let p = problem(
        c.post(&tj)
            .json(&json!({"meshes": ["aaaa", "bbbb"], "iterations": 10, "loss": "geodesic"}))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("unknown mesh"),
        "{p}"
    );
    let cr = srv.url("/v1/correspondences");
    problem(
        c.post(&cr)
            .header("content-type", "text/plain")
            .body("x")
            .send()
            .unwrap(),
        415,
    );
    let p = problem(
        c.post(&cr)
            .json(&json!({"source": "aaaa", "target": "bbbb"}))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("unknown mesh"),
        "{p}"
    );
    problem(
        c.post(&cr)
            .json(&json!({"source": "a", "target": "b", "refine": "icp"}))
            .send()
            .unwrap(),
        422,
    );
    problem(
        c.post(&cr).json(&json!({"source": "a"})).send().unwrap(),
        422,
    );

    // 413: over the body limit: a declared length (raw and multipart), and a chunked body that only
    // turns out too long while it is read
    for ct in [
        "application/octet-stream",
        "multipart/form-data; boundary=XyZ",
    ] {
        let head = format!("POST /v1/meshes HTTP/1.1\r\nHost: x\r\nContent-Type: {ct}\r\nContent-Length: 100000\r\nConnection: close\r\n\r\n");
        let (status, body) = raw_http(&srv, head.as_bytes());
        assert_eq!(status, 413, "{body}");
        assert!(
            body.contains("application/problem+json") && body.contains("\"status\":413"),
            "{body}"
        );
    }
    let mut chunked = b"POST /v1/meshes HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n".to_vec();
    for _ in 0..70 {
        chunked.extend_from_slice(b"400\r\n");
        chunked.extend_from_slice(&[b'x'; 1024]);
        chunked.extend_from_slice(b"\r\n");
    }
    chunked.extend_from_slice(b"0\r\n\r\n");
    let (status, body) = raw_http(&srv, &chunked);
    assert_eq!(status, 413, "{body}");
    assert!(body.contains("application/problem+json"), "{body}");

    // uploads: 422 for what is not a mesh, and for more vertices than the limit (100 here)
    let p = problem(
        c.post(srv.url("/v1/meshes"))
            .body("this is not a mesh")
            .send()
            .unwrap(),
        422,
    );
    assert_eq!(p["type"], "urn:heatcorr:problem:mesh-unknown-format");
    let p = problem(
        c.post(srv.url("/v1/meshes"))
            .body(icosphere_off(2))
            .send()
            .unwrap(),
        422,
    );
    assert_eq!(p["type"], "urn:heatcorr:problem:mesh-too-many-vertices");
    assert!(p["detail"].as_str().unwrap().contains("162"), "{p}");
    problem(
        c.post(srv.url("/v1/meshes"))
            .body(Vec::<u8>::new())
            .send()
            .unwrap(),
        422,
    );
    let form = reqwest::blocking::multipart::Form::new().text("nofile", "x");
    problem(
        c.post(srv.url("/v1/meshes"))
            .multipart(form)
            .send()
            .unwrap(),
        422,
    );

    // the model registry: shipped model is the default, cannot be deleted
    let list = ok_json(
        c.get(srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(list["default"], "shipped-v1");
    let m = ok_json(
        c.get(srv.url("/v1/models/shipped-v1")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["card"]["name"], "shipped-v1");
    assert_eq!(m["source"], "shipped");
    let p = problem(
        c.delete(srv.url("/v1/models/shipped-v1")).send().unwrap(),
        409,
    );
    assert!(p["detail"].as_str().unwrap().contains("default"));

    // readiness: the default model must load, which needs the FM-Net module
    let r = c.get(srv.url("/readyz")).send().unwrap();
    if engine::available(Capability::LoadModel) {
        assert_eq!(r.status(), 503, "fake weights must not load");
    } else {
        let p = problem(r, 503);
        assert!(p["detail"].as_str().unwrap().contains("shipped-v1"), "{p}");
    }

    // lists are valid against the spec
    ok_json(
        c.get(srv.url("/v1/meshes")).send().unwrap(),
        200,
        "MeshList",
    );
    ok_json(
        c.get(srv.url("/v1/training-jobs")).send().unwrap(),
        200,
        "TrainingJobList",
    );

    // metrics count requests by route and status
    let metrics = c.get(srv.url("/metrics")).send().unwrap().text().unwrap();
    assert!(
        metrics.contains("heatcorr_http_requests_total"),
        "{metrics}"
    );
    assert!(metrics.contains("route=\"/v1/models/{id}\""), "{metrics}");
    assert!(metrics.contains("status=\"405\""));
    assert!(metrics.contains("heatcorr_http_request_duration_seconds_bucket"));
    assert!(metrics.contains("heatcorr_queue_depth"));
    assert!(
        metrics.contains("heatcorr_jobs_running_here 0"),
        "{metrics}"
    );
    srv.stop();
    std::fs::remove_dir_all(data).ok();
    std::fs::remove_dir_all(models).ok();
}

#[test]
fn bearer_tokens_guard_every_route_but_liveness() {
    let (data, models) = (temp_dir("auth-data"), temp_dir("auth-models"));
    let mut s = settings(&data, &models);
    s.api_tokens = vec!["s3cret".into()];
    let srv = TestServer::start(s);
    let c = client();
    let r = c
        .post(srv.url("/v1/training-jobs"))
        .json(&json!({}))
        .send()
        .unwrap();
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    problem(r, 401);
    problem(
        c.delete(srv.url("/v1/meshes/x"))
            .bearer_auth("wrong")
            .send()
            .unwrap(),
        401,
    );
    // with the token the request reaches the handler (404: no such mesh)
    problem(
        c.delete(srv.url("/v1/meshes/x"))
            .bearer_auth("s3cret")
            .send()
            .unwrap(),
        404,
    );
    // reads need a token too (scans of people are personal data); liveness does not
    problem(c.get(srv.url("/v1/models")).send().unwrap(), 401);
    ok_json(
        c.get(srv.url("/v1/models"))
            .bearer_auth("s3cret")
            .send()
            .unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(c.get(srv.url("/healthz")).send().unwrap().status(), 200);
    srv.stop();
    std::fs::remove_dir_all(data).ok();
    std::fs::remove_dir_all(models).ok();
}

#[test]
fn restart_on_the_same_data_dir_keeps_registry_and_meshes() {
    let (data, models) = (temp_dir("restart-data"), temp_dir("restart-models"));
    shipped_model(&models, "a-model");
    shipped_model(&models, "b-model");
    let c = client();
    let srv = TestServer::start(settings(&data, &models));
    assert!(
        shared_stores() || data.join("heatcorr.sqlite3").is_file(),
        "first start creates the database"
    );
    assert!(
        is_stored(
            &data,
            &format!("{}/weights.safetensors", model_key(&data, "a-model"))
        ),
        "shipped model copied into the data dir"
    );
    let list = ok_json(
        c.get(srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(list["default"], "a-model");
    assert_eq!(list["models"].as_array().unwrap().len(), 2);
    let m = ok_json(
        c.post(srv.url("/v1/models/b-model/default"))
            .send()
            .unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["default"], true);
    assert_eq!(
        c.delete(srv.url("/v1/models/a-model"))
            .send()
            .unwrap()
            .status(),
        204
    );
    assert!(!model_files_left(&data, "a-model"));

    // meshes: upload, the same upload again (raw and multipart), every format, a broken file
    let off = icosphere_off(2);
    let first = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(off.clone())
            .send()
            .unwrap(),
        201,
        "Mesh",
    );
    assert_eq!(first["vertices"], 162);
    assert_eq!(first["faces"], 320);
    assert_eq!(first["format"], "off");
    let again = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(off.clone())
            .send()
            .unwrap(),
        200,
        "Mesh",
    );
    assert_eq!(again["id"], first["id"]);
    let form = reqwest::blocking::multipart::Form::new().part(
        "file",
        reqwest::blocking::multipart::Part::text(off.clone()).file_name("sphere.off"),
    );
    let multi = ok_json(
        c.post(srv.url("/v1/meshes"))
            .multipart(form)
            .send()
            .unwrap(),
        200,
        "Mesh",
    );
    assert_eq!(
        multi["id"], first["id"],
        "same bytes, same id, whatever the transport"
    );
    let id = first["id"].as_str().unwrap().to_string();
    let m = wait_mesh(&c, &srv, &id);
    assert_eq!(m["status"], "ready", "{m}");
    assert!(
        m["report"]["eigen_residual_max"].as_f64().unwrap() < 1e-6,
        "{m}"
    );
    assert!(
        is_stored(&data, &format!("shapes/{id}.shape")),
        "the shape is cached on disk"
    );
    let sphere = heatcorr::mesh::generate::icosphere(1);
    for f in [Format::Obj, Format::Ply, Format::Glb, Format::Gltf] {
        let bytes = heatcorr::mesh::io::write_mesh(&sphere, f);
        let m = ok_json(
            c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap(),
            201,
            "Mesh",
        );
        assert_eq!(m["format"], f.extension(), "{m}");
        assert_eq!(m["vertices"], 42, "{m}");
        let m = wait_mesh(&c, &srv, m["id"].as_str().unwrap());
        assert_eq!(m["status"], "ready", "{m}");
    }
    let broken = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
    let p = problem(
        c.post(srv.url("/v1/meshes")).body(broken).send().unwrap(),
        422,
    );
    assert_eq!(
        p["type"], "urn:heatcorr:problem:mesh-index-out-of-range",
        "{p}"
    );
    let list = ok_json(
        c.get(srv.url("/v1/meshes")).send().unwrap(),
        200,
        "MeshList",
    );
    assert_eq!(list["meshes"].as_array().unwrap().len(), 5);
    let mesh_id = Some(id);
    srv.stop();

    // restart: same registry (deleted model not re-registered from models/ ... it is, as shipped)
    let srv = TestServer::start(settings(&data, &models));
    let list = ok_json(
        c.get(srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(
        list["default"], "b-model",
        "the default switch survives a restart"
    );
    if let Some(id) = mesh_id {
        let m = ok_json(
            c.get(srv.url(&format!("/v1/meshes/{id}"))).send().unwrap(),
            200,
            "Mesh",
        );
        assert_eq!(m["status"], "ready");
        assert_eq!(
            c.delete(srv.url(&format!("/v1/meshes/{id}")))
                .send()
                .unwrap()
                .status(),
            204
        );
        problem(
            c.get(srv.url(&format!("/v1/meshes/{id}"))).send().unwrap(),
            404,
        );
    }
    srv.stop();
    std::fs::remove_dir_all(data).ok();
    std::fs::remove_dir_all(models).ok();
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

fn wait_job(
    c: &Client,
    srv: &TestServer,
    id: &str,
    what: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    poll_job(c, srv, id, what, Duration::from_secs(30), pred)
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

#[test]
fn training_jobs_queue_events_cancel_limits_and_restart() {
    let (data, models) = (temp_dir("jobs-data"), temp_dir("jobs-models"));
    let mut s = settings(&data, &models);
    s.max_queued_jobs = 2;
    s.request_timeout = Duration::from_secs(2);
    s.events_keep_alive = Duration::from_millis(300);
    let srv = start_with_counting(s.clone());
    let c = client();
    ready_mesh_row(&srv, "mesh-a");
    ready_mesh_row(&srv, "mesh-b");
    let body = |iterations: u64| {
        json!({"meshes": ["mesh-a", "mesh-b"], "loss": "heat", "iterations": iterations,
               "schedule": [{"from_iteration": 0, "t": 0.1}, {"from_iteration": iterations / 2, "t": 0.01}],
               "vertices_per_step": 1500, "learning_rate": 0.001, "seed": 1})
    };

    // what the trainer does not do is refused, not ignored
    let mut sup = body(100);
    sup["loss"] = json!("supervised");
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&sup)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("ground_truth"),
        "{p}"
    );
    let mut fine = body(100);
    fine["base_model"] = json!("nope");
    problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&fine)
            .send()
            .unwrap(),
        422,
    );
    // a short job to succeeded, followed through server-sent events
    let r = c
        .post(srv.url("/v1/training-jobs"))
        .json(&body(400))
        .send()
        .unwrap();
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let job = ok_json(r, 202, "TrainingJob");
    assert_eq!(job["status"], "queued");
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(loc, format!("/v1/training-jobs/{id}"));
    // one connection, read as the events arrive: the job's states in order, then the end
    let mut stream = sse_open(&c, &srv, &id, None).expect("a stream");
    let first = stream.next_event().expect("the current state at once");
    assert_eq!(
        first.retry,
        Some(1000),
        "the first event sets the retry delay"
    );
    let mut events = vec![first];
    while let Some(e) = stream.next_event() {
        events.push(e);
        assert!(events.len() < 5000);
    }
    let (last, progress) = events.split_last().unwrap();
    assert_eq!(
        last.event, "end",
        "the stream closes after the terminal event"
    );
    assert_eq!(last.data["status"], "succeeded");
    assert_eq!(last.data["iteration"], 400);
    assert!(
        progress.iter().all(|e| e.event == "progress"
            && ["queued", "running"].contains(&e.data["status"].as_str().unwrap())),
        "{progress:?}"
    );
    let iterations: Vec<i64> = events
        .iter()
        .map(|e| e.data["iteration"].as_i64().unwrap())
        .collect();
    assert!(
        iterations.windows(2).all(|w| w[0] <= w[1]),
        "progress is monotone: {iterations:?}"
    );
    let running: BTreeSet<i64> = progress
        .iter()
        .filter(|e| e.data["status"] == "running")
        .map(|e| e.data["iteration"].as_i64().unwrap())
        .collect();
    assert!(
        running.len() >= 2,
        "at least two progress events with increasing iteration while running: {iterations:?}"
    );
    let ids: BTreeSet<&str> = events.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids.len(), events.len(), "one event per state");
    // a client that saw the end is told to stop
    assert!(sse_open(&c, &srv, &id, Some(&last.id)).is_none());
    // a client reconnecting from an earlier state gets the newer ones only: here, the end
    let mut again = sse_open(&c, &srv, &id, Some(&progress[0].id)).expect("a stream");
    let e = again.next_event().unwrap();
    assert_eq!((e.event.as_str(), e.id.as_str()), ("end", last.id.as_str()));
    assert!(again.next_event().is_none());
    let done = wait_job(&c, &srv, &id, "succeeded", |j| j["status"] == "succeeded");
    assert_eq!(done["iteration"], 400);
    assert_eq!(done["t"], 0.01, "the heat schedule decayed");
    assert!(!done["loss_history"].as_array().unwrap().is_empty());
    problem(
        c.post(srv.url(&format!("/v1/training-jobs/{id}/cancel")))
            .send()
            .unwrap(),
        409,
    );

    // cancel a running job
    let long = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&body(1_000_000))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let long_id = long["id"].as_str().unwrap().to_string();
    wait_job(&c, &srv, &long_id, "running", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() > 0
    });
    let r = ok_json(
        c.post(srv.url(&format!("/v1/training-jobs/{long_id}/cancel")))
            .send()
            .unwrap(),
        200,
        "TrainingJob",
    );
    assert_eq!(r["cancel_requested"], true);
    let cancelled = wait_job(&c, &srv, &long_id, "cancelled", |j| {
        j["status"] == "cancelled"
    });
    let stopped_at = cancelled["iteration"].as_i64().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let later = wait_job(&c, &srv, &long_id, "still", |_| true);
    assert_eq!(
        later["iteration"].as_i64().unwrap(),
        stopped_at,
        "a cancelled job stops"
    );

    // the queue limit: one running, two queued, the next one 429
    let running = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&body(1_000_000))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let running_id = running["id"].as_str().unwrap().to_string();
    wait_job(&c, &srv, &running_id, "running", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() >= 20
    });
    let q1 = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&body(100))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let q2 = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&body(100))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let r = c
        .post(srv.url("/v1/training-jobs"))
        .json(&body(100))
        .send()
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    problem(r, 429);
    // an event stream on a queued job that does not change (the running job holds the only worker):
    // its state at once, then keep-alive comments, and the stream outlives the 2 s request timeout
    let started = Instant::now();
    let mut quiet = sse_open(&c, &srv, q1["id"].as_str().unwrap(), None).expect("a stream");
    let e = quiet.next_event().unwrap();
    assert_eq!(
        (e.event.as_str(), e.data["status"].as_str()),
        ("progress", Some("queued"))
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "no waiting for a change"
    );
    let reader = std::thread::spawn(move || {
        let e = quiet.next_event();
        (e, quiet.comments)
    });
    std::thread::sleep(Duration::from_millis(2600));
    assert!(
        !reader.is_finished(),
        "the stream stays open past the request timeout"
    );
    // a queued job cancelled at once
    let r = ok_json(
        c.post(srv.url(&format!(
            "/v1/training-jobs/{}/cancel",
            q2["id"].as_str().unwrap()
        )))
        .send()
        .unwrap(),
        200,
        "TrainingJob",
    );
    assert_eq!(r["status"], "cancelled");
    srv.stop();
    let (after, comments) = reader.join().unwrap();
    assert!(after.is_none(), "shutdown ends the quiet stream: {after:?}");
    assert!(
        comments >= 3,
        "keep-alive comments on a quiet stream: {comments}"
    );

    // restart: the running job resumes from its checkpoint, the queued one stays queued until run,
    // cancelled jobs stay cancelled
    let parked_at = {
        let store = records_of(&data);
        let j = store.get_job(&running_id).unwrap().unwrap();
        assert_eq!(
            j.status,
            JobStatus::Queued,
            "shutdown checkpoints a running job back into the queue"
        );
        assert!(j.checkpoint.is_some());
        assert_eq!(
            store
                .get_job(q1["id"].as_str().unwrap())
                .unwrap()
                .unwrap()
                .status,
            JobStatus::Queued
        );
        j.iteration
    };
    let srv = start_with_counting(s);
    let resumed = wait_job(&c, &srv, &running_id, "resumed", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() > parked_at
    });
    assert!(
        resumed["iteration"].as_i64().unwrap() >= parked_at,
        "continues from the checkpoint"
    );
    c.post(srv.url(&format!("/v1/training-jobs/{running_id}/cancel")))
        .send()
        .unwrap();
    wait_job(
        &c,
        &srv,
        q1["id"].as_str().unwrap(),
        "queued job runs after restart",
        |j| j["status"] == "succeeded",
    );
    let list = ok_json(
        c.get(srv.url("/v1/training-jobs")).send().unwrap(),
        200,
        "TrainingJobList",
    );
    let statuses: Vec<_> = list["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["status"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(
        statuses,
        [
            "succeeded",
            "cancelled",
            "cancelled",
            "succeeded",
            "cancelled"
        ],
        "{list}"
    );
    srv.stop();
    std::fs::remove_dir_all(data).ok();
    std::fs::remove_dir_all(models).ok();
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

#[test]
fn training_job_through_the_queue_registers_a_default_model() {
    let f = train_flow();
    let list = ok_json(
        f.c.get(f.srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(list["default"], "flow-model");
    f.srv.stop();
    std::fs::remove_dir_all(&f.dirs.0).ok();
    std::fs::remove_dir_all(&f.dirs.1).ok();
}

/// The trained model serves: the permuted copy is matched against its ground truth (smooth shapes
/// without local detail give a singular A A^T at full resolution: 422 mesh-degenerate-features), the
/// .npy answer, the GLB, the multipart one-shot, 503 when all slots are busy, 202 over the budget.
#[test]
fn trained_model_serves_correspondences_npy_glb_multipart_busy_and_async() {
    let Flow {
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
    } = train_flow();
    let upload = |bytes: Vec<u8>| upload_new(&c, &srv, bytes);
    // a correspondence with the trained model, against the ground truth
    let req = json!({"source": sid, "target": tid, "refine": "none"});
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    let map: Vec<u32> = r["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(map.len(), n);
    assert_eq!(r["source_vertices"], n);
    assert_eq!(r["model"], "flow-model");
    let exact = map.iter().zip(&perm).filter(|(a, b)| a == b).count() as f64 / n as f64;
    assert!(exact > 0.9, "fraction of exactly matched vertices {exact}");
    // the learned-feature cache: the first request ran the network, the same request again does not,
    // and gives the same answer
    assert_eq!(r["feature_cache"], "miss", "{}", r["timings_ms"]);
    let again = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(again["feature_cache"], "hit");
    assert_eq!(again["map"], r["map"], "a cache hit gives the same map");
    assert_eq!(again["confidence"], r["confidence"]);
    let network = |v: &Value| v["timings_ms"]["network"].as_f64().unwrap();
    assert!(
        network(&again) < 0.25 * network(&r).max(0.4),
        "no network on a hit: {} ms vs {} ms",
        network(&again),
        network(&r)
    );
    for field in [
        "load_model",
        "load_shapes",
        "fmap",
        "point_map",
        "lift",
        "total",
    ] {
        assert!(
            again["timings_ms"][field].as_f64().is_some(),
            "timings_ms.{field}"
        );
    }
    // the orientation-aware solve: echoed, a map of every vertex from the cached features; a weight
    // out of range is a 422 problem
    let oriented = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(
                &json!({"source": sid, "target": tid, "refine": "none", "fmap_orientation": 10.0}),
            )
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(oriented["fmap_orientation"], 10.0);
    assert_eq!(r["fmap_orientation"], 0.0);
    assert_eq!(oriented["map"].as_array().unwrap().len(), n);
    assert_eq!(oriented["feature_cache"], "hit");
    for bad in [json!(-1.0), json!(1e9), json!("ten")] {
        let p = problem(
            c.post(srv.url("/v1/correspondences"))
                .json(&json!({"source": sid, "target": tid, "fmap_orientation": bad}))
                .send()
                .unwrap(),
            422,
        );
        assert!(
            p["detail"]
                .as_str()
                .unwrap_or_default()
                .contains("fmap_orientation"),
            "{p}"
        );
    }
    // the same map as the uncached path (network on both shapes, the model and shapes from disk)
    {
        let shape = |id: &str| stored(&data, &format!("shapes/{id}.shape"));
        let direct = engine::correspond(
            &stored_model(&data, "flow-model"),
            &shape(&sid),
            &shape(&tid),
            &engine::MatchOptions {
                refine: "none".into(),
                reverse: false,
                fmap_orientation: None,
                partial_source: None,
                cancel: Default::default(),
            },
        )
        .unwrap();
        assert_eq!(json!(direct.map), r["map"], "cached == uncached");
        // f32 values through JSON text: serde_json's parser may be 1 ulp off in f64, never in f32
        let conf: Vec<f32> = r["confidence"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(direct.confidence, conf);
        // and the functional map from cached features is bit for bit the network's C as
        // `fmnet::infer::functional_map` computes it
        let model = heatcorr::fmnet::load_model(&stored_model(&data, "flow-model")).unwrap();
        let (x, y) = (
            heatcorr::shape::Shape::from_bytes(&shape(&sid)).unwrap(),
            heatcorr::shape::Shape::from_bytes(&shape(&tid)).unwrap(),
        );
        let c_direct = heatcorr::fmnet::infer::functional_map(&model, &x, &y).unwrap();
        let (fx, fy) = (
            heatcorr::correspond::spectral_features(&model, &x).unwrap(),
            heatcorr::correspond::spectral_features(&model, &y).unwrap(),
        );
        assert_eq!(fx.coefficients.nrows(), model.k);
        let lambda = model.fmap_lambda();
        let reg = (lambda > 0.0).then_some(heatcorr::fmnet::fmap_layer::LaplacianReg {
            lambda,
            evals_x: &fx.evals,
            evals_y: &fy.evals,
        });
        let c_cached = heatcorr::fmnet::fmap_layer::functional_map_host(
            fx.coefficients.as_ref(),
            fy.coefficients.as_ref(),
            reg,
        )
        .unwrap()
        .c;
        assert_eq!((&c_direct - &c_cached).norm_max(), 0.0);
    }
    // a refined correspondence and its fraction of exactly matched vertices
    let refined = |refine: &str| -> (Value, f64) {
        let r = ok_json(
            c.post(srv.url("/v1/correspondences"))
                .json(&json!({"source": sid, "target": tid, "refine": refine}))
                .send()
                .unwrap(),
            200,
            "Correspondence",
        );
        let map = r["map"].as_array().unwrap();
        let exact = map
            .iter()
            .zip(&perm)
            .filter(|(a, &b)| a.as_u64() == Some(b as u64))
            .count() as f64
            / n as f64;
        (r, exact)
    };
    let (zoom, zexact) = refined("zoomout");
    assert!(zexact > 0.9, "zoomout: fraction exact {zexact}");
    // ZoomOut from the network's map, the SHOT map and the learned-feature map, the best-oriented
    // answer: on a permuted copy every start finds the permutation, so every answer keeps orientation
    let (sel, sexact) = refined("zoomout-select");
    assert!(sexact > 0.9, "zoomout-select: fraction exact {sexact}");
    assert_eq!(sel["refine"], "zoomout-select");
    let selection = &sel["selection"];
    let starts = ["network", "descriptors", "features"];
    let scores: Vec<f64> = starts
        .iter()
        .map(|start| selection[start]["score"].as_f64().unwrap())
        .collect();
    for (start, score) in starts.iter().zip(&scores) {
        assert!(*score > 0.8, "{start} start: orientation score {score}");
    }
    // the better of the SHOT and feature starts (SHOT's on ties) if it beats the network's score
    // by more than the margin, else the network's
    let margin = selection["margin"].as_f64().unwrap();
    assert_eq!(margin, heatcorr::correspond::SELECT_MARGIN);
    let other = if scores[2] > scores[1] { 2 } else { 1 };
    let best = if scores[other] > scores[0] + margin {
        other
    } else {
        0
    };
    assert_eq!(selection["chosen"], starts[best], "{selection}");
    assert!(zoom["selection"].is_null());

    eprintln!(
        "[{:.1}s] correspondences: exact {exact:.3} (none), {zexact:.3} (zoomout)",
        t0.elapsed().as_secs_f64()
    );
    // .npy by Accept: the same map
    let r = c
        .post(srv.url("/v1/correspondences"))
        .header("accept", "application/x-npy")
        .json(&req)
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/x-npy");
    let npy = r.bytes().unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
    let hl = u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let values: Vec<u32> = npy[10 + hl..]
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(values, map);

    // the visualization parses as glTF with two meshes
    let cid = zoom["id"].as_str().unwrap();
    let r = c
        .get(srv.url(&format!("/v1/correspondences/{cid}/visualization.glb")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    let glb = r.bytes().unwrap();
    let g = gltf::Gltf::from_slice(&glb).expect("a valid GLB");
    assert_eq!(g.meshes().count(), 2);

    // multipart one-shot with the files themselves
    let form = reqwest::blocking::multipart::Form::new()
        .part(
            "source",
            reqwest::blocking::multipart::Part::bytes(off_text(&src)).file_name("s.off"),
        )
        .part(
            "target",
            reqwest::blocking::multipart::Part::bytes(off_text(&tgt)).file_name("t.off"),
        )
        .text("refine", "none");
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .multipart(form)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(r["map"], json!(map));

    // all correspondence slots busy: 503 with Retry-After after the bounded wait
    let permit = srv
        .rt
        .block_on(
            srv.server
                .as_ref()
                .unwrap()
                .app()
                .match_slots
                .clone()
                .acquire_owned(),
        )
        .unwrap();
    let r = c
        .post(srv.url("/v1/correspondences"))
        .json(&req)
        .send()
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    problem(r, 503);
    drop(permit);

    eprintln!(
        "[{:.1}s] npy, glb, multipart, busy done",
        t0.elapsed().as_secs_f64()
    );
    // over the synchronous budget: 202 and a job to poll
    let big = lumpy(4);
    let (bs, bt) = (
        upload(off_text(&big)),
        upload(off_text(&heatcorr::mesh::generate::rigid(
            &big,
            [0.1, 0.2, 0.3],
            [0.0; 3],
        ))),
    );
    let r = c
        .post(srv.url("/v1/correspondences"))
        .json(&json!({"source": bs, "target": bt}))
        .send()
        .unwrap();
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let j = ok_json(r, 202, "CorrespondenceJob");
    assert_eq!(j["status"], "queued");
    let done = poll_correspondence(&c, &srv, &loc);
    check_schema("Correspondence", &done);
    assert_eq!(done["map"].as_array().unwrap().len(), big.n_vertices());

    // deleting a mesh drops its cached features; the same file uploaded again has the same id, and its
    // features are computed afresh (a miss) into the same map
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    assert!(cache.features(&sid, "flow-model").is_some());
    assert!(cache.shape(&sid).is_some());
    let r = c
        .delete(srv.url(&format!("/v1/meshes/{sid}")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(cache.features(&sid, "flow-model").is_none(), "invalidated");
    assert!(cache.shape(&sid).is_none(), "invalidated");
    assert!(cache.features(&tid, "flow-model").is_some(), "others kept");
    let sid2 = upload(off_text(&src));
    assert_eq!(sid2, sid, "content-addressed ids");
    let fresh = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(fresh["feature_cache"], "miss");
    assert_eq!(fresh["map"], json!(map));
    srv.stop();
    std::fs::remove_dir_all(data).ok();
    std::fs::remove_dir_all(models).ok();
}

/// What the library computes for a part `part_bytes` of the mesh `whole_id` with the flow's model:
/// the part preprocessed at the whole's area with the part's own shape's parameters, the pullback's
/// map (refine none), the reference for the service's partial sources.
fn library_partial_map(data: &Path, part_id: &str, part_bytes: &[u8], whole_id: &str) -> Vec<u32> {
    use heatcorr::shape::Shape;
    let shape = |id: &str| Shape::from_bytes(&stored(data, &format!("shapes/{id}.shape"))).unwrap();
    let (own, whole) = (shape(part_id), shape(whole_id));
    let (part, _) = heatcorr::pipeline::preprocess_at_area(
        part_bytes,
        Some(Format::Off),
        &own.params,
        &heatcorr::mesh::io::ReadOptions::default(),
        Some(whole.normalisation.scale.powi(-2)),
    )
    .unwrap();
    assert_ne!(
        part.normalisation.scale, own.normalisation.scale,
        "the part's own unit area is not the whole's"
    );
    let model = heatcorr::fmnet::load_model(&stored_model(data, "flow-model")).unwrap();
    let opts = heatcorr::correspond::CorrespondOptions {
        partial_source: true,
        ..Default::default()
    };
    heatcorr::correspond::correspond(&model, &part, &whole, &opts)
        .unwrap()
        .map
}

fn map_of(v: &Value) -> Vec<u32> {
    v["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i.as_u64().unwrap() as u32)
        .collect()
}

/// `partial_source`: a part cut from the flow's source (20 % of its area removed), uploaded as a
/// mesh of its own, is matched into the permuted whole. The answer is the library's (the part
/// preprocessed again at the whole's area, the pullback solved), one target vertex per part vertex;
/// the part's shape and features are cached per pair and dropped with either mesh; multipart takes
/// the field; the reverse direction is refused; over the synchronous budget the job gives the
/// library's answer too.
#[test]
fn a_partial_source_is_matched_into_the_whole_at_the_wholes_scale() {
    let Flow {
        srv,
        c,
        tid,
        src,
        dirs: (data, models),
        ..
    } = train_flow();
    let upload = |bytes: Vec<u8>| upload_new(&c, &srv, bytes);
    let cut = heatcorr::mesh::cut::cut_geodesic_ball(&src, 17, 0.2).unwrap();
    let part_bytes = off_text(&cut.mesh);
    let pid = upload(part_bytes.clone());
    let req = json!({"source": pid, "target": tid, "refine": "none", "partial_source": true});
    let r = post_correspondence(&c, &srv, &req);
    assert_eq!(r["partial_source"], true);
    assert_eq!(r["source_vertices"], cut.mesh.n_vertices());
    let map = map_of(&r);
    assert_eq!(map.len(), cut.mesh.n_vertices());
    assert_eq!(map, library_partial_map(&data, &pid, &part_bytes, &tid));
    assert!(r["timings_ms"]["preprocess_partial"].as_f64().unwrap() > 0.0);
    // without the flag the part is preprocessed at its own unit area: another shape, another map
    let plain = post_correspondence(
        &c,
        &srv,
        &json!({"source": pid, "target": tid, "refine": "none"}),
    );
    assert_eq!(plain["partial_source"], false);
    assert_eq!(map_of(&plain).len(), map.len());
    assert_ne!(plain["map"], r["map"]);
    // the same request again: the part's shape and features from the cache
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    let key = heatcorr::service::cache::partial_key(&pid, &tid);
    assert!(cache.shape(&key).is_some() && cache.features(&key, "flow-model").is_some());
    let again = post_correspondence(&c, &srv, &req);
    assert_eq!(again["feature_cache"], "hit");
    assert_eq!(again["map"], r["map"]);
    // multipart: the field as text, the same map; a bad value is a 422
    let form = |flag: &str| {
        reqwest::blocking::multipart::Form::new()
            .part(
                "source",
                reqwest::blocking::multipart::Part::bytes(part_bytes.clone()).file_name("p.off"),
            )
            .part(
                "target",
                reqwest::blocking::multipart::Part::bytes(stored(&data, &format!("uploads/{tid}")))
                    .file_name("t.off"),
            )
            .text("refine", "none")
            .text("partial_source", flag.to_string())
    };
    let m = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .multipart(form("true"))
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(m["map"], r["map"]);
    let p = problem(
        c.post(srv.url("/v1/correspondences"))
            .multipart(form("yes"))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("partial_source"),
        "{p}"
    );
    // the whole has no map into a part of it
    let p = problem(
        c.post(srv.url("/v1/correspondences"))
            .json(
                &json!({"source": pid, "target": tid, "partial_source": true,
                          "direction": "target-to-source"}),
            )
            .send()
            .unwrap(),
        422,
    );
    assert!(p["detail"].as_str().unwrap().contains("direction"), "{p}");
    // deleting the whole drops the pair's cached part
    let r = c
        .delete(srv.url(&format!("/v1/meshes/{tid}")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(cache.shape(&key).is_none() && cache.features(&key, "flow-model").is_none());

    // over the synchronous budget (2000 vertices): a job, with the library's answer
    let big = lumpy(4);
    let big_part = heatcorr::mesh::cut::cut_geodesic_ball(&big, 5, 0.2).unwrap();
    let big_part_bytes = off_text(&big_part.mesh);
    let whole = heatcorr::mesh::generate::rigid(&big, [0.1, 0.2, 0.3], [0.0; 3]);
    let (bp, bw) = (upload(big_part_bytes.clone()), upload(off_text(&whole)));
    let r = c
        .post(srv.url("/v1/correspondences"))
        .json(&json!({"source": bp, "target": bw, "refine": "none", "partial_source": true}))
        .send()
        .unwrap();
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    ok_json(r, 202, "CorrespondenceJob");
    let done = poll_correspondence(&c, &srv, &loc);
    check_schema("Correspondence", &done);
    assert_eq!(done["partial_source"], true, "{done}");
    assert_eq!(
        map_of(&done),
        library_partial_map(&data, &bp, &big_part_bytes, &bw)
    );
    srv.stop();
    drop((data, models));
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

fn upload_ready(c: &Client, srv: &TestServer, bytes: Vec<u8>) -> String {
    let m = c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap();
    let status = m.status().as_u16();
    assert!(status == 201 || status == 200, "upload: {status}");
    let m: Value = m.json().unwrap();
    let id = m["id"].as_str().unwrap().to_string();
    assert_eq!(wait_mesh(c, srv, &id)["status"], "ready");
    id
}

/// A ready mesh row with the given preprocessing parameters (no shape file: only the submission
/// checks read it).
fn ready_mesh_row_with(srv: &TestServer, id: &str, params: Value) {
    ready_mesh_row(srv, id);
    let store = &srv.server.as_ref().unwrap().app().store;
    let mut row = store.get_mesh(id).unwrap().unwrap();
    row.params = params;
    // rewrite the row through the store's own API: delete and insert it again as ready
    assert!(store.delete_mesh(id).unwrap());
    row.status = MeshStatus::Preprocessing;
    store.insert_mesh_if_absent(&row).unwrap();
    store.finish_mesh(id, Ok((json!([]), json!({})))).unwrap();
}

/// || a - b ||_F / || b ||_F of two shapes' learned spectral features.
fn feature_distance(
    a: &heatcorr::correspond::SpectralFeatures,
    b: &heatcorr::correspond::SpectralFeatures,
) -> f64 {
    (&a.coefficients - &b.coefficients).norm_l2() / b.coefficients.norm_l2()
}

/// `base_model`: a job fine-tunes from the shipped default model. With two steps at a tiny learning
/// rate its network is nearly the base's (features within 1e-3, relative), while the same job from
/// scratch gives features that are nothing like the base's; the card and the job name the base; a
/// base the meshes do not fit is 422; a base model still needed by a queued job cannot be deleted.
#[test]
fn training_job_fine_tunes_from_a_base_model() {
    let models = crate::common::shipped_models();
    let data = temp_dir("finetune-data");
    let srv = default_model_server(&data, &models, |_| {});
    let c = client();
    let t0 = Instant::now();
    let a = lumpy(3);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(&c, &srv, off_text(&a)),
        upload_ready(&c, &srv, off_text(&b)),
    );
    eprintln!("[{:.1}s] uploaded", t0.elapsed().as_secs_f64());
    let body = |name: &str, base: Option<&str>| {
        json!({"meshes": [ma, mb], "loss": "heat", "iterations": 2,
               "schedule": [{"from_iteration": 0, "t": 0.01}], "vertices_per_step": 200,
               "learning_rate": 1e-7, "seed": 3, "name": name, "base_model": base})
    };
    let run = |body: Value| -> Value {
        let job = submit_training(&c, &srv, &body);
        let id = job["id"].as_str().unwrap().to_string();
        wait_for_job_end(&c, &srv, &id, Duration::from_secs(300))
    };
    let ft = run(body("ft-model", Some("default")));
    assert_eq!(ft["status"], "succeeded", "{ft}");
    assert_eq!(ft["base_model"], "default");
    let scratch = run(body("scratch-model", None));
    assert_eq!(scratch["status"], "succeeded", "{scratch}");
    assert_eq!(scratch["base_model"], Value::Null);
    eprintln!("[{:.1}s] trained", t0.elapsed().as_secs_f64());

    // the registry names the base model, in the entry and in the card
    let m = ok_json(
        c.get(srv.url("/v1/models/ft-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["base_model"], "default", "{m}");
    assert_eq!(m["card"]["base_model"], "default");
    assert_eq!(m["card"]["training"]["base_model"], "default");
    let base_card = ok_json(
        c.get(srv.url("/v1/models/default")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(
        m["card"]["config"], base_card["card"]["config"],
        "the base's architecture"
    );
    assert_eq!(m["card"]["k"], base_card["card"]["k"], "the base's k");
    // and what the run started from: the base's weights and its own run
    assert_eq!(
        m["card"]["train"]["init"]["weights_sha256"], base_card["card"]["weights_sha256"],
        "{m}"
    );
    assert_eq!(
        m["card"]["train"]["init"]["train"],
        base_card["card"]["train"]
    );
    let solve = |card: &Value| {
        card["train"]["weights"]["fmap_orientation"]
            .as_f64()
            .unwrap_or(0.0)
    };
    assert_eq!(
        solve(&m["card"]),
        solve(&base_card["card"]),
        "the base's functional-map solve: {}",
        m["card"]
    );
    eprintln!(
        "fine-tuned with the base's solve weight {}",
        solve(&m["card"])
    );
    let s = ok_json(
        c.get(srv.url("/v1/models/scratch-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(s["base_model"], Value::Null);
    assert!(s["card"]["train"].get("init").is_none(), "{s}");

    // the weights came from the base: nearly its features; from scratch: other features
    let load = |id: &str| heatcorr::fmnet::load_model(&stored_model(&data, id)).unwrap();
    let shape =
        heatcorr::shape::Shape::from_bytes(&stored(&data, &format!("shapes/{ma}.shape"))).unwrap();
    let feats = |id: &str| heatcorr::correspond::spectral_features(&load(id), &shape).unwrap();
    let (f_base, f_ft, f_scratch) = (feats("default"), feats("ft-model"), feats("scratch-model"));
    let (d_ft, d_scratch) = (
        feature_distance(&f_ft, &f_base),
        feature_distance(&f_scratch, &f_base),
    );
    eprintln!("feature distance to the base: fine-tuned {d_ft:.2e}, from scratch {d_scratch:.2e}");
    assert!(d_ft < 1e-3, "fine-tuned features {d_ft} from the base's");
    assert!(
        d_scratch > 0.1,
        "from-scratch features {d_scratch} from the base's"
    );

    // bases the meshes do not fit: 422 with the reason
    let mut small = body("x", Some("default"));
    small["vertices_per_step"] = json!(50);
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&small)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("vertices_per_step"),
        "{p}"
    );
    let mut other = serde_json::to_value(heatcorr::shape::PreprocessParams::default()).unwrap();
    other["shot_radius"] = json!(0.2);
    ready_mesh_row_with(&srv, "other-a", other.clone());
    ready_mesh_row_with(&srv, "other-b", other);
    let mut mismatch = body("x", Some("default"));
    mismatch["meshes"] = json!(["other-a", "other-b"]);
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&mismatch)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("preprocessed"),
        "{p}"
    );
    let mut unknown = body("x", Some("no-such-model"));
    unknown["name"] = Value::Null;
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&unknown)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("unknown base_model"),
        "{p}"
    );

    // a model that a queued job fine-tunes from cannot be deleted until the job is done
    let mut long = body("long", None);
    long["iterations"] = json!(100000);
    let long = submit_training(&c, &srv, &long);
    let queued = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&body("ft2", Some("ft-model")))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let p = problem(
        c.delete(srv.url("/v1/models/ft-model")).send().unwrap(),
        409,
    );
    assert!(p["detail"].as_str().unwrap().contains("base model"), "{p}");
    for j in [&queued, &long] {
        let id = j["id"].as_str().unwrap();
        let r = c
            .post(srv.url(&format!("/v1/training-jobs/{id}/cancel")))
            .send()
            .unwrap();
        assert_eq!(r.status(), 200);
    }
    let qid = queued["id"].as_str().unwrap();
    wait_job(&c, &srv, qid, "cancelled", |j| j["status"] == "cancelled");
    assert_eq!(
        c.delete(srv.url("/v1/models/ft-model"))
            .send()
            .unwrap()
            .status(),
        204
    );
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

/// Simultaneous cache misses: N concurrent correspondence requests between the same two cold meshes,
/// every other one in the opposite direction (so requests want the two shapes' features in opposite
/// orders while each computes its two side by side), run the network once per mesh (the cache's
/// computation counter), all in one direction get the same map, and each says `miss` (it computed
/// one of the two) or `shared` (it waited for a concurrent computation).
#[test]
fn concurrent_cache_misses_compute_the_features_once() {
    let models = crate::common::shipped_models();
    const N: usize = 4;
    let data = temp_dir("singleflight-data");
    let srv = default_model_server(&data, &models, |s| {
        s.max_concurrent_matches = N;
        s.match_wait = Duration::from_secs(60);
    });
    let c = client();
    let a = lumpy(3);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(&c, &srv, off_text(&a)),
        upload_ready(&c, &srv, off_text(&b)),
    );
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    assert_eq!(cache.feature_computations(), 0, "a cold cache");
    let req = json!({"source": ma, "target": mb, "refine": "none"});
    let reversed = json!({"source": mb, "target": ma, "refine": "none"});
    let barrier = std::sync::Barrier::new(N);
    let answers: Vec<Value> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..N)
            .map(|i| {
                let (c, req, barrier, url) = (
                    c.clone(),
                    if i % 2 == 0 { &req } else { &reversed }.clone(),
                    &barrier,
                    srv.url("/v1/correspondences"),
                );
                scope.spawn(move || {
                    barrier.wait();
                    ok_json(
                        c.post(url).json(&req).send().unwrap(),
                        200,
                        "Correspondence",
                    )
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let kinds: Vec<&str> = answers
        .iter()
        .map(|a| a["feature_cache"].as_str().unwrap())
        .collect();
    eprintln!("feature_cache of {N} concurrent requests: {kinds:?}");
    assert_eq!(
        cache.feature_computations(),
        2,
        "the network ran once per mesh, not once per request: {kinds:?}"
    );
    let misses = kinds.iter().filter(|k| **k == "miss").count();
    assert!((1..=2).contains(&misses), "{kinds:?}");
    assert!(
        kinds.iter().all(|k| *k == "miss" || *k == "shared"),
        "{kinds:?}"
    );
    for (i, a) in answers.iter().enumerate().skip(2) {
        assert_eq!(a["map"], answers[i % 2]["map"], "request {i}");
    }
    let again = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(again["feature_cache"], "hit");
    assert_eq!(cache.feature_computations(), 2);
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

/// `inference_precision` (`HEATCORR_INFERENCE_PRECISION`) sets the precision of every model's
/// network: the response says which ran, and the bf16 map is the f32 one (the shipped card's, by the
/// uncached path) at nearly every vertex.
#[test]
fn the_server_sets_the_inference_precision() {
    let models = crate::common::shipped_models();
    let data = temp_dir("precision-data");
    let srv = default_model_server(&data, &models, |s| {
        s.inference_precision = Some(heatcorr::fmnet::host_net::Precision::Bf16);
    });
    let c = client();
    let a = lumpy(3);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(&c, &srv, off_text(&a)),
        upload_ready(&c, &srv, off_text(&b)),
    );
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&json!({"source": ma, "target": mb, "refine": "none"}))
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(r["precision"], "bf16");
    let shape = |id: &str| stored(&data, &format!("shapes/{id}.shape"));
    let f32_map = engine::correspond(
        &models.join("default"),
        &shape(&ma),
        &shape(&mb),
        &engine::MatchOptions {
            refine: "none".into(),
            reverse: false,
            fmap_orientation: None,
            partial_source: None,
            cancel: Default::default(),
        },
    )
    .unwrap();
    assert_eq!(f32_map.precision, "f32");
    let map = r["map"].as_array().unwrap();
    assert_eq!(map.len(), f32_map.map.len());
    let same = map
        .iter()
        .zip(&f32_map.map)
        .filter(|(x, y)| x.as_u64() == Some(**y as u64))
        .count();
    eprintln!(
        "bf16 and f32 maps agree at {same} of {} vertices",
        map.len()
    );
    assert!(same * 100 >= 95 * map.len(), "{same} of {}", map.len());
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

/// The request timeout (`request_timeout`, `HEATCORR_REQUEST_TIMEOUT_S`): a correspondence that runs
/// past it answers 503 problem+json "the request timed out" at the timeout, not when the computation
/// ends; the computation still finishes in the background, keeping its correspondence slot until then
/// (all slots free only once its features are cached), and the server serves on.
#[test]
fn a_request_past_the_timeout_answers_503_problem_json() {
    let models = crate::common::shipped_models();
    const TIMEOUT: Duration = Duration::from_millis(200);
    let data = temp_dir("timeout-data");
    let srv = default_model_server(&data, &models, |s| {
        s.request_timeout = TIMEOUT;
        s.max_concurrent_matches = 2;
    });
    let c = client();
    // meshes whose cold correspondence (model load, two network passes, ZoomOut) takes well over
    // the timeout
    let a = lumpy(4);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(&c, &srv, off_text(&a)),
        upload_ready(&c, &srv, off_text(&b)),
    );
    let app = srv.server.as_ref().unwrap().app().clone();
    let done = || {
        app.match_cache.features(&ma, "default").is_some()
            && app.match_cache.features(&mb, "default").is_some()
    };
    assert!(!done(), "a cold cache");
    let cancelled = || {
        let m = c.get(srv.url("/metrics")).send().unwrap().text().unwrap();
        m.lines()
            .find_map(|l| l.strip_prefix("heatcorr_correspondences_cancelled_total "))
            .map_or(0.0, |v| v.trim().parse::<f64>().unwrap())
    };
    let cancelled_before = cancelled();
    let sent = Instant::now();
    let r = c
        .post(srv.url("/v1/correspondences"))
        .header("x-request-id", "slow-1")
        .json(&json!({"source": ma, "target": mb, "refine": "zoomout"}))
        .send()
        .unwrap();
    let answered = sent.elapsed();
    // read the slots before the cache: all slots free must mean the computation has ended
    let free_slots = app.match_slots.available_permits();
    let finished = done();
    assert_eq!(r.headers()["x-request-id"], "slow-1");
    let p = problem(r, 503);
    assert_eq!(p["detail"], "the request timed out", "{p}");
    assert_eq!(p["request_id"], "slow-1");
    assert_eq!(p["instance"], "/v1/correspondences");
    assert!(
        answered >= TIMEOUT && answered < TIMEOUT + Duration::from_secs(5),
        "answered after {answered:?}"
    );
    assert!(
        finished || free_slots < 2,
        "the timed-out computation still runs but gave its slot back"
    );
    // the features (shared through the cache) are finished in the background and cached; the
    // request's own part (the functional map, ZoomOut) is cancelled, and every slot is free again
    let start = Instant::now();
    while !(done() && app.match_slots.available_permits() == 2) {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the background computation did not finish"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        cancelled() - cancelled_before,
        1.0,
        "the timed-out request's computation was not cancelled"
    );
    eprintln!(
        "answered 503 after {answered:?}; the computation ended by {:?} after the request (still running when answered: {})",
        sent.elapsed(),
        !finished
    );
    ok_json(c.get(srv.url("/healthz")).send().unwrap(), 200, "Health");
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

/// Mean distance from the matched target vertex to the true one (the identity: the meshes are bends
/// of one mesh), over the source vertices, in units of the target's bounding-box diagonal.
fn identity_map_error(map: &[Value], target: &heatcorr::mesh::TriMesh) -> f64 {
    let p = &target.positions;
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for q in p {
        for d in 0..3 {
            lo[d] = lo[d].min(q[d]);
            hi[d] = hi[d].max(q[d]);
        }
    }
    let diag = (0..3).map(|d| (hi[d] - lo[d]).powi(2)).sum::<f64>().sqrt();
    assert_eq!(map.len(), p.len());
    let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|d| (a[d] - b[d]).powi(2)).sum::<f64>().sqrt();
    map.iter()
        .enumerate()
        .map(|(i, j)| dist(p[j.as_u64().unwrap() as usize], p[i]))
        .sum::<f64>()
        / (p.len() as f64 * diag)
}

/// Loss `supervised` with `"ground_truth": "identity"`: bends of one mesh (vertex i the same point on
/// each, uploaded as OFF so repair keeps the order) train through the queue to `succeeded` and
/// register a model. The ground truth is used: the soft-error loss falls (to below 0.85 of its start
/// and of the same job's whose meshes carry a wrong ground truth: each vertex-permuted, so vertex i
/// is another point on every mesh, a labelling no network can fit), and on a held-out pair of bends
/// inside the training range the supervised model's mean error is below 0.8 of the same job's start
/// (the same seed's initial network, one step at a vanishing learning rate) and of the wrong-truth
/// model. Measured (2 shared cores): loss 0.390 -> 0.295 vs 0.426 -> 0.421; held-out error 0.210 vs
/// 0.363 (untrained) and 0.350 (wrong truth) of the bounding-box diagonal. A held-out bend outside
/// the training range (-0.9) did not separate after 100 steps on 4 shapes (0.32 / 0.37 / 0.30).
/// Without ground_truth, with another vertex count, or with a mesh whose preprocessing changed the
/// vertex order: 422 naming the reason.
#[test]
fn supervised_training_uses_the_identity_ground_truth() {
    let (data, models) = (temp_dir("sup-data"), temp_dir("sup-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 4 << 20;
    s.sync_budget_vertices = 2000;
    s.preprocess.shot_radius = 0.25;
    s.preprocess.k = 30;
    let srv = TestServer::start(s);
    let c = client();
    let t0 = Instant::now();
    let base = lumpy(3);
    let n = base.n_vertices();
    let upload = |m: &heatcorr::mesh::TriMesh| upload_ready(&c, &srv, off_text(m));
    let angles = [-0.6, -0.2, 0.3, 0.7];
    let train: Vec<heatcorr::mesh::TriMesh> = angles
        .iter()
        .map(|&a| heatcorr::mesh::generate::bend(&base, a))
        .collect();
    let ids: Vec<String> = train.iter().map(upload).collect();
    // wrong ground truth: every training mesh relabelled by its own permutation
    let wrong: Vec<String> = train
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let step = [37u32, 101, 211, 307][k];
            let perm: Vec<u32> = (0..n as u32)
                .map(|i| (i * step + 5 * k as u32) % n as u32)
                .collect();
            assert_eq!(perm.iter().collect::<BTreeSet<_>>().len(), n);
            let faces: Vec<usize> = (0..m.n_faces()).collect();
            upload(&heatcorr::mesh::generate::permuted(m, &perm, &faces))
        })
        .collect();
    // held out: two other bends
    let (hx, hy) = (
        heatcorr::mesh::generate::bend(&base, -0.4),
        heatcorr::mesh::generate::bend(&base, 0.5),
    );
    let (hx_id, hy_id) = (upload(&hx), upload(&hy));
    eprintln!(
        "[{:.1}s] uploaded {n}-vertex meshes",
        t0.elapsed().as_secs_f64()
    );

    let body = |meshes: &[String], name: &str, iterations: u64, lr: f64| {
        json!({"meshes": meshes, "loss": "supervised", "ground_truth": "identity",
               "iterations": iterations, "schedule": [{"from_iteration": 0, "t": 0.05}],
               "vertices_per_step": 640, "learning_rate": lr, "seed": 5, "name": name})
    };
    let post = |b: &Value| c.post(srv.url("/v1/training-jobs")).json(b).send().unwrap();
    let run = |b: Value| -> Value {
        let job = ok_json(post(&b), 202, "TrainingJob");
        let id = job["id"].as_str().unwrap().to_string();
        wait_for_job_end(&c, &srv, &id, Duration::from_secs(600))
    };

    // the refusals first: no job runs for them
    let mut none = body(&ids, "x", 10, 1e-3);
    none.as_object_mut().unwrap().remove("ground_truth");
    let p = problem(post(&none), 422);
    assert!(
        p["detail"].as_str().unwrap().contains("ground_truth"),
        "{p}"
    );
    let coarse = upload(&lumpy(2));
    let p = problem(
        post(&body(&[ids[0].clone(), coarse.clone()], "x", 10, 1e-3)),
        422,
    );
    let d = p["detail"].as_str().unwrap();
    assert!(d.contains("one vertex count") && d.contains(&coarse), "{p}");
    // an unreferenced vertex: same count on both, but repair removes it, so the order map is not
    // the identity
    let mut loose = base.clone();
    loose.positions.push([3.0, 3.0, 3.0]);
    let (la, lb) = (
        upload(&loose),
        upload(&heatcorr::mesh::generate::bend(&loose, 0.4)),
    );
    let p = problem(post(&body(&[la.clone(), lb], "x", 10, 1e-3)), 422);
    let d = p["detail"].as_str().unwrap();
    assert!(d.contains("in their order") && d.contains(&la), "{p}");

    let iterations: u64 = 100;
    let lr = 1e-3;
    let sup = run(body(&ids, "sup-model", iterations, lr));
    assert_eq!(sup["status"], "succeeded", "{sup}");
    assert_eq!(sup["model"], "sup-model");
    assert_eq!(sup["spec"]["ground_truth"], "identity");
    let m = ok_json(
        c.get(srv.url("/v1/models/sup-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["card"]["training"]["loss"], "supervised");
    assert_eq!(m["card"]["training"]["ground_truth"], "identity");
    let start = run(body(&ids, "start-model", 1, 1e-9));
    assert_eq!(start["status"], "succeeded", "{start}");
    let bad = run(body(&wrong, "wrong-model", iterations, lr));
    assert_eq!(bad["status"], "succeeded", "{bad}");
    eprintln!("[{:.1}s] trained", t0.elapsed().as_secs_f64());

    let error = |model: &str| {
        let r = ok_json(
            c.post(srv.url("/v1/correspondences"))
                // the network's own map refined (the default, zoomout-select, may answer from the
                // SHOT start, which does not depend on the model)
                .json(
                    &json!({"source": hx_id, "target": hy_id, "model": model, "refine": "zoomout"}),
                )
                .send()
                .unwrap(),
            200,
            "Correspondence",
        );
        identity_map_error(r["map"].as_array().unwrap(), &hy)
    };
    let (e_sup, e_start, e_wrong) = (
        error("sup-model"),
        error("start-model"),
        error("wrong-model"),
    );
    let mean = |h: &[Value]| h.iter().map(|p| p[1].as_f64().unwrap()).sum::<f64>() / h.len() as f64;
    let (hs, hw) = (
        sup["loss_history"].as_array().unwrap(),
        bad["loss_history"].as_array().unwrap(),
    );
    let (s0, s1) = (mean(&hs[..20]), mean(&hs[hs.len() - 20..]));
    let (w0, w1) = (mean(&hw[..20]), mean(&hw[hw.len() - 20..]));
    eprintln!(
        "soft-error loss, mean of the first and last 20 steps: supervised {s0:.4} -> {s1:.4}, wrong ground truth {w0:.4} -> {w1:.4}"
    );
    eprintln!(
        "held-out mean error / bbox diagonal: supervised {e_sup:.4}, untrained {e_start:.4}, wrong ground truth {e_wrong:.4}"
    );
    srv.stop();
    std::fs::remove_dir_all(&data).ok();
    std::fs::remove_dir_all(&models).ok();
    // consistent labels can be fitted, inconsistent ones cannot
    assert!(s1 < 0.85 * s0, "supervised loss {s0} -> {s1}");
    assert!(
        s1 < 0.85 * w1,
        "supervised loss {s1} vs wrong ground truth {w1}"
    );
    assert!(
        e_sup < 0.8 * e_start,
        "supervised {e_sup} vs untrained {e_start}"
    );
    assert!(
        e_sup < 0.8 * e_wrong,
        "supervised {e_sup} vs wrong ground truth {e_wrong}"
    );
}

// ---- hardening regressions (issue 29): each test failed before its fix ----

/// A ready mesh row owned by `tenant` (no shape file: only the submission checks read it).
fn ready_mesh_row_of(srv: &TestServer, id: &str, tenant: &str) {
    ready_mesh_row(srv, id);
    let store = &srv.server.as_ref().unwrap().app().store;
    let mut row = store.get_mesh(id).unwrap().unwrap();
    store.delete_mesh(id).unwrap();
    row.tenant = tenant.into();
    store.insert_mesh_if_absent(&row).unwrap();
    store.finish_mesh(id, Ok((json!([]), json!({})))).unwrap();
}

#[test]
fn a_training_job_never_takes_a_published_or_reserved_name() {
    let (data, models) = (temp_dir("names-data"), temp_dir("names-models"));
    shipped_model(&models, "plain");
    let srv = start_with_counting(settings(&data, &models));
    let c = client();
    ready_mesh_row(&srv, "mesh-a");
    ready_mesh_row(&srv, "mesh-b");
    let body = |name: &str| {
        json!({"meshes": ["mesh-a", "mesh-b"], "loss": "heat", "iterations": 100000, "name": name,
               "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 1500,
               "learning_rate": 0.001, "seed": 1})
    };
    let post = |b: Value| {
        c.post(srv.url("/v1/training-jobs"))
            .json(&b)
            .send()
            .unwrap()
    };
    for taken in ["plain", "default"] {
        let p = problem(post(body(taken)), 409);
        assert!(p["detail"].as_str().unwrap().contains(taken), "{p}");
    }
    // a name a queued or running job will publish is taken too
    let job = ok_json(post(body("fresh")), 202, "TrainingJob");
    problem(post(body("fresh")), 409);
    let jobs: Value = c
        .get(srv.url("/v1/training-jobs"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(jobs["jobs"].as_array().unwrap().len(), 1, "{jobs}");
    // the published model's files are untouched
    assert_eq!(
        stored(
            &data,
            &format!("{}/weights.safetensors", model_key(&data, "plain"))
        ),
        b"not real weights"
    );
    c.post(srv.url(&format!(
        "/v1/training-jobs/{}/cancel",
        job["id"].as_str().unwrap()
    )))
    .send()
    .unwrap();
    srv.stop();
}

#[test]
fn a_second_server_on_one_data_directory_is_refused() {
    let (data, models) = (temp_dir("lock-data"), temp_dir("lock-models"));
    let first = TestServer::start(settings(&data, &models));
    let second = first.rt.block_on(Server::start(settings(&data, &models)));
    let Err(e) = second else {
        panic!("a second server started on the same data directory");
    };
    assert!(
        e.to_string().contains("in use by another heatcorr server"),
        "{e}"
    );
    first.stop();
    // once the first has stopped, the directory is free
    TestServer::start(settings(&data, &models)).stop();
}

#[test]
fn a_failed_mesh_is_preprocessed_again_when_uploaded_again() {
    if shared_stores() {
        // an object store has no directory to put a file in the place of
        crate::common::note(
            "runs on the data directory only: its fault is a file where the shapes directory was",
        );
        return;
    }
    let (data, models) = (temp_dir("retry-data"), temp_dir("retry-models"));
    let srv = TestServer::start(settings(&data, &models));
    let c = client();
    // a transient fault: the shapes directory cannot be written (a file in its place)
    let shapes = data.join("shapes");
    std::fs::remove_dir_all(&shapes).unwrap();
    std::fs::write(&shapes, b"in the way").unwrap();
    let bytes = icosphere_off(2).into_bytes();
    let m = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(bytes.clone())
            .send()
            .unwrap(),
        201,
        "Mesh",
    );
    let id = m["id"].as_str().unwrap().to_string();
    let failed = wait_mesh(&c, &srv, &id);
    assert_eq!(failed["status"], "failed", "{failed}");
    assert!(failed["error"]
        .as_str()
        .unwrap()
        .contains("storing the shape"));
    // fixed; the same upload is preprocessed again (202), not answered with the old failure
    std::fs::remove_file(&shapes).unwrap();
    std::fs::create_dir_all(&shapes).unwrap();
    let again = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(bytes.clone())
            .send()
            .unwrap(),
        202,
        "Mesh",
    );
    assert_eq!(again["id"], id.as_str());
    assert_eq!(again["status"], "preprocessing");
    assert_eq!(wait_mesh(&c, &srv, &id)["status"], "ready");
    // a ready mesh uploaded again is left alone (200)
    ok_json(
        c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap(),
        200,
        "Mesh",
    );
    srv.stop();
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

#[test]
fn tokens_carry_a_tenant_and_a_scope() {
    let (data, models) = (temp_dir("tenant-data"), temp_dir("tenant-models"));
    shipped_model(&models, "plain");
    let mut s = settings(&data, &models);
    tenant_settings(&mut s);
    let srv = start_with_counting(s);
    let c = client();
    let get = |path: &str, token: Option<&str>| {
        let r = c.get(srv.url(path));
        match token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
        .send()
        .unwrap()
    };
    // liveness and readiness stay open; every other route needs a token, reads included
    assert_eq!(get("/healthz", None).status(), 200);
    // (503 here: the stand-in shipped model does not load; the point is that no token is asked)
    assert_ne!(get("/readyz", None).status(), 401);
    for path in [
        "/v1/meshes",
        "/v1/models",
        "/v1/training-jobs",
        "/openapi.yaml",
        "/metrics",
    ] {
        let r = get(path, None);
        assert_eq!(r.headers()["www-authenticate"], "Bearer", "{path}");
        problem(r, 401);
    }
    // the scheme is case-insensitive (RFC 9110 11.1)
    let r = c
        .get(srv.url("/v1/meshes"))
        .header("authorization", "bearer acme-r")
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    // /metrics: its own token or an admin one
    assert_eq!(get("/metrics", Some("m")).status(), 200);
    assert_eq!(get("/metrics", Some("root")).status(), 200);
    problem(get("/metrics", Some("acme-w")), 403);
    problem(get("/v1/meshes", Some("m")), 401);
    // a read token cannot write
    let p = problem(
        c.post(srv.url("/v1/meshes"))
            .bearer_auth("acme-r")
            .body(icosphere_off(1))
            .send()
            .unwrap(),
        403,
    );
    assert!(p["detail"].as_str().unwrap().contains("write"), "{p}");
    // one file uploaded by two tenants: two records, neither visible to the other
    let upload = |token: &str| {
        let r = c
            .post(srv.url("/v1/meshes"))
            .bearer_auth(token)
            .body(icosphere_off(1))
            .send()
            .unwrap();
        ok_json(r, 201, "Mesh")["id"].as_str().unwrap().to_string()
    };
    let (a, b) = (upload("acme-w"), upload("beta-w"));
    assert_ne!(a, b);
    let ids = |token: &str| -> Vec<String> {
        let v: Value = get("/v1/meshes", Some(token)).json().unwrap();
        v["meshes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["id"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(ids("acme-r"), vec![a.clone()]);
    assert_eq!(ids("beta-w"), vec![b.clone()]);
    assert_eq!(ids("root").len(), 2);
    problem(get(&format!("/v1/meshes/{b}"), Some("acme-r")), 404);
    problem(
        c.delete(srv.url(&format!("/v1/meshes/{a}")))
            .bearer_auth("beta-w")
            .send()
            .unwrap(),
        404,
    );
    assert_eq!(
        get(&format!("/v1/meshes/{a}"), Some("acme-r")).status(),
        200
    );
    // training jobs belong to their tenant; another tenant's meshes are unknown to it
    ready_mesh_row_of(&srv, "acme-1", "acme");
    ready_mesh_row_of(&srv, "acme-2", "acme");
    let body = json!({"meshes": ["acme-1", "acme-2"], "loss": "heat", "iterations": 100000,
                      "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 1500,
                      "learning_rate": 0.001, "seed": 1});
    problem(
        c.post(srv.url("/v1/training-jobs"))
            .bearer_auth("beta-w")
            .json(&body)
            .send()
            .unwrap(),
        422,
    );
    let job = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .bearer_auth("acme-w")
            .json(&body)
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let jid = job["id"].as_str().unwrap();
    problem(
        get(&format!("/v1/training-jobs/{jid}"), Some("beta-w")),
        404,
    );
    problem(
        get(&format!("/v1/training-jobs/{jid}/events"), Some("beta-w")),
        404,
    );
    problem(
        c.post(srv.url(&format!("/v1/training-jobs/{jid}/cancel")))
            .bearer_auth("beta-w")
            .send()
            .unwrap(),
        404,
    );
    let listed: Value = get("/v1/training-jobs", Some("beta-w")).json().unwrap();
    assert!(listed["jobs"].as_array().unwrap().is_empty(), "{listed}");
    assert_eq!(
        get(&format!("/v1/training-jobs/{jid}"), Some("acme-r")).status(),
        200
    );
    // shipped models: read by all, changed by admins only
    assert_eq!(get("/v1/models/plain", Some("beta-w")).status(), 200);
    problem(
        c.delete(srv.url("/v1/models/plain"))
            .bearer_auth("acme-w")
            .send()
            .unwrap(),
        403,
    );
    problem(
        c.post(srv.url("/v1/models/plain/default"))
            .bearer_auth("acme-w")
            .send()
            .unwrap(),
        403,
    );
    assert_eq!(
        c.post(srv.url("/v1/models/plain/default"))
            .bearer_auth("root")
            .send()
            .unwrap()
            .status(),
        200
    );
    c.post(srv.url(&format!("/v1/training-jobs/{jid}/cancel")))
        .bearer_auth("acme-w")
        .send()
        .unwrap();
    srv.stop();
}

/// Every file of the servers on `dir` but the database's: under the data directory, relative to
/// it, and under shared stores also each object in the bucket (`s3:` and its key) but the local
/// copies of models fetched from it.
fn data_files(dir: &Path) -> BTreeSet<String> {
    let mut out = data_dir_files(dir);
    if shared_stores() {
        out.retain(|f| !f.starts_with("cache/"));
        let blobs = blobs_of(dir);
        for top in [
            "uploads",
            "shapes",
            "correspondences",
            "models",
            "checkpoints",
        ] {
            for key in blobs.list(top).unwrap() {
                out.insert(format!("s3:{top}/{key}"));
            }
        }
    }
    out
}

/// Every file under `dir` except the database's, relative to it.
fn data_dir_files(dir: &Path) -> BTreeSet<String> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeSet<String>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                if !rel.starts_with("heatcorr.sqlite3") {
                    out.insert(rel);
                }
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(dir, dir, &mut out);
    out
}

#[test]
fn deletes_and_retention_remove_every_file_of_a_resource() {
    let models = crate::common::shipped_models();
    let data = temp_dir("retention-data");
    let srv = default_model_server(&data, &models, |s| {
        tenant_settings(s);
        s.retention = Some(Duration::from_secs(3));
    });
    let c = client();
    let before = data_files(&data);
    let upload = |bytes: Vec<u8>| {
        let r = c
            .post(srv.url("/v1/meshes"))
            .bearer_auth("acme-w")
            .body(bytes)
            .send()
            .unwrap();
        let id = ok_json(r, 201, "Mesh")["id"].as_str().unwrap().to_string();
        let start = Instant::now();
        while c
            .get(srv.url(&format!("/v1/meshes/{id}")))
            .bearer_auth("acme-w")
            .send()
            .unwrap()
            .json::<Value>()
            .unwrap()["status"]
            == "preprocessing"
        {
            assert!(start.elapsed() < Duration::from_secs(60));
            std::thread::sleep(Duration::from_millis(25));
        }
        id
    };
    let (s, t) = (
        upload(off_text(&lumpy(3))),
        upload(off_text(&heatcorr::mesh::generate::icosphere(3))),
    );
    let corr = |token: &str| {
        c.post(srv.url("/v1/correspondences"))
            .bearer_auth(token)
            .json(&json!({"source": s, "target": t, "refine": "none"}))
            .send()
            .unwrap()
    };
    // another tenant cannot match with acme's meshes, nor read acme's map
    problem(corr("beta-w"), 422);
    let m = ok_json(corr("acme-w"), 200, "Correspondence");
    let id = m["id"].as_str().unwrap();
    for path in [
        format!("/v1/correspondences/{id}"),
        format!("/v1/correspondences/{id}/visualization.glb"),
    ] {
        problem(
            c.get(srv.url(&path)).bearer_auth("beta-w").send().unwrap(),
            404,
        );
        assert_eq!(
            c.get(srv.url(&path))
                .bearer_auth("acme-r")
                .send()
                .unwrap()
                .status(),
            200
        );
    }
    assert!(
        data_files(&data).len() >= before.len() + 5,
        "uploads, shapes, the map"
    );
    // DELETE takes every file of the resource with it
    let del = |path: String| {
        c.delete(srv.url(&path))
            .bearer_auth("acme-w")
            .send()
            .unwrap()
    };
    problem(
        c.delete(srv.url(&format!("/v1/correspondences/{id}")))
            .bearer_auth("beta-w")
            .send()
            .unwrap(),
        404,
    );
    assert_eq!(del(format!("/v1/correspondences/{id}")).status(), 204);
    problem(
        c.get(srv.url(&format!("/v1/correspondences/{id}")))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        404,
    );
    assert_eq!(del(format!("/v1/meshes/{s}")).status(), 204);
    assert_eq!(del(format!("/v1/meshes/{t}")).status(), 204);
    assert_eq!(data_files(&data), before, "what DELETE left behind");
    // retention: what is older than its time to live goes, files included, without a request
    let (s, t) = (
        upload(off_text(&lumpy(3))),
        upload(off_text(&heatcorr::mesh::generate::icosphere(3))),
    );
    let m = ok_json(corr("acme-w"), 200, "Correspondence");
    let id = m["id"].as_str().unwrap().to_string();
    assert_ne!(data_files(&data), before);
    let start = Instant::now();
    while data_files(&data) != before {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "retention left {:?}",
            data_files(&data).difference(&before).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    for path in [
        format!("/v1/meshes/{s}"),
        format!("/v1/meshes/{t}"),
        format!("/v1/correspondences/{id}"),
    ] {
        problem(
            c.get(srv.url(&path)).bearer_auth("root").send().unwrap(),
            404,
        );
    }
    srv.stop();
}

// ---- content negotiation of a map: JSON, .npy, 406 ----

/// The map of a `.npy` answer (read by the crate's own reader: dtype, shape and length checked).
fn npy_map(r: Response) -> Vec<u32> {
    assert_eq!(r.status(), 200, "{}", r.url());
    assert_eq!(r.headers()["content-type"], "application/x-npy");
    let (shape, map) = heatcorr::npy::read_npy_u32(&r.bytes().unwrap()).expect("a uint32 .npy");
    assert_eq!(shape, vec![map.len()]);
    map
}

/// `POST /v1/correspondences` and `GET /v1/correspondences/{id}` answer the map as JSON or `.npy` by
/// `Accept` (weights, wildcards) or `?format=`, 406 problem+json when Accept allows neither, and a
/// job's JSON status (or 409 to a request that takes only `.npy`) until its map exists.
#[test]
fn correspondences_negotiate_json_npy_and_406() {
    let models = crate::common::shipped_models();
    let data = temp_dir("negotiate-data");
    let srv = default_model_server(&data, &models, |s| s.sync_budget_vertices = 2000);
    let c = client();
    let a = lumpy(3);
    let b = heatcorr::mesh::generate::bend(&a, -0.8);
    let (ma, mb) = (
        upload_ready(&c, &srv, off_text(&a)),
        upload_ready(&c, &srv, off_text(&b)),
    );
    let req = json!({"source": ma, "target": mb, "refine": "none"});
    let post = |accept: Option<&str>, query: &str, body: &Value| {
        let mut r = c
            .post(srv.url(&format!("/v1/correspondences{query}")))
            .json(body);
        if let Some(a) = accept {
            r = r.header("accept", a);
        }
        r.send().unwrap()
    };
    let r = post(None, "", &req);
    assert!(r.headers()["vary"]
        .to_str()
        .unwrap()
        .to_ascii_lowercase()
        .contains("accept"));
    let record = ok_json(r, 200, "Correspondence");
    let map = map_of(&record);
    assert_eq!(map.len(), a.positions.len());
    let id = record["id"].as_str().unwrap().to_string();

    // POST: JSON for no preference and wildcards, .npy where it weighs more, 406 where neither
    for accept in [
        "*/*",
        "application/*",
        "application/json",
        "text/html, */*;q=0.1",
    ] {
        let v = ok_json(post(Some(accept), "", &req), 200, "Correspondence");
        assert_eq!(map_of(&v), map, "{accept}");
    }
    for accept in [
        "application/x-npy",
        "application/json;q=0.5, application/x-npy",
        "application/json;q=0, */*",
    ] {
        assert_eq!(npy_map(post(Some(accept), "", &req)), map, "{accept}");
    }
    assert_eq!(npy_map(post(None, "?format=npy", &req)), map);
    let mut with_format = req.clone();
    with_format["format"] = json!("npy");
    assert_eq!(
        npy_map(post(Some("application/json"), "", &with_format)),
        map
    );
    for accept in [
        "text/html",
        "application/json;q=0, application/x-npy;q=0",
        "image/*",
    ] {
        let p = problem(post(Some(accept), "", &req), 406);
        assert_eq!(p["type"], "urn:heatcorr:problem:not-acceptable", "{accept}");
        assert_eq!(
            p["acceptable"],
            json!(["application/json", "application/x-npy"])
        );
    }
    problem(post(None, "?format=csv", &req), 422);
    // the body's format and the query's disagree
    problem(post(None, "?format=json", &with_format), 422);

    // GET by id: the same choices
    let get = |accept: Option<&str>, query: &str| {
        let mut r = c.get(srv.url(&format!("/v1/correspondences/{id}{query}")));
        if let Some(a) = accept {
            r = r.header("accept", a);
        }
        r.send().unwrap()
    };
    for accept in [None, Some("*/*"), Some("application/*;q=0.8")] {
        let v = ok_json(get(accept, ""), 200, "Correspondence");
        assert_eq!(v["map"], record["map"], "{accept:?}");
    }
    assert_eq!(npy_map(get(Some("application/x-npy"), "")), map);
    assert_eq!(
        npy_map(get(
            Some("application/json;q=0.1, application/x-npy;q=0.9"),
            ""
        )),
        map
    );
    assert_eq!(npy_map(get(None, "?format=npy")), map);
    // an explicit format wins over Accept
    assert_eq!(npy_map(get(Some("text/html"), "?format=npy")), map);
    let v = ok_json(
        get(Some("application/x-npy"), "?format=json"),
        200,
        "Correspondence",
    );
    assert_eq!(v["map"], record["map"]);
    let r = get(Some("text/html"), "");
    assert!(r.headers()["vary"].to_str().unwrap().contains("accept"));
    let p = problem(r, 406);
    assert!(p["detail"].as_str().unwrap().contains("text/html"), "{p}");
    problem(get(None, "?format=xml"), 422);
    let r = c
        .get(srv.url("/v1/correspondences/0123456789abcdef"))
        .header("accept", "application/x-npy")
        .send()
        .unwrap();
    problem(r, 404);

    // over the synchronous budget: a job; while it has no map, .npy alone is a 409 with Retry-After,
    // a request that also takes JSON gets the job's status; then the map in either form
    let big = upload_ready(&c, &srv, off_text(&lumpy(4)));
    let r = post(
        Some("application/x-npy"),
        "",
        &json!({"source": ma, "target": big, "refine": "none"}),
    );
    assert_eq!(r.status(), 202);
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let job = ok_json(r, 202, "CorrespondenceJob");
    let r = c
        .get(srv.url(&loc))
        .header("accept", "application/x-npy")
        .send()
        .unwrap();
    if r.status() == 409 {
        eprintln!("the job had no map yet: 409");
        assert!(r.headers().contains_key("retry-after"));
        let p = problem(r, 409);
        assert!(
            matches!(p["job_status"].as_str(), Some("queued" | "running")),
            "{p}"
        );
    } else {
        eprintln!("the job had already ended");
        assert_eq!(npy_map(r).len(), a.positions.len());
    }
    let start = Instant::now();
    let map_async = loop {
        let r = c
            .get(srv.url(&loc))
            .header("accept", "application/x-npy, application/json;q=0.5")
            .send()
            .unwrap();
        assert_eq!(r.status(), 200);
        if r.headers()["content-type"] == "application/x-npy" {
            break npy_map(r);
        }
        let v = ok_json(r, 200, "CorrespondenceJob");
        assert!(
            matches!(v["status"].as_str(), Some("queued" | "running")),
            "{v}"
        );
        assert!(start.elapsed() < Duration::from_secs(120), "{v}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(map_async.len(), a.positions.len());
    let done = ok_json(c.get(srv.url(&loc)).send().unwrap(), 200, "Correspondence");
    assert_eq!(done["id"], job["id"]);
    assert_eq!(map_of(&done), map_async);
    srv.stop();
}

// ---- connections and memory (issue 29 #8) ----

#[test]
fn slow_and_idle_connections_are_closed_and_counted() {
    use std::io::{Read, Write};
    let (data, models) = (temp_dir("conn-data"), temp_dir("conn-models"));
    let mut s = settings(&data, &models);
    s.header_read_timeout = Duration::from_secs(1);
    s.max_connections = 8;
    let srv = TestServer::start(s);
    let addr = srv.base.trim_start_matches("http://").to_string();
    // eight connections take every slot: four silent, four sending half a request head
    let mut held: Vec<std::net::TcpStream> = (0..8)
        .map(|i| {
            let mut t = std::net::TcpStream::connect(&addr).unwrap();
            if i % 2 == 1 {
                t.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                    .unwrap();
            }
            t
        })
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    // a ninth client waits in the backlog until the server has closed the held ones
    let start = Instant::now();
    let r = client().get(srv.url("/healthz")).send().unwrap();
    let waited = start.elapsed();
    assert_eq!(r.status(), 200);
    assert!(
        waited >= Duration::from_millis(500),
        "the ninth connection was served at once ({waited:?}): no connection limit"
    );
    assert!(waited < Duration::from_secs(5), "{waited:?}");
    for t in &mut held {
        t.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut buf = [0u8; 512];
        // closed by the server: end of stream (or a 408 answer, then the end)
        let n = t.read(&mut buf).unwrap_or(0);
        let text = String::from_utf8_lossy(&buf[..n]);
        assert!(n == 0 || text.starts_with("HTTP/1.1 408"), "{text}");
    }
    srv.stop();
}

#[test]
fn request_bodies_in_flight_are_bounded() {
    use std::io::Write;
    let (data, models) = (temp_dir("inflight-data"), temp_dir("inflight-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 64 * 1024;
    s.max_body_bytes_in_flight = 128 * 1024;
    let srv = TestServer::start(s);
    let addr = srv.base.trim_start_matches("http://").to_string();
    // two uploads that declare the largest body and send a little of it hold the whole budget
    let open_upload = || {
        let mut t = std::net::TcpStream::connect(&addr).unwrap();
        t.write_all(
            format!(
                "POST /v1/meshes HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\nOFF\n",
                64 * 1024
            )
            .as_bytes(),
        )
        .unwrap();
        t
    };
    let held = vec![open_upload(), open_upload()];
    std::thread::sleep(Duration::from_millis(300));
    let c = client();
    let r = c
        .post(srv.url("/v1/meshes"))
        .body(icosphere_off(1))
        .send()
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    let p = problem(r, 503);
    assert!(
        p["detail"].as_str().unwrap().contains("request bodies"),
        "{p}"
    );
    // reads are not bounded by it
    assert_eq!(c.get(srv.url("/v1/meshes")).send().unwrap().status(), 200);
    drop(held);
    let start = Instant::now();
    loop {
        let r = c
            .post(srv.url("/v1/meshes"))
            .body(icosphere_off(1))
            .send()
            .unwrap();
        if r.status() == 201 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{}", r.status());
        std::thread::sleep(Duration::from_millis(50));
    }
    srv.stop();
}

#[test]
fn oversized_multipart_is_413_and_echoed_input_is_cut() {
    let (data, models) = (temp_dir("big-data"), temp_dir("big-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 2 << 20;
    let srv = TestServer::start(s);
    let c = client();
    // a chunked multipart body (no Content-Length, so the limit is met while the handler reads it)
    let mut body = Vec::new();
    body.extend_from_slice(
        b"--b\r\nContent-Disposition: form-data; name=\"source\"; filename=\"a.off\"\r\n\r\n",
    );
    body.extend(std::iter::repeat_n(b' ', 3 << 20));
    body.extend_from_slice(b"\r\n--b--\r\n");
    let mut request = b"POST /v1/correspondences HTTP/1.1\r\nHost: x\r\n\
        Content-Type: multipart/form-data; boundary=b\r\nTransfer-Encoding: chunked\r\n\r\n"
        .to_vec();
    for chunk in body.chunks(64 * 1024) {
        request.extend_from_slice(format!("{:x}\r\n", chunk.len()).as_bytes());
        request.extend_from_slice(chunk);
        request.extend_from_slice(b"\r\n");
    }
    request.extend_from_slice(b"0\r\n\r\n");
    let text = {
        use std::io::{Read, Write};
        let mut t = std::net::TcpStream::connect(srv.base.trim_start_matches("http://")).unwrap();
        t.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        // the server may answer and stop reading before the body has all been sent
        let _ = t.write_all(&request);
        let mut buf = Vec::new();
        let _ = t.read_to_end(&mut buf);
        String::from_utf8_lossy(&buf).to_string()
    };
    assert!(
        text.starts_with("HTTP/1.1 413"),
        "{}",
        &text[..text.len().min(400)]
    );
    assert!(text.contains("application/problem+json"), "{text}");
    // a one-megabyte id is echoed cut, and the answer keeps its problem fields
    let long = "x".repeat(1 << 20);
    let p = problem(
        c.post(srv.url("/v1/correspondences"))
            .json(&json!({"source": long, "target": "y"}))
            .send()
            .unwrap(),
        422,
    );
    assert!(p["detail"].as_str().unwrap().len() < 4096, "detail not cut");
    assert!(
        p["instance"].is_string() && p["request_id"].is_string(),
        "{p}"
    );
    srv.stop();
}

/// Every page of a list route for `token`, `limit` rows a page, following `next_cursor` to its end:
/// the ids in order, each page checked against `schema`.
fn all_pages(
    c: &Client,
    srv: &TestServer,
    path: &str,
    field: &str,
    schema: &str,
    token: &str,
    limit: usize,
) -> Vec<String> {
    let (mut ids, mut cursor) = (Vec::new(), None::<String>);
    for _ in 0..100 {
        let mut url = format!("{path}?limit={limit}");
        if let Some(cur) = &cursor {
            url.push_str(&format!("&cursor={cur}"));
        }
        let v = ok_json(
            c.get(srv.url(&url)).bearer_auth(token).send().unwrap(),
            200,
            schema,
        );
        let rows = v[field].as_array().unwrap();
        assert!(rows.len() <= limit, "{url}: {v}");
        ids.extend(rows.iter().map(|r| r["id"].as_str().unwrap().to_string()));
        match v["next_cursor"].as_str() {
            Some(next) => {
                assert_eq!(rows.len(), limit, "a page before the last is full: {v}");
                // opaque, and naming no other tenant's rows
                assert!(!next.contains("beta") && !next.contains("acme"), "{next}");
                cursor = Some(next.to_string());
            }
            None => {
                assert!(v["next_cursor"].is_null(), "{v}");
                return ids;
            }
        }
    }
    panic!("{path}: more than 100 pages");
}

#[test]
fn list_routes_page_by_limit_and_cursor_within_the_tenant() {
    let (data, models) = (temp_dir("page-data"), temp_dir("page-models"));
    shipped_model(&models, "plain");
    let mut s = settings(&data, &models);
    tenant_settings(&mut s);
    let srv = start_with_counting(s);
    let c = client();
    let store = &srv.server.as_ref().unwrap().app().store;
    // interleaved rows of two tenants, some within one millisecond (the order breaks ties by id)
    let (mut acme_meshes, mut acme_jobs, mut acme_models) = (vec![], vec![], vec![]);
    for i in 0..7 {
        let (a, b) = (format!("acme-m{i}"), format!("beta-m{i}"));
        ready_mesh_row_of(&srv, &a, "acme");
        ready_mesh_row_of(&srv, &b, "beta");
        acme_meshes.push(a);
        for tenant in ["acme", "beta"] {
            let id = format!("{tenant}-j{i}");
            let spec = json!({"meshes": ["acme-m0", "acme-m0"], "loss": "heat", "iterations": 100,
                              "schedule": [{"from_iteration": 0, "t": 0.1}],
                              "vertices_per_step": 1500, "learning_rate": 0.001, "seed": 1});
            let job = heatcorr::service::store::NewJob {
                id: &id,
                kind: "training",
                spec: &spec,
                iterations: 100,
                tenant,
                model_name: None,
            };
            store.enqueue(&job, 1000).unwrap();
            let model = heatcorr::service::store::ModelRow {
                id: format!("{tenant}-model{i}"),
                card: json!({"name": format!("{tenant}-model{i}")}),
                dir: format!("models/{tenant}-model{i}"),
                source: "trained".into(),
                job: Some(id.clone()),
                is_default: false,
                created_at: heatcorr::service::store::now_rfc3339(),
                tenant: tenant.into(),
            };
            assert!(store.insert_model(&model).unwrap());
            if tenant == "acme" {
                acme_jobs.push(id);
                acme_models.push(model.id);
            }
        }
    }
    // one page: every row of the tenant in creation order, next_cursor null
    let one = ok_json(
        c.get(srv.url("/v1/meshes"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let ids: Vec<&str> = one["meshes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, acme_meshes, "{one}");
    assert!(one["next_cursor"].is_null());
    for limit in [1, 2, 3, 7, 1000] {
        assert_eq!(
            all_pages(
                &c,
                &srv,
                "/v1/meshes",
                "meshes",
                "MeshList",
                "acme-r",
                limit
            ),
            acme_meshes,
            "limit {limit}"
        );
        assert_eq!(
            all_pages(
                &c,
                &srv,
                "/v1/training-jobs",
                "jobs",
                "TrainingJobList",
                "acme-r",
                limit
            ),
            acme_jobs,
            "limit {limit}"
        );
        // the shipped models are everyone's: first (created before), then acme's
        let m = all_pages(
            &c,
            &srv,
            "/v1/models",
            "models",
            "ModelList",
            "acme-r",
            limit,
        );
        assert_eq!(m[0], "plain", "{m:?}");
        assert_eq!(m[1..], acme_models[..], "limit {limit}");
    }
    // the admin sees both tenants, paged the same way
    assert_eq!(
        all_pages(&c, &srv, "/v1/meshes", "meshes", "MeshList", "root", 4).len(),
        14
    );
    // a row deleted between two pages neither repeats nor skips the others
    let first = ok_json(
        c.get(srv.url("/v1/meshes?limit=3"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let cur = first["next_cursor"].as_str().unwrap().to_string();
    store.delete_mesh("acme-m2").unwrap();
    store.delete_mesh("acme-m3").unwrap();
    let second = ok_json(
        c.get(srv.url(&format!("/v1/meshes?limit=3&cursor={cur}")))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let ids: Vec<&str> = second["meshes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["acme-m4", "acme-m5", "acme-m6"], "{second}");
    assert!(second["next_cursor"].is_null());
    // bad limits and cursors: 422 problem+json naming the parameter
    for q in ["limit=0", "limit=1001", "limit=ten", "limit=-3", "limit="] {
        for path in ["/v1/meshes", "/v1/training-jobs", "/v1/models"] {
            let p = problem(
                c.get(srv.url(&format!("{path}?{q}")))
                    .bearer_auth("acme-r")
                    .send()
                    .unwrap(),
                422,
            );
            assert_eq!(p["parameter"], "limit", "{path}?{q}: {p}");
        }
    }
    // a cursor of another list, or no cursor at all, is refused rather than read as a position
    for bad in [cur.as_str(), "garbage", "eyJ4Ijp9"] {
        let p = problem(
            c.get(srv.url(&format!("/v1/training-jobs?cursor={bad}")))
                .bearer_auth("acme-r")
                .send()
                .unwrap(),
            422,
        );
        assert_eq!(p["parameter"], "cursor", "{p}");
    }
    srv.stop();
}

/// A runner that reports `spec.iterations` iterations at once (a loss each, a checkpoint every 1000),
/// then holds the job running until it is cancelled (at most 60 s).
struct BurstRunner;

impl JobRunner for BurstRunner {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
        let n = ctx.job.spec["iterations"].as_u64().unwrap();
        for i in 1..=n {
            (ctx.progress)(Progress {
                iteration: i,
                t: Some(0.1),
                loss: Some(1.0 / (i as f64 + 0.37)),
                iterations_per_second: Some(1000.0),
                eta_seconds: Some((n - i) as f64 / 1000.0),
                checkpoint: (i % 1000 == 0).then(|| format!("checkpoints/{}/c{i}", ctx.job.id)),
            });
        }
        let start = Instant::now();
        while !ctx.cancel.load(Ordering::SeqCst) && start.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(Outcome::Stopped)
    }
}

#[test]
fn progress_events_carry_a_bounded_loss_summary_and_the_job_the_whole_history() {
    let (data, models) = (temp_dir("summary-data"), temp_dir("summary-models"));
    let mut runners: HashMap<String, Arc<dyn JobRunner>> = HashMap::new();
    runners.insert("training".into(), Arc::new(BurstRunner));
    let srv = TestServer::start_with_runners(settings(&data, &models), runners);
    let c = client();
    ready_mesh_row(&srv, "mesh-a");
    ready_mesh_row(&srv, "mesh-b");
    let n = 10_000u64;
    let body = json!({"meshes": ["mesh-a", "mesh-b"], "loss": "heat", "iterations": n,
                      "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 1500,
                      "learning_rate": 0.001, "seed": 1});
    let job = submit_training(&c, &srv, &body);
    let id = job["id"].as_str().unwrap().to_string();
    // the job's GET: the whole history (written with the checkpoint at the last iteration)
    let j = wait_job(&c, &srv, &id, "every iteration", |j| {
        j["status"] == "running" && j["loss_history"].as_array().unwrap().len() as u64 == n
    });
    let whole = j["loss_history"].as_array().unwrap().clone();
    assert_eq!(j["loss_summary"]["points"], n);

    // a progress event: the summary only, its size bounded whatever the run's length
    let mut sse = sse_open(&c, &srv, &id, None).expect("a stream");
    let e = sse.next_event().unwrap();
    assert_eq!(e.event, "progress");
    let size = e.data.to_string().len();
    let whole_size = Value::Array(whole.clone()).to_string().len();
    assert!(
        whole_size > 200_000,
        "the whole history is {whole_size} bytes"
    );
    assert!(size < 16_000, "a progress event of {size} bytes");
    assert!(e.data.get("loss_history").is_none(), "{}", e.data);
    let summary = &e.data["loss_summary"];
    assert_eq!(summary["points"], n);
    let recent = summary["recent"].as_array().unwrap();
    assert_eq!(recent.len(), 100);
    assert_eq!(recent[..], whole[whole.len() - 100..]);
    let down = summary["downsampled"].as_array().unwrap();
    assert!(down.len() <= 200 && down.len() >= 100, "{}", down.len());
    assert_eq!(down.first(), whole.first());
    assert_eq!(down.last(), whole.last());
    let its: Vec<u64> = down.iter().map(|p| p[0].as_u64().unwrap()).collect();
    assert!(its.windows(2).all(|w| w[0] < w[1]), "{its:?}");
    drop(sse);

    // ?history=full: the events carry the whole history too; anything else is 422
    let r = c
        .get(srv.url(&format!("/v1/training-jobs/{id}/events?history=full")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    use std::io::BufRead as _;
    let mut full = SseReader {
        lines: std::io::BufReader::new(r).lines(),
        comments: 0,
    };
    let e = full.next_event().unwrap();
    assert_eq!(e.data["loss_history"].as_array().unwrap().len() as u64, n);
    drop(full);
    problem(
        c.get(srv.url(&format!("/v1/training-jobs/{id}/events?history=all")))
            .send()
            .unwrap(),
        422,
    );
    // a list carries summaries only
    let list = ok_json(
        c.get(srv.url("/v1/training-jobs")).send().unwrap(),
        200,
        "TrainingJobList",
    );
    assert!(list["jobs"][0].get("loss_history").is_none());
    assert_eq!(list["jobs"][0]["loss_summary"]["points"], n);
    ok_json(
        c.post(srv.url(&format!("/v1/training-jobs/{id}/cancel")))
            .send()
            .unwrap(),
        200,
        "TrainingJob",
    );
    wait_job(&c, &srv, &id, "cancelled", |j| j["status"] == "cancelled");
    srv.stop();
}

/// The `{"meshes": [...]}` block of a viewer page, and one base64 f32 array of it decoded.
fn viewer_data(html: &str) -> Value {
    let tag = r#"<script type="application/json" id="heatcorr-data">"#;
    let start = html.find(tag).expect("a data block") + tag.len();
    let end = start + html[start..].find("</script>").unwrap();
    serde_json::from_str(&html[start..end]).unwrap()
}

fn viewer_f32s(v: &Value) -> Vec<f32> {
    use base64::Engine as _;
    base64::engine::general_purpose::STANDARD
        .decode(v.as_str().unwrap())
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn the_viewer_page_carries_the_scene_for_its_tenant_only() {
    let models = crate::common::shipped_models();
    let data = temp_dir("viewer-data");
    let srv = default_model_server(&data, &models, tenant_settings);
    let c = client();
    let upload = |bytes: Vec<u8>| {
        let r = c
            .post(srv.url("/v1/meshes"))
            .bearer_auth("acme-w")
            .body(bytes)
            .send()
            .unwrap();
        ok_json(r, 201, "Mesh")["id"].as_str().unwrap().to_string()
    };
    let (src, tgt) = (lumpy(2), heatcorr::mesh::generate::icosphere(3));
    let (s, t) = (upload(off_text(&src)), upload(off_text(&tgt)));
    let start = Instant::now();
    let m = loop {
        let r = c
            .post(srv.url("/v1/correspondences"))
            .bearer_auth("acme-w")
            .json(&json!({"source": s, "target": t, "refine": "none"}))
            .send()
            .unwrap();
        if r.status() == 409 {
            // a mesh is still preprocessing
            assert!(start.elapsed() < Duration::from_secs(60));
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        break ok_json(r, 200, "Correspondence");
    };
    let id = m["id"].as_str().unwrap();
    let map: Vec<usize> = m["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let path = format!("/v1/correspondences/{id}/view");
    let r = c.get(srv.url(&path)).bearer_auth("acme-r").send().unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "text/html; charset=utf-8");
    assert!(r.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .contains("connect-src 'none'"));
    let html = r.text().unwrap();
    assert!(html.starts_with("<!DOCTYPE html>"));
    assert!(html.contains(r#"<script type="importmap">"#));
    let scene = viewer_data(&html);
    let (sm, tm) = (&scene["meshes"][0], &scene["meshes"][1]);
    assert_eq!(sm["vertices"], src.n_vertices());
    assert_eq!(tm["vertices"], tgt.n_vertices());
    assert_eq!(tm["faces"], tgt.faces.len());
    // the source's first vertex where it was uploaded (the target is shifted beside it)
    let sp = viewer_f32s(&sm["positions"]);
    assert_eq!(sp.len(), 3 * src.n_vertices());
    assert!((sp[0] as f64 - src.positions[0][0]).abs() < 1e-6);
    // source vertex i wears the colour of target vertex map[i]
    let (sc, tc) = (viewer_f32s(&sm["colors"]), viewer_f32s(&tm["colors"]));
    for (i, &j) in map.iter().enumerate() {
        assert_eq!(sc[3 * i..3 * i + 3], tc[3 * j..3 * j + 3], "vertex {i}");
    }
    // the colours vary over the target (a smooth function of position, not one flat colour)
    assert!(tc.chunks(3).any(|c| c != &tc[..3]));
    // another tenant: not found, as problem+json; no token: 401
    problem(
        c.get(srv.url(&path)).bearer_auth("beta-w").send().unwrap(),
        404,
    );
    problem(c.get(srv.url(&path)).send().unwrap(), 401);
    problem(
        c.get(srv.url("/v1/correspondences/nope/view"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        404,
    );
}

#[test]
fn oversized_request_heads_answer_414_and_431_problem_json() {
    let (data, models) = (temp_dir("head-data"), temp_dir("head-models"));
    let srv = TestServer::start(settings(&data, &models));
    let body_of = |text: &str| -> Value {
        let (head, body) = text.split_once("\r\n\r\n").expect("a head and a body");
        assert!(
            head.to_ascii_lowercase()
                .contains("content-type: application/problem+json"),
            "{head}"
        );
        serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body}"))
    };
    // a request target over the limit
    let long = format!(
        "GET /v1/meshes/{} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        "a".repeat(heatcorr::service::app::MAX_URI_BYTES)
    );
    let (status, text) = raw_http(&srv, long.as_bytes());
    assert_eq!(status, 414, "{text}");
    let p = body_of(&text);
    assert_eq!(p["status"], 414, "{p}");
    assert!(
        p["detail"].as_str().unwrap().contains("request target"),
        "{p}"
    );
    // too many header fields
    let mut many = String::from("GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n");
    for i in 0..=heatcorr::service::app::MAX_HEADER_FIELDS {
        many.push_str(&format!("x-h{i}: v\r\n"));
    }
    many.push_str("\r\n");
    let (status, text) = raw_http(&srv, many.as_bytes());
    assert_eq!(status, 431, "{text}");
    assert_eq!(body_of(&text)["status"], 431);
    // few fields, too many bytes
    let big = format!(
        "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\nx-a: {}\r\nx-b: {}\r\n\r\n",
        "v".repeat(heatcorr::service::app::MAX_HEADER_BYTES / 2),
        "v".repeat(heatcorr::service::app::MAX_HEADER_BYTES / 2),
    );
    let (status, text) = raw_http(&srv, big.as_bytes());
    assert_eq!(status, 431, "{text}");
    assert!(body_of(&text)["detail"].as_str().unwrap().contains("bytes"));
    // just under every limit: served
    let fine = format!(
        "GET /healthz?{} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        "q".repeat(heatcorr::service::app::MAX_URI_BYTES - 20)
    );
    assert_eq!(raw_http(&srv, fine.as_bytes()).0, 200);
    srv.stop();
}

/// The listen backlog is `max_connections` (the kernel's default 128 drops SYNs in a burst of new
/// connections, whose clients then wait a second to retry), read back with `ss` (iproute2).
#[test]
fn the_listen_backlog_holds_max_connections() {
    let (data, models) = (temp_dir("backlog-data"), temp_dir("backlog-models"));
    let mut s = settings(&data, &models);
    s.max_connections = 1000;
    let srv = TestServer::start(s);
    let port = srv.base.rsplit(':').next().unwrap().to_string();
    let out = match std::process::Command::new("ss")
        .args(["-ltnH", &format!("sport = :{port}")])
        .output()
    {
        Ok(o) => String::from_utf8_lossy(&o.stdout).to_string(),
        Err(e) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "ss (iproute2) is needed under CI: {e}"
            );
            crate::common::skip(&format!("ss (iproute2) is not installed: {e}"));
            return;
        }
    };
    // State Recv-Q Send-Q ...: a listening socket's Send-Q is its backlog
    let backlog: u32 = out
        .split_whitespace()
        .nth(2)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no listening socket on {port}: {out:?}"));
    let somaxconn: u32 = std::fs::read_to_string("/proc/sys/net/core/somaxconn")
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(4096);
    assert_eq!(backlog, 1000.min(somaxconn), "{out}");
    srv.stop();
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
            assert!(passed >= 27, "the suite ran only {passed} tests: {summary}");
            crate::common::note(&format!("on PostgreSQL and S3: {summary}"));
        }
        Err(output) => panic!("the suite on PostgreSQL and S3 failed:\n{output}"),
    }
}

/// A mesh record reports holes and handles in its warnings: a sphere with three holes has three
/// boundary loops, a torus genus 1, a closed sphere neither.
#[test]
fn mesh_records_report_boundary_loops_and_genus() {
    let (data, models) = (temp_dir("topology-data"), temp_dir("topology-models"));
    let srv = TestServer::start(settings(&data, &models));
    let c = client();
    let sphere = heatcorr::mesh::generate::icosphere(3);
    let holed = heatcorr::eval::degrade::degrade(
        &sphere,
        heatcorr::eval::degrade::Degradation::Holes(6.0),
        "topology",
    )
    .unwrap()
    .mesh;
    let torus = heatcorr::mesh::generate::torus(1.0, 0.35, 32, 16);
    let warnings = |m: &heatcorr::mesh::TriMesh| {
        let id = upload_new(&c, &srv, off_text(m));
        let m = wait_mesh(&c, &srv, &id);
        check_schema("Mesh", &m);
        m["warnings"].clone()
    };
    let w = warnings(&holed);
    assert!(
        w.as_array()
            .unwrap()
            .contains(&json!({"kind": "boundary-loops", "count": 3})),
        "{w}"
    );
    assert_eq!(warnings(&torus), json!([{"kind": "genus", "genus": 1}]));
    assert_eq!(warnings(&sphere), json!([]));
    srv.stop();
}
