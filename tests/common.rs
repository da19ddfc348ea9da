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

/// A new empty directory under the system's temporary directory (named by `tag` and this process),
/// removed with everything in it when dropped.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        let d = std::env::temp_dir().join(format!("heatcorr-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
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

/// A PostgreSQL server of the tests' own: Debian's `postgresql` binaries, a cluster made by `initdb`
/// in a temporary directory (trust authentication, user `heatcorr`, loopback only) and started once
/// per test process, stopped when the process ends. [`postgres`] hands it out.
pub struct Postgres {
    pub port: u16,
    next: std::sync::atomic::AtomicU32,
    /// Of a server that takes TLS only ([`postgres_tls`]): the CA that signed its certificate.
    pub root_cert: Option<PathBuf>,
}

impl Postgres {
    /// A new, empty database; its URL.
    pub fn database(&self, tag: &str) -> String {
        let n = self.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        // the process id too: a child test process may make databases on its parent's server
        let name = format!("{tag}_{}_{n}", std::process::id());
        let mut admin =
            ::postgres::Client::connect(&self.url("postgres"), ::postgres::NoTls).unwrap();
        admin
            .batch_execute(&format!("CREATE DATABASE \"{name}\""))
            .unwrap();
        self.url(&name)
    }

    /// The URL of database `name`.
    pub fn url(&self, name: &str) -> String {
        format!("postgres://heatcorr@127.0.0.1:{}/{name}", self.port)
    }
}

/// The directory of Debian's PostgreSQL binaries (the newest version installed).
fn postgres_bin() -> Option<PathBuf> {
    let mut versions: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .filter_map(|e| Some(e.ok()?.path().join("bin")))
        .filter(|b| b.join("initdb").is_file())
        .collect();
    versions.sort();
    versions.pop()
}

/// `cmd` run as the `postgres` user when this process is root (PostgreSQL refuses root), through
/// util-linux's setpriv; `death_signal` is sent to it when the thread that starts it ends.
fn as_postgres_user(cmd: &Path, death_signal: Option<&str>) -> std::process::Command {
    let root = running_as_root();
    let mut c = std::process::Command::new("setpriv");
    if root {
        c.args(["--reuid=postgres", "--regid=postgres", "--init-groups"]);
    }
    if let Some(sig) = death_signal {
        c.arg(format!("--pdeathsig={sig}"));
    }
    c.arg("--").arg(cmd);
    c
}

/// Whether this process runs as root.
pub fn running_as_root() -> bool {
    std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

/// The port of a PostgreSQL server of a parent test process, for a child test process to use instead
/// of starting its own ([`child_suite`]).
const PARENT_POSTGRES: &str = "HEATCORR_TEST_POSTGRES_PORT";
/// The endpoint of the parent test process's S3 server, likewise.
const PARENT_S3: &str = "HEATCORR_TEST_S3_ENDPOINT";

/// The tests' PostgreSQL server, started on first use. `None` where PostgreSQL is not installed
/// (with a visible skip line); under `CI=true` that fails the test instead (`.ci/run` installs
/// Debian's `postgresql`).
pub fn postgres() -> Option<&'static Postgres> {
    static PG: std::sync::OnceLock<Option<Postgres>> = std::sync::OnceLock::new();
    let pg = PG.get_or_init(|| {
        if let Some(port) = std::env::var(PARENT_POSTGRES)
            .ok()
            .and_then(|p| p.parse().ok())
        {
            return Some(Postgres {
                port,
                next: std::sync::atomic::AtomicU32::new(0),
                root_cert: None,
            });
        }
        let bin = postgres_bin()?;
        Some(start_postgres(&bin, false))
    });
    if pg.is_none() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "PostgreSQL (Debian's postgresql) is not installed under CI=true"
        );
        skip("PostgreSQL is not installed (/usr/lib/postgresql/*/bin/initdb)");
    }
    pg.as_ref()
}

/// A second PostgreSQL server of the tests' own that takes its databases over TLS only (a
/// certificate for `localhost` from a CA of the test's own, [`Postgres::root_cert`]; plain connections only to the
/// `postgres` database, where [`Postgres::database`] makes them). `None` as for [`postgres`].
pub fn postgres_tls() -> Option<&'static Postgres> {
    static PG: std::sync::OnceLock<Option<Postgres>> = std::sync::OnceLock::new();
    postgres()?;
    PG.get_or_init(|| Some(start_postgres(&postgres_bin()?, true)))
        .as_ref()
}

