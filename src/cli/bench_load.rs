//! `heatcorr bench load`: a bounded load test of `heatcorr serve`, run as a child process so that its
//! memory is its own. Four phases: concurrent correspondence clients between two cached meshes, a
//! burst of distinct uploads, idle connections held open while one client keeps working, and the
//! queue's claim wait for training jobs ([`claims`]). One JSON
//! object: per phase the requests, throughput, latency percentiles, status counts and the server's
//! peak resident memory; the server's VmHWM at the end; the machine and the command line.
//!
//! A 503 must carry Retry-After; any other 5xx, a 503 without it, a dropped request or a failed
//! preprocessing is a failure: the report is printed and the command exits non-zero.

mod claims;

use clap::Args;
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::{generate, simplify, TriMesh};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::ErrorKind;
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Barrier};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const FAUST: &str = "../shared/data/faust/registrations";
/// Vertices of the generated meshes when neither files nor FAUST are there (about FAUST's size).
const GENERATED_VERTICES: usize = 7000;

#[derive(Args)]
pub struct LoadBench {
    /// Source mesh [default: ../shared/data/faust/registrations/tr_reg_000.off when present, else a
    /// generated mesh of 7000 vertices].
    #[arg(long, requires = "target")]
    pub source: Option<PathBuf>,
    /// Target mesh [default: tr_reg_001.off beside the FAUST source, else a bent copy of the generated
    /// source].
    #[arg(long, requires = "source")]
    pub target: Option<PathBuf>,
    /// Use generated meshes of this many vertices (even where FAUST is present).
    #[arg(long, conflicts_with = "source")]
    pub vertices: Option<usize>,
    /// Concurrent clients of the correspondence phase, each sending its next request when the
    /// previous one is answered.
    #[arg(long, default_value_t = 16)]
    pub clients: usize,
    /// Length of the correspondence phase, in seconds.
    #[arg(long, default_value_t = 60)]
    pub seconds: u64,
    /// Distinct meshes (the source, perturbed) uploaded at once; the phase lasts until all are
    /// preprocessed.
    #[arg(long, default_value_t = 50)]
    pub uploads: usize,
    /// Connections opened and left silent in the idle phase.
    #[arg(long, default_value_t = 500)]
    pub idle: usize,
    /// How long the idle connections are held, in seconds (one correspondence client runs meanwhile).
    #[arg(long, default_value_t = 20)]
    pub idle_seconds: u64,
    /// `refine` of the correspondence requests.
    #[arg(long, default_value = "none")]
    pub refine: String,
    /// Models directory of the server.
    #[arg(long, default_value = "models")]
    pub models_dir: PathBuf,
    /// One more argument for `heatcorr serve` (repeat it: `--serve-arg=--max-concurrent-matches=4`).
    #[arg(long, allow_hyphen_values = true)]
    pub serve_arg: Vec<String>,
    /// Servers to start, each on a data directory of its own and all with the same arguments: give
    /// them one database and one object store (`--serve-arg=--database-url=...`,
    /// `--serve-arg=--object-store=...`, the `AWS_*` variables in the environment). The clients,
    /// the uploads and the idle connections are spread over them in turn; the meshes are uploaded
    /// through the first and polled through the first.
    #[arg(long, default_value_t = 1)]
    pub replicas: usize,
    /// One-step training jobs of the claims phase, per case (0: no claims phase).
    #[arg(long, default_value_t = 10)]
    pub jobs: usize,
}

/// The servers' memory, sampled on each; peaks are the largest of any one server.
struct Rss(Vec<RssSampler>);

impl Rss {
    fn take_peak_mb(&self) -> f64 {
        self.0
            .iter()
            .map(RssSampler::take_peak_mb)
            .fold(0.0, f64::max)
    }
}

