//! The metadata store: meshes, jobs (the queue), models and correspondence records, behind one
//! interface ([`MetaStore`]) with two implementations: embedded SQLite in the data directory (the
//! default, [`sqlite`]) and PostgreSQL (`HEATCORR_DATABASE_URL`, [`postgres`]). Both run the same
//! versioned schema; every byte else (uploads, shapes, maps, checkpoints, models) is in files, written
//! atomically (`fsutil::write_atomic`).

mod pg_tls;
pub mod postgres;
mod rows;
pub mod schema;
pub mod sqlite;
mod status;

use serde_json::Value;
use std::path::Path;
use std::sync::Arc;

pub use sqlite::SqliteStore;
pub use status::{JobStatus, MeshStatus};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database error: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("database error: {0}")]
    Postgres(#[from] ::postgres::Error),
    /// PostgreSQL could not be connected to (down, unreachable, refusing, or the login failed).
    #[error("cannot connect to the database: {}", with_causes(.0))]
    Connect(#[source] ::postgres::Error),
    #[error("database unavailable: {0}")]
    Unavailable(String),
    /// TLS to PostgreSQL failed: a certificate that does not verify, a server without TLS, a bad
    /// `sslmode` or `sslrootcert`; waiting does not mend it.
    #[error("TLS to the database: {0}")]
    Tls(String),
    #[error("file error: {0}")]
    Io(#[from] std::io::Error),
    #[error("corrupt row: {0}")]
    Corrupt(String),
}

/// `e` and its causes, for a message (the client's own says "db error" and no more).
pub fn with_causes(e: &dyn std::error::Error) -> String {
    std::iter::successors(Some(e), |x| x.source())
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(": ")
}

impl StoreError {
    /// Whether the database could not be reached (not connected, or the connection broke): a
    /// request may succeed when retried, so the service answers 503 with Retry-After.
    pub fn is_unreachable(&self) -> bool {
        match self {
            StoreError::Connect(_) | StoreError::Unavailable(_) => true,
            StoreError::Postgres(e) => {
                e.is_closed()
                    || std::error::Error::source(e).is_some_and(|s| s.is::<std::io::Error>())
            }
            _ => false,
        }
    }
}

/// The store the service holds (`Arc<Store>`), whichever database is behind it.
pub type Store = dyn MetaStore;

/// Opens the store: PostgreSQL at `database_url` when one is given, else SQLite in `data_dir`
/// (`heatcorr.sqlite3`). Migrations run before it returns.
pub fn open(database_url: Option<&str>, data_dir: &Path) -> Result<Arc<Store>, StoreError> {
    Ok(match database_url {
        Some(url) => Arc::new(postgres::PgStore::open(url)?),
        None => Arc::new(SqliteStore::open(&data_dir.join("heatcorr.sqlite3"))?),
    })
}

#[derive(Debug, Clone, PartialEq)]
pub struct MeshRow {
    pub id: String,
    pub content_hash: String,
    pub params: Value,
    pub status: MeshStatus,
    pub format: Option<String>,
    pub vertices: i64,
    pub faces: i64,
    pub bytes: i64,
    pub warnings: Value,
    pub report: Option<Value>,
    pub error: Option<String>,
    pub created_at: String,
    pub updated_at: String,
    /// The tenant that uploaded it ('' without tenants).
    pub tenant: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    /// The order of submission (the queue's and the list's order).
    pub seq: i64,
    pub id: String,
    pub kind: String,
    pub status: JobStatus,
    pub spec: Value,
    pub iteration: i64,
    pub iterations: i64,
    pub t: Option<f64>,
    pub loss_history: Value,
    /// A bounded summary of `loss_history` ([`crate::service::queue::loss_summary`]); null before the
    /// first progress row.
    pub loss_summary: Value,
    pub iterations_per_second: Option<f64>,
    pub eta_seconds: Option<f64>,
    pub model: Option<String>,
    pub result: Option<Value>,
    pub error: Option<String>,
    pub checkpoint: Option<String>,
    pub cancel_requested: bool,
    pub attempts: i64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    /// The tenant that submitted it ('' without tenants).
    pub tenant: String,
    /// The fencing token of its latest claim: each claim takes the next, and the writes of a run
    /// carry the token of their claim, so a server that lost the job cannot write over the new run.
    pub fence: i64,
    /// The server whose lease it runs under (while running).
    pub lease_owner: Option<String>,
}

/// A running job's progress, as its run records it ([`MetaStore::update_progress`]) under its fence.
#[derive(Debug, Clone, Copy)]
pub struct ProgressUpdate<'a> {
    pub iteration: i64,
    /// The diffusion time of the heat-decay schedule at `iteration`.
    pub t: Option<f64>,
    /// The whole loss history, only when it is to be written (it grows with the run).
    pub loss_history: Option<&'a Value>,
    pub loss_summary: &'a Value,
    pub iterations_per_second: Option<f64>,
    pub eta_seconds: Option<f64>,
    /// The latest checkpoint's key, when one was written.
    pub checkpoint: Option<&'a str>,
}

/// A running job's lease as its server renews it ([`MetaStore::renew_lease`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lease {
    /// Still this server's, until the new expiry; `cancel_requested`: a cancel came through any server.
    Held { cancel_requested: bool },
    /// Claimed by another server (this one's lease ran out), or ended.
    Lost,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ModelRow {
    pub id: String,
    pub card: Value,
    pub dir: String,
    pub source: String,
    pub job: Option<String>,
    pub is_default: bool,
    pub created_at: String,
    /// The tenant that trained it ('' for shipped models and without tenants).
    pub tenant: String,
}

/// What a restart did to the jobs that were in flight.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct Recovery {
    pub requeued: usize,
    pub cancelled: usize,
}

