//! The SQLite store (the default): one database (WAL) in the data directory, with versioned
//! migrations; writers are serialised by one connection's lock, and SQLite's own locking keeps several
//! processes on one file apart.

use super::rows;
use super::schema::{self, Dialect};
use super::{
    now_rfc3339, DeleteModel, Enqueued, JobRow, JobStatus, Lease, MeshRow, MeshStatus, MetaStore,
    ModelRow, NewJob, ProgressUpdate, Recovery, StoreError,
};
use rusqlite::{params, Connection, OptionalExtension, Row};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The SQLite implementation of [`MetaStore`].
pub struct SqliteStore {
    conn: Mutex<Connection>,
    path: PathBuf,
}

/// The row mappings for rusqlite's `query_row` and `query_map`, which take a `rusqlite::Result`
/// (a corrupt JSON column comes back as a conversion failure).
fn sqlite_result<T>(r: Result<T, StoreError>) -> rusqlite::Result<T> {
    r.map_err(|e| match e {
        StoreError::Sqlite(e) => e,
        other => rusqlite::Error::FromSqlConversionFailure(
            0,
            rusqlite::types::Type::Text,
            Box::new(other),
        ),
    })
}
fn mesh_from_row(r: &Row) -> rusqlite::Result<MeshRow> {
    sqlite_result(rows::mesh(r))
}
fn job_from_row(r: &Row) -> rusqlite::Result<JobRow> {
    sqlite_result(rows::job(r))
}
fn model_from_row(r: &Row) -> rusqlite::Result<ModelRow> {
    sqlite_result(rows::model(r))
}

/// How long a statement waits on another connection's lock before it fails.
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);

/// Run `f` again while SQLite answers SQLITE_BUSY, for up to [`BUSY_TIMEOUT`]. SQLite answers BUSY
/// at once, without waiting on the busy timeout, where waiting could deadlock: two connections that
/// both read a new file and both want it exclusively to switch it to WAL.
fn retry_busy<T>(mut f: impl FnMut() -> rusqlite::Result<T>) -> rusqlite::Result<T> {
    let deadline = Instant::now() + BUSY_TIMEOUT;
    let mut pause = Duration::from_millis(1);
    loop {
        match f() {
            Err(rusqlite::Error::SqliteFailure(e, _))
                if e.code == rusqlite::ErrorCode::DatabaseBusy && Instant::now() < deadline =>
            {
                std::thread::sleep(pause);
                pause = (pause * 2).min(Duration::from_millis(50));
            }
            other => return other,
        }
    }
}

