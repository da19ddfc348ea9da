//! Service configuration: command-line options, each also an environment variable `HEATCORR_*`, and an
//! optional YAML/JSON file. Precedence: command line / environment > file > built-in defaults.

use super::access::TokenGrant;
use super::ServiceError;
use crate::shape::PreprocessParams;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Default interval of the keep-alive comments of the event streams.
pub const EVENTS_KEEP_ALIVE: Duration = Duration::from_secs(10);

/// `heatcorr serve` options. Every option is `None` unless given on the command line or in the
/// environment, so that a config file can supply it; [`ServeConfig::resolve`] fills in the defaults.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ServeConfig {
    /// Address to listen on, HOST:PORT; a host name is resolved to its first address
    /// (`localhost:8080`) [default: 127.0.0.1:8080].
    #[arg(long, env = "HEATCORR_ADDR")]
    pub addr: Option<String>,
    /// Data directory (database, cached shapes, uploads, checkpoints, models) [default: ./heatcorr-data].
    #[arg(long, env = "HEATCORR_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// PostgreSQL for the metadata and the job queue, `postgres://USER:PASSWORD@HOST:PORT/DB`
    /// [default: embedded SQLite in the data directory].
    #[arg(long, env = "HEATCORR_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// S3-compatible object store for uploads, shapes, results, models and checkpoints,
    /// `s3://BUCKET/PREFIX`; endpoint and credentials from `AWS_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID`,
    /// `AWS_SECRET_ACCESS_KEY`, `AWS_REGION` [default: files in the data directory].
    #[arg(long, env = "HEATCORR_OBJECT_STORE")]
    pub object_store: Option<String>,
    /// YAML or JSON file with any of these options (snake_case keys).
    #[arg(long, env = "HEATCORR_CONFIG")]
    pub config: Option<PathBuf>,
    /// Directory of shipped models; each subdirectory holding a model card is registered on start
    /// (none there: the default model built into the binary) [default: models].
    #[arg(long, env = "HEATCORR_MODELS_DIR")]
    pub models_dir: Option<PathBuf>,
    /// Largest request body in bytes (413 beyond) [default: 67108864].
    #[arg(long, env = "HEATCORR_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Most vertices an uploaded mesh may have (422 beyond) [default: 250000].
    #[arg(long, env = "HEATCORR_MAX_VERTICES")]
    pub max_vertices: Option<usize>,
    /// Concurrent preprocessing computations [default: 2].
    #[arg(long, env = "HEATCORR_PREPROCESS_WORKERS")]
    pub preprocess_workers: Option<usize>,
    /// Training / asynchronous job workers [default: 1].
    #[arg(long, env = "HEATCORR_JOB_WORKERS")]
    pub job_workers: Option<usize>,
    /// Concurrent correspondence computations [default: 2].
    #[arg(long, env = "HEATCORR_MAX_CONCURRENT_MATCHES")]
    pub max_concurrent_matches: Option<usize>,
    /// How long a correspondence request waits for a free slot before 503 [default: 2000].
    #[arg(long, env = "HEATCORR_MATCH_WAIT_MS")]
    pub match_wait_ms: Option<u64>,
    /// Most queued (not yet running) jobs; 429 beyond [default: 16].
    #[arg(long, env = "HEATCORR_MAX_QUEUED_JOBS")]
    pub max_queued_jobs: Option<usize>,
    /// Synchronous budget for a correspondence: source vertices + target vertices; above it the request
    /// answers 202 with a job to poll [default: 60000].
    #[arg(long, env = "HEATCORR_SYNC_BUDGET_VERTICES")]
    pub sync_budget_vertices: Option<usize>,
    /// Request timeout in seconds: a request not answered by then gets 503 problem+json ("the request
    /// timed out"); a correspondence computation already running finishes in the background, keeping
    /// its slot, and caches its features [default: 120].
    #[arg(long, env = "HEATCORR_REQUEST_TIMEOUT_S")]
    pub request_timeout_s: Option<u64>,
    /// Most open connections; past it new connections wait in the listen backlog [default: 1024].
    #[arg(long, env = "HEATCORR_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Longest wait for a request's headers, in seconds; slow senders and idle keep-alive
    /// connections are closed after it [default: 15].
    #[arg(long, env = "HEATCORR_HEADER_READ_TIMEOUT_S")]
    pub header_read_timeout_s: Option<u64>,
    /// Shutdown grace period in seconds: on SIGTERM/SIGINT requests in flight get this long to
    /// finish, then their connections are closed and the server exits [default: 30].
    #[arg(long, env = "HEATCORR_SHUTDOWN_GRACE_S")]
    pub shutdown_grace_s: Option<u64>,
    /// Seconds a server holds a running job without renewing its lease (it renews three times in
    /// that time); a job whose server died is taken up by another server after this long [default: 30].
    #[arg(long, env = "HEATCORR_JOB_LEASE_S")]
    pub job_lease_s: Option<u64>,
    /// Seconds a starting server waits for its PostgreSQL database and object store to answer
    /// before it gives up [default: 120].
    #[arg(long, env = "HEATCORR_STARTUP_WAIT_S")]
    pub startup_wait_s: Option<u64>,
    /// Most request-body bytes being received and read at once (uploads in flight); a request that
    /// would go past it gets 503 with Retry-After [default: 3 x max_body_bytes].
    #[arg(long, env = "HEATCORR_MAX_BODY_BYTES_IN_FLIGHT")]
    pub max_body_bytes_in_flight: Option<usize>,
    /// Admin API tokens (comma-separated); when any token is configured (here or as `tokens` in the
    /// config file), every route but /healthz and /readyz needs `Authorization: Bearer <token>`.
    #[arg(long, env = "HEATCORR_API_TOKENS", value_delimiter = ',')]
    pub api_tokens: Option<Vec<String>>,
    /// A token that reads /metrics only (admin tokens read it too).
    #[arg(long, env = "HEATCORR_METRICS_TOKEN")]
    pub metrics_token: Option<String>,
    /// Time to live of uploads and correspondence results, in seconds: older ones are deleted, files
    /// included, by a sweep every minute [default: kept until deleted].
    #[arg(long, env = "HEATCORR_RETENTION_S")]
    pub retention_s: Option<u64>,
    /// Laplace-Beltrami eigenpairs computed per uploaded mesh [default: 150].
    #[arg(long, env = "HEATCORR_K")]
    pub k: Option<usize>,
    /// Meshes with more vertices are simplified to this many for processing [default: 8000].
    #[arg(long, env = "HEATCORR_VERTEX_BUDGET")]
    pub vertex_budget: Option<usize>,
    /// SHOT support radius on the unit-area shape [default: 0.09].
    #[arg(long, env = "HEATCORR_SHOT_RADIUS")]
    pub shot_radius: Option<f64>,
    /// Most (mesh, model) learned-feature entries kept in memory for correspondences, least recently
    /// used out; each holds k x 352 spectral coefficients (about 0.3 MB at k = 120); 0 disables
    /// [default: 256].
    #[arg(long, env = "HEATCORR_FEATURE_CACHE")]
    pub feature_cache: Option<usize>,
    /// Most preprocessed shapes kept loaded in memory (about 20 MB each at 6890 vertices); 0 disables
    /// [default: 16].
    #[arg(long, env = "HEATCORR_SHAPE_CACHE")]
    pub shape_cache: Option<usize>,
    /// Precision of the network's products for every model (f32, or bf16 inputs with f32 sums on
    /// AMX tiles where the CPU has them) [default: each model card's `inference_precision`, f32].
    #[arg(long, env = "HEATCORR_INFERENCE_PRECISION")]
    pub inference_precision: Option<crate::fmnet::host_net::Precision>,
}

