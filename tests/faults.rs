//! Faults of the machine under the real `heatcorr serve` process: a full data directory (a small
//! tmpfs), a read-only data directory, and SIGTERM with a long request in flight.
//!
//! The tmpfs tests need `mount` (root); where it is not permitted they print a SKIP line, and fail
//! under `CI=true`.

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{free_port, lumpy, serve, wait_healthy};

fn spawn(port: u16, data: &Path, models: &Path) -> Child {
    crate::common::spawn_quiet(serve(port, data, models))
}

fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap()
}

/// A tmpfs of `size` at `dir`, unmounted on drop; `None` (with a SKIP line) where mounting is not
/// permitted, a failure under CI=true.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, options: &str, test: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(dir).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", options, "tmpfs"])
            .arg(dir)
            .output();
        match out {
            Ok(o) if o.status.success() => Some(Tmpfs(dir.to_path_buf())),
            other => {
                let why = match other {
                    Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
                    Err(e) => e.to_string(),
                };
                if std::env::var("CI").as_deref() == Ok("true") {
                    panic!("{test}: mounting a tmpfs is not permitted under CI: {why}");
                }
                println!("SKIP {test}: mounting a tmpfs is not permitted here ({why})");
                eprintln!("SKIP {test}: mounting a tmpfs is not permitted here ({why})");
                None
            }
        }
    }
    fn remount(&self, options: &str) {
        let o = Command::new("mount")
            .args(["-o", &format!("remount,{options}")])
            .arg(&self.0)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "remount: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn upload(
    c: &reqwest::blocking::Client,
    base: &str,
    m: &heatcorr::mesh::TriMesh,
) -> reqwest::blocking::Response {
    c.post(format!("{base}/v1/meshes"))
        .body(write_mesh(m, Format::Ply))
        .send()
        .unwrap()
}

