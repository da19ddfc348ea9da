//! `heatcorr bench ...`: benchmarks that print JSON (speed targets live here, not in timed tests).

use clap::{Args, Subcommand};
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::{generate, simplify, TriMesh};
use heatcorr::pipeline;
use heatcorr::shape::PreprocessParams;
use serde_json::{json, Value};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Time every preprocessing phase on FAUST (when present) and on generated meshes of several sizes.
    Preprocess(PreprocessBench),
    /// Latency of POST /v1/correspondences between two cached meshes, over HTTP, for one client and
    /// for several concurrent clients (an in-process server on a loopback port, or `--url`).
    Correspond(CorrespondBench),
    /// Time the shift-invert eigensolve alone on matrices from `preprocess --export-mm` (JSON).
    Eigen(super::bench_eigen::EigenBench),
    /// Time a training step and the network's share of it (JSON).
    TrainStep(super::bench_train::TrainStepBench),
    /// Time the heat kernel matrix against the all-pairs geodesic matrix (heat method) per mesh size.
    HeatVsGeodesic(super::bench_heat::HeatVsGeodesicBench),
    /// A bounded load test of `heatcorr serve` (a child process): concurrent correspondence clients
    /// on cached meshes, a burst of distinct uploads, idle connections; throughput, latency
    /// percentiles, status counts and the server's peak memory (JSON; non-zero exit on a 5xx other
    /// than 503 with Retry-After).
    Load(super::bench_load::LoadBench),
}

#[derive(Args)]
pub struct PreprocessBench {
    /// Vertex counts of generated test shapes (a bumpy sphere simplified to each size).
    #[arg(long, value_delimiter = ',', default_value = "5000,15000,30000,50000")]
    pub sizes: Vec<usize>,
    /// Real meshes to time as well (default: FAUST tr_reg_000 from ../shared/data when present).
    #[arg(long)]
    pub mesh: Vec<PathBuf>,
    /// Runs per input; the median is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    #[arg(long, default_value_t = PreprocessParams::default().k)]
    pub k: usize,
    /// Internal: time one input in this process and print its JSON (each input runs in its own
    /// process so that its peak memory is its own).
    #[arg(long, hide = true)]
    pub single: Option<String>,
}