/// What the service asks of its database. Every write that must not race (a claim, the queue limit,
/// the default model) is atomic in each implementation, also across processes on one database.
pub trait MetaStore: Send + Sync {
    /// How many schema migrations have run.
    fn schema_version(&self) -> Result<i64, StoreError>;
    /// Cheap liveness check of the database (`/readyz`).
    fn ping(&self) -> Result<(), StoreError>;

    // ---- meshes ----

    /// Insert a new mesh row unless one with the same id exists. Returns the row and whether it was new.
    fn insert_mesh_if_absent(&self, row: &MeshRow) -> Result<(MeshRow, bool), StoreError>;
    fn get_mesh(&self, id: &str) -> Result<Option<MeshRow>, StoreError>;
    /// Every mesh, oldest first (by `created_at`, then id).
    fn list_meshes(&self) -> Result<Vec<MeshRow>, StoreError>;
    fn meshes_with_status(&self, status: MeshStatus) -> Result<Vec<MeshRow>, StoreError>;
    /// Finish preprocessing: `ready` with warnings and report, or `failed` with the reason; `false`
    /// when the mesh is not `preprocessing` (any more).
    fn finish_mesh(
        &self,
        id: &str,
        result: Result<(Value, Value), String>,
    ) -> Result<bool, StoreError>;
    /// Put a `failed` mesh back to `preprocessing` (its upload is preprocessed again). `false` when the
    /// mesh is not `failed` (another upload of it got there first, or it was deleted).
    fn retry_mesh(&self, id: &str) -> Result<bool, StoreError>;
    fn delete_mesh(&self, id: &str) -> Result<bool, StoreError>;

    // ---- jobs ----

    /// Enqueue a job unless `max_queued` jobs are already waiting (then `Ok(None)`).
    fn enqueue_job(
        &self,
        id: &str,
        kind: &str,
        spec: &Value,
        iterations: i64,
        max_queued: usize,
    ) -> Result<Option<JobRow>, StoreError> {
        let job = NewJob {
            id,
            kind,
            spec,
            iterations,
            tenant: "",
            model_name: None,
        };
        match self.enqueue(&job, max_queued)? {
            Enqueued::Queued(row) => Ok(Some(row)),
            _ => Ok(None),
        }
    }
    /// Enqueue `job` unless `max_queued` jobs are already waiting ([`Enqueued::QueueFull`]). A job that
    /// will publish a model named `model_name` is refused ([`Enqueued::NameTaken`]) when a model of
    /// that name exists or a queued or running job already claims it (its spec's `name`). The checks
    /// and the insert are one transaction that excludes every other enqueue on the database.
    fn enqueue(&self, job: &NewJob, max_queued: usize) -> Result<Enqueued, StoreError>;
    /// Claim the oldest job of one of `kinds` that is queued, or running under a lease that ran out
    /// (its server died or stalled): it runs under `owner`'s lease for `lease_ms` from now (the
    /// database's clock), with the next fencing token. Two workers (or two servers on the same
    /// database) never claim the same job.
    fn claim_job(
        &self,
        kinds: &[&str],
        owner: &str,
        lease_ms: i64,
    ) -> Result<Option<JobRow>, StoreError>;
    /// Extend the lease of the run `fence` of job `id` by `lease_ms` from now.
    fn renew_lease(&self, id: &str, fence: i64, lease_ms: i64) -> Result<Lease, StoreError>;
    fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError>;
    /// The jobs of `kind` in submission order.
    fn list_jobs(&self, kind: &str) -> Result<Vec<JobRow>, StoreError>;
    fn count_jobs(&self, status: JobStatus) -> Result<i64, StoreError>;
    /// Record a running job's progress: `loss_summary` always, the whole `loss_history` only when given
    /// (it grows with the run; the queue writes it at checkpoints, every few seconds and at the end).
    fn update_progress(&self, id: &str, fence: i64, p: &ProgressUpdate) -> Result<(), StoreError>;
    /// Move a running job to a terminal state (`false`: it was not running, or not as run `fence`).
    fn finish_job(
        &self,
        id: &str,
        fence: i64,
        status: JobStatus,
        model: Option<&str>,
        result: Option<&Value>,
        error: Option<&str>,
    ) -> Result<bool, StoreError>;
    /// A running job interrupted by shutdown goes back to the queue (it resumes from its checkpoint).
    fn requeue_job(&self, id: &str, fence: i64) -> Result<bool, StoreError>;
    /// Cancel: a queued job is cancelled at once; a running one gets `cancel_requested` (its worker stops
    /// it). Returns the row after the change, or `None` for an unknown id.
    fn request_cancel(&self, id: &str) -> Result<Option<JobRow>, StoreError>;
    /// Delete a job's record if it has ended (a running one keeps its record until it stops).
    fn delete_finished_job(&self, id: &str) -> Result<bool, StoreError>;
    /// Start-up recovery after a crash or a kill: running jobs whose cancel was requested become
    /// cancelled; the other running jobs go back to the queue and resume from their last checkpoint.
    /// Queued jobs stay queued, terminal jobs stay as they are. SQLite (one server a data directory)
    /// recovers every running job; PostgreSQL, which other live servers share, only those whose lease
    /// ran out.
    fn recover_jobs(&self) -> Result<Recovery, StoreError>;