/// The same options as read from a config file.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    addr: Option<String>,
    data_dir: Option<PathBuf>,
    database_url: Option<String>,
    object_store: Option<String>,
    models_dir: Option<PathBuf>,
    max_body_bytes: Option<usize>,
    max_vertices: Option<usize>,
    preprocess_workers: Option<usize>,
    job_workers: Option<usize>,
    max_concurrent_matches: Option<usize>,
    match_wait_ms: Option<u64>,
    max_queued_jobs: Option<usize>,
    sync_budget_vertices: Option<usize>,
    request_timeout_s: Option<u64>,
    max_connections: Option<usize>,
    header_read_timeout_s: Option<u64>,
    shutdown_grace_s: Option<u64>,
    job_lease_s: Option<u64>,
    startup_wait_s: Option<u64>,
    max_body_bytes_in_flight: Option<usize>,
    api_tokens: Option<Vec<String>>,
    /// Tokens with a tenant and a scope (config file only).
    tokens: Option<Vec<TokenGrant>>,
    metrics_token: Option<String>,
    retention_s: Option<u64>,
    k: Option<usize>,
    vertex_budget: Option<usize>,
    shot_radius: Option<f64>,
    feature_cache: Option<usize>,
    shape_cache: Option<usize>,
    inference_precision: Option<crate::fmnet::host_net::Precision>,
}