pub fn run(args: LoadBench) -> Result<(), String> {
    if args.clients == 0 || args.seconds == 0 || args.replicas == 0 {
        return Err("--clients, --seconds and --replicas must be positive".into());
    }
    let load_before = load_average();
    let meshes = meshes(&args)?;
    let burst = burst_bodies(&meshes.base, args.uploads);
    let mut servers = (0..args.replicas)
        .map(|_| Server::start(&args))
        .collect::<Result<Vec<Server>, String>>()?;
    let rss = Rss(servers.iter().map(|s| RssSampler::start(s.pid)).collect());
    let addrs: Vec<SocketAddr> = servers.iter().map(|s| s.addr).collect();
    let outcome = run_phases(&args, &meshes, burst, &addrs, &rss);
    let hwm_mb = servers
        .iter()
        .filter_map(|s| proc_status_kb(s.pid, "VmHWM").map(mb))
        .reduce(f64::max);
    let (phases, mut failures) = outcome.map_err(|e| format!("{e}{}", servers[0].log_tail()))?;
    for (i, server) in servers.iter_mut().enumerate() {
        if let Some(code) = server.exited() {
            failures.push(format!("server {i} exited during the test ({code})"));
        }
    }
    let server = &servers[0];
    let report = json!({
        "benchmark": "load",
        // the command as a reader types it: no path of this machine's binary
        "command": std::iter::once("heatcorr".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        "machine": machine(),
        // the 1-minute load average before the run (other work on the machine) and after it (this
        // run included)
        "load_average": {"before": load_before, "after": load_average()},
        "server": {
            // the temporary data directory is this run's own: not a path to publish
            "args": server.args.iter().map(|a| if a.starts_with("--data-dir=") {
                "--data-dir=<temporary directory>".to_string()
            } else {
                a.clone()
            }).collect::<Vec<_>>(),
            "replicas": args.replicas,
            "peak_rss_mb": hwm_mb,
            "peak_rss_under_1gb": hwm_mb.map(|m| m < 1024.0),
        },
        "meshes": {"source": meshes.source.describe(), "target": meshes.target.describe(),
                   "uploaded": format!("{} perturbed copies of the source (PLY)", args.uploads)},
        "phases": phases,
        "failures": failures,
        "ok": failures.is_empty(),
    });
    println!(
        "{}",
        serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?
    );
    if failures.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "{} failure(s): {}",
            failures.len(),
            failures.join("; ")
        ))
    }
}

/// Upload the pair, warm each server's caches with one request, then the three phases in order.
fn run_phases(
    args: &LoadBench,
    meshes: &Meshes,
    burst: Vec<Vec<u8>>,
    addrs: &[SocketAddr],
    rss: &Rss,
) -> Result<(Value, Vec<String>), String> {
    let addr = addrs[0];
    let (sid, sv) = upload_and_wait(addr, &meshes.source)?;
    let (tid, tv) = upload_and_wait(addr, &meshes.target)?;
    let body = json!({"source": sid, "target": tid, "refine": args.refine, "format": "json"})
        .to_string()
        .into_bytes();
    for &a in addrs {
        let first = correspondence(a, &body)?;
        if first.status != 200 {
            return Err(format!(
                "the first correspondence request to {a}: HTTP {}: {}",
                first.status,
                String::from_utf8_lossy(&first.body)
            ));
        }
    }
    eprintln!("meshes ready ({sv} and {tv} vertices); phase 1: correspondences");
    let p1 = correspondence_phase(addrs, &body, args.clients, args.seconds, rss);
    eprintln!("phase 2: {} uploads", burst.len());
    let p2 = upload_phase(addrs, burst, rss);
    eprintln!("phase 3: {} idle connections", args.idle);
    let p3 = idle_phase(addrs, &body, args.idle, args.idle_seconds, rss);
    let p4 = (args.jobs > 0).then(|| {
        eprintln!("phase 4: claims of {} training jobs per case", args.jobs);
        claims::claims_phase(addrs, &[sid.clone(), tid.clone()], args.jobs)
    });
    let failures = [Some(&p1), Some(&p2), Some(&p3), p4.as_ref()]
        .into_iter()
        .flatten()
        .flat_map(|p| p.failures.clone())
        .collect();
    let phases = json!({"correspondences": p1.report, "uploads": p2.report, "idle": p3.report,
                        "claims": p4.map(|p| p.report)});
    Ok((phases, failures))
}

