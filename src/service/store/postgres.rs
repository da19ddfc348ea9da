//! The PostgreSQL store (`HEATCORR_DATABASE_URL=postgres://...`): the same schema as SQLite's, in the
//! same numbered migrations, run once however many processes start together (under an advisory
//! lock). Jobs are claimed with `FOR UPDATE SKIP LOCKED`; the enqueue checks (the global queue limit,
//! a model name in use) and the default-model switch run under transaction-scoped advisory locks, so
//! that they hold across every process on the database.
//!
//! One connection, used by one call at a time (as SQLite's), made again after it breaks. The
//! `postgres` client drives its own runtime, which may not run inside the service's: a call made
//! from within a tokio runtime runs on a short-lived scoped thread.

use super::pg_tls::{self, Tls};
use super::rows::{job as job_from_row, mesh as mesh_from_row, model as model_from_row};
use super::schema::{self, Dialect};
use super::{
    now_rfc3339, DeleteModel, Enqueued, JobRow, JobStatus, Lease, MeshRow, MeshStatus, MetaStore,
    ModelRow, NewJob, ProgressUpdate, Recovery, StoreError,
};
use postgres::{Client, NoTls, Row, Transaction};
use serde_json::Value;
use std::sync::Mutex;
use std::time::Duration;

/// Advisory lock keys (one 64-bit space per database): the migrations, the queue's enqueue checks,
/// the default model.
const LOCK_MIGRATE: i64 = 0x6865_6174_0001;
const LOCK_ENQUEUE: i64 = 0x6865_6174_0002;
const LOCK_DEFAULT_MODEL: i64 = 0x6865_6174_0003;

/// The PostgreSQL implementation of [`MetaStore`].
pub struct PgStore {
    config: postgres::Config,
    tls: Tls,
    client: Mutex<Option<Client>>,
}

/// The synchronous client closes its connection on a runtime of its own, which cannot start on a
/// thread that drives a tokio runtime, where the last handle on the store may well be dropped (a
/// server's shutdown): a connection left open is closed on a thread of its own.
impl Drop for PgStore {
    fn drop(&mut self) {
        let client = self.client.get_mut().ok().and_then(Option::take);
        if let Some(client) = client {
            if tokio::runtime::Handle::try_current().is_ok() {
                let _ = std::thread::Builder::new()
                    .name("pg-close".into())
                    .spawn(move || drop(client));
            }
        }
    }
}

fn connect(config: &postgres::Config, tls: &Tls) -> Result<Client, StoreError> {
    let connected = match tls {
        Tls::Plain => config.connect(NoTls),
        Tls::Verified(make) => config.connect(make.clone()),
    };
    connected.map_err(|e| {
        // a certificate that does not verify, or a server without TLS, does not pass by waiting
        if e.to_string().starts_with("error performing TLS handshake") {
            StoreError::Tls(super::with_causes(&e))
        } else {
            StoreError::Connect(e)
        }
    })
}

/// The rows of `query`, each mapped by `f`.
fn rows<T>(
    c: &mut impl postgres::GenericClient,
    query: &str,
    params: &[&(dyn postgres::types::ToSql + Sync)],
    f: fn(&Row) -> Result<T, StoreError>,
) -> Result<Vec<T>, StoreError> {
    c.query(query, params)?.iter().map(f).collect()
}

/// The row of `query`, if any, mapped by `f`.
fn row<T>(
    c: &mut impl postgres::GenericClient,
    query: &str,
    params: &[&(dyn postgres::types::ToSql + Sync)],
    f: fn(&Row) -> Result<T, StoreError>,
) -> Result<Option<T>, StoreError> {
    c.query_opt(query, params)?.as_ref().map(f).transpose()
}

