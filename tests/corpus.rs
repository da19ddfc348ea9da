//! The hostile-input corpus (tests/corpus/, described file by file in tests/corpus/NOTES.tsv and
//! made by tests/corpus/gen.py): every file goes through `POST /v1/meshes` as a raw body and as a
//! multipart `file` part against a real in-process server, and through `heatcorr preprocess`.
//!
//! For each file, by its `expect` column:
//! - `reject`: both uploads answer 4xx `application/problem+json` with a one-line detail; the CLI exits
//!   non-zero with exactly one line on stderr;
//! - `fail`: the upload is stored (2xx), preprocessing ends `failed` with a one-line error; the CLI
//!   exits non-zero with one line;
//! - `ready`: the upload is stored and preprocessing ends `ready`; the CLI exits 0.
//!
//! Always: no panic or backtrace on stderr, at most 2 s from the request until the mesh has left
//! `preprocessing` (and for the CLI run), and the server still answers `/healthz` afterwards. Files
//! naming external resources (a relative path that is a FIFO in the CLI's working directory, a
//! loopback port this test listens on) must never be opened: a read of the FIFO would hang the CLI,
//! a fetch would reach the listener.

use heatcorr::service::{Server, Settings};
use reqwest::blocking::{multipart, Client, Response};
use serde_json::Value;
use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BOUND: Duration = Duration::from_secs(2);
/// The port the corpus's `http://127.0.0.1:47613/...` URIs name.
const PROBE_PORT: u16 = 47613;

struct Entry {
    file: String,
    expect: String,
}

fn corpus_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/corpus")
}

fn entries() -> Vec<Entry> {
    let notes = std::fs::read_to_string(corpus_dir().join("NOTES.tsv")).unwrap();
    let mut out = Vec::new();
    for line in notes.lines().skip(1) {
        let cols: Vec<&str> = line.split('\t').collect();
        assert_eq!(cols.len(), 4, "NOTES.tsv line: {line}");
        assert!(
            matches!(cols[3], "reject" | "fail" | "ready"),
            "expect column: {line}"
        );
        out.push(Entry {
            file: cols[0].to_string(),
            expect: cols[3].to_string(),
        });
    }
    out
}

struct TempDir(PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!(
        "heatcorr-corpus-{tag}-{}",
        uuid::Uuid::new_v4().simple()
    ));
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

#[test]
fn corpus_is_described_and_small() {
    let listed: std::collections::BTreeSet<String> =
        entries().into_iter().map(|e| e.file).collect();
    let mut total = 0u64;
    let mut on_disk = std::collections::BTreeSet::new();
    for f in std::fs::read_dir(corpus_dir()).unwrap() {
        let f = f.unwrap();
        let name = f.file_name().to_string_lossy().to_string();
        if matches!(name.as_str(), "NOTES.tsv" | "gen.py" | "README.md") {
            continue;
        }
        total += f.metadata().unwrap().len();
        on_disk.insert(name);
    }
    assert_eq!(listed, on_disk, "every corpus file has a line in NOTES.tsv");
    assert!(listed.len() >= 60, "{} files", listed.len());
    assert!(total < 2 << 20, "the corpus is {total} bytes");
}

/// A problem document: 4xx, the media type, `status` equal to the HTTP status, a one-line detail.
fn check_problem(resp: Response, what: &str) -> Result<(), String> {
    let status = resp.status().as_u16();
    let ct = resp
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let body = resp.text().map_err(|e| format!("{what}: body: {e}"))?;
    if !(400..500).contains(&status) {
        return Err(format!("{what}: expected 4xx, got {status}: {body}"));
    }
    if !ct.starts_with("application/problem+json") {
        return Err(format!("{what}: {status} with content type '{ct}'"));
    }
    let p: Value = serde_json::from_str(&body).map_err(|e| format!("{what}: {e}: {body}"))?;
    if p["status"] != status || !p["type"].is_string() || !p["title"].is_string() {
        return Err(format!("{what}: not a problem document: {body}"));
    }
    if p["detail"]
        .as_str()
        .is_some_and(|d| d.contains(['\n', '\r']))
    {
        return Err(format!("{what}: multi-line detail: {body}"));
    }
    Ok(())
}