// ---- the meshes ----

/// An upload: its bytes and media type.
struct Input {
    name: String,
    bytes: Vec<u8>,
    content_type: &'static str,
    vertices: usize,
}

impl Input {
    fn describe(&self) -> Value {
        json!({"name": self.name, "vertices": self.vertices, "bytes": self.bytes.len()})
    }
}

struct Meshes {
    source: Input,
    target: Input,
    /// What the upload burst perturbs: the source mesh.
    base: TriMesh,
}

fn meshes(args: &LoadBench) -> Result<Meshes, String> {
    let files = match (&args.source, &args.target, args.vertices) {
        (Some(s), Some(t), _) => Some((s.clone(), t.clone())),
        (_, _, Some(_)) => None,
        _ => {
            let (s, t) = (
                Path::new(FAUST).join("tr_reg_000.off"),
                Path::new(FAUST).join("tr_reg_001.off"),
            );
            (s.is_file() && t.is_file()).then_some((s, t))
        }
    };
    match files {
        Some((s, t)) => {
            let (source, base) = file_input(&s)?;
            let (target, _) = file_input(&t)?;
            Ok(Meshes {
                source,
                target,
                base,
            })
        }
        None => {
            let n = args.vertices.unwrap_or(GENERATED_VERTICES);
            let base = bumpy(n);
            let source = mesh_input(format!("generated-{n}"), &base);
            let target = mesh_input(format!("generated-{n}-bent"), &generate::bend(&base, 0.3));
            Ok(Meshes {
                source,
                target,
                base,
            })
        }
    }
}

fn file_input(p: &Path) -> Result<(Input, TriMesh), String> {
    let bytes = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
    let format = io::format_from_extension(p);
    let mesh = io::read_mesh(&bytes, format, &ReadOptions::default())
        .map_err(|e| format!("{}: {e}", p.display()))?;
    let input = Input {
        name: p.display().to_string(),
        content_type: format.map_or("application/octet-stream", |f| f.media_type()),
        vertices: mesh.positions.len(),
        bytes,
    };
    Ok((input, mesh))
}

fn mesh_input(name: String, m: &TriMesh) -> Input {
    Input {
        name,
        bytes: io::write_mesh(m, Format::Ply),
        content_type: Format::Ply.media_type(),
        vertices: m.positions.len(),
    }
}

/// A radially modulated icosphere (no sphere's eigenvalue multiplets) of about `n` vertices: the
/// smallest subdivision level with at least `n`, simplified to `n`.
fn bumpy(n: usize) -> TriMesh {
    let level = (0..8u32)
        .find(|&l| 10 * 4usize.pow(l) + 2 >= n)
        .unwrap_or(7);
    let mut m = generate::icosphere(level);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.25 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    simplify::simplify(&m, n).mesh
}

/// `count` PLY uploads of `base`, each moved by its own seeded noise (1e-4 of the bounding box's
/// diagonal) so that their content hashes, and so their mesh ids, differ.
fn burst_bodies(base: &TriMesh, count: usize) -> Vec<Vec<u8>> {
    use rand::{Rng, SeedableRng};
    let (lo, hi) = base
        .positions
        .iter()
        .fold(([f64::MAX; 3], [f64::MIN; 3]), |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
            )
        });
    let diag = (0..3).map(|d| (hi[d] - lo[d]).powi(2)).sum::<f64>().sqrt();
    (0..count)
        .map(|i| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(i as u64 + 1);
            let mut m = base.clone();
            for p in m.positions.iter_mut() {
                for x in p.iter_mut() {
                    *x += 1e-4 * diag * (rng.random::<f64>() - 0.5);
                }
            }
            io::write_mesh(&m, Format::Ply)
        })
        .collect()
}

