//! The metadata store's contract, held by both implementations: embedded SQLite and PostgreSQL (a
//! real server, `common::postgres`). Every test runs on each backend; what must hold across
//! processes (one claim per job, the global queue limit, a model name used once, migrations run once)
//! is tested with several connections at once.

use heatcorr::service::store::{
    self, now_rfc3339, DeleteModel, Enqueued, JobStatus, Lease, MeshRow, MeshStatus, MetaStore,
    ModelRow, NewJob, ProgressUpdate, Recovery, SqliteStore, Store,
};
use serde_json::json;
use std::sync::Arc;

use crate::common::{postgres, TempDir};

/// A lease long enough for any test step.
const LEASE: i64 = 30_000;

/// A fresh database of one backend, and how to open another connection to it.
struct Backend {
    name: &'static str,
    open: Box<dyn Fn() -> Arc<Store> + Send + Sync>,
    _dir: Option<TempDir>,
}

/// A fresh SQLite database and a fresh PostgreSQL database (when PostgreSQL is installed; a
/// visible skip of that backend otherwise, a failure under CI=true).
fn backends(tag: &str) -> Vec<Backend> {
    let dir = TempDir::new(&format!("store-{tag}-{}", uuid::Uuid::new_v4()));
    let db = dir.path().join("heatcorr.sqlite3");
    let mut out = vec![Backend {
        name: "sqlite",
        open: Box::new(move || Arc::new(SqliteStore::open(&db).unwrap()) as Arc<Store>),
        _dir: Some(dir),
    }];
    if let Some(pg) = postgres() {
        let url = pg.database(tag);
        out.push(Backend {
            name: "postgres",
            open: Box::new(move || {
                store::open(Some(&url), std::path::Path::new("unused")).unwrap()
            }),
            _dir: None,
        });
    }
    out
}

fn mesh(id: &str, created_at: &str) -> MeshRow {
    MeshRow {
        id: id.into(),
        content_hash: format!("hash-{id}"),
        params: json!({"k": 30}),
        status: MeshStatus::Preprocessing,
        format: Some("off".into()),
        vertices: 642,
        faces: 1280,
        bytes: 1000,
        warnings: json!([]),
        report: None,
        error: None,
        created_at: created_at.into(),
        updated_at: created_at.into(),
        tenant: "t1".into(),
    }
}

/// A store whose last handle goes on a thread that drives a runtime (as at a server's shutdown)
/// closes quietly: PostgreSQL's synchronous client cannot start its own runtime there.
#[test]
fn a_store_dropped_inside_a_runtime_closes_quietly() {
    for b in backends("drop_in_runtime") {
        let store = (b.open)();
        store.list_models().unwrap();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move { drop(store) });
    }
}

#[test]
fn both_backends_run_the_same_migrations_once() {
    for b in backends("migrations") {
        let first = (b.open)();
        let v = first.schema_version().unwrap();
        assert_eq!(v, 4, "{}", b.name);
        // several processes starting at once migrate once and all come up
        let versions: Vec<i64> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..4)
                .map(|_| s.spawn(|| (b.open)().schema_version().unwrap()))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(versions, vec![4; 4], "{}", b.name);
        first.ping().unwrap();
    }
}

#[test]
fn migrations_run_once_when_many_open_a_new_database_together() {
    for b in backends("concurrent_migrate") {
        let versions: Vec<i64> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..6)
                .map(|_| s.spawn(|| (b.open)().schema_version().unwrap()))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(versions, vec![4; 6], "{}", b.name);
    }
}

/// SQLite answers "database is locked" at once, past the busy timeout, to two connections that
/// both want a new file exclusively to switch it to WAL; opening must wait that out, every time.
#[test]
fn many_sqlite_openers_of_a_new_file_all_come_up() {
    let dir = TempDir::new(&format!("store-sqlite-race-{}", uuid::Uuid::new_v4()));
    for round in 0..60 {
        let db = dir.path().join(format!("heatcorr-{round}.sqlite3"));
        std::thread::scope(|s| {
            let hs: Vec<_> = (0..6)
                .map(|_| s.spawn(|| SqliteStore::open(&db).map(|st| st.schema_version())))
                .collect();
            for h in hs {
                let v = h.join().unwrap();
                assert!(matches!(v, Ok(Ok(4))), "round {round}: {v:?}");
            }
        });
    }
}