fn mesh_status(c: &reqwest::blocking::Client, base: &str, id: &str, want_final: bool) -> Value {
    let t = Instant::now();
    loop {
        let v: Value = c
            .get(format!("{base}/v1/meshes/{id}"))
            .send()
            .unwrap()
            .json()
            .unwrap();
        if !want_final || v["status"] != "preprocessing" {
            return v;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "{v}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn map(c: &reqwest::blocking::Client, base: &str, a: &str, b: &str) -> reqwest::blocking::Response {
    c.post(format!("{base}/v1/correspondences"))
        .json(&json!({"source": a, "target": b}))
        .send()
        .unwrap()
}

/// Fills the file system of `dir` with `path` until it refuses (ENOSPC).
fn fill(path: &Path) {
    use std::io::Write;
    let mut f = std::fs::File::create(path).unwrap();
    let chunk = vec![0x5au8; 64 * 1024];
    loop {
        match f.write(&chunk) {
            Ok(0) => break,
            Ok(_) => {}
            Err(e) => {
                assert_eq!(e.raw_os_error(), Some(28), "filling: {e}");
                break;
            }
        }
    }
    // the last partial pages too
    loop {
        match f.write(&chunk[..512]) {
            Ok(0) | Err(_) => break,
            Ok(_) => {}
        }
    }
    let _ = f.sync_all();
}

fn assert_storage_problem(r: reqwest::blocking::Response, what: &str) {
    let status = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let body: Value = r.json().unwrap_or(Value::Null);
    assert!(
        status == 507 || status == 503,
        "{what}: {status} {body} (want 507 or 503)"
    );
    assert_eq!(ct, "application/problem+json", "{what}: {body}");
    assert_eq!(body["status"], status, "{body}");
    assert_ne!(body["type"], "urn:heatcorr:problem:internal", "{body}");
    let detail = body["detail"].as_str().unwrap_or("").to_lowercase();
    assert!(
        detail.contains("space") || detail.contains("full") || detail.contains("storage"),
        "{what}: the detail does not say the disk is full: {body}"
    );
}

#[test]
fn a_full_data_directory_answers_507_keeps_what_is_stored_and_recovers() {
    let root = std::env::temp_dir().join(format!("heatcorr-full-{}", std::process::id()));
    // no shipped models directory: the built-in default model is registered (and maps compute)
    let (data, models) = (root.join("data"), root.join("no-models"));
    let Some(_fs) = Tmpfs::mount(&data, "size=64m", "disk full") else {
        return;
    };
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let c = client();
    let mut server = spawn(port, &data, &models);
    wait_healthy(&c, &base);
    let ids = two_ready_meshes_and_a_map(&c, &base);
    let shape_bytes = largest_stored_shape(&data);
    println!("a stored shape takes {shape_bytes} bytes");
    let filler = data.join("filler");
    fill(&filler);
    let c_mesh = lumpy(3, 1.0);
    full_it_refuses_an_upload_and_keeps_what_is_stored(&c, &base, &ids, &c_mesh);
    let c_id =
        with_room_for_the_upload_only_the_mesh_fails(&c, &base, &filler, shape_bytes, &c_mesh);
    // space freed: the same upload succeeds
    std::fs::remove_file(&filler).unwrap();
    let id = freed_the_upload_succeeds(&c, &base, &ids, &c_mesh, c_id.as_deref());
    // and the database opens again after a restart, with every mesh ready
    server.kill().ok();
    server.wait().ok();
    let mut server = spawn(port, &data, &models);
    wait_healthy(&c, &base);
    for id in ids.iter().chain([&id]) {
        assert_eq!(mesh_status(&c, &base, id, false)["status"], "ready");
    }
    let r = map(&c, &base, &ids[1], &id);
    assert!(r.status().is_success(), "{}", r.status());
    server.kill().ok();
    server.wait().ok();
    drop(_fs);
    std::fs::remove_dir_all(&root).ok();
}

/// Two meshes uploaded (201) and preprocessed (ready), and a map between them; their ids.
fn two_ready_meshes_and_a_map(c: &reqwest::blocking::Client, base: &str) -> Vec<String> {
    let (a, b) = (lumpy(3, 0.0), generate::bend(&lumpy(3, 0.0), 0.2));
    let mut ids = Vec::new();
    for m in [&a, &b] {
        let r = upload(c, base, m);
        assert_eq!(r.status(), 201);
        let id = r.json::<Value>().unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string();
        let v = mesh_status(c, base, &id, true);
        assert_eq!(v["status"], "ready", "{v}");
        ids.push(id);
    }
    let r = map(c, base, &ids[0], &ids[1]);
    assert!(
        r.status().is_success(),
        "{}: {}",
        r.status(),
        r.text().unwrap_or_default()
    );
    ids
}

/// The size of the largest shape file stored in `data`.
fn largest_stored_shape(data: &Path) -> u64 {
    std::fs::read_dir(data.join("shapes"))
        .unwrap()
        .filter_map(|e| e.ok()?.metadata().ok())
        .map(|m| m.len())
        .max()
        .unwrap()
}

/// On a full disk an upload is refused with a clear problem, a map answers (or is refused the same
/// way), and what was stored is intact.
fn full_it_refuses_an_upload_and_keeps_what_is_stored(
    c: &reqwest::blocking::Client,
    base: &str,
    ids: &[String],
    c_mesh: &heatcorr::mesh::TriMesh,
) {
    assert_storage_problem(upload(c, base, c_mesh), "upload on a full disk");
    let r = map(c, base, &ids[1], &ids[0]);
    if !r.status().is_success() {
        assert_storage_problem(r, "a map on a full disk");
    }
    for id in ids {
        assert_eq!(mesh_status(c, base, id, false)["status"], "ready");
    }
}

/// With room for the upload but not for its shape the mesh fails (cleanly), or the upload is
/// refused with a clear problem; the failed mesh's id.
fn with_room_for_the_upload_only_the_mesh_fails(
    c: &reqwest::blocking::Client,
    base: &str,
    filler: &Path,
    shape_bytes: u64,
    c_mesh: &heatcorr::mesh::TriMesh,
) -> Option<String> {
    let room = (shape_bytes / 4).max(64 * 1024);
    let len = std::fs::metadata(filler).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(filler)
        .unwrap()
        .set_len(len.saturating_sub(room))
        .unwrap();
    let r = upload(c, base, c_mesh);
    if r.status().as_u16() == 201 {
        let id = r.json::<Value>().unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string();
        let v = mesh_status(c, base, &id, true);
        assert_eq!(v["status"], "failed", "the shape cannot fit: {v}");
        Some(id)
    } else {
        assert_storage_problem(r, "upload with little room");
        None
    }
}

/// Space freed: the same upload succeeds (a failed mesh is preprocessed again: 202, with the failed
/// mesh's id), is ready, and maps; its id.
fn freed_the_upload_succeeds(
    c: &reqwest::blocking::Client,
    base: &str,
    ids: &[String],
    c_mesh: &heatcorr::mesh::TriMesh,
    c_id: Option<&str>,
) -> String {
    let r = upload(c, base, c_mesh);
    let want = if c_id.is_some() { 202 } else { 201 };
    assert_eq!(r.status().as_u16(), want);
    let id = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    if let Some(c_id) = c_id {
        assert_eq!(id, c_id);
    }
    assert_eq!(mesh_status(c, base, &id, true)["status"], "ready");
    let r = map(c, base, &ids[0], &id);
    assert!(r.status().is_success(), "{}", r.status());
    id
}

#[test]
fn a_read_only_data_directory_ends_serve_with_one_clear_line() {
    let root = std::env::temp_dir().join(format!("heatcorr-ro-{}", std::process::id()));
    let (data, models) = (root.join("data"), root.join("models"));
    std::fs::create_dir_all(&models).unwrap();
    let Some(fs) = Tmpfs::mount(&data, "size=4m", "read-only data directory") else {
        return;
    };
    fs.remount("ro");
    let t = Instant::now();
    let mut child = serve(free_port(), &data, &models)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(20) {
            child.kill().ok();
            panic!("serve kept running on a read-only data directory");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert!(!status.success(), "exit {status}, stderr {err:?}");
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line on stderr: {err:?}");
    assert!(
        !err.contains("panicked") && !err.contains("backtrace"),
        "{err}"
    );
    assert!(
        err.to_lowercase().contains("read-only") || err.to_lowercase().contains("writ"),
        "the line says the directory cannot be written: {err}"
    );
    assert!(
        err.contains(&*data.to_string_lossy()),
        "the line names the directory: {err}"
    );
    drop(fs);
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn sigterm_stops_the_server_within_its_grace_period_with_a_request_in_flight() {
    use std::io::Write;
    let root = std::env::temp_dir().join(format!("heatcorr-term-{}", std::process::id()));
    let (data, models) = (root.join("data"), root.join("models"));
    std::fs::create_dir_all(&models).unwrap();
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let c = client();
    let mut server = serve(port, &data, &models)
        .args(["--shutdown-grace-s", "2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_healthy(&c, &base);
    // a long request: an upload whose body arrives slowly (it would run to the request timeout)
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "POST /v1/meshes HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n\
         Content-Length: 1000000\r\n\r\nply\n"
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let t = Instant::now();
    let ok = Command::new("kill")
        .args(["-TERM", &server.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    // keep the request alive while the server shuts down
    let status = loop {
        let _ = s.write_all(b"0 ");
        if let Some(st) = server.try_wait().unwrap() {
            break st;
        }
        if t.elapsed() > Duration::from_secs(15) {
            server.kill().ok();
            server.wait().ok();
            panic!("SIGTERM did not stop the server within 15 s (grace period 2 s)");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let took = t.elapsed();
    assert!(status.success(), "exit after SIGTERM: {status}");
    assert!(
        took >= Duration::from_millis(1500),
        "the request in flight did not get the grace period: {took:?}"
    );
    assert!(took < Duration::from_secs(8), "took {took:?}");
    std::fs::remove_dir_all(&root).ok();
}
