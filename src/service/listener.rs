//! The accept loop: HTTP/1 and HTTP/2 connections served by hyper with bounds that `axum::serve` does
//! not set: a limit on open connections (past it the listener waits, and new connections queue in the
//! kernel's backlog), a header-read timeout that also closes idle keep-alive connections (hyper starts
//! it whenever a connection waits for a request head, so a slow or silent client is dropped), and
//! graceful shutdown that lets requests in flight finish.

use axum::body::Body;
use axum::extract::Request;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tower::ServiceExt;

/// What the HTTP/1 parser accepts (header fields), above the edge's limit
/// (`app::MAX_HEADER_FIELDS`), so that a request between the two is answered with problem+json
/// rather than by the parser with an empty body. The parser's own limits still apply beyond: its
/// fixed 64 KiB URI limit and its read buffer answer 414 / 431 with no body.
pub const PARSER_MAX_HEADER_FIELDS: usize = 1024;

/// Bounds on connections.
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    /// Most connections open at once.
    pub max_connections: usize,
    /// Longest wait for a request's head (headers), from the connection's start or the end of its
    /// previous response: slow senders and idle keep-alive connections are closed after it.
    pub header_read_timeout: Duration,
}

/// Serve `router` on `listener` until `stop` turns true; then stop accepting, ask every connection to
/// close after its request in flight, and return once all are closed.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    let (closing_tx, closing_rx) = watch::channel(false);
    loop {
        let permit = tokio::select! {
            p = slots.clone().acquire_owned() => p.map_err(std::io::Error::other)?,
            _ = until_true(&mut stop) => break,
        };
        let (tcp, _peer) = tokio::select! {
            a = listener.accept() => match a {
                Ok(a) => a,
                Err(e) => {
                    // out of descriptors and the like: wait, do not spin
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = until_true(&mut stop) => break,
        };
        let _ = tcp.set_nodelay(true);
        let service = TowerToHyperService::new(
            router
                .clone()
                .map_request(|req: Request<Incoming>| req.map(Body::new)),
        );
        let mut closing = closing_rx.clone();
        tokio::spawn(async move {
            let _slot = permit;
            let mut builder = Builder::new(TokioExecutor::new());
            builder
                .http1()
                .timer(TokioTimer::new())
                .header_read_timeout(limits.header_read_timeout)
                .max_headers(PARSER_MAX_HEADER_FIELDS);
            builder
                .http2()
                .timer(TokioTimer::new())
                .keep_alive_interval(limits.header_read_timeout)
                .keep_alive_timeout(limits.header_read_timeout)
                .max_concurrent_streams(64);
            let conn = builder.serve_connection_with_upgrades(TokioIo::new(tcp), service);
            tokio::pin!(conn);
            tokio::select! {
                r = conn.as_mut() => {
                    if let Err(e) = r {
                        tracing::debug!(error = %e, "connection ended with an error");
                    }
                    return;
                }
                _ = until_true(&mut closing) => conn.as_mut().graceful_shutdown(),
            }
            let _ = conn.await;
        });
    }
    drop(listener);
    let _ = closing_tx.send(true);
    // every connection task holds a slot: all slots back means all connections closed
    let _ = slots.acquire_many(limits.max_connections as u32).await;
    Ok(())
}

/// Wait until the flag is true (or its sender is gone).
async fn until_true(flag: &mut watch::Receiver<bool>) {
    let _ = flag.wait_for(|v| *v).await;
}