impl PgStore {
    /// Connects to `url` (`postgres://user:password@host:port/database`; a connect timeout of 10 s
    /// unless the URL sets one; TLS by its `sslmode`, [`pg_tls`]) and runs the pending migrations
    /// under an advisory lock.
    pub fn open(url: &str) -> Result<PgStore, StoreError> {
        let request =
            pg_tls::split(url).map_err(|e| StoreError::Tls(format!("database URL: {e}")))?;
        let mut config: postgres::Config = request
            .url
            .parse()
            .map_err(|e| StoreError::Unavailable(format!("database URL: {e}")))?;
        let tls = if request.tls {
            config.ssl_mode(postgres::config::SslMode::Require);
            pg_tls::verified(request.root_cert.as_deref()).map_err(StoreError::Tls)?
        } else {
            Tls::Plain
        };
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(Duration::from_secs(10));
        }
        config.application_name("heatcorr");
        let store = PgStore {
            config,
            tls,
            client: Mutex::new(None),
        };
        store.with(|c| {
            c.batch_execute(&format!("SELECT pg_advisory_lock({LOCK_MIGRATE})"))?;
            let migrated = migrate(c);
            c.batch_execute(&format!("SELECT pg_advisory_unlock({LOCK_MIGRATE})"))?;
            migrated
        })?;
        Ok(store)
    }

    /// Runs `f` with the connection (made first if there is none or it broke). Inside a tokio
    /// runtime (the service's handlers) it runs on a scoped thread, since the client's own
    /// `block_on` may not run there; elsewhere (job workers' threads, the CLI, tests) directly.
    fn with<T: Send>(
        &self,
        f: impl FnOnce(&mut Client) -> Result<T, StoreError> + Send,
    ) -> Result<T, StoreError> {
        let mut guard = self.client.lock().unwrap_or_else(|p| p.into_inner());
        let slot: &mut Option<Client> = &mut guard;
        let (config, tls) = (&self.config, &self.tls);
        let call = move || {
            if slot.as_ref().is_none_or(|c| c.is_closed()) {
                *slot = None;
                *slot = Some(connect(config, tls)?);
            }
            let client = slot.as_mut().expect("connected above");
            let out = f(client);
            if client.is_closed() {
                *slot = None;
            }
            out
        };
        if tokio::runtime::Handle::try_current().is_err() {
            return call();
        }
        std::thread::scope(|s| {
            s.spawn(call)
                .join()
                .unwrap_or_else(|_| Err(StoreError::Unavailable("a database call panicked".into())))
        })
    }

    /// Runs `f` in one transaction (committed when `f` returns `Ok`, rolled back otherwise).
    fn transaction<T: Send>(
        &self,
        f: impl FnOnce(&mut Transaction) -> Result<T, StoreError> + Send,
    ) -> Result<T, StoreError> {
        self.with(|c| {
            let mut tx = c.transaction()?;
            let out = f(&mut tx)?;
            tx.commit()?;
            Ok(out)
        })
    }
}

/// Applies the migrations not yet run (the caller holds the migration lock); `heatcorr_schema.version`
/// holds how many have run.
fn migrate(c: &mut Client) -> Result<(), StoreError> {
    c.batch_execute(
        "CREATE TABLE IF NOT EXISTS heatcorr_schema (version BIGINT NOT NULL);
         INSERT INTO heatcorr_schema (version) SELECT 0 WHERE NOT EXISTS (SELECT 1 FROM heatcorr_schema);",
    )?;
    let version: i64 = c
        .query_one("SELECT version FROM heatcorr_schema", &[])?
        .try_get(0)?;
    if version as usize > schema::VERSION {
        return Err(StoreError::Corrupt(format!(
            "database schema version {version} is newer than this build ({})",
            schema::VERSION
        )));
    }
    for i in version as usize..schema::VERSION {
        let mut tx = c.transaction()?;
        tx.batch_execute(&schema::migration(i, Dialect::Postgres))?;
        tx.execute(
            "UPDATE heatcorr_schema SET version = $1",
            &[&(i as i64 + 1)],
        )?;
        tx.commit()?;
    }
    Ok(())
}

