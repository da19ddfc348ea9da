//! Fixtures shared by the test modules.

use std::io::Write;
use std::path::{Path, PathBuf};

/// The repository's root.
pub fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `../shared/data/<rel>` (`rel` empty: the folder itself) when it exists. When it does not, the
/// test skips with a visible line ([`skip`]) and gets `None`; but when `../shared/data` exists
/// and lacks `rel`, the data is broken, and the test fails instead of skipping.
pub fn shared_data(rel: &str) -> Option<PathBuf> {
    let root = repo().join("../shared/data");
    let p = if rel.is_empty() {
        root.clone()
    } else {
        root.join(rel)
    };
    if p.exists() {
        return Some(p);
    }
    assert!(
        !root.is_dir(),
        "../shared/data exists but has no {rel}: the test would skip instead of running"
    );
    skip(&format!("../shared/data/{rel} is absent"));
    None
}

/// Say that the running test is skipped, on the process's standard error itself: the test
/// harness captures `eprintln!`, which would hide the line of a test that then passes.
pub fn skip(why: &str) {
    let name = std::thread::current().name().unwrap_or("?").to_string();
    let _ = writeln!(std::io::stderr(), "skipped: {name}: {why}");
}

/// The models shipped in `models/` (committed with the repository, so never absent in a checkout).
pub fn shipped_models() -> PathBuf {
    let dir = repo().join("models");
    for m in ["default", "plain", "oriented"] {
        assert!(
            dir.join(m).join("card.json").is_file(),
            "models/{m} ships with the repository but is missing"
        );
    }
    dir
}

/// A free loopback port (bound and released: a test server takes it next).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `heatcorr serve` on `port` with `data` and `models` and one job worker, not started.
pub fn serve(port: u16, data: &Path, models: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"));
    c.args(["serve", "--addr", &format!("127.0.0.1:{port}")])
        .arg("--data-dir")
        .arg(data)
        .arg("--models-dir")
        .arg(models)
        .args(["--job-workers", "1"]);
    c
}

/// `cmd` started with its output discarded.
pub fn spawn_quiet(mut cmd: std::process::Command) -> std::process::Child {
    cmd.stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("the heatcorr binary starts")
}

/// Waits up to 30 s for `GET {base}/healthz` to answer 2xx.
pub fn wait_healthy(c: &reqwest::blocking::Client, base: &str) {
    let t = std::time::Instant::now();
    while t.elapsed() < std::time::Duration::from_secs(30) {
        if c.get(format!("{base}/healthz"))
            .send()
            .is_ok_and(|r| r.status().is_success())
        {
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    panic!("the server did not become healthy");
}

/// Runs `cmd` to its end or to `deadline` (then kills it): its exit status (`None` when killed),
/// standard output and standard error, both drained on threads so a chatty run cannot block.
pub fn run_until(
    mut cmd: std::process::Command,
    deadline: std::time::Instant,
    what: &str,
) -> (Option<std::process::ExitStatus>, String, String) {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{what} does not start: {e}"));
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = r.read_to_string(&mut s);
            s
        })
    };
    let out = drain(Box::new(child.stdout.take().unwrap()));
    let err = drain(Box::new(child.stderr.take().unwrap()));
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    (status, out.join().unwrap(), err.join().unwrap())
}

/// A shape with local detail (SHOT needs it; smooth spheres give features of too low rank):
/// `level` subdivisions of the icosahedron, bumped and stretched; `phase` shifts the bumps.
pub fn lumpy(level: u32, phase: f64) -> heatcorr::mesh::TriMesh {
    let mut m = heatcorr::mesh::generate::icosphere(level);
    for p in m.positions.iter_mut() {
        let r =
            1.0 + 0.15 * (4.0 * p[0] + phase).sin() * (3.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    m
}

/// `POST {base}/v1/meshes` with `m` as PLY (201, or 200 when it was stored before), then waits up to
/// 60 s for its preprocessing to end; its id. A failed preprocessing fails the test.
pub fn upload_ready(
    c: &reqwest::blocking::Client,
    base: &str,
    m: &heatcorr::mesh::TriMesh,
) -> String {
    use heatcorr::mesh::io::{write_mesh, Format};
    let r = c
        .post(format!("{base}/v1/meshes"))
        .body(write_mesh(m, Format::Ply))
        .send()
        .unwrap();
    assert!(r.status() == 201 || r.status() == 200, "{}", r.status());
    let v: serde_json::Value = r.json().unwrap();
    let id = v["id"].as_str().unwrap().to_string();
    let t = std::time::Instant::now();
    loop {
        let v: serde_json::Value = c
            .get(format!("{base}/v1/meshes/{id}"))
            .send()
            .unwrap()
            .json()
            .unwrap();
        if v["status"] == "ready" {
            return id;
        }
        assert_ne!(v["status"], "failed", "{v}");
        assert!(t.elapsed() < std::time::Duration::from_secs(60));
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

/// A figure or fact a test reports, on the process's standard error itself (see [`skip`]).
pub fn note(what: &str) {
    let name = std::thread::current().name().unwrap_or("?").to_string();
    let _ = writeln!(std::io::stderr(), "note: {name}: {what}");
}
