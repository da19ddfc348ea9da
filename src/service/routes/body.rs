//! Request bodies that come as JSON or as multipart form data, read by one extractor; what cannot be
//! read is answered as problem+json.

use super::meshes::{is_multipart, read_parts, UploadedFile};
use crate::service::problem::{kind_for_status, Problem};
use crate::service::state::AppState;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::Json;
use serde::de::DeserializeOwned;
use std::collections::HashMap;

/// A body that is either a JSON document `T` (`application/json`) or multipart form data (files and
/// text fields, by part name). Any other content type is refused as JSON would refuse it (415).
pub enum JsonOrMultipart<T> {
    Json(T),
    Multipart(Parts),
}

/// The parts of a multipart body by name (the last part of a name wins).
pub struct Parts(HashMap<String, UploadedFile>);

impl Parts {
    /// Text field `name`, trimmed; `None` if absent or not UTF-8.
    pub fn text(&self, name: &str) -> Option<String> {
        let f = self.0.get(name)?;
        std::str::from_utf8(&f.bytes)
            .ok()
            .map(|s| s.trim().to_string())
    }

    /// Take the file part `name` out.
    pub fn take(&mut self, name: &str) -> Option<UploadedFile> {
        self.0.remove(name)
    }
}

impl<T: DeserializeOwned> FromRequest<AppState> for JsonOrMultipart<T> {
    type Rejection = Problem;

    async fn from_request(req: Request, app: &AppState) -> Result<Self, Problem> {
        if is_multipart(&req) {
            let parts = read_parts(req, app).await.map_err(|r| {
                if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    Problem::new(
                        StatusCode::PAYLOAD_TOO_LARGE,
                        "payload-too-large",
                        "the request body is larger than the configured limit",
                    )
                } else {
                    Problem::bad_request(format!("unreadable multipart body ({})", r.status()))
                }
            })?;
            return Ok(JsonOrMultipart::Multipart(Parts(
                parts.into_iter().collect(),
            )));
        }
        let Json(body) = Json::<T>::from_request(req, app).await.map_err(|r| {
            let status = r.status();
            Problem::new(status, kind_for_status(status), r.body_text())
        })?;
        Ok(JsonOrMultipart::Json(body))
    }
}