/// A stored upload: 2xx with an id; then wait until it leaves `preprocessing` (within the bound
/// counted from `start`); the final mesh document.
fn check_stored(
    c: &Client,
    base: &str,
    resp: Response,
    start: Instant,
    what: &str,
) -> Result<Value, String> {
    let status = resp.status().as_u16();
    let body = resp.text().map_err(|e| format!("{what}: body: {e}"))?;
    if !(200..300).contains(&status) {
        return Err(format!(
            "{what}: expected the upload stored, got {status}: {body}"
        ));
    }
    let m: Value = serde_json::from_str(&body).map_err(|e| format!("{what}: {e}: {body}"))?;
    let id = m["id"]
        .as_str()
        .ok_or(format!("{what}: no id: {body}"))?
        .to_string();
    loop {
        let m: Value = c
            .get(format!("{base}/v1/meshes/{id}"))
            .send()
            .and_then(|r| r.json())
            .map_err(|e| format!("{what}: GET mesh: {e}"))?;
        if m["status"] != "preprocessing" {
            if start.elapsed() > BOUND {
                return Err(format!("{what}: preprocessing took {:?}", start.elapsed()));
            }
            return Ok(m);
        }
        if start.elapsed() > BOUND + Duration::from_secs(8) {
            return Err(format!(
                "{what}: still preprocessing after {:?}",
                start.elapsed()
            ));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn check_upload(
    c: &Client,
    base: &str,
    e: &Entry,
    bytes: &[u8],
    multipart: bool,
) -> Result<(), String> {
    let what = format!(
        "{} ({})",
        e.file,
        if multipart { "multipart" } else { "raw" }
    );
    let start = Instant::now();
    let req = c.post(format!("{base}/v1/meshes"));
    let req = if multipart {
        let part = multipart::Part::bytes(bytes.to_vec()).file_name(e.file.clone());
        req.multipart(multipart::Form::new().part("file", part))
    } else {
        req.body(bytes.to_vec())
    };
    let resp = req
        .send()
        .map_err(|err| format!("{what}: request: {err}"))?;
    if e.expect == "reject" {
        check_problem(resp, &what)?;
        if start.elapsed() > BOUND {
            return Err(format!("{what}: the answer took {:?}", start.elapsed()));
        }
        return Ok(());
    }
    let m = check_stored(c, base, resp, start, &what)?;
    match (e.expect.as_str(), m["status"].as_str()) {
        ("ready", Some("ready")) => Ok(()),
        ("fail", Some("failed")) => {
            let err = m["error"].as_str().unwrap_or("");
            if err.is_empty() || err.contains(['\n', '\r']) {
                Err(format!("{what}: failed without a one-line error: {m}"))
            } else {
                Ok(())
            }
        }
        _ => Err(format!("{what}: expected {}, got {m}", e.expect)),
    }
}

fn check_cli(e: &Entry, path: &Path, work: &Path) -> Result<(), String> {
    let what = format!("{} (cli)", e.file);
    let out = work.join("out.shape");
    let start = Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .current_dir(work)
        .args([
            "preprocess",
            "--k",
            "2",
            "--max-vertices",
            "250000",
            "--no-features",
            "--out",
        ])
        .arg(&out)
        .arg(path)
        .env_remove("RUST_BACKTRACE")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|err| format!("{what}: spawn: {err}"))?;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > BOUND + Duration::from_secs(8) {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!(
                "{what}: still running after {:?}, killed",
                start.elapsed()
            ));
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let elapsed = start.elapsed();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    if stderr.contains("panicked")
        || stderr.contains("internal error")
        || stderr.contains("backtrace")
    {
        return Err(format!("{what}: panic: {stderr}"));
    }
    if elapsed > BOUND {
        return Err(format!("{what}: took {elapsed:?}"));
    }
    match e.expect.as_str() {
        "ready" if !status.success() => {
            Err(format!("{what}: expected success, got {status}: {stderr}"))
        }
        "ready" => Ok(()),
        _ if status.success() => Err(format!("{what}: expected a failure, exited 0: {stderr}")),
        _ if stderr.lines().count() != 1 || !stderr.ends_with('\n') || stderr.contains('\r') => {
            Err(format!(
                "{what}: expected one line on stderr, got {stderr:?}"
            ))
        }
        _ => Ok(()),
    }
}

#[test]
fn every_corpus_file_is_answered_cleanly() {
    // The listener the corpus's loopback URIs name; a connection to it is a fetch.
    let probe = std::net::TcpListener::bind(("127.0.0.1", PROBE_PORT)).ok();
    if probe.is_none() {
        eprintln!("note: port {PROBE_PORT} taken; the no-fetch check is skipped");
    }
    let data = temp_dir("data");
    let models = temp_dir("models");
    let work = temp_dir("work");
    // `probe.bin` in the CLI's working directory is a FIFO: opening it for reading blocks.
    let fifo = work.0.join("probe.bin");
    let made = Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !made {
        std::fs::write(&fifo, b"").unwrap();
    }

    let mut settings = Settings::for_data_dir(&data.0);
    settings.models_dir = models.0.clone();
    settings.max_body_bytes = 4 << 20;
    settings.preprocess.k = 2;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let server = rt.block_on(Server::start(settings)).expect("server starts");
    let base = format!("http://{}", server.addr());
    let c = Client::builder()
        .timeout(Duration::from_secs(20))
        .build()
        .unwrap();

    let mut failures = Vec::new();
    let all = entries();
    for e in &all {
        let path = corpus_dir().join(&e.file);
        let bytes = std::fs::read(&path).unwrap();
        for multipart in [false, true] {
            if let Err(msg) = check_upload(&c, &base, e, &bytes, multipart) {
                failures.push(msg);
            }
        }
        if let Err(msg) = check_cli(e, &path, &work.0) {
            failures.push(msg);
        }
        match c.get(format!("{base}/healthz")).send() {
            Ok(r) if r.status().is_success() => {}
            Ok(r) => failures.push(format!("{}: /healthz answered {}", e.file, r.status())),
            Err(err) => {
                failures.push(format!("{}: /healthz: {err}", e.file));
                break;
            }
        }
    }
    if let Some(l) = &probe {
        l.set_nonblocking(true).unwrap();
        if let Ok((_, peer)) = l.accept() {
            failures.push(format!(
                "something fetched an external URI (connection from {peer})"
            ));
        }
    }
    rt.block_on(server.shutdown()).expect("graceful shutdown");
    assert!(
        failures.is_empty(),
        "{} of {} corpus files misbehaved:\n{}",
        failures.len(),
        all.len(),
        failures.join("\n")
    );
}
