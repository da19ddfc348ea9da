//! RFC 9457 problem details: every error the service answers is `application/problem+json` with
//! `type`, `title`, `status` and `detail` (plus `instance`, the request id, and extensions).

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::{json, Map, Value};

pub const PROBLEM_JSON: &str = "application/problem+json";

/// A problem answer. `kind` becomes `type: "urn:heatcorr:problem:<kind>"`.
#[derive(Debug, Clone)]
pub struct Problem {
    pub status: StatusCode,
    pub kind: String,
    pub title: String,
    pub detail: String,
    pub retry_after_s: Option<u64>,
    pub extensions: Map<String, Value>,
}

impl Problem {
    pub fn new(status: StatusCode, kind: &str, detail: impl Into<String>) -> Problem {
        Problem {
            status,
            kind: kind.to_string(),
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            detail: bounded(detail.into()),
            retry_after_s: None,
            extensions: Map::new(),
        }
    }
    pub fn title(mut self, title: impl Into<String>) -> Problem {
        self.title = title.into();
        self
    }
    pub fn retry_after(mut self, seconds: u64) -> Problem {
        self.retry_after_s = Some(seconds);
        self
    }
    pub fn with(mut self, key: &str, value: Value) -> Problem {
        self.extensions.insert(key.to_string(), value);
        self
    }

    pub fn bad_request(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::BAD_REQUEST, "bad-request", detail)
    }
    pub fn not_found(what: &str, id: &str) -> Problem {
        Problem::new(
            StatusCode::NOT_FOUND,
            "not-found",
            format!("no {what} with id '{id}'"),
        )
    }
    pub fn validation(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::UNPROCESSABLE_ENTITY, "validation", detail)
    }
    pub fn conflict(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::CONFLICT, "conflict", detail)
    }
    pub fn internal(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
    }
    /// The data directory is full (ENOSPC, EDQUOT, SQLite's "database or disk is full"): nothing was
    /// stored, what was stored before is intact, and the same request succeeds once space is freed.
    pub fn insufficient_storage(detail: impl Into<String>) -> Problem {
        Problem::new(
            StatusCode::INSUFFICIENT_STORAGE,
            "insufficient-storage",
            format!(
                "{}; nothing was stored, retry once space is freed on the data directory",
                detail.into()
            ),
        )
        .title("Insufficient storage")
    }
    /// An io error while `doing` something: 507 when the file system is full, 500 otherwise.
    pub fn from_io(doing: &str, e: &std::io::Error) -> Problem {
        if is_storage_full_io(e) {
            Problem::insufficient_storage(format!("{doing}: {e}"))
        } else {
            Problem::internal(format!("{doing}: {e}"))
        }
    }
    /// Any error (a store error, an io error, a SQLite error, or one wrapping them): 503 with
    /// Retry-After when the database cannot be reached, 507 when its cause is a full file system or
    /// database, 500 otherwise.
    pub fn from_error<E: std::error::Error + 'static>(e: E) -> Problem {
        if database_unreachable(&e) {
            Problem::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "database-unavailable",
                e.to_string(),
            )
            .retry_after(2)
        } else if is_storage_full(&e) {
            Problem::insufficient_storage(e.to_string())
        } else {
            Problem::internal(e.to_string())
        }
    }
    /// A failure of the blob store ([`crate::service::blobs`]): 503 with Retry-After when the object
    /// store cannot be reached or answers with an error, 507 for a full disk, 500 otherwise.
    pub fn from_blob(doing: &str, e: &crate::service::blobs::BlobError) -> Problem {
        use crate::service::blobs::BlobError;
        match e {
            BlobError::Object(m) => Problem::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "object-store-unavailable",
                format!("{doing}: {m}"),
            )
            .retry_after(2),
            BlobError::Io { source, .. } => Problem::from_io(doing, source),
            other => Problem::internal(format!("{doing}: {other}")),
        }
    }
    /// An error known only by its message (a worker's `String`): 507 when it names a full disk.
    pub fn from_message(doing: &str, msg: &str) -> Problem {
        if is_storage_full_message(msg) {
            Problem::insufficient_storage(format!("{doing}: {msg}"))
        } else {
            Problem::internal(format!("{doing}: {msg}"))
        }
    }
    /// A capability whose module is not part of this build yet.
    pub fn unavailable_in_build(what: &str) -> Problem {
        Problem::new(
            StatusCode::NOT_IMPLEMENTED,
            "not-available-in-build",
            format!("{what} is not available in this build"),
        )
        .title("Not available in this build")
    }

    pub fn body(&self) -> Value {
        let mut body = json!({
            "type": format!("urn:heatcorr:problem:{}", self.kind),
            "title": self.title,
            "status": self.status.as_u16(),
            "detail": self.detail,
        });
        let obj = body.as_object_mut().expect("object");
        for (k, v) in &self.extensions {
            obj.insert(k.clone(), v.clone());
        }
        body
    }
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}: {}", self.status.as_u16(), self.kind, self.detail)
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self.body()).unwrap_or_default();
        let mut res = (self.status, body).into_response();
        res.headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if let Some(s) = self.retry_after_s {
            res.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if self.status == StatusCode::NOT_ACCEPTABLE {
            // the answer depended on Accept (a cache must not serve it to another Accept)
            res.headers_mut()
                .insert(header::VARY, HeaderValue::from_static("accept"));
        }
        if self.status == StatusCode::UNAUTHORIZED {
            res.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        res
    }
}