#[test]
fn meshes_and_correspondences_behave_alike() {
    for b in backends("meshes") {
        let s = (b.open)();
        let a = mesh("a", "2026-01-01T00:00:00.000Z");
        let (row, new) = s.insert_mesh_if_absent(&a).unwrap();
        assert!(new, "{}", b.name);
        assert_eq!(row, a, "{}", b.name);
        let (_, again) = s.insert_mesh_if_absent(&a).unwrap();
        assert!(!again, "{}", b.name);
        s.insert_mesh_if_absent(&mesh("b", "2026-01-02T00:00:00.000Z"))
            .unwrap();
        let ids: Vec<String> = s.list_meshes().unwrap().into_iter().map(|m| m.id).collect();
        assert_eq!(ids, ["a", "b"], "{}", b.name);
        assert!(s
            .finish_mesh("a", Ok((json!(["w"]), json!({"ms": 1}))))
            .unwrap());
        assert!(
            !s.finish_mesh("a", Err("late".into())).unwrap(),
            "{}",
            b.name
        );
        let got = s.get_mesh("a").unwrap().unwrap();
        assert_eq!(
            (got.status.as_str(), got.report, got.warnings),
            ("ready", Some(json!({"ms": 1})), json!(["w"])),
            "{}",
            b.name
        );
        assert!(s.finish_mesh("b", Err("bad mesh".into())).unwrap());
        assert!(s.retry_mesh("b").unwrap());
        assert!(!s.retry_mesh("b").unwrap(), "{}", b.name);
        assert_eq!(
            s.meshes_with_status(MeshStatus::Preprocessing)
                .unwrap()
                .len(),
            1
        );
        s.insert_correspondence("c1", "t1").unwrap();
        s.insert_correspondence("c1", "t2").unwrap();
        assert_eq!(s.correspondence_owner("c1").unwrap().as_deref(), Some("t2"));
        assert_eq!(s.correspondence_owner("zz").unwrap(), None);
        // retention: `b` is preprocessing again (kept), `a` is old, c1 is new
        let (meshes, corrs) = s.expired("2026-06-01T00:00:00.000Z").unwrap();
        assert_eq!(
            (meshes, corrs),
            (vec!["a".to_string()], vec![]),
            "{}",
            b.name
        );
        assert!(s.delete_correspondence("c1").unwrap());
        assert!(s.delete_mesh("a").unwrap());
        assert!(!s.delete_mesh("a").unwrap());
        assert!(s.get_mesh("a").unwrap().is_none(), "{}", b.name);
    }
}

#[test]
fn claim_is_exclusive_across_connections() {
    for b in backends("claim") {
        let s = (b.open)();
        for i in 0..40 {
            s.enqueue_job(&format!("job-{i:02}"), "training", &json!({}), 1, 1000)
                .unwrap()
                .unwrap();
        }
        let claimed: Vec<String> = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..4)
                .map(|_| {
                    sc.spawn(|| {
                        let s = (b.open)();
                        let mut mine = Vec::new();
                        while let Some(j) = s.claim_job(&["training"], "test", LEASE).unwrap() {
                            mine.push(j.id);
                        }
                        mine
                    })
                })
                .collect();
            hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
        });
        let mut sorted = claimed.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(
            sorted.len(),
            40,
            "{}: every job claimed exactly once",
            b.name
        );
        assert_eq!(claimed.len(), 40, "{}", b.name);
        assert_eq!(s.count_jobs(JobStatus::Running).unwrap(), 40);
        assert!(s.claim_job(&["other"], "test", LEASE).unwrap().is_none());
    }
}