    // ---- correspondences ----

    /// Record a stored correspondence result and its owner.
    fn insert_correspondence(&self, id: &str, tenant: &str) -> Result<(), StoreError>;
    /// The owner of a stored correspondence (`None`: no record; results stored before owners were
    /// recorded belong to the unnamed tenant).
    fn correspondence_owner(&self, id: &str) -> Result<Option<String>, StoreError>;
    fn delete_correspondence(&self, id: &str) -> Result<bool, StoreError>;

    // ---- retention ----

    /// Meshes (not `preprocessing`) and correspondences created before `cutoff` (RFC 3339, as
    /// [`now_rfc3339`] writes it): what the retention sweeper removes.
    fn expired(&self, cutoff: &str) -> Result<(Vec<String>, Vec<String>), StoreError>;

    // ---- models ----

    /// Insert a model unless one with its id exists (`false` then).
    fn insert_model(&self, row: &ModelRow) -> Result<bool, StoreError>;
    fn get_model(&self, id: &str) -> Result<Option<ModelRow>, StoreError>;
    fn default_model(&self) -> Result<Option<ModelRow>, StoreError>;
    fn list_models(&self) -> Result<Vec<ModelRow>, StoreError>;
    /// Make `id` the default model (one transaction). `false` when the id is unknown.
    fn set_default_model(&self, id: &str) -> Result<bool, StoreError>;
    /// Delete a model that is not the default; what happened.
    fn delete_model(&self, id: &str) -> Result<DeleteModel, StoreError>;
}

/// A job to enqueue ([`MetaStore::enqueue`]).
#[derive(Clone, Copy, Debug)]
pub struct NewJob<'a> {
    pub id: &'a str,
    pub kind: &'a str,
    pub spec: &'a Value,
    pub iterations: i64,
    /// The tenant submitting it.
    pub tenant: &'a str,
    /// The model the job will publish under this name, if it names one.
    pub model_name: Option<&'a str>,
}

/// What [`MetaStore::enqueue`] did.
#[derive(Debug, PartialEq)]
#[allow(
    clippy::large_enum_variant,
    reason = "one value an enqueue, returned at once: boxing the row would buy nothing"
)]
pub enum Enqueued {
    Queued(JobRow),
    /// `max_queued` jobs are already waiting.
    QueueFull,
    /// The model name is taken (the reason).
    NameTaken(String),
}

#[derive(Debug, PartialEq)]
pub enum DeleteModel {
    NotFound,
    IsDefault,
    Deleted(ModelRow),
}

/// The format recorded for a mesh's upload (detected or declared at upload time), as a reading hint.
pub fn format_of(row: &MeshRow) -> Option<crate::mesh::io::Format> {
    row.format
        .as_deref()
        .and_then(|f| serde_json::from_value(Value::String(f.into())).ok())
}

/// The current UTC time as RFC 3339 with milliseconds (`YYYY-MM-DDThh:mm:ss.sssZ`).
pub fn now_rfc3339() -> String {
    rfc3339(std::time::SystemTime::now())
}

/// `t` as RFC 3339 UTC with milliseconds, the format of every timestamp in the store (so that they
/// compare as strings).
pub fn rfc3339(t: std::time::SystemTime) -> String {
    let d = t.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + if month <= 2 { 1 } else { 0 };
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60,
        d.subsec_millis()
    )
}