// ---- the server process ----

struct Server {
    child: Child,
    pid: u32,
    addr: SocketAddr,
    /// Temporary directory: the data directory and the server's log.
    root: PathBuf,
    args: Vec<String>,
}

impl Server {
    /// `heatcorr serve` (this executable) on a free loopback port with a fresh data directory, once
    /// it answers /readyz.
    fn start(args: &LoadBench) -> Result<Server, String> {
        let root =
            std::env::temp_dir().join(format!("heatcorr-load-{}", uuid::Uuid::new_v4().simple()));
        std::fs::create_dir_all(&root).map_err(|e| format!("{}: {e}", root.display()))?;
        let port = free_port()?;
        let addr: SocketAddr = ([127, 0, 0, 1], port).into();
        let mut serve_args = vec![
            "serve".to_string(),
            format!("--addr={addr}"),
            format!("--data-dir={}", root.join("data").display()),
            format!("--models-dir={}", args.models_dir.display()),
        ];
        serve_args.extend(args.serve_arg.iter().cloned());
        let log = std::fs::File::create(root.join("server.log")).map_err(|e| e.to_string())?;
        let log2 = log.try_clone().map_err(|e| e.to_string())?;
        let exe = std::env::current_exe().map_err(|e| e.to_string())?;
        let child = Command::new(exe)
            .args(&serve_args)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2)
            .spawn()
            .map_err(|e| format!("starting heatcorr serve: {e}"))?;
        let mut server = Server {
            pid: child.id(),
            child,
            addr,
            root,
            args: serve_args,
        };
        server.wait_ready()?;
        Ok(server)
    }

    fn wait_ready(&mut self) -> Result<(), String> {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(120) {
            if let Some(code) = self.exited() {
                return Err(format!("heatcorr serve exited ({code}){}", self.log_tail()));
            }
            let r = exchange(
                self.addr,
                "GET",
                "/readyz",
                None,
                b"",
                Duration::from_secs(5),
            );
            if r.is_ok_and(|a| a.status == 200) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Err(format!(
            "heatcorr serve was not ready after 120 s{}",
            self.log_tail()
        ))
    }

    /// How the server ended, if it has.
    fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(status)) => Some(status.to_string()),
            Ok(None) => None,
            Err(e) => Some(e.to_string()),
        }
    }

    /// The last lines of the server's log, for error messages.
    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(self.root.join("server.log")).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let tail = lines[lines.len().saturating_sub(5)..].join("\n");
        if tail.is_empty() {
            String::new()
        } else {
            format!("\nthe server's log ends:\n{tail}")
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.root);
    }
}

fn free_port() -> Result<u16, String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| e.to_string())?;
    Ok(l.local_addr().map_err(|e| e.to_string())?.port())
}

/// A field of /proc/<pid>/status in kB (`VmRSS`, `VmHWM`).
fn proc_status_kb(pid: u32, field: &str) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn mb(kb: u64) -> f64 {
    kb as f64 / 1024.0
}

/// The server's VmRSS sampled every 50 ms on a thread; [`RssSampler::take_peak_mb`] returns the
/// largest sample since the previous call.
struct RssSampler {
    peak_kb: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    pid: u32,
}