/// A smooth shape without the symmetries of a sphere (whose eigenvalues cluster in multiplets):
/// a radially modulated icosphere, simplified to `n` vertices, so each size has irregular triangles.
fn bumpy_sphere(n: usize) -> TriMesh {
    let level = if n <= 40_000 { 6 } else { 7 };
    let mut m = generate::icosphere(level);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.25 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    simplify::simplify(&m, n).mesh
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// SHOT of `shape` on one thread, alone and right after a faer product on the same thread (medians
/// of `repeat` runs each): faer's kernels leave the vector registers' upper halves dirty, which made
/// SHOT about 4.6 times slower until it cleaned them (`heatcorr::simd_state`). The two figures should
/// agree.
fn shot_after_a_dense_product(
    shape: &heatcorr::shape::Shape,
    repeat: usize,
) -> Result<Value, String> {
    use heatcorr::descriptors::shot::{shot, ShotParams};
    let params = ShotParams::paper(shape.params.shot_radius);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| e.to_string())?;
    let (mut alone, mut after) = (Vec::new(), Vec::new());
    pool.install(|| {
        for _ in 0..repeat {
            let t = std::time::Instant::now();
            std::hint::black_box(shot(&shape.mesh.positions, &shape.mesh.faces, &params));
            alone.push(t.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(heatcorr::simd_state::run_a_faer_product());
            let t = std::time::Instant::now();
            std::hint::black_box(shot(&shape.mesh.positions, &shape.mesh.faces, &params));
            after.push(t.elapsed().as_secs_f64() * 1e3);
        }
    });
    Ok(json!({"alone": median(alone), "after_a_faer_product": median(after)}))
}

fn time_one(
    name: &str,
    bytes: &[u8],
    hint: Option<Format>,
    args: &PreprocessBench,
) -> Result<Value, String> {
    let params = PreprocessParams {
        k: args.k,
        // time the whole mesh: no simplification inside the benchmark
        vertex_budget: usize::MAX / 2,
        ..PreprocessParams::default()
    };
    let limits = ReadOptions::default();
    let mut phases: Vec<[f64; 7]> = Vec::new();
    let mut last = None;
    let mut shape = None;
    let runs = args.repeat.max(1);
    for run in 0..runs {
        let (s, r) = pipeline::preprocess(bytes, hint, &params, &limits)
            .map_err(|e| format!("{name}: {e}"))?;
        // only the last run's shape is kept (for the SHOT figures below), so that no run's peak
        // memory includes an earlier run's shape
        if run + 1 == runs {
            shape = Some(s);
        }
        let t = &r.timings_ms;
        phases.push([
            t.load,
            t.repair,
            t.simplify,
            t.laplacian,
            t.eigen,
            t.shot,
            t.total,
        ]);
        last = Some(r);
    }
    let r = last.unwrap();
    let col = |i: usize| median(phases.iter().map(|p| p[i]).collect());
    let peak_rss_mb = peak_rss_mb();
    let shot_one_thread = shot_after_a_dense_product(&shape.unwrap(), runs)?;
    Ok(json!({
        "input": name,
        "vertices": r.processing_vertices,
        "k": args.k,
        "runs": phases.len(),
        "median_ms": {
            "load": col(0), "repair": col(1), "simplify": col(2), "laplacian": col(3),
            "eigen": col(4), "shot": col(5), "total": col(6),
        },
        "shot_one_thread_ms": shot_one_thread,
        "eigen_residual_max": r.eigen_residual_max,
        "orthonormality_max": r.orthonormality_max,
        "peak_rss_mb": peak_rss_mb,
    }))
}

fn input_bytes(spec: &str) -> Result<(String, Vec<u8>, Option<Format>), String> {
    if let Some(n) = spec.strip_prefix("bumpy:") {
        let n: usize = n.parse().map_err(|_| format!("bad size {n}"))?;
        let m = bumpy_sphere(n);
        Ok((
            format!("bumpy-sphere-{}", m.positions.len()),
            io::write_mesh(&m, Format::Ply),
            Some(Format::Ply),
        ))
    } else {
        let p = PathBuf::from(spec);
        let b = std::fs::read(&p).map_err(|e| format!("cannot read {spec}: {e}"))?;
        Ok((spec.to_string(), b, io::format_from_extension(&p)))
    }
}

pub fn run(cmd: BenchCommand) -> Result<(), String> {
    let args = match cmd {
        BenchCommand::Preprocess(args) => args,
        BenchCommand::Correspond(args) => return correspond::run(&args),
        BenchCommand::Eigen(args) => return super::bench_eigen::run(&args),
        BenchCommand::TrainStep(args) => return super::bench_train::run(args),
        BenchCommand::HeatVsGeodesic(args) => return super::bench_heat::run(args),
        BenchCommand::Load(args) => return super::bench_load::run(args),
    };
    if let Some(spec) = &args.single {
        let (name, bytes, hint) = input_bytes(spec)?;
        println!("{}", time_one(&name, &bytes, hint, &args)?);
        return Ok(());
    }
    let mut specs: Vec<String> = args.mesh.iter().map(|p| p.display().to_string()).collect();
    if specs.is_empty() {
        let faust = PathBuf::from("../shared/data/faust/registrations/tr_reg_000.off");
        if faust.exists() {
            specs.push(faust.display().to_string());
        }
    }
    specs.extend(args.sizes.iter().map(|n| format!("bumpy:{n}")));
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let mut results = Vec::new();
    for spec in &specs {
        let out = std::process::Command::new(&exe)
            .args([
                "bench",
                "preprocess",
                "--repeat",
                &args.repeat.to_string(),
                "--k",
                &args.k.to_string(),
                "--single",
                spec,
            ])
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(format!(
                "{spec}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        let v: Value = serde_json::from_slice(&out.stdout).map_err(|e| format!("{spec}: {e}"))?;
        eprintln!("{v}");
        results.push(v);
    }
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "benchmark": "preprocess",
            "threads": rayon::current_num_threads(),
            "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            "results": results,
        }))
        .unwrap()
    );
    Ok(())
}

pub use correspond::CorrespondBench;