const ENOSPC: i32 = 28;
const EDQUOT: i32 = 122;

/// An io error meaning "no space": ENOSPC (`StorageFull`) or EDQUOT (`QuotaExceeded`).
pub fn is_storage_full_io(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    ) || matches!(e.raw_os_error(), Some(ENOSPC) | Some(EDQUOT))
}

/// The messages of a full disk, for errors that reach us as text (`io::Error`'s and SQLite's).
pub fn is_storage_full_message(msg: &str) -> bool {
    let m = msg.to_ascii_lowercase();
    m.contains("no space left on device")
        || m.contains("disk quota exceeded")
        || m.contains("database or disk is full")
        || m.contains("storage full")
}

/// `e` and the errors it wraps, outermost first.
fn causes<'a>(
    e: &'a (dyn std::error::Error + 'static),
) -> impl Iterator<Item = &'a (dyn std::error::Error + 'static)> {
    std::iter::successors(Some(e), |x| x.source())
}

/// Whether `e` (or an error it wraps) is the database being out of reach
/// ([`crate::service::store::StoreError::is_unreachable`]).
fn database_unreachable(e: &(dyn std::error::Error + 'static)) -> bool {
    causes(e)
        .find_map(|x| x.downcast_ref::<crate::service::store::StoreError>())
        .is_some_and(|s| s.is_unreachable())
}

/// Whether `e` or one of its sources is a full file system (io) or a full database (SQLite
/// `SQLITE_FULL`).
pub fn is_storage_full(e: &(dyn std::error::Error + 'static)) -> bool {
    causes(e).any(|x| {
        x.downcast_ref::<std::io::Error>()
            .is_some_and(is_storage_full_io)
            || matches!(
                x.downcast_ref::<rusqlite::Error>(),
                Some(rusqlite::Error::SqliteFailure(f, _)) if f.code == rusqlite::ErrorCode::DiskFull
            )
    }) || is_storage_full_message(&e.to_string())
}

/// The longest `detail`: a detail that echoes a client's input (a megabyte-long id, say) is cut, so
/// that the answer stays small and keeps its problem fields.
pub const MAX_DETAIL_BYTES: usize = 2048;

fn bounded(mut detail: String) -> String {
    if detail.len() > MAX_DETAIL_BYTES {
        let mut cut = MAX_DETAIL_BYTES;
        while !detail.is_char_boundary(cut) {
            cut -= 1;
        }
        detail.truncate(cut);
        detail.push_str("... (cut)");
    }
    detail
}

/// The problem `kind` for an error status produced outside our handlers (router fallbacks, axum
/// extractor rejections, tower-http layers).
pub fn kind_for_status(status: StatusCode) -> &'static str {
    match status.as_u16() {
        400 => "bad-request",
        401 => "unauthorized",
        403 => "forbidden",
        404 => "not-found",
        405 => "method-not-allowed",
        406 => "not-acceptable",
        408 | 503 => "unavailable",
        409 => "conflict",
        413 => "payload-too-large",
        415 => "unsupported-media-type",
        422 => "validation",
        429 => "too-many-requests",
        507 => "insufficient-storage",
        _ => "error",
    }
}

#[cfg(test)]
mod storage_tests {
    use super::*;

    #[test]
    fn a_full_disk_is_507_and_other_io_errors_are_500() {
        let full = std::io::Error::from_raw_os_error(ENOSPC);
        let p = Problem::from_io("storing the upload", &full);
        assert_eq!(p.status.as_u16(), 507);
        assert_eq!(p.kind, "insufficient-storage");
        assert!(
            p.detail.contains("retry once space is freed"),
            "{}",
            p.detail
        );
        let quota = std::io::Error::from_raw_os_error(EDQUOT);
        assert_eq!(Problem::from_io("x", &quota).status.as_u16(), 507);
        let denied = std::io::Error::from_raw_os_error(13);
        assert_eq!(Problem::from_io("x", &denied).status.as_u16(), 500);
    }

    #[test]
    fn a_full_database_is_507_through_the_store_error() {
        let sq = rusqlite::Error::SqliteFailure(
            rusqlite::ffi::Error::new(rusqlite::ffi::SQLITE_FULL),
            Some("database or disk is full".into()),
        );
        let e = crate::service::store::StoreError::Sqlite(sq);
        assert_eq!(Problem::from_error(e).status.as_u16(), 507);
        let busy = rusqlite::Error::SqliteFailure(
            rusqlite::ffi::Error::new(rusqlite::ffi::SQLITE_BUSY),
            None,
        );
        let e = crate::service::store::StoreError::Sqlite(busy);
        assert_eq!(Problem::from_error(e).status.as_u16(), 500);
        assert_eq!(
            Problem::from_message(
                "storing the result",
                "No space left on device (os error 28)"
            )
            .status
            .as_u16(),
            507
        );
    }
}
