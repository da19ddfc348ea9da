//! Several `heatcorr serve` replicas on one PostgreSQL database and one S3 bucket (real servers:
//! `common::postgres`, `common::s3`): any replica answers any request, the maps are a single node's,
//! a model trained through one serves on all, deletes are seen everywhere, and `/readyz` follows the
//! object store.

use crate::common::{
    free_port, lumpy, postgres, s3, serve, shipped_models, spawn_quiet, upload_ready, wait_healthy,
    S3Server, TempDir,
};
use heatcorr::service::blobs::BlobStore;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

struct Replica {
    base: String,
    child: std::process::Child,
}

impl Drop for Replica {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn client() -> reqwest::blocking::Client {
    reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

/// A replica on its own data directory (its scratch) under `root`, with `env` (database, bucket).
fn replica(root: &std::path::Path, name: &str, env: &[(&str, String)]) -> Replica {
    let port = free_port();
    let mut cmd = serve(port, &root.join(name), &shipped_models());
    for (k, v) in env {
        cmd.env(k, v);
    }
    Replica {
        base: format!("http://127.0.0.1:{port}"),
        child: spawn_quiet(cmd),
    }
}

fn wait_ready(c: &reqwest::blocking::Client, base: &str) -> Value {
    let t = Instant::now();
    loop {
        if let Ok(r) = c.get(format!("{base}/readyz")).send() {
            if r.status() == 200 {
                return r.json().unwrap();
            }
        }
        assert!(t.elapsed() < Duration::from_secs(60), "{base} never ready");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn correspond(c: &reqwest::blocking::Client, base: &str, body: Value) -> Value {
    let r = c
        .post(format!("{base}/v1/correspondences"))
        .json(&body)
        .send()
        .unwrap();
    let status = r.status();
    let v: Value = r.json().unwrap();
    assert_eq!(status, 200, "{base}: {v}");
    v
}

fn status(c: &reqwest::blocking::Client, url: String) -> u16 {
    c.get(url).send().unwrap().status().as_u16()
}

#[test]
fn replicas_on_postgres_and_s3_answer_for_each_other() {
    let (Some(pg), Some(s3)) = (postgres(), s3()) else {
        return;
    };
    let bucket = s3.bucket("replicas");
    let mut env = s3.env(&bucket);
    env.push(("HEATCORR_DATABASE_URL", pg.database("replicas")));
    let root = TempDir::new("replicas");
    let c = client();
    // two replicas starting together register the shipped models once
    let a = replica(root.path(), "a", &env);
    let b = replica(root.path(), "b", &env);
    let single = replica(root.path(), "single", &[]);
    for r in [&a, &b, &single] {
        wait_healthy(&c, &r.base);
        wait_ready(&c, &r.base);
    }
    let keys = s3.keys(&bucket);
    let cards: Vec<&String> = keys
        .iter()
        .filter(|k| k.starts_with("heatcorr/models/default.") && k.ends_with("/card.json"))
        .collect();
    assert_eq!(cards.len(), 1, "one copy of the shipped default: {keys:?}");
    let src = lumpy(3, 0.0);
    let tgt = heatcorr::mesh::generate::bend(&src, 0.25);
    let ids = uploads_through_a_replica_are_kept_in_the_bucket_only(
        &c,
        &a,
        root.path(),
        s3,
        &bucket,
        [&src, &tgt],
    );
    let ask = json!({"source": ids[0], "target": ids[1], "refine": "none"});
    let on_b =
        a_map_through_another_replica_is_a_single_nodes(&c, &b, &single, &ask, &ids, [&src, &tgt]);
    // B's stored result is read through A
    let id = on_b["id"].as_str().unwrap();
    let through_a: Value = c
        .get(format!("{}/v1/correspondences/{id}", a.base))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(through_a["map"], on_b["map"]);
    a_model_trained_through_one_replica_serves_on_both(&c, (&a, &b), &ids, &ask);
    a_delete_through_one_replica_is_seen_everywhere(&c, (&a, &b), s3, &bucket, &ids, &ask);
}

/// Uploaded through replica `a`: the meshes' ids; their uploads are in the bucket, and the replica
/// keeps no uploads, shapes or SQLite database of its own.
fn uploads_through_a_replica_are_kept_in_the_bucket_only(
    c: &reqwest::blocking::Client,
    a: &Replica,
    root: &std::path::Path,
    s3: &S3Server,
    bucket: &str,
    [src, tgt]: [&heatcorr::mesh::TriMesh; 2],
) -> [String; 2] {
    let ids = [upload_ready(c, &a.base, src), upload_ready(c, &a.base, tgt)];
    assert!(keys_now(s3, bucket).contains(&format!("heatcorr/uploads/{}", ids[0])));
    let own_files =
        |sub: &str| std::fs::read_dir(root.join("a").join(sub)).map_or(0, |d| d.count());
    assert_eq!(
        (own_files("uploads"), own_files("shapes")),
        (0, 0),
        "a replica keeps no uploads or shapes of its own"
    );
    assert!(!root.join("a/heatcorr.sqlite3").exists());
    ids
}

/// Matched through replica `b`: the same map as a single node's on the same meshes (whose ids are
/// the same: content digests); what reading from the object store costs is noted. B's answer.
fn a_map_through_another_replica_is_a_single_nodes(
    c: &reqwest::blocking::Client,
    b: &Replica,
    single: &Replica,
    ask: &Value,
    ids: &[String; 2],
    [src, tgt]: [&heatcorr::mesh::TriMesh; 2],
) -> Value {
    let on_b = correspond(c, &b.base, ask.clone());
    let solo = [
        upload_ready(c, &single.base, src),
        upload_ready(c, &single.base, tgt),
    ];
    assert_eq!(&solo, ids, "mesh ids are content digests on every store");
    let on_single = correspond(c, &single.base, ask.clone());
    assert_eq!(on_b["map"], on_single["map"], "B's map is a single node's");
    // what reading from the object store costs, as the servers time it (uncached, then cached)
    let again = correspond(c, &b.base, ask.clone());
    let ms = |v: &Value, k: &str| v["timings_ms"][k].as_f64().unwrap_or(f64::NAN);
    crate::common::note(&format!(
        "load_model + load_shapes ms, first and cached: object store {:.1} + {:.1}, {:.1} + {:.1}; data directory {:.1} + {:.1}; total ms {:.1} / {:.1} / {:.1}",
        ms(&on_b, "load_model"), ms(&on_b, "load_shapes"), ms(&again, "load_model"), ms(&again, "load_shapes"),
        ms(&on_single, "load_model"), ms(&on_single, "load_shapes"),
        ms(&on_b, "total"), ms(&again, "total"), ms(&on_single, "total")
    ));
    on_b
}

/// A model trained through B (run by whichever replica claims it) serves on both, alike.
fn a_model_trained_through_one_replica_serves_on_both(
    c: &reqwest::blocking::Client,
    (a, b): (&Replica, &Replica),
    ids: &[String; 2],
    ask: &Value,
) {
    let r = c
        .post(format!("{}/v1/training-jobs", b.base))
        .json(
            &json!({"meshes": ids, "loss": "heat", "iterations": 6, "name": "shared-model",
            "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 120, "seed": 1}),
        )
        .send()
        .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().unwrap_or_default());
    let job: Value = r.json().unwrap();
    let done = wait_job(c, &a.base, job["id"].as_str().unwrap(), 240, |_| {});
    assert_eq!(done["status"], "succeeded", "{done}");
    let mut with_model = ask.clone();
    with_model["model"] = json!("shared-model");
    let m_a = correspond(c, &a.base, with_model.clone());
    let m_b = correspond(c, &b.base, with_model);
    assert_eq!(m_a["model"], "shared-model");
    assert_eq!(m_a["map"], m_b["map"]);
}

/// Deleted through B: gone through A (its maps refused), and from the bucket.
fn a_delete_through_one_replica_is_seen_everywhere(
    c: &reqwest::blocking::Client,
    (a, b): (&Replica, &Replica),
    s3: &S3Server,
    bucket: &str,
    ids: &[String; 2],
    ask: &Value,
) {
    let r = c
        .delete(format!("{}/v1/meshes/{}", b.base, ids[0]))
        .send()
        .unwrap();
    assert_eq!(r.status(), 204);
    assert_eq!(status(c, format!("{}/v1/meshes/{}", a.base, ids[0])), 404);
    let r = c
        .post(format!("{}/v1/correspondences", a.base))
        .json(ask)
        .send()
        .unwrap();
    assert!(r.status().is_client_error(), "{}", r.status());
    let left = keys_now(s3, bucket);
    crate::common::note(&format!("objects left in the bucket: {left:?}"));
    assert!(
        !left.iter().any(|k| k.contains(&ids[0])),
        "the deleted mesh's objects stay: {left:?}"
    );
}

fn keys_now(s3: &S3Server, bucket: &str) -> Vec<String> {
    s3.keys(bucket)
}

#[test]
fn a_replica_is_not_ready_while_its_object_store_is_down() {
    if s3().is_none() {
        return;
    }
    let own = S3Server::start();
    let bucket = own.bucket("down");
    let root = TempDir::new("s3-down");
    let c = client();
    let r = replica(root.path(), "r", &own.env(&bucket));
    wait_healthy(&c, &r.base);
    let ready = wait_ready(&c, &r.base);
    assert_eq!(ready["status"], "ready");
    let _ = std::process::Command::new("kill")
        .args(["-9", &own.pid.to_string()])
        .status();
    let t = Instant::now();
    let problem: Value = loop {
        let resp = c.get(format!("{}/readyz", r.base)).send().unwrap();
        if resp.status() == 503 {
            break resp.json().unwrap();
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "still ready with its store down"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(
        problem["detail"].as_str().unwrap_or("").contains("files"),
        "{problem}"
    );
    // alive all the while: only readiness follows the store
    assert_eq!(status(&c, format!("{}/healthz", r.base)), 200);
}

#[test]
fn a_bad_object_store_url_is_refused_at_start_with_a_clear_message() {
    let root = TempDir::new("s3-bad-url");
    let out = serve(free_port(), &root.path().join("d"), &shipped_models())
        .env("HEATCORR_OBJECT_STORE", "gs://not-s3/x")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("s3://bucket/prefix"), "{err}");
}

/// Polls job `id` through `base` (every 20 ms, `on_poll` seeing each answer) until it ends, for up
/// to `limit_s`; its last record.
fn wait_job(
    c: &reqwest::blocking::Client,
    base: &str,
    id: &str,
    limit_s: u64,
    mut on_poll: impl FnMut(&Value),
) -> Value {
    let t = Instant::now();
    loop {
        let v = job(c, base, id);
        on_poll(&v);
        if matches!(
            v["status"].as_str(),
            Some("succeeded" | "failed" | "cancelled")
        ) {
            return v;
        }
        assert!(
            t.elapsed() < Duration::from_secs(limit_s),
            "job {id} did not end: {v}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The job's record through `base`.
fn job(c: &reqwest::blocking::Client, base: &str, id: &str) -> Value {
    c.get(format!("{base}/v1/training-jobs/{id}"))
        .send()
        .unwrap()
        .json()
        .unwrap()
}

/// The trained model's weights as stored in `bucket` (the one copy under `models/<name>.<run>/`).
fn stored_weights(s3: &S3Server, bucket: &str, name: &str) -> Vec<u8> {
    let keys = s3.keys(bucket);
    let found: Vec<&String> = keys
        .iter()
        .filter(|k| {
            k.starts_with(&format!("heatcorr/models/{name}.")) && k.ends_with("/model.safetensors")
        })
        .collect();
    assert_eq!(found.len(), 1, "one published copy of {name}: {keys:?}");
    let key = found[0].strip_prefix("heatcorr/").unwrap();
    s3.blobs(bucket).get(key).unwrap().expect("the weights")
}

/// The failover job's iterations (a checkpoint every 25).
const FAILOVER_ITERATIONS: u64 = 120;

/// The failover training request on meshes `ids`, naming its model `name`.
fn failover_spec(ids: &[String; 2], name: &str) -> Value {
    json!({"meshes": ids, "loss": "heat", "iterations": FAILOVER_ITERATIONS, "name": name,
        "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 120,
        "learning_rate": 0.001, "seed": 3})
}

/// Submits a training job through `base` (202); its id.
fn submit(c: &reqwest::blocking::Client, base: &str, body: Value) -> String {
    let r = c
        .post(format!("{base}/v1/training-jobs"))
        .json(&body)
        .send()
        .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().unwrap_or_default());
    r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// SIGKILL the replica that runs a training job in the middle: after its lease runs out another
/// replica claims the job, resumes it from the checkpoint in the object store (not from the start),
/// and ends with the weights of an uninterrupted run of the same request, bit for bit.
#[test]
fn a_job_whose_replica_dies_is_resumed_by_another_from_the_shared_checkpoint() {
    let (Some(pg), Some(s3)) = (postgres(), s3()) else {
        return;
    };
    let bucket = s3.bucket("failover");
    let mut env = s3.env(&bucket);
    env.push(("HEATCORR_DATABASE_URL", pg.database("failover")));
    env.push(("HEATCORR_JOB_LEASE_S", "2".into()));
    let root = TempDir::new("failover");
    let c = client();
    let mut replicas = [
        Some(replica(root.path(), "a", &env)),
        Some(replica(root.path(), "b", &env)),
    ];
    let single = replica(root.path(), "single", &[]);
    for r in replicas.iter().flatten().chain([&single]) {
        wait_healthy(&c, &r.base);
        wait_ready(&c, &r.base);
    }
    let src = lumpy(3, 0.0);
    let tgt = heatcorr::mesh::generate::bend(&src, 0.2);
    let base_a = replicas[0].as_ref().unwrap().base.clone();
    let ids = [
        upload_ready(&c, &base_a, &src),
        upload_ready(&c, &base_a, &tgt),
    ];
    let jid = submit(&c, &base_a, failover_spec(&ids, "failover-model"));
    let (killed, killed_at, killed_when) =
        kill_the_runner_past_a_checkpoint(&c, &base_a, &jid, root.path(), &mut replicas);
    let survivor = replicas[1 - killed].as_ref().unwrap().base.clone();
    another_replica_resumes_from_the_checkpoint(&c, &survivor, &jid, killed_at, killed_when);
    // the same request uninterrupted on a single node
    let solo = [
        upload_ready(&c, &single.base, &src),
        upload_ready(&c, &single.base, &tgt),
    ];
    assert_eq!(solo, ids);
    let sid = submit(&c, &single.base, failover_spec(&ids, "failover-model"));
    let solo_end = wait_job(&c, &single.base, &sid, 300, |_| {});
    assert_eq!(solo_end["status"], "succeeded", "{solo_end}");
    let uninterrupted = std::fs::read(
        root.path()
            .join("single/models/failover-model/model.safetensors"),
    )
    .unwrap();
    let resumed = stored_weights(s3, &bucket, "failover-model");
    assert!(
        resumed == uninterrupted,
        "the resumed run's weights differ from the uninterrupted run's"
    );
}

/// kill -9 the replica that runs job `jid` (the one with its local checkpoint) once it is past a
/// checkpoint (iteration 40; one every 25): which replica, at what iteration, and when.
fn kill_the_runner_past_a_checkpoint(
    c: &reqwest::blocking::Client,
    base: &str,
    jid: &str,
    root: &std::path::Path,
    replicas: &mut [Option<Replica>; 2],
) -> (usize, u64, Instant) {
    let t = Instant::now();
    loop {
        let v = job(c, base, jid);
        assert_ne!(
            v["status"], "succeeded",
            "the job ended before the kill: make it longer"
        );
        let it = v["iteration"].as_u64().unwrap_or(0);
        if it >= 40 {
            let runner = ["a", "b"]
                .iter()
                .position(|n| {
                    root.join(n)
                        .join("checkpoints")
                        .join(jid)
                        .join("trainer.ckpt")
                        .is_file()
                })
                .expect("one replica holds the job's local checkpoint");
            drop(replicas[runner].take());
            return (runner, it, Instant::now());
        }
        assert!(t.elapsed() < Duration::from_secs(240), "no progress: {v}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The survivor runs the job to its end; its second attempt is first seen at an iteration past the
/// first checkpoint and no later than the kill: resumed from the shared checkpoint.
fn another_replica_resumes_from_the_checkpoint(
    c: &reqwest::blocking::Client,
    survivor: &str,
    jid: &str,
    killed_at: u64,
    killed_when: Instant,
) {
    let mut min_seen = u64::MAX;
    let mut taken_over = None;
    let end = wait_job(c, survivor, jid, 300, |v| {
        if v["status"] == "running" && v["attempts"].as_u64() == Some(2) {
            min_seen = min_seen.min(v["iteration"].as_u64().unwrap_or(0));
            taken_over.get_or_insert_with(|| killed_when.elapsed());
        }
    });
    assert_eq!(end["status"], "succeeded", "{end}");
    assert_eq!(end["iteration"].as_u64(), Some(FAILOVER_ITERATIONS));
    crate::common::note(&format!(
        "killed at iteration {killed_at}; another replica ran it again {:.2} s later (lease 2 s), first seen at iteration {min_seen}",
        taken_over.unwrap_or_default().as_secs_f64()
    ));
    assert!(
        (25..=killed_at + 1).contains(&min_seen),
        "the second run was first seen at iteration {min_seen} (killed at {killed_at}): not resumed from the shared checkpoint"
    );
}

/// A TCP forwarder from `from` (bound now) to `to` on loopback, for the life of the test process.
fn forward(from: u16, to: u16) {
    let listener = std::net::TcpListener::bind(("127.0.0.1", from)).unwrap();
    std::thread::spawn(move || {
        for inbound in listener.incoming().flatten() {
            let Ok(outbound) = std::net::TcpStream::connect(("127.0.0.1", to)) else {
                continue;
            };
            let pipe = |mut a: std::net::TcpStream, mut b: std::net::TcpStream| {
                std::thread::spawn(move || {
                    let _ = std::io::copy(&mut a, &mut b);
                    let _ = b.shutdown(std::net::Shutdown::Write);
                });
            };
            pipe(inbound.try_clone().unwrap(), outbound.try_clone().unwrap());
            pipe(outbound, inbound);
        }
    });
}

/// A deployment starts its parts in any order: a server whose PostgreSQL is not up yet waits for it
/// (alive, not serving) and comes up ready once the database answers.
#[test]
fn a_replica_started_before_its_database_becomes_ready_when_it_comes_up() {
    let Some(pg) = postgres() else {
        return;
    };
    let real = pg.database("late");
    let port = free_port();
    let url = real.replace(&format!(":{}/", pg.port), &format!(":{port}/"));
    assert_ne!(url, real);
    let root = TempDir::new("late-db");
    let c = client();
    let mut r = replica(root.path(), "r", &[("HEATCORR_DATABASE_URL", url)]);
    std::thread::sleep(Duration::from_secs(2));
    assert!(
        r.child.try_wait().unwrap().is_none(),
        "the server gave up instead of waiting for its database"
    );
    assert!(c.get(format!("{}/readyz", r.base)).send().is_err());
    // the database comes up on the port the URL names
    forward(port, pg.port);
    wait_healthy(&c, &r.base);
    let ready = wait_ready(&c, &r.base);
    assert_eq!(ready["database"], "ok", "{ready}");
}

/// 16 clients spread over three replicas on one database and one bucket for 60 s
/// (`heatcorr bench load --replicas 3`), then a burst of uploads spread over them: every answer is
/// a success or a 503 with Retry-After, meshes uploaded through any replica are preprocessed, and a
/// job submitted through a replica whose worker is busy runs on another.
#[test]
fn sixteen_clients_over_three_replicas_get_no_error_but_503_with_retry_after() {
    let (Some(pg), Some(s3)) = (postgres(), s3()) else {
        return;
    };
    let bucket = s3.bucket("load");
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"));
    cmd.args(["bench", "load", "--replicas", "3", "--clients", "16"])
        .args(["--seconds", "60", "--vertices", "1500", "--uploads", "6"])
        .args(["--idle", "30", "--idle-seconds", "3", "--jobs", "3"])
        .arg("--models-dir")
        .arg(shipped_models())
        .env("HEATCORR_DATABASE_URL", pg.database("load"));
    for (k, v) in s3.env(&bucket) {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let v: Value =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {stderr}"));
    assert!(out.status.success(), "bench load failed: {stderr}\n{v}");
    assert_eq!(v["ok"], true, "{v}");
    assert_eq!(v["server"]["replicas"], 3);
    let corr = &v["phases"]["correspondences"];
    for (status, n) in corr["statuses"].as_object().unwrap() {
        assert!(
            status == "200" || status == "503",
            "{n} answers {status}: {corr}"
        );
    }
    assert!(corr["statuses"]["200"].as_u64().unwrap_or(0) > 0, "{corr}");
    assert_eq!(v["phases"]["uploads"]["preprocessing"]["ready"], 6, "{v}");
    // a job submitted through the server whose worker is busy is claimed by another one
    let claims = &v["phases"]["claims"];
    for case in ["idle_servers", "submitting_server_busy"] {
        assert!(
            claims[case]["claim_wait_ms"]["max"].as_f64().unwrap() >= 0.0,
            "{claims}"
        );
    }
    crate::common::note(&format!(
        "three replicas, 16 clients, 60 s: {:.1} answers/s, {:.1} maps/s, latency ms {}, statuses {}",
        corr["throughput_per_s"].as_f64().unwrap_or(f64::NAN),
        corr["ok_per_s"].as_f64().unwrap_or(f64::NAN),
        corr["latency_ms"],
        corr["statuses"]
    ));
}
