//! The schema, once for both databases: numbered migrations, each written with three
//! placeholders for the types that the two dialects spell differently (`{int}` a 64-bit integer,
//! `{real}` a double, `{serial}` the job queue's increasing key). Migration n of SQLite and of
//! PostgreSQL make the same tables.

/// The migrations, applied in order, as templates.
const MIGRATIONS: &[&str] = &[
    // 1: meshes, jobs, models, correspondences
    r#"
    CREATE TABLE meshes (
        id TEXT PRIMARY KEY,
        content_hash TEXT NOT NULL,
        params TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('preprocessing', 'ready', 'failed')),
        format TEXT,
        vertices {int} NOT NULL,
        faces {int} NOT NULL,
        bytes {int} NOT NULL,
        warnings TEXT NOT NULL DEFAULT '[]',
        report TEXT,
        error TEXT,
        created_at TEXT NOT NULL,
        updated_at TEXT NOT NULL
    );
    CREATE TABLE jobs (
        seq {serial},
        id TEXT NOT NULL UNIQUE,
        kind TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
        spec TEXT NOT NULL,
        iteration {int} NOT NULL DEFAULT 0,
        iterations {int} NOT NULL DEFAULT 0,
        t {real},
        loss_history TEXT NOT NULL DEFAULT '[]',
        iterations_per_second {real},
        eta_seconds {real},
        model TEXT,
        result TEXT,
        error TEXT,
        checkpoint TEXT,
        cancel_requested {int} NOT NULL DEFAULT 0,
        attempts {int} NOT NULL DEFAULT 0,
        created_at TEXT NOT NULL,
        started_at TEXT,
        finished_at TEXT
    );
    CREATE INDEX jobs_status ON jobs (status, seq);
    CREATE TABLE models (
        id TEXT PRIMARY KEY,
        card TEXT NOT NULL,
        dir TEXT NOT NULL,
        source TEXT NOT NULL,
        job TEXT,
        is_default {int} NOT NULL DEFAULT 0,
        created_at TEXT NOT NULL
    );
    CREATE UNIQUE INDEX models_one_default ON models (is_default) WHERE is_default = 1;
    "#,
    // 2: owners (the tenant that made a mesh, job, model or correspondence; '' without tenants) and a
    // record of every stored correspondence, for ownership and retention
    r#"
    ALTER TABLE meshes ADD COLUMN tenant TEXT NOT NULL DEFAULT '';
    ALTER TABLE jobs ADD COLUMN tenant TEXT NOT NULL DEFAULT '';
    ALTER TABLE models ADD COLUMN tenant TEXT NOT NULL DEFAULT '';
    CREATE TABLE correspondences (
        id TEXT PRIMARY KEY,
        tenant TEXT NOT NULL DEFAULT '',
        created_at TEXT NOT NULL
    );
    CREATE INDEX meshes_created ON meshes (created_at);
    CREATE INDEX correspondences_created ON correspondences (created_at);
    "#,
    // 3: a bounded summary of a job's loss history (the last values and a downsampled curve), written
    // with every progress row; the whole history is written less often (checkpoints, every few seconds,
    // the end)
    r#"
    ALTER TABLE jobs ADD COLUMN loss_summary TEXT NOT NULL DEFAULT 'null';
    "#,
    // 4: job leases, for several servers on one database: the server running a job holds it until
    // `lease_expires` (milliseconds since 1970 by the database's clock) and renews it; a job whose lease
    // ran out is claimed again, with the next fencing token (`fence`), which every write of its
    // progress and end must carry
    r#"
    ALTER TABLE jobs ADD COLUMN fence {int} NOT NULL DEFAULT 0;
    ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
    ALTER TABLE jobs ADD COLUMN lease_expires {int};
    "#,
];

/// The SQL dialect a migration is written out for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dialect {
    Sqlite,
    Postgres,
}

/// Now in milliseconds since 1970, by the database's clock (one clock for every server on it).
pub fn now_ms(dialect: Dialect) -> &'static str {
    match dialect {
        Dialect::Sqlite => "CAST((julianday('now') - 2440587.5) * 86400000.0 AS INTEGER)",
        Dialect::Postgres => "(EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT",
    }
}

/// A job that a worker may claim: queued, or running under a lease that ran out.
pub fn claimable(dialect: Dialect) -> String {
    format!(
        "(status = 'queued' OR (status = 'running' AND lease_expires < {}))",
        now_ms(dialect)
    )
}

/// A running job that no live server holds (its lease ran out, or it never had one).
pub fn orphaned(dialect: Dialect) -> String {
    format!(
        "status = 'running' AND (lease_expires IS NULL OR lease_expires < {})",
        now_ms(dialect)
    )
}

/// Migration `i` (0-based) in `dialect`.
pub fn migration(i: usize, dialect: Dialect) -> String {
    let (int, real, serial) = match dialect {
        Dialect::Sqlite => ("INTEGER", "REAL", "INTEGER PRIMARY KEY AUTOINCREMENT"),
        Dialect::Postgres => ("BIGINT", "DOUBLE PRECISION", "BIGSERIAL PRIMARY KEY"),
    };
    MIGRATIONS[i]
        .replace("{int}", int)
        .replace("{real}", real)
        .replace("{serial}", serial)
}

/// How many migrations there are (the schema version of an up-to-date database).
pub const VERSION: usize = MIGRATIONS.len();

#[cfg(test)]
mod tests {
    use super::*;

    /// No placeholder is left in either dialect, and each spells the types its own way.
    #[test]
    fn each_dialect_gets_every_placeholder_filled() {
        for i in 0..VERSION {
            for d in [Dialect::Sqlite, Dialect::Postgres] {
                assert!(!migration(i, d).contains('{'), "{d:?} {i}");
            }
        }
        let first = migration(0, Dialect::Sqlite);
        assert!(first.contains("seq INTEGER PRIMARY KEY AUTOINCREMENT"));
        assert!(first.contains("t REAL,"));
        let pg = migration(0, Dialect::Postgres);
        assert!(
            pg.contains("seq BIGSERIAL PRIMARY KEY") && pg.contains("vertices BIGINT NOT NULL")
        );
    }
}