#[test]
fn the_queue_limit_and_model_names_hold_across_connections() {
    for b in backends("limit") {
        // 12 submissions at once through 4 connections, room for 5
        let results: Vec<Enqueued> = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..4)
                .map(|t| {
                    let b = &b;
                    sc.spawn(move || {
                        let s = (b.open)();
                        (0..3)
                            .map(|i| {
                                let id = format!("j{t}-{i}");
                                let spec = json!({});
                                let job = NewJob {
                                    id: &id,
                                    kind: "training",
                                    spec: &spec,
                                    iterations: 1,
                                    tenant: "",
                                    model_name: None,
                                };
                                s.enqueue(&job, 5).unwrap()
                            })
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            hs.into_iter().flat_map(|h| h.join().unwrap()).collect()
        });
        let queued = results
            .iter()
            .filter(|r| matches!(r, Enqueued::Queued(_)))
            .count();
        assert_eq!(queued, 5, "{}: {results:?}", b.name);
        assert_eq!((b.open)().count_jobs(JobStatus::Queued).unwrap(), 5);

        // one model name, claimed by 6 submissions at once: one is accepted
        let names: Vec<Enqueued> = std::thread::scope(|sc| {
            let hs: Vec<_> = (0..6)
                .map(|t| {
                    let b = &b;
                    sc.spawn(move || {
                        let s = (b.open)();
                        let id = format!("named-{t}");
                        let spec = json!({"name": "body-v2"});
                        let job = NewJob {
                            id: &id,
                            kind: "training",
                            spec: &spec,
                            iterations: 1,
                            tenant: "",
                            model_name: Some("body-v2"),
                        };
                        s.enqueue(&job, 100).unwrap()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let accepted = names
            .iter()
            .filter(|r| matches!(r, Enqueued::Queued(_)))
            .count();
        let taken = names
            .iter()
            .filter(|r| matches!(r, Enqueued::NameTaken(_)))
            .count();
        assert_eq!((accepted, taken), (1, 5), "{}: {names:?}", b.name);
    }
}

#[test]
fn the_queue_limit_refuses_a_job_beyond_it() {
    for b in backends("queue_limit") {
        let s = (b.open)();
        assert!(s
            .enqueue_job("a", "training", &json!({}), 10, 2)
            .unwrap()
            .is_some());
        assert!(s
            .enqueue_job("b", "training", &json!({}), 10, 2)
            .unwrap()
            .is_some());
        assert!(
            s.enqueue_job("c", "training", &json!({}), 10, 2)
                .unwrap()
                .is_none(),
            "{}: 429 beyond the limit",
            b.name
        );
        assert!(s
            .enqueue_job("c", "training", &json!({}), 10, 3)
            .unwrap()
            .is_some());
    }
}

/// Jobs a, b and c queued; a and b claimed on a short lease (a crash then leaves jobs that no live
/// server holds), a with progress at iteration 5 and a checkpoint.
fn three_queued_two_claimed(s: &Arc<Store>) {
    for id in ["a", "b", "c"] {
        s.enqueue_job(id, "training", &json!({}), 10, 10)
            .unwrap()
            .unwrap();
    }
    let a = s.claim_job(&["training"], "test", 2000).unwrap().unwrap();
    assert_eq!(a.id, "a");
    let bj = s.claim_job(&["training"], "test", 2000).unwrap().unwrap();
    assert_eq!(bj.id, "b");
    s.update_progress(
        "a",
        a.fence,
        &ProgressUpdate {
            iteration: 5,
            t: Some(0.1),
            loss_history: Some(&json!([[5, 1.5]])),
            loss_summary: &json!({"points": 1}),
            iterations_per_second: Some(10.0),
            eta_seconds: Some(0.5),
            checkpoint: Some("ckpt/a"),
        },
    )
    .unwrap();
}

/// A cancel of a running job (b) is a request the runner sees; of a queued one (c) it is final; of
/// no job, nothing.
#[test]
fn a_cancel_is_requested_of_a_running_job_and_final_for_a_queued_one() {
    for b in backends("cancel") {
        let s = (b.open)();
        three_queued_two_claimed(&s);
        assert_eq!(
            s.request_cancel("b").unwrap().unwrap().status,
            JobStatus::Running
        );
        assert_eq!(
            s.request_cancel("c").unwrap().unwrap().status,
            JobStatus::Cancelled
        );
        assert!(s.request_cancel("zzz").unwrap().is_none());
    }
}

/// [`three_queued_two_claimed`], b's and c's cancel asked, then a crash: the store opened again
/// after the leases ran out.
fn after_a_crash(b: &Backend) -> Arc<Store> {
    let s = (b.open)();
    three_queued_two_claimed(&s);
    s.request_cancel("b").unwrap().unwrap();
    s.request_cancel("c").unwrap().unwrap();
    drop(s);
    std::thread::sleep(std::time::Duration::from_millis(2100));
    (b.open)()
}

/// Recovery after a crash requeues the lost job with its progress, and cancels the one whose cancel
/// was asked while it ran.
#[test]
fn recovery_requeues_a_lost_job_with_its_progress_and_cancels_the_cancelled() {
    for b in backends("recovery") {
        let s = after_a_crash(&b);
        assert_eq!(
            s.recover_jobs().unwrap(),
            Recovery {
                requeued: 1,
                cancelled: 1
            },
            "{}",
            b.name
        );
        let a = s.get_job("a").unwrap().unwrap();
        assert_eq!(
            (a.status.as_str(), a.iteration, a.checkpoint.as_deref()),
            ("queued", 5, Some("ckpt/a")),
            "{}",
            b.name
        );
        assert_eq!(a.loss_history, json!([[5, 1.5]]));
        assert_eq!(a.t, Some(0.1));
        assert_eq!(
            s.get_job("b").unwrap().unwrap().status,
            JobStatus::Cancelled
        );
        assert_eq!(
            s.get_job("c").unwrap().unwrap().status,
            JobStatus::Cancelled
        );
    }
}

/// A recovered job is claimed again (its second attempt); once finished it stays terminal with its
/// model and result, is listed with the others, and can be deleted.
#[test]
fn a_recovered_job_runs_again_and_once_finished_stays_terminal() {
    for b in backends("rerun") {
        let s = after_a_crash(&b);
        s.recover_jobs().unwrap();
        let a = s.claim_job(&["training"], "test", LEASE).unwrap().unwrap();
        assert_eq!(a.attempts, 2, "{}", b.name);
        assert!(s
            .finish_job(
                "a",
                a.fence,
                JobStatus::Succeeded,
                Some("m1"),
                Some(&json!({"ok": 1})),
                None
            )
            .unwrap());
        assert!(
            !s.finish_job("a", a.fence, JobStatus::Failed, None, None, Some("x"))
                .unwrap(),
            "{}: terminal stays terminal",
            b.name
        );
        let a = s.get_job("a").unwrap().unwrap();
        assert_eq!(
            (a.model.as_deref(), a.result, a.eta_seconds),
            (Some("m1"), Some(json!({"ok": 1})), Some(0.0)),
            "{}",
            b.name
        );
        let ids: Vec<String> = s
            .list_jobs("training")
            .unwrap()
            .into_iter()
            .map(|j| j.id)
            .collect();
        assert_eq!(ids, ["a", "b", "c"], "{}", b.name);
        assert!(s.delete_finished_job("a").unwrap());
        assert!(s.get_job("a").unwrap().is_none());
    }
}

/// A server that lost its job (its lease ran out: it died or stalled) is fenced out: another claims
/// the job with the next token, and the old token's writes change nothing; a cancel through any
/// server reaches the one that runs the job through its lease.
#[test]
fn leases_hand_a_lost_job_over_and_fence_out_its_old_server() {
    for b in backends("leases") {
        let s = (b.open)();
        s.enqueue_job("x", "training", &json!({}), 10, 10)
            .unwrap()
            .unwrap();
        let one = s.claim_job(&["training"], "s1", 400).unwrap().unwrap();
        assert_eq!((one.fence, one.lease_owner.as_deref()), (1, Some("s1")));
        assert_eq!(
            s.renew_lease("x", 1, 400).unwrap(),
            Lease::Held {
                cancel_requested: false
            }
        );
        assert!(
            s.claim_job(&["training"], "s2", 400).unwrap().is_none(),
            "{}: a held job is not claimed",
            b.name
        );
        std::thread::sleep(std::time::Duration::from_millis(600));
        let two = s.claim_job(&["training"], "s2", LEASE).unwrap().unwrap();
        assert_eq!(
            (
                two.id.as_str(),
                two.fence,
                two.attempts,
                two.lease_owner.as_deref()
            ),
            ("x", 2, 2, Some("s2")),
            "{}",
            b.name
        );
        // the old server's writes are refused
        assert_eq!(s.renew_lease("x", 1, LEASE).unwrap(), Lease::Lost);
        s.update_progress("x", 1, &progress_at(99)).unwrap();
        assert_eq!(s.get_job("x").unwrap().unwrap().iteration, 0, "{}", b.name);
        assert!(!s
            .finish_job("x", 1, JobStatus::Succeeded, None, None, None)
            .unwrap());
        assert!(!s.requeue_job("x", 1).unwrap());
        s.update_progress("x", 2, &progress_at(7)).unwrap();
        assert_eq!(s.get_job("x").unwrap().unwrap().iteration, 7);
        // a cancel through any server reaches the holder at its next renewal
        s.request_cancel("x").unwrap();
        assert_eq!(
            s.renew_lease("x", 2, LEASE).unwrap(),
            Lease::Held {
                cancel_requested: true
            }
        );
        assert!(s
            .finish_job("x", 2, JobStatus::Cancelled, None, None, None)
            .unwrap());
        assert_eq!(s.renew_lease("x", 2, LEASE).unwrap(), Lease::Lost);
        // start-up recovery: SQLite (one server a data directory) takes back every running job;
        // PostgreSQL leaves the jobs that live servers hold
        s.enqueue_job("y", "training", &json!({}), 10, 10)
            .unwrap()
            .unwrap();
        s.claim_job(&["training"], "s3", LEASE).unwrap().unwrap();
        let requeued = s.recover_jobs().unwrap().requeued;
        let expected = if b.name == "sqlite" { 1 } else { 0 };
        assert_eq!(requeued, expected, "{}", b.name);
    }
}

#[test]
fn models_default_switch_and_delete_guard() {
    for b in backends("models") {
        let s = (b.open)();
        for id in ["m1", "m2"] {
            let row = ModelRow {
                id: id.into(),
                card: json!({"name": id}),
                dir: format!("models/{id}"),
                source: "trained".into(),
                job: None,
                is_default: false,
                created_at: now_rfc3339(),
                tenant: String::new(),
            };
            assert!(s.insert_model(&row).unwrap());
            assert!(!s.insert_model(&row).unwrap(), "{}", b.name);
        }
        assert!(s.default_model().unwrap().is_none());
        assert!(s.set_default_model("m1").unwrap());
        assert!(!s.set_default_model("nope").unwrap());
        assert_eq!(s.delete_model("m1").unwrap(), DeleteModel::IsDefault);
        // switched from several connections at once, there is still exactly one default
        std::thread::scope(|sc| {
            for i in 0..8 {
                let b = &b;
                sc.spawn(move || {
                    let s = (b.open)();
                    assert!(s
                        .set_default_model(if i % 2 == 0 { "m1" } else { "m2" })
                        .unwrap());
                });
            }
        });
        let defaults = s
            .list_models()
            .unwrap()
            .iter()
            .filter(|m| m.is_default)
            .count();
        assert_eq!(defaults, 1, "{}", b.name);
        assert!(s.set_default_model("m2").unwrap());
        assert_eq!(s.default_model().unwrap().unwrap().id, "m2");
        assert!(matches!(
            s.delete_model("m1").unwrap(),
            DeleteModel::Deleted(_)
        ));
        assert_eq!(s.delete_model("m1").unwrap(), DeleteModel::NotFound);
        assert_eq!(
            s.get_model("m2").unwrap().unwrap().card,
            json!({"name": "m2"})
        );
    }
}

/// `heatcorr serve` on a PostgreSQL database: what starting it again needs, and a client.
struct PgService {
    url: String,
    port: u16,
    base: String,
    data: std::path::PathBuf,
    models: std::path::PathBuf,
    c: reqwest::blocking::Client,
}

impl PgService {
    /// The server started on the database (`HEATCORR_DATABASE_URL`), once healthy.
    fn start(&self) -> std::process::Child {
        use crate::common::{serve, spawn_quiet, wait_healthy};
        let mut cmd = serve(self.port, &self.data, &self.models);
        cmd.env("HEATCORR_DATABASE_URL", &self.url);
        let server = spawn_quiet(cmd);
        wait_healthy(&self.c, &self.base);
        server
    }

    fn get(&self, path: &str) -> reqwest::blocking::Response {
        self.c.get(format!("{}{path}", self.base)).send().unwrap()
    }
}

fn stop(mut server: std::process::Child) {
    server.kill().unwrap();
    server.wait().unwrap();
}

/// `heatcorr serve` on PostgreSQL (`HEATCORR_DATABASE_URL`): meshes and maps go through it and are
/// there after a restart, `/readyz` names the database, and once the database is gone `/readyz`
/// answers 503 problem+json.
#[test]
fn the_service_runs_on_postgres_and_is_not_ready_without_it() {
    let Some(pg) = postgres() else {
        return;
    };
    let root = TempDir::new("pg-serve");
    let port = crate::common::free_port();
    let svc = PgService {
        url: pg.database("service"),
        port,
        base: format!("http://127.0.0.1:{port}"),
        data: root.path().join("data"),
        models: crate::common::shipped_models(),
        c: reqwest::blocking::Client::builder()
            .timeout(std::time::Duration::from_secs(60))
            .build()
            .unwrap(),
    };
    let server = svc.start();
    ready_on_the_database_without_a_sqlite_file(&svc);
    let (ids, corr) = a_map_and_a_training_job_go_through_postgres(&svc);
    stop(server);
    let server = svc.start();
    meshes_and_the_map_are_there_after_a_restart(&svc, &ids, &corr);
    not_ready_once_the_database_is_gone(&svc, pg);
    stop(server);
}

fn ready_on_the_database_without_a_sqlite_file(svc: &PgService) {
    let ready: serde_json::Value = svc.get("/readyz").json().unwrap();
    assert_eq!(ready["database"], "ok", "{ready}");
    assert!(
        !svc.data.join("heatcorr.sqlite3").exists(),
        "with a database URL there is no SQLite database"
    );
}

/// Two meshes, a map between them, and a training job (queued, claimed and finished through
/// PostgreSQL, its model registered there); the rows are in PostgreSQL. The mesh ids and the map.
fn a_map_and_a_training_job_go_through_postgres(
    svc: &PgService,
) -> ([String; 2], serde_json::Value) {
    use crate::common::{lumpy, upload_ready};
    let (c, base) = (&svc.c, &svc.base);
    let src = lumpy(3, 0.0);
    let tgt = heatcorr::mesh::generate::bend(&src, 0.2);
    let ids = [upload_ready(c, base, &src), upload_ready(c, base, &tgt)];
    let r = c
        .post(format!("{base}/v1/correspondences"))
        .json(&json!({"source": ids[0], "target": ids[1], "refine": "none"}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    let corr: serde_json::Value = r.json().unwrap();
    let r = c
        .post(format!("{base}/v1/training-jobs"))
        .json(
            &json!({"meshes": ids, "loss": "heat", "iterations": 6, "name": "pg-model",
            "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 120, "seed": 1}),
        )
        .send()
        .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().unwrap_or_default());
    let job: serde_json::Value = r.json().unwrap();
    let done = wait_for_the_job(svc, job["id"].as_str().unwrap());
    assert_eq!(done["status"], "succeeded", "{done}");
    let mut admin = ::postgres::Client::connect(&svc.url, ::postgres::NoTls).unwrap();
    let n: i64 = admin
        .query_one("SELECT COUNT(*) FROM meshes WHERE status = 'ready'", &[])
        .unwrap()
        .get(0);
    assert_eq!(n, 2);
    let m: i64 = admin
        .query_one("SELECT COUNT(*) FROM models WHERE id = 'pg-model'", &[])
        .unwrap()
        .get(0);
    assert_eq!(m, 1);
    (ids, corr)
}

/// Polls training job `id` until it leaves queued/running (at most 120 s); its last view.
fn wait_for_the_job(svc: &PgService, id: &str) -> serde_json::Value {
    let t = std::time::Instant::now();
    loop {
        let v: serde_json::Value = svc.get(&format!("/v1/training-jobs/{id}")).json().unwrap();
        if v["status"] != "queued" && v["status"] != "running" {
            return v;
        }
        assert!(t.elapsed() < std::time::Duration::from_secs(120), "{v}");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

fn meshes_and_the_map_are_there_after_a_restart(
    svc: &PgService,
    ids: &[String],
    corr: &serde_json::Value,
) {
    for id in ids {
        let v: serde_json::Value = svc.get(&format!("/v1/meshes/{id}")).json().unwrap();
        assert_eq!(v["status"], "ready", "{v}");
    }
    let again: serde_json::Value = svc
        .get(&format!(
            "/v1/correspondences/{}",
            corr["id"].as_str().unwrap()
        ))
        .json()
        .unwrap();
    assert_eq!(again["map"], corr["map"]);
}

/// The database goes away: `/readyz` answers 503 with a problem document, and a request that needs
/// the database 503 with Retry-After, not a 500.
fn not_ready_once_the_database_is_gone(svc: &PgService, pg: &crate::common::Postgres) {
    let name = svc.url.rsplit('/').next().unwrap();
    let mut admin = ::postgres::Client::connect(&pg.url("postgres"), ::postgres::NoTls).unwrap();
    admin
        .batch_execute(&format!("DROP DATABASE \"{name}\" WITH (FORCE)"))
        .unwrap();
    let r = svc.get("/readyz");
    assert_eq!(r.status(), 503);
    assert_eq!(
        r.headers()["content-type"].to_str().unwrap(),
        "application/problem+json"
    );
    let p: serde_json::Value = r.json().unwrap();
    assert!(p["detail"].as_str().unwrap().starts_with("database"), "{p}");
    let r = svc.get("/v1/meshes");
    assert_eq!(r.status(), 503);
    assert!(r.headers().contains_key("retry-after"));
    let p: serde_json::Value = r.json().unwrap();
    assert!(
        p["type"]
            .as_str()
            .unwrap_or("")
            .ends_with("database-unavailable"),
        "{p}"
    );
}

/// TLS to PostgreSQL by the URL's `sslmode`, against a server that takes its databases over TLS
/// only: a verified connection works; without TLS the server refuses; a certificate that the
/// client cannot trust (no `sslrootcert`) or whose name is not the host's is refused by the client,
/// as an error of its own (not "unreachable": waiting does not mend it), and a server on such a URL
/// fails at once instead of waiting for the database.
#[test]
fn postgres_over_tls_verifies_the_servers_certificate() {
    let Some(pg) = crate::common::postgres_tls() else {
        return;
    };
    let ca = pg.root_cert.as_ref().unwrap().display().to_string();
    let name = pg.database("tls").rsplit('/').next().unwrap().to_string();
    let url =
        |host: &str, query: &str| format!("postgres://heatcorr@{host}:{}/{name}?{query}", pg.port);
    let open = |u: String| store::open(Some(&u), std::path::Path::new("unused"));

    let store = open(url(
        "localhost",
        &format!("sslmode=verify-full&sslrootcert={ca}"),
    ))
    .expect("a verified TLS connection");
    store.list_models().unwrap();
    let store = open(url(
        "localhost",
        &format!("sslmode=require&sslrootcert={ca}"),
    ))
    .unwrap();
    store.list_models().unwrap();

    let plain = open(url("localhost", "sslmode=disable"))
        .err()
        .expect("plain text is refused");
    assert!(plain.to_string().contains("no encryption"), "{plain}");

    for (what, u) in [
        (
            "an untrusted certificate",
            url("localhost", "sslmode=require"),
        ),
        (
            "a certificate for another name",
            url(
                "127.0.0.1",
                &format!("sslmode=verify-full&sslrootcert={ca}"),
            ),
        ),
    ] {
        let e = open(u).err().unwrap_or_else(|| panic!("{what} was taken"));
        assert!(matches!(e, store::StoreError::Tls(_)), "{what}: {e:?}");
        assert!(!e.is_unreachable(), "{what}: {e}");
        assert!(e.to_string().contains("certificate"), "{what}: {e}");
    }
    let e = open(url(
        "localhost",
        "sslmode=verify-full&sslrootcert=/nonexistent/ca.pem",
    ))
    .err()
    .unwrap();
    assert!(e.to_string().contains("/nonexistent/ca.pem"), "{e}");

    // the service does not wait out its startup wait on a certificate it will never trust
    let dir = TempDir::new(&format!("store-tls-{}", uuid::Uuid::new_v4()));
    let mut s = heatcorr::service::Settings::for_data_dir(dir.path());
    s.database_url = Some(url("localhost", "sslmode=require"));
    s.startup_wait = std::time::Duration::from_secs(300);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let t = std::time::Instant::now();
    let started = rt.block_on(heatcorr::service::Server::start(s));
    let e = started.err().expect("the server refuses to start");
    assert!(e.to_string().contains("TLS"), "{e}");
    assert!(
        t.elapsed() < std::time::Duration::from_secs(60),
        "it waited {:?}",
        t.elapsed()
    );
}

/// Progress at `iteration` with nothing else recorded.
fn progress_at(iteration: i64) -> ProgressUpdate<'static> {
    ProgressUpdate {
        iteration,
        t: None,
        loss_history: None,
        loss_summary: &serde_json::Value::Null,
        iterations_per_second: None,
        eta_seconds: None,
        checkpoint: None,
    }
}