/// `heatcorr bench correspond`: the service's correspondence latency over real HTTP.
mod correspond {
    use clap::Args;
    use heatcorr::service::{ServeConfig, Server};
    use serde_json::{json, Value};
    use std::net::{SocketAddr, ToSocketAddrs};
    use std::path::{Path, PathBuf};
    use std::time::{Duration, Instant};

    const FAUST: &str = "../shared/data/faust/registrations";

    #[derive(Args)]
    pub struct CorrespondBench {
        /// A running server (`http://host:port`); default: start one in this process on a loopback
        /// port with a temporary data directory.
        #[arg(long)]
        pub url: Option<String>,
        /// Source mesh [default: ../shared/data/faust/registrations/tr_reg_000.off].
        #[arg(long)]
        pub source: Option<PathBuf>,
        /// Target mesh [default: ../shared/data/faust/registrations/tr_reg_001.off].
        #[arg(long)]
        pub target: Option<PathBuf>,
        /// Timed requests per client.
        #[arg(long, default_value_t = 30)]
        pub requests: usize,
        /// Concurrent clients of the second round (the first round is one client).
        #[arg(long, default_value_t = 4)]
        pub clients: usize,
        /// `none` times refine=none; `zoomout` times refine=none and refine=zoomout.
        #[arg(long, default_value = "none")]
        pub refine: String,
        /// Shipped models of the in-process server.
        #[arg(long, default_value = "models")]
        pub models_dir: PathBuf,
        /// Bearer token for the uploads and requests (a server with API tokens).
        #[arg(long, env = "HEATCORR_BENCH_TOKEN")]
        pub token: Option<String>,
    }

    /// One HTTP/1.1 exchange over a fresh connection (`Connection: close`): status and body.
    fn http(
        addr: SocketAddr,
        method: &str,
        path: &str,
        content_type: Option<&str>,
        token: Option<&str>,
        body: &[u8],
    ) -> Result<(u16, Vec<u8>), String> {
        let req = crate::cli::http1::Request {
            method,
            path,
            content_type,
            token,
            body,
        };
        let a = crate::cli::http1::exchange(addr, &req, Duration::from_secs(300))?;
        Ok((a.status, a.body))
    }

    fn json_of(
        r: Result<(u16, Vec<u8>), String>,
        want: &[u16],
        what: &str,
    ) -> Result<Value, String> {
        let (status, body) = r.map_err(|e| format!("{what}: {e}"))?;
        if !want.contains(&status) {
            return Err(format!(
                "{what}: HTTP {status}: {}",
                String::from_utf8_lossy(&body)
            ));
        }
        serde_json::from_slice(&body).map_err(|e| format!("{what}: {e}"))
    }