/// Resolved settings: every value present and checked.
#[derive(Debug, Clone)]
pub struct Settings {
    pub addr: SocketAddr,
    pub data_dir: PathBuf,
    /// PostgreSQL instead of the embedded SQLite (`None`: SQLite in `data_dir`).
    pub database_url: Option<String>,
    /// An object store instead of the data directory's files (`None`: the data directory).
    pub object_store: Option<String>,
    pub models_dir: PathBuf,
    pub max_body_bytes: usize,
    pub max_vertices: usize,
    pub preprocess_workers: usize,
    pub job_workers: usize,
    pub max_concurrent_matches: usize,
    pub match_wait: Duration,
    pub max_queued_jobs: usize,
    pub sync_budget_vertices: usize,
    pub request_timeout: Duration,
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    /// How long requests in flight get to finish after a shutdown signal.
    pub shutdown_grace: Duration,
    /// How long a running job's lease lasts unrenewed.
    pub job_lease: Duration,
    /// How long a starting server waits for its database and object store.
    pub startup_wait: Duration,
    pub max_body_bytes_in_flight: usize,
    /// Admin tokens of the unnamed tenant.
    pub api_tokens: Vec<String>,
    /// Tokens with a tenant and a scope.
    pub tokens: Vec<TokenGrant>,
    pub metrics_token: Option<String>,
    /// Time to live of uploads and results (`None`: kept until deleted).
    pub retention: Option<Duration>,
    pub preprocess: PreprocessParams,
    pub feature_cache: usize,
    pub shape_cache: usize,
    /// Overrides every model's inference precision when set.
    pub inference_precision: Option<crate::fmnet::host_net::Precision>,
    /// Interval of the keep-alive comments of the training event streams (10 s).
    pub events_keep_alive: Duration,
}

/// `HOST:PORT` (an IP address or a host name, `[v6]:port` too) as the first address it resolves to.
pub fn resolve_addr(addr: &str) -> Result<SocketAddr, ServiceError> {
    use std::net::ToSocketAddrs as _;
    if let Ok(a) = addr.parse::<SocketAddr>() {
        return Ok(a);
    }
    let bad = |why: String| ServiceError::Config(format!("addr '{addr}': {why}"));
    if addr
        .rsplit_once(':')
        .is_none_or(|(h, p)| h.is_empty() || p.parse::<u16>().is_err())
    {
        return Err(bad(
            "expected HOST:PORT, e.g. localhost:8080 or 0.0.0.0:8080".into(),
        ));
    }
    addr.to_socket_addrs()
        .map_err(|e| bad(format!("cannot resolve the host: {e}")))?
        .next()
        .ok_or_else(|| bad("the host resolves to no address".into()))
}