impl RssSampler {
    fn start(pid: u32) -> RssSampler {
        let peak_kb = Arc::new(AtomicU64::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (p, s) = (peak_kb.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                if let Some(kb) = proc_status_kb(pid, "VmRSS") {
                    p.fetch_max(kb, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        RssSampler {
            peak_kb,
            stop,
            thread: Some(thread),
            pid,
        }
    }

    fn take_peak_mb(&self) -> f64 {
        let now = proc_status_kb(self.pid, "VmRSS").unwrap_or(0);
        mb(self.peak_kb.swap(0, Ordering::Relaxed).max(now))
    }
}

impl Drop for RssSampler {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn load_average() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

fn machine() -> Value {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let cpu = cpuinfo
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string());
    let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
    let mem_kb = meminfo
        .lines()
        .find(|l| l.starts_with("MemTotal:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok());
    json!({
        "cpu": cpu,
        "cores": std::thread::available_parallelism().map(|n| n.get()).ok(),
        "memory_mb": mem_kb.map(mb),
    })
}

// ---- HTTP/1.1 over one connection per request ----

use super::http1::Answer;

/// One exchange with the server ([`super::http1::exchange`]), without a token.
fn exchange(
    addr: SocketAddr,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: &[u8],
    timeout: Duration,
) -> Result<Answer, String> {
    let req = super::http1::Request {
        method,
        path,
        content_type,
        token: None,
        body,
    };
    super::http1::exchange(addr, &req, timeout)
}

fn json_body(a: &Answer, what: &str) -> Result<Value, String> {
    serde_json::from_slice(&a.body).map_err(|e| format!("{what}: {e}"))
}

fn correspondence(addr: SocketAddr, body: &[u8]) -> Result<Answer, String> {
    exchange(
        addr,
        "POST",
        "/v1/correspondences",
        Some("application/json"),
        body,
        Duration::from_secs(180),
    )
}

fn post_mesh(addr: SocketAddr, content_type: &str, bytes: &[u8]) -> Result<Answer, String> {
    exchange(
        addr,
        "POST",
        "/v1/meshes",
        Some(content_type),
        bytes,
        Duration::from_secs(120),
    )
}

/// The status of mesh `id`: `preprocessing`, `ready` or `failed`, and its vertex count.
fn mesh_status(addr: SocketAddr, id: &str) -> Result<(String, u64), String> {
    let a = exchange(
        addr,
        "GET",
        &format!("/v1/meshes/{id}"),
        None,
        b"",
        Duration::from_secs(30),
    )?;
    let v = json_body(&a, "mesh status")?;
    let status = v["status"].as_str().unwrap_or("unknown").to_string();
    Ok((status, v["vertices"].as_u64().unwrap_or(0)))
}

/// The id of an accepted upload (200, 201 or 202).
fn upload_id(a: &Answer) -> Option<String> {
    if !matches!(a.status, 200..=202) {
        return None;
    }
    let v: Value = serde_json::from_slice(&a.body).ok()?;
    v["id"].as_str().map(String::from)
}

/// Upload one mesh and wait until it is preprocessed: its id and vertex count.
fn upload_and_wait(addr: SocketAddr, input: &Input) -> Result<(String, u64), String> {
    let what = format!("uploading {}", input.name);
    let a =
        post_mesh(addr, input.content_type, &input.bytes).map_err(|e| format!("{what}: {e}"))?;
    let id = upload_id(&a).ok_or_else(|| {
        format!(
            "{what}: HTTP {}: {}",
            a.status,
            String::from_utf8_lossy(&a.body)
        )
    })?;
    let start = Instant::now();
    loop {
        match mesh_status(addr, &id).map_err(|e| format!("{what}: {e}"))? {
            (s, n) if s == "ready" => return Ok((id, n)),
            (s, _) if s == "preprocessing" && start.elapsed() < Duration::from_secs(900) => {
                std::thread::sleep(Duration::from_millis(100))
            }
            (s, _) => return Err(format!("{what}: the mesh is {s}")),
        }
    }
}

// ---- tallies ----

/// What a phase's requests got: latencies of every answer, counts by status, the problems.
#[derive(Default)]
struct Tally {
    /// (status, latency) of every answer
    latencies_ms: Vec<(u16, f64)>,
    statuses: BTreeMap<String, usize>,
    missing_retry_after: usize,
    unexplained_5xx: usize,
    transport_errors: usize,
    first_problem: Option<String>,
}

impl Tally {
    fn record(&mut self, ms: f64, r: &Result<Answer, String>) {
        let a = match r {
            Ok(a) => a,
            Err(e) => {
                self.transport_errors += 1;
                *self.statuses.entry("transport_error".into()).or_default() += 1;
                self.first_problem.get_or_insert_with(|| e.clone());
                return;
            }
        };
        self.latencies_ms.push((a.status, ms));
        *self.statuses.entry(a.status.to_string()).or_default() += 1;
        let problem = match a.status {
            503 if !a.retry_after => {
                self.missing_retry_after += 1;
                true
            }
            500..=599 if a.status != 503 => {
                self.unexplained_5xx += 1;
                true
            }
            _ => false,
        };
        if problem && self.first_problem.is_none() {
            let text: String = String::from_utf8_lossy(&a.body).chars().take(300).collect();
            self.first_problem = Some(format!("HTTP {}: {text}", a.status));
        }
    }

    fn merge(&mut self, o: Tally) {
        self.latencies_ms.extend(o.latencies_ms);
        for (k, n) in o.statuses {
            *self.statuses.entry(k).or_default() += n;
        }
        self.missing_retry_after += o.missing_retry_after;
        self.unexplained_5xx += o.unexplained_5xx;
        self.transport_errors += o.transport_errors;
        if self.first_problem.is_none() {
            self.first_problem = o.first_problem;
        }
    }

    fn requests(&self) -> usize {
        self.statuses.values().sum()
    }

    /// Requests, throughput over `wall_s` (all answers and 2xx), latency percentiles of the answers
    /// (all, and by status), status counts.
    fn report(&self, wall_s: f64) -> Value {
        let all: Vec<f64> = self.latencies_ms.iter().map(|&(_, ms)| ms).collect();
        let mut by_status: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for &(status, ms) in &self.latencies_ms {
            by_status.entry(status.to_string()).or_default().push(ms);
        }
        let ok = self
            .latencies_ms
            .iter()
            .filter(|(s, _)| (200..300).contains(s))
            .count();
        let by_status: BTreeMap<String, Value> = by_status
            .into_iter()
            .map(|(k, v)| (k, latency_summary(&v)))
            .collect();
        json!({
            "requests": self.requests(),
            "wall_s": wall_s,
            "throughput_per_s": self.requests() as f64 / wall_s.max(1e-9),
            "ok_per_s": ok as f64 / wall_s.max(1e-9),
            "latency_ms": latency_summary(&all),
            "latency_ms_by_status": by_status,
            "statuses": self.statuses,
            "first_problem": self.first_problem,
        })
    }

    fn failures(&self, phase: &str) -> Vec<String> {
        let mut out = Vec::new();
        let mut add = |n: usize, what: &str| {
            if n > 0 {
                out.push(format!("{phase}: {n} {what}"));
            }
        };
        add(self.unexplained_5xx, "5xx answers other than 503");
        add(self.missing_retry_after, "503 answers without Retry-After");
        add(self.transport_errors, "requests without an answer");
        out
    }
}

fn latency_summary(v: &[f64]) -> Value {
    if v.is_empty() {
        return Value::Null;
    }
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    json!({"min": v[0], "p50": at(0.5), "p99": at(0.99), "max": v[v.len() - 1]})
}

/// A phase's JSON and its failures.
struct Phase {
    report: Value,
    failures: Vec<String>,
}

// ---- phase 1: concurrent correspondences ----

/// One client: a request, its answer, the next request, until `deadline`.
fn closed_loop(addr: SocketAddr, body: &[u8], deadline: Instant) -> Tally {
    let mut t = Tally::default();
    while Instant::now() < deadline {
        let start = Instant::now();
        let r = correspondence(addr, body);
        t.record(start.elapsed().as_secs_f64() * 1e3, &r);
    }
    t
}

fn correspondence_phase(
    addrs: &[SocketAddr],
    body: &[u8],
    clients: usize,
    seconds: u64,
    rss: &Rss,
) -> Phase {
    rss.take_peak_mb();
    let start = Instant::now();
    let deadline = start + Duration::from_secs(seconds);
    let tallies: Vec<Tally> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..clients)
            .map(|i| {
                let addr = addrs[i % addrs.len()];
                sc.spawn(move || closed_loop(addr, body, deadline))
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or_default())
            .collect()
    });
    let wall = start.elapsed().as_secs_f64();
    let mut all = Tally::default();
    tallies.into_iter().for_each(|t| all.merge(t));
    let mut report = all.report(wall);
    report["clients"] = json!(clients);
    report["server_peak_rss_mb"] = json!(rss.take_peak_mb());
    Phase {
        failures: all.failures("correspondences"),
        report,
    }
}

// ---- phase 2: a burst of uploads ----

fn upload_phase(addrs: &[SocketAddr], bodies: Vec<Vec<u8>>, rss: &Rss) -> Phase {
    rss.take_peak_mb();
    let start = Instant::now();
    let barrier = Barrier::new(bodies.len());
    let answers: Vec<(f64, Result<Answer, String>)> = std::thread::scope(|sc| {
        let hs: Vec<_> = bodies
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let barrier = &barrier;
                let addr = addrs[i % addrs.len()];
                sc.spawn(move || {
                    barrier.wait();
                    let t = Instant::now();
                    let r = post_mesh(addr, Format::Ply.media_type(), b);
                    (t.elapsed().as_secs_f64() * 1e3, r)
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap_or((0.0, Err("panicked".into()))))
            .collect()
    });
    let posted = start.elapsed().as_secs_f64();
    let mut tally = Tally::default();
    let mut ids = Vec::new();
    for (ms, r) in &answers {
        tally.record(*ms, r);
        ids.extend(r.as_ref().ok().and_then(upload_id));
    }
    let distinct = ids.iter().collect::<std::collections::BTreeSet<_>>().len();
    let (ready, failed, unfinished) = wait_all(addrs[0], &ids, Duration::from_secs(1800));
    let all_done_s = start.elapsed().as_secs_f64();
    let mut failures = tally.failures("uploads");
    if failed + unfinished > 0 {
        failures.push(format!(
            "uploads: {failed} preprocessing failed, {unfinished} unfinished"
        ));
    }
    let mut report = tally.report(posted);
    report["distinct_ids"] = json!(distinct);
    report["preprocessing"] = json!({
        "ready": ready, "failed": failed, "unfinished": unfinished,
        "all_done_s": all_done_s,
        "meshes_per_s": ready as f64 / all_done_s.max(1e-9),
    });
    report["server_peak_rss_mb"] = json!(rss.take_peak_mb());
    Phase { report, failures }
}

/// Poll the meshes until none is `preprocessing` or `limit` has passed: (ready, failed, unfinished).
/// Each round asks about the pending meshes in upload order and stops at the first still being
/// preprocessed (the pool takes them about in that order), so polling costs the server little.
fn wait_all(addr: SocketAddr, ids: &[String], limit: Duration) -> (usize, usize, usize) {
    let start = Instant::now();
    let mut pending: Vec<&String> = ids.iter().collect();
    let (mut ready, mut failed) = (0, 0);
    while !pending.is_empty() && start.elapsed() < limit {
        while let Some(id) = pending.first() {
            match mesh_status(addr, id) {
                Ok((s, _)) if s == "ready" => ready += 1,
                Ok((s, _)) if s == "preprocessing" => break,
                Ok(_) => failed += 1,
                Err(_) => break,
            }
            pending.remove(0);
        }
        if !pending.is_empty() {
            std::thread::sleep(Duration::from_millis(250));
        }
    }
    (ready, failed, pending.len())
}

// ---- phase 3: idle connections ----

fn idle_phase(addrs: &[SocketAddr], body: &[u8], count: usize, hold_s: u64, rss: &Rss) -> Phase {
    rss.take_peak_mb();
    let start = Instant::now();
    let (streams, open_errors) = open_idle(addrs, count);
    let opened_ms = start.elapsed().as_secs_f64() * 1e3;
    let opened = streams.len();
    let connect_ms: Vec<f64> = streams
        .iter()
        .map(|(_, began, done)| (*done - *began).as_secs_f64() * 1e3)
        .collect();
    let hold = Duration::from_secs(hold_s);
    let (closed, probe) = std::thread::scope(|sc| {
        let probe = sc.spawn(|| closed_loop(addrs[0], body, Instant::now() + hold));
        let closed = watch_closes(streams, hold);
        (closed, probe.join().unwrap_or_default())
    });
    let wall = start.elapsed().as_secs_f64() - opened_ms / 1e3;
    let mut failures = probe.failures("idle (the concurrent client)");
    if !open_errors.is_empty() {
        failures.push(format!(
            "idle: {} of {count} connections could not be opened ({})",
            open_errors.len(),
            open_errors[0]
        ));
    }
    let closed_s: Vec<f64> = closed.iter().flatten().copied().collect();
    let report = json!({
        "connections": count,
        "opened": opened,
        "open_errors": open_errors.len(),
        "open_all_ms": opened_ms,
        "connect_ms": latency_summary(&connect_ms),
        "held_s": hold_s,
        "closed_by_server": closed_s.len(),
        "closed_after_s": latency_summary(&closed_s),
        "still_open_at_end": opened - closed_s.len(),
        "concurrent_client": probe.report(wall),
        "server_peak_rss_mb": rss.take_peak_mb(),
    });
    Phase { report, failures }
}

type Opened = (TcpStream, Instant, Instant);

/// Open `count` connections and send nothing on them: each with when its connect began and ended,
/// and the errors.
fn open_idle(addrs: &[SocketAddr], count: usize) -> (Vec<Opened>, Vec<String>) {
    let (mut streams, mut errors) = (Vec::new(), Vec::new());
    for i in 0..count {
        let t = Instant::now();
        match TcpStream::connect_timeout(&addrs[i % addrs.len()], Duration::from_secs(10)) {
            Ok(s) => streams.push((s, t, Instant::now())),
            Err(e) => errors.push(e.to_string()),
        }
    }
    (streams, errors)
}

/// Hold the connections for `hold`, checking every 250 ms which the server has closed: for each,
/// when (seconds after it was opened), or `None` if still open at the end.
fn watch_closes(streams: Vec<Opened>, hold: Duration) -> Vec<Option<f64>> {
    let start = Instant::now();
    for (s, _, _) in &streams {
        let _ = s.set_nonblocking(true);
    }
    let mut closed: Vec<Option<f64>> = vec![None; streams.len()];
    loop {
        for ((s, _, opened), c) in streams.iter().zip(closed.iter_mut()) {
            if c.is_none() && is_closed(s) {
                *c = Some(opened.elapsed().as_secs_f64());
            }
        }
        if start.elapsed() >= hold {
            return closed;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Whether the peer has closed (or reset, or answered on) a silent connection.
fn is_closed(s: &TcpStream) -> bool {
    let mut b = [0u8; 1];
    match s.peek(&mut b) {
        Ok(_) => true,
        Err(e) => e.kind() != ErrorKind::WouldBlock,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_503_without_retry_after_and_a_500_are_failures() {
        let mut t = Tally::default();
        let answer = |status, retry_after| {
            Ok(Answer {
                status,
                retry_after,
                body: Vec::new(),
            })
        };
        t.record(1.0, &answer(200, false));
        t.record(1.0, &answer(503, true));
        assert!(t.failures("p").is_empty());
        t.record(1.0, &answer(503, false));
        t.record(1.0, &answer(500, false));
        t.record(1.0, &Err("reset".into()));
        assert_eq!(t.failures("p").len(), 3);
        assert_eq!(t.requests(), 5);
        assert_eq!(t.statuses["503"], 2);
    }

    #[test]
    fn burst_uploads_differ() {
        let base = bumpy(200);
        let b = burst_bodies(&base, 3);
        assert!(b[0] != b[1] && b[1] != b[2]);
    }
}
