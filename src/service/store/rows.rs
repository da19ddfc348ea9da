//! The store's rows read from a database row by column name, once for both databases: each
//! implementation only says how to read a text, integer or real column ([`Columns`]).

use super::{JobRow, JobStatus, MeshRow, MeshStatus, ModelRow, StoreError};
use serde_json::Value;

/// A database row's columns by name (JSON columns are text).
pub(super) trait Columns {
    fn text(&self, name: &str) -> Result<String, StoreError>;
    fn opt_text(&self, name: &str) -> Result<Option<String>, StoreError>;
    fn int(&self, name: &str) -> Result<i64, StoreError>;
    fn opt_real(&self, name: &str) -> Result<Option<f64>, StoreError>;

    fn json(&self, name: &str) -> Result<Value, StoreError> {
        serde_json::from_str(&self.text(name)?)
            .map_err(|e| StoreError::Corrupt(format!("{name}: {e}")))
    }
    fn status<S>(&self, name: &str, parse: fn(&str) -> Option<S>) -> Result<S, StoreError> {
        let text = self.text(name)?;
        parse(&text).ok_or_else(|| StoreError::Corrupt(format!("{name}: unknown status {text:?}")))
    }
    fn opt_json(&self, name: &str) -> Result<Option<Value>, StoreError> {
        self.opt_text(name)?
            .map(|s| serde_json::from_str(&s))
            .transpose()
            .map_err(|e| StoreError::Corrupt(format!("{name}: {e}")))
    }
}

impl Columns for rusqlite::Row<'_> {
    fn text(&self, name: &str) -> Result<String, StoreError> {
        Ok(self.get(name)?)
    }
    fn opt_text(&self, name: &str) -> Result<Option<String>, StoreError> {
        Ok(self.get(name)?)
    }
    fn int(&self, name: &str) -> Result<i64, StoreError> {
        Ok(self.get(name)?)
    }
    fn opt_real(&self, name: &str) -> Result<Option<f64>, StoreError> {
        Ok(self.get(name)?)
    }
}

impl Columns for postgres::Row {
    fn text(&self, name: &str) -> Result<String, StoreError> {
        Ok(self.try_get(name)?)
    }
    fn opt_text(&self, name: &str) -> Result<Option<String>, StoreError> {
        Ok(self.try_get(name)?)
    }
    fn int(&self, name: &str) -> Result<i64, StoreError> {
        Ok(self.try_get(name)?)
    }
    fn opt_real(&self, name: &str) -> Result<Option<f64>, StoreError> {
        Ok(self.try_get(name)?)
    }
}

pub(super) fn mesh(r: &impl Columns) -> Result<MeshRow, StoreError> {
    Ok(MeshRow {
        id: r.text("id")?,
        content_hash: r.text("content_hash")?,
        params: r.json("params")?,
        status: r.status("status", MeshStatus::parse)?,
        format: r.opt_text("format")?,
        vertices: r.int("vertices")?,
        faces: r.int("faces")?,
        bytes: r.int("bytes")?,
        warnings: r.json("warnings")?,
        report: r.opt_json("report")?,
        error: r.opt_text("error")?,
        created_at: r.text("created_at")?,
        updated_at: r.text("updated_at")?,
        tenant: r.text("tenant")?,
    })
}

pub(super) fn job(r: &impl Columns) -> Result<JobRow, StoreError> {
    Ok(JobRow {
        seq: r.int("seq")?,
        id: r.text("id")?,
        kind: r.text("kind")?,
        status: r.status("status", JobStatus::parse)?,
        spec: r.json("spec")?,
        iteration: r.int("iteration")?,
        iterations: r.int("iterations")?,
        t: r.opt_real("t")?,
        loss_history: r.json("loss_history")?,
        loss_summary: r.json("loss_summary")?,
        iterations_per_second: r.opt_real("iterations_per_second")?,
        eta_seconds: r.opt_real("eta_seconds")?,
        model: r.opt_text("model")?,
        result: r.opt_json("result")?,
        error: r.opt_text("error")?,
        checkpoint: r.opt_text("checkpoint")?,
        cancel_requested: r.int("cancel_requested")? != 0,
        attempts: r.int("attempts")?,
        created_at: r.text("created_at")?,
        started_at: r.opt_text("started_at")?,
        finished_at: r.opt_text("finished_at")?,
        tenant: r.text("tenant")?,
        fence: r.int("fence")?,
        lease_owner: r.opt_text("lease_owner")?,
    })
}

pub(super) fn model(r: &impl Columns) -> Result<ModelRow, StoreError> {
    Ok(ModelRow {
        id: r.text("id")?,
        card: r.json("card")?,
        dir: r.text("dir")?,
        source: r.text("source")?,
        job: r.opt_text("job")?,
        is_default: r.int("is_default")? != 0,
        created_at: r.text("created_at")?,
        tenant: r.text("tenant")?,
    })
}