impl ServeConfig {
    /// Merge command line / environment, the config file (if any) and the defaults.
    pub fn resolve(&self) -> Result<Settings, ServiceError> {
        let file = match &self.config {
            Some(path) => read_file_config(path)?,
            None => FileConfig::default(),
        };
        let defaults = PreprocessParams::default();
        macro_rules! pick {
            ($field:ident, $default:expr) => {
                self.$field
                    .clone()
                    .or(file.$field.clone())
                    .unwrap_or_else(|| $default)
            };
        }
        let settings = Settings {
            addr: resolve_addr(&pick!(addr, "127.0.0.1:8080".to_string()))?,
            data_dir: pick!(data_dir, PathBuf::from("./heatcorr-data")),
            database_url: self
                .database_url
                .clone()
                .or(file.database_url.clone())
                .filter(|u| !u.is_empty()),
            object_store: self
                .object_store
                .clone()
                .or(file.object_store.clone())
                .filter(|u| !u.is_empty()),
            models_dir: pick!(models_dir, PathBuf::from(crate::models::DEFAULT_MODELS_DIR)),
            max_body_bytes: pick!(max_body_bytes, 64 << 20),
            max_vertices: pick!(max_vertices, 250_000),
            preprocess_workers: pick!(preprocess_workers, 2),
            job_workers: pick!(job_workers, 1),
            max_concurrent_matches: pick!(max_concurrent_matches, 2),
            match_wait: Duration::from_millis(pick!(match_wait_ms, 2000)),
            max_queued_jobs: pick!(max_queued_jobs, 16),
            sync_budget_vertices: pick!(sync_budget_vertices, 60_000),
            request_timeout: Duration::from_secs(pick!(request_timeout_s, 120)),
            max_connections: pick!(max_connections, 1024),
            header_read_timeout: Duration::from_secs(pick!(header_read_timeout_s, 15)),
            shutdown_grace: Duration::from_secs(pick!(shutdown_grace_s, 30)),
            job_lease: Duration::from_secs(pick!(job_lease_s, 30)),
            startup_wait: Duration::from_secs(pick!(startup_wait_s, 120)),
            max_body_bytes_in_flight: pick!(
                max_body_bytes_in_flight,
                3 * pick!(max_body_bytes, 64 << 20)
            ),
            api_tokens: pick!(api_tokens, Vec::new())
                .into_iter()
                .map(|t| t.trim().to_string())
                .filter(|t| !t.is_empty())
                .collect(),
            tokens: file.tokens.clone().unwrap_or_default(),
            metrics_token: self
                .metrics_token
                .clone()
                .or(file.metrics_token.clone())
                .map(|t| t.trim().to_string())
                .filter(|t| !t.is_empty()),
            retention: self
                .retention_s
                .or(file.retention_s)
                .map(Duration::from_secs),
            preprocess: PreprocessParams {
                k: pick!(k, defaults.k),
                vertex_budget: pick!(vertex_budget, defaults.vertex_budget),
                shot_radius: pick!(shot_radius, defaults.shot_radius),
                ..defaults.clone()
            },
            feature_cache: pick!(feature_cache, 256),
            shape_cache: pick!(shape_cache, 16),
            inference_precision: self.inference_precision.or(file.inference_precision),
            events_keep_alive: EVENTS_KEEP_ALIVE,
        };
        settings.check()?;
        Ok(settings)
    }
}

fn read_file_config(path: &Path) -> Result<FileConfig, ServiceError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        ServiceError::Config(format!("cannot read config file {}: {e}", path.display()))
    })?;
    serde_yaml_ng::from_str(&text)
        .map_err(|e| ServiceError::Config(format!("invalid config file {}: {e}", path.display())))
}