impl MetaStore for PgStore {
    fn schema_version(&self) -> Result<i64, StoreError> {
        self.with(|c| {
            Ok(c.query_one("SELECT version FROM heatcorr_schema", &[])?
                .try_get(0)?)
        })
    }

    fn ping(&self) -> Result<(), StoreError> {
        self.with(|c| {
            c.batch_execute("SELECT 1")?;
            Ok(())
        })
    }

    fn insert_mesh_if_absent(&self, m: &MeshRow) -> Result<(MeshRow, bool), StoreError> {
        let (params, warnings) = (m.params.to_string(), m.warnings.to_string());
        let report = m.report.as_ref().map(|v| v.to_string());
        self.with(|c| {
            let n = c.execute(
                "INSERT INTO meshes (id, content_hash, params, status, format, vertices, faces, bytes, warnings, report, error, created_at, updated_at, tenant)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $12, $13) ON CONFLICT (id) DO NOTHING",
                &[&m.id, &m.content_hash, &params, &m.status.as_str(), &m.format, &m.vertices, &m.faces,
                  &m.bytes, &warnings, &report, &m.error, &m.created_at, &m.tenant],
            )?;
            let current = row(c, "SELECT * FROM meshes WHERE id = $1", &[&m.id], mesh_from_row)?
                .ok_or_else(|| StoreError::Corrupt(format!("mesh {} vanished", m.id)))?;
            Ok((current, n == 1))
        })
    }

    fn get_mesh(&self, id: &str) -> Result<Option<MeshRow>, StoreError> {
        self.with(|c| {
            row(
                c,
                "SELECT * FROM meshes WHERE id = $1",
                &[&id],
                mesh_from_row,
            )
        })
    }

    fn list_meshes(&self) -> Result<Vec<MeshRow>, StoreError> {
        self.with(|c| {
            rows(
                c,
                "SELECT * FROM meshes ORDER BY created_at, id",
                &[],
                mesh_from_row,
            )
        })
    }

    fn meshes_with_status(&self, status: MeshStatus) -> Result<Vec<MeshRow>, StoreError> {
        self.with(|c| {
            rows(
                c,
                "SELECT * FROM meshes WHERE status = $1 ORDER BY created_at, id",
                &[&status.as_str()],
                mesh_from_row,
            )
        })
    }

    fn finish_mesh(
        &self,
        id: &str,
        result: Result<(Value, Value), String>,
    ) -> Result<bool, StoreError> {
        let now = now_rfc3339();
        self.with(|c| {
            let n = match &result {
                Ok((warnings, report)) => c.execute(
                    "UPDATE meshes SET status = 'ready', warnings = $2, report = $3, error = NULL, updated_at = $4 WHERE id = $1 AND status = 'preprocessing'",
                    &[&id, &warnings.to_string(), &report.to_string(), &now],
                )?,
                Err(reason) => c.execute(
                    "UPDATE meshes SET status = 'failed', error = $2, updated_at = $3 WHERE id = $1 AND status = 'preprocessing'",
                    &[&id, reason, &now],
                )?,
            };
            Ok(n == 1)
        })
    }

    fn retry_mesh(&self, id: &str) -> Result<bool, StoreError> {
        let now = now_rfc3339();
        self.with(|c| {
            Ok(c.execute(
                "UPDATE meshes SET status = 'preprocessing', error = NULL, updated_at = $2 WHERE id = $1 AND status = 'failed'",
                &[&id, &now],
            )? == 1)
        })
    }

    fn delete_mesh(&self, id: &str) -> Result<bool, StoreError> {
        self.with(|c| Ok(c.execute("DELETE FROM meshes WHERE id = $1", &[&id])? == 1))
    }