impl SqliteStore {
    /// Open (creating if needed) the database at `path`, switch to WAL and run pending migrations.
    pub fn open(path: &Path) -> Result<SqliteStore, StoreError> {
        let mut conn = Connection::open(path)?;
        conn.busy_timeout(BUSY_TIMEOUT)?;
        let mode: String =
            retry_busy(|| conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)))?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(StoreError::Corrupt(format!(
                "could not switch the database to WAL (mode {mode})"
            )));
        }
        conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")?;
        // the version is read and the pending migrations run in one write transaction, so that
        // several processes opening a new database at once migrate it once
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        let version: i64 = tx.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if version as usize > schema::VERSION {
            return Err(StoreError::Corrupt(format!(
                "database schema version {version} is newer than this build ({})",
                schema::VERSION
            )));
        }
        for i in version as usize..schema::VERSION {
            tx.execute_batch(&schema::migration(i, Dialect::Sqlite))?;
            tx.execute_batch(&format!("PRAGMA user_version = {}", i + 1))?;
        }
        tx.commit()?;
        Ok(SqliteStore {
            conn: Mutex::new(conn),
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave SQLite inconsistent (transactions roll back).
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl MetaStore for SqliteStore {
    fn schema_version(&self) -> Result<i64, StoreError> {
        Ok(self
            .conn()
            .query_row("PRAGMA user_version", [], |r| r.get(0))?)
    }

    /// Cheap liveness check of the database.
    fn ping(&self) -> Result<(), StoreError> {
        self.conn()
            .query_row("SELECT 1", [], |r| r.get::<_, i64>(0))?;
        Ok(())
    }

    // ---- meshes ----

    /// Insert a new mesh row unless one with the same id exists. Returns the row and whether it was new.
    fn insert_mesh_if_absent(&self, row: &MeshRow) -> Result<(MeshRow, bool), StoreError> {
        let conn = self.conn();
        let n = conn.execute(
            "INSERT OR IGNORE INTO meshes (id, content_hash, params, status, format, vertices, faces, bytes, warnings, report, error, created_at, updated_at, tenant)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?12, ?13)",
            params![
                row.id,
                row.content_hash,
                row.params.to_string(),
                row.status.as_str(),
                row.format,
                row.vertices,
                row.faces,
                row.bytes,
                row.warnings.to_string(),
                row.report.as_ref().map(|v| v.to_string()),
                row.error,
                row.created_at,
                row.tenant
            ],
        )?;
        let current = conn.query_row(
            "SELECT * FROM meshes WHERE id = ?1",
            [&row.id],
            mesh_from_row,
        )?;
        Ok((current, n == 1))
    }

    fn get_mesh(&self, id: &str) -> Result<Option<MeshRow>, StoreError> {
        Ok(self
            .conn()
            .query_row("SELECT * FROM meshes WHERE id = ?1", [id], mesh_from_row)
            .optional()?)
    }

    fn list_meshes(&self) -> Result<Vec<MeshRow>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare("SELECT * FROM meshes ORDER BY created_at, id")?;
        let rows = st
            .query_map([], mesh_from_row)?
            .collect::<Result<Vec<_>, _>>()?;
        Ok(rows)
    }

    fn meshes_with_status(&self, status: MeshStatus) -> Result<Vec<MeshRow>, StoreError> {
        let conn = self.conn();
        let mut st =
            conn.prepare("SELECT * FROM meshes WHERE status = ?1 ORDER BY created_at, id")?;
        let rows = st
            .query_map([status.as_str()], mesh_from_row)?
            .collect::<Result<Vec<_>, _>>()?;
        Ok(rows)
    }

    /// Finish preprocessing: `ready` with warnings and report, or `failed` with the reason.
    fn finish_mesh(
        &self,
        id: &str,
        result: Result<(Value, Value), String>,
    ) -> Result<bool, StoreError> {
        let now = now_rfc3339();
        let n = match result {
            Ok((warnings, report)) => self.conn().execute(
                "UPDATE meshes SET status = 'ready', warnings = ?2, report = ?3, error = NULL, updated_at = ?4 WHERE id = ?1 AND status = 'preprocessing'",
                params![id, warnings.to_string(), report.to_string(), now],
            )?,
            Err(reason) => self.conn().execute(
                "UPDATE meshes SET status = 'failed', error = ?2, updated_at = ?3 WHERE id = ?1 AND status = 'preprocessing'",
                params![id, reason, now],
            )?,
        };
        Ok(n == 1)
    }

    /// Put a `failed` mesh back to `preprocessing` (its upload is preprocessed again). `false` when the
    /// mesh is not `failed` (another upload of it got there first, or it was deleted).
    fn retry_mesh(&self, id: &str) -> Result<bool, StoreError> {
        Ok(self.conn().execute(
            "UPDATE meshes SET status = 'preprocessing', error = NULL, updated_at = ?2 WHERE id = ?1 AND status = 'failed'",
            params![id, now_rfc3339()],
        )? == 1)
    }

    fn delete_mesh(&self, id: &str) -> Result<bool, StoreError> {
        Ok(self
            .conn()
            .execute("DELETE FROM meshes WHERE id = ?1", [id])?
            == 1)
    }

    // ---- jobs ----

    /// Enqueue `job` unless `max_queued` jobs are already waiting ([`Enqueued::QueueFull`]). A job that
    /// will publish a model named `model_name` is refused ([`Enqueued::NameTaken`]) when a model of
    /// that name exists or a queued or running job already claims it (its spec's `name`). The checks
    /// and the insert run in one immediate transaction, so two submissions with one name cannot both
    /// be accepted.
    fn enqueue(&self, job: &NewJob, max_queued: usize) -> Result<Enqueued, StoreError> {
        let NewJob {
            id,
            kind,
            spec,
            iterations,
            tenant,
            model_name,
        } = *job;
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        if let Some(name) = model_name {
            let model: Option<i64> = tx
                .query_row("SELECT 1 FROM models WHERE id = ?1", [name], |r| r.get(0))
                .optional()?;
            if model.is_some() {
                return Ok(Enqueued::NameTaken(format!(
                    "a model named '{name}' already exists"
                )));
            }
            let job: Option<String> = tx
                .query_row(
                    "SELECT id FROM jobs WHERE status IN ('queued', 'running') AND json_extract(spec, '$.name') = ?1",
                    [name],
                    |r| r.get(0),
                )
                .optional()?;
            if let Some(job) = job {
                return Ok(Enqueued::NameTaken(format!(
                    "job '{job}' will already publish a model named '{name}'"
                )));
            }
        }
        let queued: i64 = tx.query_row(
            "SELECT COUNT(*) FROM jobs WHERE status = 'queued'",
            [],
            |r| r.get(0),
        )?;
        if queued as usize >= max_queued {
            return Ok(Enqueued::QueueFull);
        }
        tx.execute(
            "INSERT INTO jobs (id, kind, status, spec, iterations, created_at, tenant) VALUES (?1, ?2, 'queued', ?3, ?4, ?5, ?6)",
            params![id, kind, spec.to_string(), iterations, now_rfc3339(), tenant],
        )?;
        let row = tx.query_row("SELECT * FROM jobs WHERE id = ?1", [id], job_from_row)?;
        tx.commit()?;
        Ok(Enqueued::Queued(row))
    }

    /// Claim the oldest claimable job of one of `kinds`: one `UPDATE ... RETURNING`, so two workers
    /// (or two processes on the same database) never claim the same job.
    fn claim_job(
        &self,
        kinds: &[&str],
        owner: &str,
        lease_ms: i64,
    ) -> Result<Option<JobRow>, StoreError> {
        let db_now = schema::now_ms(Dialect::Sqlite);
        let claimable = schema::claimable(Dialect::Sqlite);
        let list = kinds
            .iter()
            .map(|k| format!("'{}'", k.replace('\'', "")))
            .collect::<Vec<_>>()
            .join(",");
        let sql = format!(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, started_at = COALESCE(started_at, ?1),
                 fence = fence + 1, lease_owner = ?2, lease_expires = {db_now} + ?3
             WHERE seq = (SELECT seq FROM jobs WHERE {claimable} AND kind IN ({list}) ORDER BY seq LIMIT 1)
               AND {claimable}
             RETURNING *"
        );
        Ok(self
            .conn()
            .query_row(&sql, params![now_rfc3339(), owner, lease_ms], job_from_row)
            .optional()?)
    }

    fn renew_lease(&self, id: &str, fence: i64, lease_ms: i64) -> Result<Lease, StoreError> {
        let db_now = schema::now_ms(Dialect::Sqlite);
        let cancel: Option<i64> = self
            .conn()
            .query_row(
                &format!(
                    "UPDATE jobs SET lease_expires = {db_now} + ?3
                     WHERE id = ?1 AND fence = ?2 AND status = 'running' RETURNING cancel_requested"
                ),
                params![id, fence, lease_ms],
                |r| r.get(0),
            )
            .optional()?;
        Ok(match cancel {
            Some(c) => Lease::Held {
                cancel_requested: c != 0,
            },
            None => Lease::Lost,
        })
    }

    fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        Ok(self
            .conn()
            .query_row("SELECT * FROM jobs WHERE id = ?1", [id], job_from_row)
            .optional()?)
    }

    fn list_jobs(&self, kind: &str) -> Result<Vec<JobRow>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare("SELECT * FROM jobs WHERE kind = ?1 ORDER BY seq")?;
        let rows = st
            .query_map([kind], job_from_row)?
            .collect::<Result<Vec<_>, _>>()?;
        Ok(rows)
    }

    fn count_jobs(&self, status: JobStatus) -> Result<i64, StoreError> {
        Ok(self.conn().query_row(
            "SELECT COUNT(*) FROM jobs WHERE status = ?1",
            [status.as_str()],
            |r| r.get(0),
        )?)
    }

    /// Record a running job's progress: `loss_summary` always, the whole `loss_history` only when given
    /// (it grows with the run; the queue writes it at checkpoints, every few seconds and at the end).
    fn update_progress(&self, id: &str, fence: i64, p: &ProgressUpdate) -> Result<(), StoreError> {
        self.conn().execute(
            "UPDATE jobs SET iteration = ?2, t = ?3, loss_history = COALESCE(?4, loss_history), loss_summary = ?5,
                 iterations_per_second = ?6, eta_seconds = ?7, checkpoint = COALESCE(?8, checkpoint)
             WHERE id = ?1 AND status = 'running' AND fence = ?9",
            params![id, p.iteration, p.t, p.loss_history.map(|h| h.to_string()), p.loss_summary.to_string(),
                    p.iterations_per_second, p.eta_seconds, p.checkpoint, fence],
        )?;
        Ok(())
    }

    /// Move a running job to a terminal state.
    fn finish_job(
        &self,
        id: &str,
        fence: i64,
        status: JobStatus,
        model: Option<&str>,
        result: Option<&Value>,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let n = self.conn().execute(
            "UPDATE jobs SET status = ?2, model = COALESCE(?3, model), result = COALESCE(?4, result), error = ?5,
                 eta_seconds = CASE WHEN ?2 = 'succeeded' THEN 0 ELSE eta_seconds END, finished_at = ?6,
                 lease_owner = NULL, lease_expires = NULL
             WHERE id = ?1 AND status = 'running' AND fence = ?7",
            params![id, status.as_str(), model, result.map(|v| v.to_string()), error, now_rfc3339(), fence],
        )?;
        Ok(n == 1)
    }

    /// A running job interrupted by shutdown goes back to the queue (it resumes from its checkpoint).
    fn requeue_job(&self, id: &str, fence: i64) -> Result<bool, StoreError> {
        Ok(self.conn().execute(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires = NULL
             WHERE id = ?1 AND status = 'running' AND fence = ?2",
            params![id, fence],
        )? == 1)
    }

    /// Cancel: a queued job is cancelled at once; a running one gets `cancel_requested` (its worker stops
    /// it). Returns the row after the change, or `None` for an unknown id.
    fn request_cancel(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let conn = self.conn();
        conn.execute(
            "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = ?2 WHERE id = ?1 AND status = 'queued'",
            params![id, now_rfc3339()],
        )?;
        conn.execute(
            "UPDATE jobs SET cancel_requested = 1 WHERE id = ?1 AND status = 'running'",
            [id],
        )?;
        Ok(conn
            .query_row("SELECT * FROM jobs WHERE id = ?1", [id], job_from_row)
            .optional()?)
    }

    /// Delete a job's record if it has ended (a running one keeps its record until it stops).
    fn delete_finished_job(&self, id: &str) -> Result<bool, StoreError> {
        Ok(self.conn().execute(
            "DELETE FROM jobs WHERE id = ?1 AND status NOT IN ('queued', 'running')",
            [id],
        )? == 1)
    }

    /// Start-up recovery after a crash or a kill: running jobs whose cancel was requested become
    /// cancelled; the other running jobs go back to the queue and resume from their last checkpoint.
    /// Queued jobs stay queued, terminal jobs stay as they are.
    fn recover_jobs(&self) -> Result<Recovery, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        let cancelled = tx.execute(
            "UPDATE jobs SET status = 'cancelled', finished_at = ?1 WHERE status = 'running' AND cancel_requested = 1",
            [now_rfc3339()],
        )?;
        let requeued = tx.execute(
            "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires = NULL WHERE status = 'running'",
            [],
        )?;
        tx.commit()?;
        Ok(Recovery {
            requeued,
            cancelled,
        })
    }

    // ---- correspondences ----

    /// Record a stored correspondence result and its owner.
    fn insert_correspondence(&self, id: &str, tenant: &str) -> Result<(), StoreError> {
        self.conn().execute(
            "INSERT OR REPLACE INTO correspondences (id, tenant, created_at) VALUES (?1, ?2, ?3)",
            params![id, tenant, now_rfc3339()],
        )?;
        Ok(())
    }

    /// The owner of a stored correspondence (`None`: no record; results stored before owners were
    /// recorded belong to the unnamed tenant).
    fn correspondence_owner(&self, id: &str) -> Result<Option<String>, StoreError> {
        Ok(self
            .conn()
            .query_row(
                "SELECT tenant FROM correspondences WHERE id = ?1",
                [id],
                |r| r.get(0),
            )
            .optional()?)
    }

    fn delete_correspondence(&self, id: &str) -> Result<bool, StoreError> {
        Ok(self
            .conn()
            .execute("DELETE FROM correspondences WHERE id = ?1", [id])?
            == 1)
    }

    // ---- retention ----

    /// Meshes (not `preprocessing`) and correspondences created before `cutoff` (RFC 3339, as
    /// [`now_rfc3339`] writes it): what the retention sweeper removes.
    fn expired(&self, cutoff: &str) -> Result<(Vec<String>, Vec<String>), StoreError> {
        let conn = self.conn();
        let ids = |sql: &str| -> Result<Vec<String>, StoreError> {
            let mut st = conn.prepare(sql)?;
            let rows = st
                .query_map([cutoff], |r| r.get(0))?
                .collect::<Result<Vec<String>, _>>()?;
            Ok(rows)
        };
        let meshes = ids(
            "SELECT id FROM meshes WHERE created_at < ?1 AND status <> 'preprocessing' ORDER BY created_at",
        )?;
        let correspondences =
            ids("SELECT id FROM correspondences WHERE created_at < ?1 ORDER BY created_at")?;
        Ok((meshes, correspondences))
    }

    // ---- models ----

    fn insert_model(&self, row: &ModelRow) -> Result<bool, StoreError> {
        let n = self.conn().execute(
            "INSERT OR IGNORE INTO models (id, card, dir, source, job, is_default, created_at, tenant) VALUES (?1, ?2, ?3, ?4, ?5, 0, ?6, ?7)",
            params![row.id, row.card.to_string(), row.dir, row.source, row.job, row.created_at, row.tenant],
        )?;
        Ok(n == 1)
    }

    fn get_model(&self, id: &str) -> Result<Option<ModelRow>, StoreError> {
        Ok(self
            .conn()
            .query_row("SELECT * FROM models WHERE id = ?1", [id], model_from_row)
            .optional()?)
    }

    fn default_model(&self) -> Result<Option<ModelRow>, StoreError> {
        Ok(self
            .conn()
            .query_row(
                "SELECT * FROM models WHERE is_default = 1",
                [],
                model_from_row,
            )
            .optional()?)
    }

    fn list_models(&self) -> Result<Vec<ModelRow>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare("SELECT * FROM models ORDER BY created_at, id")?;
        let rows = st
            .query_map([], model_from_row)?
            .collect::<Result<Vec<_>, _>>()?;
        Ok(rows)
    }

    /// Make `id` the default model (one transaction). `false` when the id is unknown.
    fn set_default_model(&self, id: &str) -> Result<bool, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        let exists: Option<i64> = tx
            .query_row("SELECT 1 FROM models WHERE id = ?1", [id], |r| r.get(0))
            .optional()?;
        if exists.is_none() {
            return Ok(false);
        }
        tx.execute(
            "UPDATE models SET is_default = 0 WHERE is_default = 1 AND id <> ?1",
            [id],
        )?;
        tx.execute("UPDATE models SET is_default = 1 WHERE id = ?1", [id])?;
        tx.commit()?;
        Ok(true)
    }

    /// Delete a model that is not the default. `Err` never; `Ok(DeleteModel::...)` says what happened.
    fn delete_model(&self, id: &str) -> Result<DeleteModel, StoreError> {
        let conn = self.conn();
        let row = conn
            .query_row("SELECT * FROM models WHERE id = ?1", [id], model_from_row)
            .optional()?;
        match row {
            None => Ok(DeleteModel::NotFound),
            Some(r) if r.is_default => Ok(DeleteModel::IsDefault),
            Some(r) => {
                conn.execute("DELETE FROM models WHERE id = ?1 AND is_default = 0", [id])?;
                Ok(DeleteModel::Deleted(r))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_db() -> (PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("heatcorr-store-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir).unwrap();
        let db = dir.join("heatcorr.sqlite3");
        (dir, db)
    }

    #[test]
    fn migrations_run_once_and_wal_is_on() {
        let (dir, db) = temp_db();
        let s = SqliteStore::open(&db).unwrap();
        assert_eq!(s.schema_version().unwrap(), schema::VERSION as i64);
        drop(s);
        let s = SqliteStore::open(&db).unwrap();
        assert_eq!(s.schema_version().unwrap(), schema::VERSION as i64);
        let mode: String = s
            .conn()
            .query_row("PRAGMA journal_mode", [], |r| r.get(0))
            .unwrap();
        assert_eq!(mode, "wal");
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporaries() {
        let (dir, _) = temp_db();
        let p = dir.join("sub").join("f.bin");
        crate::fsutil::write_atomic(&p, b"one").unwrap();
        crate::fsutil::write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(dir.join("sub"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1);
        let t = now_rfc3339();
        assert_eq!(t.len(), 24);
        assert!(t.starts_with("20") && t.ends_with('Z'));
        std::fs::remove_dir_all(dir).ok();
    }
}