/// A CA (`ca.crt`) and a certificate for `localhost` it signed, with its key, in `dir` (by the
/// openssl command): the server's certificate and key.
fn certificate_for_localhost(dir: &Path) -> (PathBuf, PathBuf) {
    let openssl = |args: &[&str]| {
        let o = std::process::Command::new("openssl")
            .args(args)
            .current_dir(dir)
            .output()
            .expect("openssl runs");
        assert!(
            o.status.success(),
            "openssl {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    openssl(
        &[
            "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
        ]
        .iter()
        .chain(&[
            "-subj",
            "/CN=heatcorr test CA",
            "-keyout",
            "ca.key",
            "-out",
            "ca.crt",
        ])
        .copied()
        .collect::<Vec<_>>(),
    );
    openssl(
        &[
            "req",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-subj",
            "/CN=localhost",
        ]
        .iter()
        .chain(&["-keyout", "server.key", "-out", "server.csr"])
        .copied()
        .collect::<Vec<_>>(),
    );
    std::fs::write(dir.join("san.ext"), "subjectAltName=DNS:localhost\n").unwrap();
    openssl(
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.crt",
            "-CAkey",
            "ca.key",
        ]
        .iter()
        .chain(&[
            "-CAcreateserial",
            "-days",
            "2",
            "-extfile",
            "san.ext",
            "-out",
            "server.crt",
        ])
        .copied()
        .collect::<Vec<_>>(),
    );
    (dir.join("server.crt"), dir.join("server.key"))
}