    fn enqueue(&self, job: &NewJob, max_queued: usize) -> Result<Enqueued, StoreError> {
        let NewJob {
            id,
            kind,
            spec,
            iterations,
            tenant,
            model_name,
        } = *job;
        let spec = spec.to_string();
        let now = now_rfc3339();
        self.transaction(|tx| {
            // every enqueue on the database, one at a time: the limit and the names are global
            tx.batch_execute(&format!("SELECT pg_advisory_xact_lock({LOCK_ENQUEUE})"))?;
            if let Some(name) = model_name {
                if tx
                    .query_opt("SELECT 1 FROM models WHERE id = $1", &[&name])?
                    .is_some()
                {
                    return Ok(Enqueued::NameTaken(format!(
                        "a model named '{name}' already exists"
                    )));
                }
                let holder = tx.query_opt(
                    "SELECT id FROM jobs WHERE status IN ('queued', 'running') AND (spec::jsonb ->> 'name') = $1",
                    &[&name],
                )?;
                if let Some(r) = holder {
                    let job: String = r.try_get(0)?;
                    return Ok(Enqueued::NameTaken(format!(
                        "job '{job}' will already publish a model named '{name}'"
                    )));
                }
            }
            let queued: i64 = tx
                .query_one("SELECT COUNT(*) FROM jobs WHERE status = 'queued'", &[])?
                .try_get(0)?;
            if queued as usize >= max_queued {
                return Ok(Enqueued::QueueFull);
            }
            let r = tx.query_one(
                "INSERT INTO jobs (id, kind, status, spec, iterations, created_at, tenant) VALUES ($1, $2, 'queued', $3, $4, $5, $6) RETURNING *",
                &[&id, &kind, &spec, &iterations, &now, &tenant],
            )?;
            Ok(Enqueued::Queued(job_from_row(&r)?))
        })
    }

    fn claim_job(
        &self,
        kinds: &[&str],
        owner: &str,
        lease_ms: i64,
    ) -> Result<Option<JobRow>, StoreError> {
        let db_now = schema::now_ms(Dialect::Postgres);
        let claimable = schema::claimable(Dialect::Postgres);
        let now = now_rfc3339();
        let sql = format!(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, started_at = COALESCE(started_at, $1),
                 fence = fence + 1, lease_owner = $3, lease_expires = {db_now} + $4
             WHERE seq = (SELECT seq FROM jobs WHERE {claimable} AND kind = ANY($2)
                          ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED)
             RETURNING *"
        );
        self.with(|c| row(c, &sql, &[&now, &kinds, &owner, &lease_ms], job_from_row))
    }

    fn renew_lease(&self, id: &str, fence: i64, lease_ms: i64) -> Result<Lease, StoreError> {
        let db_now = schema::now_ms(Dialect::Postgres);
        let sql = format!(
            "UPDATE jobs SET lease_expires = {db_now} + $3
             WHERE id = $1 AND fence = $2 AND status = 'running' RETURNING cancel_requested"
        );
        self.with(|c| {
            Ok(match c.query_opt(&sql, &[&id, &fence, &lease_ms])? {
                Some(r) => Lease::Held {
                    cancel_requested: r.try_get::<_, i64>(0)? != 0,
                },
                None => Lease::Lost,
            })
        })
    }

    fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        self.with(|c| row(c, "SELECT * FROM jobs WHERE id = $1", &[&id], job_from_row))
    }

    fn list_jobs(&self, kind: &str) -> Result<Vec<JobRow>, StoreError> {
        self.with(|c| {
            rows(
                c,
                "SELECT * FROM jobs WHERE kind = $1 ORDER BY seq",
                &[&kind],
                job_from_row,
            )
        })
    }

    fn count_jobs(&self, status: JobStatus) -> Result<i64, StoreError> {
        self.with(|c| {
            Ok(c.query_one(
                "SELECT COUNT(*) FROM jobs WHERE status = $1",
                &[&status.as_str()],
            )?
            .try_get(0)?)
        })
    }

    fn update_progress(&self, id: &str, fence: i64, p: &ProgressUpdate) -> Result<(), StoreError> {
        let history = p.loss_history.map(|h| h.to_string());
        let summary = p.loss_summary.to_string();
        self.with(|c| {
            c.execute(
                "UPDATE jobs SET iteration = $2, t = $3, loss_history = COALESCE($4, loss_history), loss_summary = $5,
                     iterations_per_second = $6, eta_seconds = $7, checkpoint = COALESCE($8, checkpoint)
                 WHERE id = $1 AND status = 'running' AND fence = $9",
                &[&id, &p.iteration, &p.t, &history, &summary, &p.iterations_per_second, &p.eta_seconds, &p.checkpoint, &fence],
            )?;
            Ok(())
        })
    }

    fn finish_job(
        &self,
        id: &str,
        fence: i64,
        status: JobStatus,
        model: Option<&str>,
        result: Option<&Value>,
        error: Option<&str>,
    ) -> Result<bool, StoreError> {
        let result = result.map(|v| v.to_string());
        let now = now_rfc3339();
        self.with(|c| {
            let n = c.execute(
                "UPDATE jobs SET status = $2, model = COALESCE($3, model), result = COALESCE($4, result), error = $5,
                     eta_seconds = CASE WHEN $2 = 'succeeded' THEN 0 ELSE eta_seconds END, finished_at = $6,
                     lease_owner = NULL, lease_expires = NULL
                 WHERE id = $1 AND status = 'running' AND fence = $7",
                &[&id, &status.as_str(), &model, &result, &error, &now, &fence],
            )?;
            Ok(n == 1)
        })
    }

    fn requeue_job(&self, id: &str, fence: i64) -> Result<bool, StoreError> {
        self.with(|c| {
            Ok(c.execute(
                "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires = NULL
                 WHERE id = $1 AND status = 'running' AND fence = $2",
                &[&id, &fence],
            )? == 1)
        })
    }

    fn request_cancel(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let now = now_rfc3339();
        self.transaction(|tx| {
            tx.execute(
                "UPDATE jobs SET status = 'cancelled', cancel_requested = 1, finished_at = $2 WHERE id = $1 AND status = 'queued'",
                &[&id, &now],
            )?;
            tx.execute(
                "UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND status = 'running'",
                &[&id],
            )?;
            row(tx, "SELECT * FROM jobs WHERE id = $1", &[&id], job_from_row)
        })
    }

    fn delete_finished_job(&self, id: &str) -> Result<bool, StoreError> {
        self.with(|c| {
            Ok(c.execute(
                "DELETE FROM jobs WHERE id = $1 AND status NOT IN ('queued', 'running')",
                &[&id],
            )? == 1)
        })
    }

    fn recover_jobs(&self) -> Result<Recovery, StoreError> {
        let orphaned = schema::orphaned(Dialect::Postgres);
        let now = now_rfc3339();
        self.transaction(|tx| {
            // only jobs no live server holds: other servers share this database
            let cancelled = tx.execute(
                &format!(
                    "UPDATE jobs SET status = 'cancelled', finished_at = $1, lease_owner = NULL
                          WHERE {orphaned} AND cancel_requested = 1"
                ),
                &[&now],
            )?;
            let requeued = tx.execute(
                &format!(
                    "UPDATE jobs SET status = 'queued', lease_owner = NULL, lease_expires = NULL
                          WHERE {orphaned}"
                ),
                &[],
            )?;
            Ok(Recovery {
                requeued: requeued as usize,
                cancelled: cancelled as usize,
            })
        })
    }

    fn insert_correspondence(&self, id: &str, tenant: &str) -> Result<(), StoreError> {
        let now = now_rfc3339();
        self.with(|c| {
            c.execute(
                "INSERT INTO correspondences (id, tenant, created_at) VALUES ($1, $2, $3)
                 ON CONFLICT (id) DO UPDATE SET tenant = EXCLUDED.tenant, created_at = EXCLUDED.created_at",
                &[&id, &tenant, &now],
            )?;
            Ok(())
        })
    }

    fn correspondence_owner(&self, id: &str) -> Result<Option<String>, StoreError> {
        self.with(|c| {
            Ok(
                c.query_opt("SELECT tenant FROM correspondences WHERE id = $1", &[&id])?
                    .map(|r| r.try_get(0))
                    .transpose()?,
            )
        })
    }

    fn delete_correspondence(&self, id: &str) -> Result<bool, StoreError> {
        self.with(|c| Ok(c.execute("DELETE FROM correspondences WHERE id = $1", &[&id])? == 1))
    }

    fn expired(&self, cutoff: &str) -> Result<(Vec<String>, Vec<String>), StoreError> {
        self.with(|c| {
            let ids = |c: &mut Client, sql: &str| -> Result<Vec<String>, StoreError> {
                c.query(sql, &[&cutoff])?
                    .iter()
                    .map(|r| Ok(r.try_get(0)?))
                    .collect()
            };
            let meshes = ids(
                c,
                "SELECT id FROM meshes WHERE created_at < $1 AND status <> 'preprocessing' ORDER BY created_at",
            )?;
            let correspondences = ids(
                c,
                "SELECT id FROM correspondences WHERE created_at < $1 ORDER BY created_at",
            )?;
            Ok((meshes, correspondences))
        })
    }

    fn insert_model(&self, m: &ModelRow) -> Result<bool, StoreError> {
        let card = m.card.to_string();
        self.with(|c| {
            Ok(c.execute(
                "INSERT INTO models (id, card, dir, source, job, is_default, created_at, tenant) VALUES ($1, $2, $3, $4, $5, 0, $6, $7)
                 ON CONFLICT (id) DO NOTHING",
                &[&m.id, &card, &m.dir, &m.source, &m.job, &m.created_at, &m.tenant],
            )? == 1)
        })
    }

    fn get_model(&self, id: &str) -> Result<Option<ModelRow>, StoreError> {
        self.with(|c| {
            row(
                c,
                "SELECT * FROM models WHERE id = $1",
                &[&id],
                model_from_row,
            )
        })
    }

    fn default_model(&self) -> Result<Option<ModelRow>, StoreError> {
        self.with(|c| {
            row(
                c,
                "SELECT * FROM models WHERE is_default = 1",
                &[],
                model_from_row,
            )
        })
    }

    fn list_models(&self) -> Result<Vec<ModelRow>, StoreError> {
        self.with(|c| {
            rows(
                c,
                "SELECT * FROM models ORDER BY created_at, id",
                &[],
                model_from_row,
            )
        })
    }

    fn set_default_model(&self, id: &str) -> Result<bool, StoreError> {
        self.transaction(|tx| {
            tx.batch_execute(&format!(
                "SELECT pg_advisory_xact_lock({LOCK_DEFAULT_MODEL})"
            ))?;
            if tx
                .query_opt("SELECT 1 FROM models WHERE id = $1", &[&id])?
                .is_none()
            {
                return Ok(false);
            }
            tx.execute(
                "UPDATE models SET is_default = 0 WHERE is_default = 1 AND id <> $1",
                &[&id],
            )?;
            tx.execute("UPDATE models SET is_default = 1 WHERE id = $1", &[&id])?;
            Ok(true)
        })
    }

    fn delete_model(&self, id: &str) -> Result<DeleteModel, StoreError> {
        self.transaction(|tx| {
            match row(
                tx,
                "SELECT * FROM models WHERE id = $1 FOR UPDATE",
                &[&id],
                model_from_row,
            )? {
                None => Ok(DeleteModel::NotFound),
                Some(r) if r.is_default => Ok(DeleteModel::IsDefault),
                Some(r) => {
                    tx.execute(
                        "DELETE FROM models WHERE id = $1 AND is_default = 0",
                        &[&id],
                    )?;
                    Ok(DeleteModel::Deleted(r))
                }
            }
        })
    }
}