impl Settings {
    fn check(&self) -> Result<(), ServiceError> {
        let positive = [
            ("max_body_bytes", self.max_body_bytes),
            ("max_vertices", self.max_vertices),
            ("preprocess_workers", self.preprocess_workers),
            ("job_workers", self.job_workers),
            ("max_concurrent_matches", self.max_concurrent_matches),
            ("max_connections", self.max_connections),
            ("k", self.preprocess.k),
            ("vertex_budget", self.preprocess.vertex_budget),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(ServiceError::Config(format!("{name} must be positive")));
            }
        }
        if !(self.preprocess.shot_radius.is_finite() && self.preprocess.shot_radius > 0.0) {
            return Err(ServiceError::Config(
                "shot_radius must be a positive number".into(),
            ));
        }
        for g in &self.tokens {
            g.check().map_err(ServiceError::Config)?;
        }
        if self.job_lease.is_zero() {
            return Err(ServiceError::Config("job_lease_s must be positive".into()));
        }
        if self.retention.is_some_and(|r| r.is_zero()) {
            return Err(ServiceError::Config("retention_s must be positive".into()));
        }
        if self.max_body_bytes_in_flight < self.max_body_bytes {
            return Err(ServiceError::Config(
                "max_body_bytes_in_flight must be at least max_body_bytes".into(),
            ));
        }
        if self.header_read_timeout.is_zero() {
            return Err(ServiceError::Config(
                "header_read_timeout_s must be positive".into(),
            ));
        }
        if self.request_timeout.is_zero() {
            return Err(ServiceError::Config(
                "request_timeout_s must be positive".into(),
            ));
        }
        Ok(())
    }

    /// Settings for tests: a data directory, a free loopback port, small limits.
    pub fn for_data_dir(data_dir: impl Into<PathBuf>) -> Settings {
        let cfg = ServeConfig {
            addr: Some("127.0.0.1:0".into()),
            data_dir: Some(data_dir.into()),
            ..Default::default()
        };
        cfg.resolve().expect("defaults are valid")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_fills_gaps_and_command_line_wins() {
        let dir = std::env::temp_dir().join(format!("heatcorr-cfg-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.yaml");
        std::fs::write(
            &file,
            "max_vertices: 1000\njob_workers: 3\napi_tokens: [a, b]\nretention_s: 3600\n\
             tokens:\n  - {token: t1, tenant: acme, scope: read}\n",
        )
        .unwrap();
        let cfg = ServeConfig {
            config: Some(file.clone()),
            job_workers: Some(5),
            ..Default::default()
        };
        let s = cfg.resolve().unwrap();
        assert_eq!(s.max_vertices, 1000);
        assert_eq!(s.job_workers, 5);
        assert_eq!(s.api_tokens, vec!["a", "b"]);
        assert_eq!(s.tokens[0].tenant, "acme");
        assert_eq!(s.retention, Some(Duration::from_secs(3600)));
        std::fs::write(
            &file,
            "tokens:\n  - {token: t1, tenant: 'a b', scope: read}\n",
        )
        .unwrap();
        assert!(matches!(cfg.resolve(), Err(ServiceError::Config(_))));
        assert_eq!(s.addr.port(), 8080);
        std::fs::write(&file, "max_vertice: 1000\n").unwrap();
        assert!(matches!(cfg.resolve(), Err(ServiceError::Config(_))));
        std::fs::write(&file, "job_workers: 0\n").unwrap();
        let cfg = ServeConfig {
            config: Some(file),
            ..Default::default()
        };
        assert!(matches!(cfg.resolve(), Err(ServiceError::Config(_))));
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn addr_takes_host_names_and_says_why_not() {
        assert_eq!(resolve_addr("127.0.0.1:9").unwrap().port(), 9);
        assert_eq!(resolve_addr("[::1]:9").unwrap().port(), 9);
        let a = resolve_addr("localhost:8080").unwrap();
        assert!(a.ip().is_loopback() && a.port() == 8080, "{a}");
        for bad in [
            "localhost",
            "localhost:http",
            ":80",
            "no-such-host.invalid:80",
        ] {
            let e = resolve_addr(bad).unwrap_err().to_string();
            assert!(e.contains(bad) && !e.contains('\n'), "{e}");
        }
        let dir = std::env::temp_dir().join(format!("heatcorr-addr-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.yaml");
        std::fs::write(&file, "addr: localhost:7001\n").unwrap();
        let cfg = ServeConfig {
            config: Some(file),
            ..Default::default()
        };
        assert_eq!(cfg.resolve().unwrap().addr.port(), 7001);
        std::fs::remove_dir_all(&dir).ok();
    }
}