/// A PostgreSQL server of the tests' own (TLS only when `tls`), started and accepting connections.
fn start_postgres(bin: &Path, tls: bool) -> Postgres {
    remove_ended_clusters();
    let dir = std::env::temp_dir().join(format!(
        "heatcorr-pg-{}{}",
        std::process::id(),
        if tls { "-tls" } else { "" }
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    to_postgres_user(&dir);
    let data = dir.join("data");
    initdb(bin, &data);
    let tls_args = if tls {
        tls_only(&dir, &data)
    } else {
        Vec::new()
    };
    let port = free_port();
    spawn_postgres(bin, &data, &dir, port, &tls_args);
    wait_accepting(port, &dir);
    Postgres {
        port,
        next: std::sync::atomic::AtomicU32::new(0),
        root_cert: tls.then(|| dir.join("ca.crt")),
    }
}

/// Removes the clusters of earlier test processes that have ended (the server stops with its
/// process; its files stay behind).
fn remove_ended_clusters() {
    for e in std::fs::read_dir(std::env::temp_dir()).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(rest) = name.strip_prefix("heatcorr-pg-") {
            let pid = rest.split('-').next().unwrap_or(rest);
            if !Path::new("/proc").join(pid).exists() {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

/// `p` handed to the `postgres` user when this process is root (the server must own its files).
fn to_postgres_user(p: &Path) {
    if running_as_root() {
        let id = |flag: &str| -> u32 {
            let o = std::process::Command::new("id")
                .args([flag, "postgres"])
                .output()
                .unwrap();
            String::from_utf8_lossy(&o.stdout).trim().parse().unwrap()
        };
        std::os::unix::fs::chown(p, Some(id("-u")), Some(id("-g"))).unwrap();
    }
}

/// A new cluster in `data`: user `heatcorr`, trust authentication.
fn initdb(bin: &Path, data: &Path) {
    let o = as_postgres_user(&bin.join("initdb"), None)
        .arg("-D")
        .arg(data)
        .args(["-U", "heatcorr", "-A", "trust", "-E", "UTF8", "--no-sync"])
        .arg("--wal-segsize=1")
        .output()
        .expect("initdb starts");
    assert!(
        o.status.success(),
        "initdb: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The cluster in `data` set to take TLS only (plain connections to the `postgres` database only,
/// where databases are made), with a certificate for `localhost` made in `dir`; the server's
/// arguments for it.
fn tls_only(dir: &Path, data: &Path) -> Vec<String> {
    use std::os::unix::fs::PermissionsExt;
    let (cert, key) = certificate_for_localhost(dir);
    for f in [&cert, &key] {
        to_postgres_user(f);
    }
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    std::fs::write(
        data.join("pg_hba.conf"),
        "local all all trust\nhost postgres all 127.0.0.1/32 trust\nhostssl all all 127.0.0.1/32 trust\n",
    )
    .unwrap();
    vec![
        "-c".to_string(),
        "ssl=on".to_string(),
        "-c".to_string(),
        format!("ssl_cert_file={}", cert.display()),
        "-c".to_string(),
        format!("ssl_key_file={}", key.display()),
    ]
}

/// The server of the cluster in `data` started on `port` (loopback only, its socket and log in
/// `dir`), for the life of the test process.
fn spawn_postgres(bin: &Path, data: &Path, dir: &Path, port: u16, extra: &[String]) {
    let mut server = as_postgres_user(&bin.join("postgres"), Some("INT"));
    server.args(extra);
    server
        .arg("-D")
        .arg(data)
        .args(["-p", &port.to_string(), "-k"])
        .arg(dir)
        .args(["-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"])
        .args([
            "-c",
            "max_connections=300",
            "-c",
            "min_wal_size=4MB",
            "-c",
            "max_wal_size=32MB",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(dir.join("server.log")).unwrap());
    // the server's parent-death signal follows the thread that starts it: one that never ends
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let child = server.spawn();
        let failed = child.is_err();
        tx.send(child.map(|c| c.id()).map_err(|e| e.to_string()))
            .unwrap();
        if !failed {
            loop {
                std::thread::park();
            }
        }
    });
    rx.recv().unwrap().expect("postgres starts");
}

/// Waits up to 30 s for the server on `port` to accept connections (its log in `dir` if not).
fn wait_accepting(port: u16, dir: &Path) {
    let url = format!("postgres://heatcorr@127.0.0.1:{port}/postgres");
    let t = std::time::Instant::now();
    while ::postgres::Client::connect(&url, ::postgres::NoTls).is_err() {
        assert!(
            t.elapsed() < std::time::Duration::from_secs(30),
            "PostgreSQL did not accept connections: {}",
            std::fs::read_to_string(dir.join("server.log")).unwrap_or_default()
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

/// An S3-compatible server of the tests' own: moto's server (PyPI's `moto[s3]` with flask and
/// flask-cors), on a loopback port, started once per test process and stopped when it ends.
/// [`s3`] hands it out.
pub struct S3Server {
    pub endpoint: String,
    /// The server's process.
    pub pid: u32,
    next: std::sync::atomic::AtomicU32,
}

impl S3Server {
    /// A new, empty bucket; its name.
    pub fn bucket(&self, tag: &str) -> String {
        let n = self.next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name = format!("{}-{}-{n}", tag.replace('_', "-"), std::process::id());
        let r = reqwest::blocking::Client::new()
            .put(format!("{}/{name}", self.endpoint))
            .send()
            .unwrap();
        assert!(
            r.status().is_success(),
            "creating bucket {name}: {}",
            r.status()
        );
        name
    }

    /// The environment a `heatcorr serve` needs to keep its files in `bucket`.
    pub fn env(&self, bucket: &str) -> Vec<(&'static str, String)> {
        let mut env = vec![("HEATCORR_OBJECT_STORE", self.url(bucket))];
        env.extend(self.credentials());
        env
    }

    /// The object-store URL of `bucket`, under the prefix the tests use.
    pub fn url(&self, bucket: &str) -> String {
        format!("s3://{bucket}/heatcorr")
    }

    /// The `AWS_*` environment that reaches this server.
    pub fn credentials(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_ACCESS_KEY_ID", "testing".into()),
            ("AWS_SECRET_ACCESS_KEY", "testing".into()),
            ("AWS_REGION", "us-east-1".into()),
        ]
    }

    /// The service's files in `bucket` (under the prefix [`S3Server::env`] gives), read as the
    /// service reads them.
    pub fn blobs(&self, bucket: &str) -> heatcorr::service::blobs::ObjectBlobs {
        let store = object_store::aws::AmazonS3Builder::new()
            .with_endpoint(&self.endpoint)
            .with_allow_http(true)
            .with_bucket_name(bucket)
            .with_region("us-east-1")
            .with_access_key_id("testing")
            .with_secret_access_key("testing")
            .build()
            .unwrap();
        let cache =
            std::env::temp_dir().join(format!("heatcorr-s3-cache-{}", uuid::Uuid::new_v4()));
        heatcorr::service::blobs::ObjectBlobs::new(
            std::sync::Arc::new(store),
            "heatcorr",
            bucket,
            &cache,
        )
        .unwrap()
    }

    /// The keys in `bucket` (one listing of up to 1000).
    pub fn keys(&self, bucket: &str) -> Vec<String> {
        let body = reqwest::blocking::get(format!("{}/{bucket}?list-type=2", self.endpoint))
            .unwrap()
            .text()
            .unwrap();
        body.split("<Key>")
            .skip(1)
            .filter_map(|s| s.split("</Key>").next())
            .map(str::to_string)
            .collect()
    }
}

/// The tests' S3-compatible server, started on first use. `None` where moto is not installed (with
/// a visible skip line); under `CI=true` that fails the test instead (`.ci/run` installs it).
pub fn s3() -> Option<&'static S3Server> {
    static S3: std::sync::OnceLock<Option<S3Server>> = std::sync::OnceLock::new();
    let s = S3.get_or_init(|| {
        if let Ok(endpoint) = std::env::var(PARENT_S3) {
            return Some(S3Server {
                endpoint,
                pid: 0,
                next: std::sync::atomic::AtomicU32::new(0),
            });
        }
        let have = std::process::Command::new("python3")
            .args(["-c", "import moto.server, flask, flask_cors"])
            .output()
            .is_ok_and(|o| o.status.success());
        have.then(S3Server::start)
    });
    if s.is_none() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "moto's S3 server (PyPI: moto[s3] flask flask-cors) is not installed under CI=true"
        );
        skip("moto's S3 server is not installed (python3 -m pip install 'moto[s3]' flask flask-cors)");
    }
    s.as_ref()
}

impl S3Server {
    /// A server of the caller's own (to stop: kill `pid`); [`s3`] first, to know it is installed.
    pub fn start() -> S3Server {
        let port = free_port();
        let log = std::env::temp_dir().join(format!("heatcorr-s3-{}.log", std::process::id()));
        let mut server = std::process::Command::new("setpriv");
        server
            .args(["--pdeathsig=KILL", "--", "python3", "-m", "moto.server"])
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap());
        // the parent-death signal follows the thread that starts it: one that never ends
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let child = server.spawn();
            let failed = child.is_err();
            tx.send(child.as_ref().map(|c| c.id()).map_err(|e| e.to_string()))
                .unwrap();
            if !failed {
                loop {
                    std::thread::park();
                }
            }
        });
        let pid = rx.recv().unwrap().expect("moto's server starts");
        let endpoint = format!("http://127.0.0.1:{port}");
        let t = std::time::Instant::now();
        while reqwest::blocking::get(format!("{endpoint}/")).is_err() {
            assert!(
                t.elapsed() < std::time::Duration::from_secs(30),
                "moto's server did not answer: {}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        S3Server {
            endpoint,
            pid,
            next: std::sync::atomic::AtomicU32::new(0),
        }
    }
}

/// This test binary's tests matching `filter` (all but `skip`) run again in a child process, one at
/// a time, with `env` added and this process's PostgreSQL and S3 servers handed on (so the child
/// starts none of its own). Its summary line when every test passed; its output's tail otherwise.
pub fn child_suite(
    filter: &str,
    skip: &str,
    env: &[(&str, String)],
    pg: &Postgres,
    s3: &S3Server,
) -> Result<String, String> {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([filter, "--skip", skip, "--test-threads=1"])
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .env(PARENT_POSTGRES, pg.port.to_string())
        .env(PARENT_S3, &s3.endpoint)
        .output()
        .expect("the test binary runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = text
        .lines()
        .find(|l| l.starts_with("test result:"))
        .unwrap_or("no summary")
        .to_string();
    if out.status.success() && summary.starts_with("test result: ok") {
        Ok(summary)
    } else {
        let tail: Vec<&str> = text.lines().rev().take(200).collect();
        Err(tail.into_iter().rev().collect::<Vec<_>>().join("\n"))
    }
}