    fn content_type(p: &Path) -> &'static str {
        match p
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("off") => "model/off",
            Some("ply") => "application/ply",
            Some("obj") => "model/obj",
            Some("glb") => "model/gltf-binary",
            Some("gltf") => "model/gltf+json",
            _ => "application/octet-stream",
        }
    }

    /// Upload a mesh and wait until it is preprocessed; its id and vertex count.
    fn upload(addr: SocketAddr, token: Option<&str>, p: &Path) -> Result<(String, u64), String> {
        let bytes = std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()))?;
        let what = format!("uploading {}", p.display());
        let v = json_of(
            http(
                addr,
                "POST",
                "/v1/meshes",
                Some(content_type(p)),
                token,
                &bytes,
            ),
            &[200, 201],
            &what,
        )?;
        let id = v["id"].as_str().ok_or("no mesh id")?.to_string();
        let start = Instant::now();
        loop {
            let m = json_of(
                http(addr, "GET", &format!("/v1/meshes/{id}"), None, None, b""),
                &[200],
                &what,
            )?;
            match m["status"].as_str() {
                Some("ready") => return Ok((id, m["vertices"].as_u64().unwrap_or(0))),
                Some("preprocessing") if start.elapsed() < Duration::from_secs(900) => {
                    std::thread::sleep(Duration::from_millis(100))
                }
                _ => return Err(format!("{what}: {m}")),
            }
        }
    }

    /// One correspondence request: client latency (ms) and the server's answer.
    fn request(addr: SocketAddr, token: Option<&str>, body: &[u8]) -> Result<(f64, Value), String> {
        let t = Instant::now();
        let r = http(
            addr,
            "POST",
            "/v1/correspondences",
            Some("application/json"),
            token,
            body,
        );
        let ms = t.elapsed().as_secs_f64() * 1e3;
        Ok((ms, json_of(r, &[200], "correspondence")?))
    }

    fn percentile(sorted: &[f64], q: f64) -> f64 {
        let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
        sorted[i]
    }

    fn summary(mut v: Vec<f64>) -> Value {
        if v.is_empty() {
            return Value::Null;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        json!({
            "median": percentile(&v, 0.5),
            "p90": percentile(&v, 0.9),
            "min": v[0],
            "max": v[v.len() - 1],
        })
    }

    /// `clients` threads, each sending `n` requests one after the other.
    fn round(
        addr: SocketAddr,
        token: Option<&str>,
        body: &[u8],
        clients: usize,
        n: usize,
    ) -> Result<Value, String> {
        let t = Instant::now();
        // one client's requests: an answer other than 200 (503 busy, say) is counted, not timed
        type Answers = Result<Vec<Result<(f64, Value), String>>, String>;
        let client = move || -> Answers {
            let mut out = Vec::with_capacity(n);
            for _ in 0..n {
                let t = Instant::now();
                let r = http(
                    addr,
                    "POST",
                    "/v1/correspondences",
                    Some("application/json"),
                    token,
                    body,
                )?;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                out.push(json_of(Ok(r), &[200], "correspondence").map(|v| (ms, v)));
            }
            Ok(out)
        };
        let results: Vec<Answers> = std::thread::scope(|sc| {
            let handles: Vec<_> = (0..clients).map(|_| sc.spawn(client)).collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err("client panicked".into())))
                .collect()
        });
        let wall = t.elapsed().as_secs_f64();
        let mut lat = Vec::new();
        let mut server: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
        let mut hits = 0;
        let mut failed: Vec<String> = Vec::new();
        for r in results {
            for a in r? {
                let (ms, v) = match a {
                    Ok(a) => a,
                    Err(e) => {
                        failed.push(e.chars().take(200).collect());
                        continue;
                    }
                };
                lat.push(ms);
                hits += (v["feature_cache"] == "hit") as usize;
                if let Some(o) = v["timings_ms"].as_object() {
                    for (k, x) in o {
                        if let Some(x) = x.as_f64() {
                            server.entry(k.clone()).or_default().push(x);
                        }
                    }
                }
            }
        }
        let requests = lat.len();
        let server_median: serde_json::Map<String, Value> = server
            .into_iter()
            .map(|(k, mut v)| {
                v.sort_by(|a, b| a.total_cmp(b));
                (k, json!(percentile(&v, 0.5)))
            })
            .collect();
        Ok(json!({
            "clients": clients,
            "requests": requests,
            "latency_ms": summary(lat),
            "throughput_per_s": requests as f64 / wall,
            "feature_cache_hits": hits,
            "failed": failed.len(),
            "first_failure": failed.first(),
            "server_timings_ms_median": server_median,
        }))
    }

    /// What the route does after the computation, timed apart: the JSON body of a 6890-vertex answer
    /// and its durable result file.
    fn response_costs(answer: &Value) -> Value {
        let t = Instant::now();
        let reps = 20;
        let mut len = 0;
        for _ in 0..reps {
            len = answer.to_string().len();
        }
        let ser = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        let dir = std::env::temp_dir().join(format!("heatcorr-bench-{}", std::process::id()));
        let bytes = answer.to_string().into_bytes();
        let mut writes = Vec::new();
        if std::fs::create_dir_all(&dir).is_ok() {
            for i in 0..5 {
                let t = Instant::now();
                if heatcorr::fsutil::write_atomic(&dir.join(format!("{i}.json")), &bytes).is_ok() {
                    writes.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            let _ = std::fs::remove_dir_all(&dir);
        }
        json!({
            "body_bytes": len,
            "json_serialise_ms": ser,
            "result_file_write_ms": summary(writes),
        })
    }

    fn median_of(mut v: Vec<f64>) -> f64 {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    }

    /// Where the point map's time goes (in-process server only, from its caches): the whole
    /// `matching::point_map_from_fmap_with_residuals` against the f32 Gram products alone that its
    /// `nearest_rows` runs (the same shapes and blocking: 256 queries per block, blocks in parallel).
    fn point_map_breakdown(
        app: &heatcorr::service::app::AppState,
        sid: &str,
        tid: &str,
    ) -> Result<Value, String> {
        use faer::linalg::matmul::matmul;
        use faer::{Accum, Mat, Par};
        use rayon::prelude::*;
        let model_id = app
            .store
            .default_model()
            .map_err(|e| e.to_string())?
            .ok_or("no default model")?
            .id;
        let cache = &app.match_cache;
        let (Some(m), Some(x), Some(y), Some(fx), Some(fy)) = (
            cache.model(&model_id),
            cache.shape(sid),
            cache.shape(tid),
            cache.features(sid, &model_id),
            cache.features(tid, &model_id),
        ) else {
            return Err("the caches lack the benchmark's entries".into());
        };
        let c = heatcorr::fmnet::fmap_layer::functional_map_host(
            fx.coefficients.as_ref(),
            fy.coefficients.as_ref(),
            None,
        )
        .map_err(|e| e.to_string())?
        .c;
        let k = m.k;
        let (phi_x, phi_y) = (x.eigenvectors.as_ref(), y.eigenvectors.as_ref());
        let reps = 5;
        let mut whole = Vec::new();
        for _ in 0..reps {
            let t = Instant::now();
            heatcorr::matching::point_map_from_fmap_with_residuals(phi_x, phi_y, c.as_ref())
                .map_err(|e| e.to_string())?;
            whole.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let data = phi_y.subcols(0, k) * &c;
        let (nq, nd) = (phi_x.nrows(), data.nrows());
        let data_aug =
            Mat::<f32>::from_fn(
                nd,
                k + 1,
                |i, j| {
                    if j < k {
                        data[(i, j)] as f32
                    } else {
                        1.0
                    }
                },
            );
        let mut gemm = Vec::new();
        for _ in 0..reps {
            let t = Instant::now();
            let starts: Vec<usize> = (0..nq).step_by(256).collect();
            let sums: Vec<f32> = starts
                .par_iter()
                .map(|&s| {
                    let b = 256.min(nq - s);
                    let q = Mat::<f32>::from_fn(b, k + 1, |i, j| {
                        if j < k {
                            phi_x[(s + i, j)] as f32
                        } else {
                            1.0
                        }
                    });
                    let mut g = Mat::<f32>::zeros(nd, b);
                    matmul(
                        g.as_mut(),
                        Accum::Replace,
                        data_aug.as_ref(),
                        q.transpose(),
                        1.0f32,
                        Par::Seq,
                    );
                    g[(0, 0)]
                })
                .collect();
            std::hint::black_box(sums);
            gemm.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let (w, g) = (median_of(whole), median_of(gemm));
        Ok(json!({
            "point_map_ms": w,
            "gram_products_ms": g,
            "gram_gflop": 2.0 * nq as f64 * nd as f64 * (k + 1) as f64 / 1e9,
            "rest_of_point_map_ms": w - g,
            "k": k,
            "runs": reps,
        }))
    }

    pub fn run(args: &CorrespondBench) -> Result<(), String> {
        let source = args
            .source
            .clone()
            .unwrap_or_else(|| PathBuf::from(FAUST).join("tr_reg_000.off"));
        let target = args
            .target
            .clone()
            .unwrap_or_else(|| PathBuf::from(FAUST).join("tr_reg_001.off"));
        for p in [&source, &target] {
            if !p.is_file() {
                println!(
                    "{}",
                    json!({"benchmark": "correspond", "skipped": format!("{} is missing", p.display())})
                );
                return Ok(());
            }
        }
        let refines: Vec<&str> = match args.refine.as_str() {
            "none" => vec!["none"],
            "zoomout" => vec!["none", "zoomout"],
            r => return Err(format!("--refine must be 'none' or 'zoomout' (got '{r}')")),
        };
        if args.requests == 0 || args.clients == 0 {
            return Err("--requests and --clients must be positive".into());
        }
        // The in-process server (kept alive until the end) or the given one.
        let mut local = None;
        let (addr, server_desc) = match &args.url {
            Some(url) => {
                let hostport = url
                    .strip_prefix("http://")
                    .ok_or_else(|| format!("only http:// URLs are supported: {url}"))?
                    .trim_end_matches('/');
                let addr = hostport
                    .to_socket_addrs()
                    .map_err(|e| format!("{hostport}: {e}"))?
                    .next()
                    .ok_or_else(|| format!("{hostport}: no address"))?;
                (addr, json!({"url": url}))
            }
            None => {
                let data = std::env::temp_dir().join(format!(
                    "heatcorr-bench-data-{}",
                    uuid::Uuid::new_v4().simple()
                ));
                let settings = ServeConfig {
                    addr: Some("127.0.0.1:0".into()),
                    data_dir: Some(data.clone()),
                    models_dir: Some(args.models_dir.clone()),
                    ..Default::default()
                }
                .resolve()
                .map_err(|e| e.to_string())?;
                let desc = json!({
                    "in_process": true,
                    "max_concurrent_matches": settings.max_concurrent_matches,
                    "feature_cache_entries": settings.feature_cache,
                    "shape_cache_entries": settings.shape_cache,
                });
                let rt = tokio::runtime::Builder::new_multi_thread()
                    .enable_all()
                    .build()
                    .map_err(|e| e.to_string())?;
                let server = rt
                    .block_on(Server::start(settings))
                    .map_err(|e| e.to_string())?;
                let addr = server.addr();
                local = Some((rt, server, data));
                (addr, desc)
            }
        };
        let token = args.token.as_deref();
        let app = local.as_ref().map(|(_, s, _)| s.app().clone());
        let outcome = (|| -> Result<Value, String> {
            let t = Instant::now();
            let (sid, sv) = upload(addr, token, &source)?;
            let (tid, tv) = upload(addr, token, &target)?;
            let upload_ms = t.elapsed().as_secs_f64() * 1e3;
            let mut rounds = Vec::new();
            let mut costs = Value::Null;
            for refine in &refines {
                let body =
                    json!({"source": sid, "target": tid, "refine": refine, "format": "json"})
                        .to_string()
                        .into_bytes();
                // the first request computes the network features (a cache miss)
                let (first_ms, first) = request(addr, token, &body)?;
                if costs.is_null() {
                    costs = response_costs(&first);
                }
                eprintln!("refine {refine}: first request {first_ms:.1} ms");
                let one = round(addr, token, &body, 1, args.requests)?;
                eprintln!("refine {refine}, 1 client: {}", one["latency_ms"]);
                let many = round(addr, token, &body, args.clients, args.requests)?;
                eprintln!(
                    "refine {refine}, {} clients: {}",
                    args.clients, many["latency_ms"]
                );
                rounds.push(json!({
                    "refine": refine,
                    "first_request": {"latency_ms": first_ms, "feature_cache": first["feature_cache"],
                                      "server_timings_ms": first["timings_ms"]},
                    "sequential": one,
                    "concurrent": many,
                }));
            }
            let breakdown = match &app {
                Some(app) => point_map_breakdown(app, &sid, &tid).unwrap_or_else(|e| json!(e)),
                None => Value::Null,
            };
            Ok(json!({
                "benchmark": "correspond",
                "point_map_breakdown": breakdown,
                "server": server_desc,
                "threads": rayon::current_num_threads(),
                "cpus": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
                "source": {"path": source.display().to_string(), "vertices": sv},
                "target": {"path": target.display().to_string(), "vertices": tv},
                "upload_and_preprocess_ms": upload_ms,
                "requests_per_client": args.requests,
                "results": rounds,
                "response_costs": costs,
            }))
        })();
        if let Some((rt, server, data)) = local {
            let _ = rt.block_on(server.shutdown());
            let _ = std::fs::remove_dir_all(data);
        }
        println!(
            "{}",
            serde_json::to_string_pretty(&outcome?).map_err(|e| e.to_string())?
        );
        Ok(())
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn percentiles_by_nearest_rank() {
            let v: Vec<f64> = (1..=10).map(|i| i as f64).collect();
            assert_eq!(percentile(&v, 0.5), 5.0);
            assert_eq!(percentile(&v, 0.9), 9.0);
            assert_eq!(percentile(&v, 1.0), 10.0);
            assert_eq!(percentile(&[3.0], 0.9), 3.0);
        }
    }
}
