//! The HTTP service (`heatcorr serve`): REST API on axum, SQLite persistence, a training job queue, a
//! model registry, problem+json errors, request ids, JSON logs and Prometheus metrics.
//!
//! ```text
//! request -> edge (request id, span, metrics, problem+json for every error) -> timeout -> body limit
//!         -> auth (bearer tokens for POST/DELETE) -> routes::* -> engine (the numerical modules)
//!                                                              -> store (SQLite + atomic files)
//!                                                              -> queue (job workers on std threads)
//! ```

pub mod access;
pub mod app;
pub mod blobs;
pub mod cache;
pub mod config;
pub mod engine;
pub mod listener;
pub mod problem;
pub mod queue;
pub mod routes;
pub mod runners;
pub mod state;
pub mod store;
pub mod training_request;
pub mod viewer;

pub use app::Server;
pub use config::{ServeConfig, Settings};

/// Errors that stop the service from starting or running.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("configuration: {0}")]
    Config(String),
    #[error("data directory {path}: {source}")]
    DataDir {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Store(#[from] store::StoreError),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: std::net::SocketAddr,
        source: std::io::Error,
    },
    #[error("server error: {0}")]
    Serve(std::io::Error),
}

/// Run the service until SIGTERM or SIGINT, then shut down gracefully: stop accepting, let requests in
/// flight finish, checkpoint running jobs back into the queue, wait for preprocessing, exit.
pub async fn run(config: ServeConfig) -> Result<(), ServiceError> {
    let settings = config.resolve()?;
    init_logging();
    let server = Server::start(settings).await?;
    tracing::info!(addr = %server.addr(), "heatcorr serving");
    shutdown_signal().await;
    tracing::info!("shutdown signal received");
    server.shutdown().await
}

/// JSON lines on stdout; `RUST_LOG` filters (default `info`). Does nothing if a subscriber is already set.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .json()
        .with_env_filter(filter)
        .with_current_span(true)
        .with_span_list(false)
        .try_init();
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

/// `heatcorr healthcheck`: GET `url` (default `http://127.0.0.1:8080/healthz`) with a plain TCP
/// HTTP/1.1 client and succeed on a 2xx status. Needs no tools in the container.
/// The readiness URL of a server listening on `addr` (`host:port`, default 127.0.0.1:8080); an
/// unspecified host (0.0.0.0, [::]) is probed on the loopback address of its family.
pub fn readiness_url(addr: Option<&str>) -> String {
    let addr = addr
        .map(str::trim)
        .filter(|a| !a.is_empty())
        .unwrap_or("127.0.0.1:8080");
    let hostport = match addr.rsplit_once(':') {
        Some(("0.0.0.0", port)) => format!("127.0.0.1:{port}"),
        Some(("[::]", port)) => format!("[::1]:{port}"),
        _ => addr.to_string(),
    };
    format!("http://{hostport}/readyz")
}

pub fn healthcheck(url: &str) -> Result<(), String> {
    use std::io::{Read, Write};
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| format!("only http:// URLs are supported: {url}"))?;
    let (hostport, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/healthz"),
    };
    let hostport = if hostport.contains(':') {
        hostport.to_string()
    } else {
        format!("{hostport}:80")
    };
    let timeout = std::time::Duration::from_secs(5);
    let addrs = std::net::ToSocketAddrs::to_socket_addrs(&hostport)
        .map_err(|e| format!("{hostport}: {e}"))?;
    let mut last = format!("{hostport}: no address");
    for addr in addrs {
        match std::net::TcpStream::connect_timeout(&addr, timeout) {
            Ok(mut s) => {
                s.set_read_timeout(Some(timeout)).ok();
                s.set_write_timeout(Some(timeout)).ok();
                let req =
                    format!("GET {path} HTTP/1.1\r\nHost: {hostport}\r\nConnection: close\r\n\r\n");
                s.write_all(req.as_bytes()).map_err(|e| e.to_string())?;
                let mut buf = Vec::new();
                let _ = s.take(4096).read_to_end(&mut buf);
                let text = String::from_utf8_lossy(&buf);
                let status = text
                    .split_whitespace()
                    .nth(1)
                    .and_then(|c| c.parse::<u16>().ok());
                return match status {
                    Some(c) if (200..300).contains(&c) => Ok(()),
                    Some(c) => Err(format!("{url} answered {c}")),
                    None => Err(format!("{url} gave no HTTP answer")),
                };
            }
            Err(e) => last = format!("{addr}: {e}"),
        }
    }
    Err(last)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_readiness_url_follows_the_listen_address() {
        use super::readiness_url;
        assert_eq!(readiness_url(None), "http://127.0.0.1:8080/readyz");
        assert_eq!(
            readiness_url(Some("0.0.0.0:9000")),
            "http://127.0.0.1:9000/readyz"
        );
        assert_eq!(readiness_url(Some("[::]:9000")), "http://[::1]:9000/readyz");
        assert_eq!(
            readiness_url(Some("10.1.2.3:81")),
            "http://10.1.2.3:81/readyz"
        );
    }
}
