//! Training jobs through the queue: events, cancel, limits, restart, fine-tuning from a base model,
//! supervised training, model names and progress summaries.

use super::*;

/// Polls a training job until it leaves queued/running; its final view.
fn wait_for_job_end(c: &Client, srv: &TestServer, id: &str, limit: Duration) -> Value {
    poll_job(c, srv, id, "the job's end", limit, |j| {
        j["status"] != "queued" && j["status"] != "running"
    })
}

/// Polls a training job until `pred` holds of its view, for at most `limit`.
fn poll_job(
    c: &Client,
    srv: &TestServer,
    id: &str,
    what: &str,
    limit: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        let j = ok_json(
            c.get(srv.url(&format!("/v1/training-jobs/{id}")))
                .send()
                .unwrap(),
            200,
            "TrainingJob",
        );
        if pred(&j) {
            return j;
        }
        assert!(start.elapsed() < limit, "timed out waiting for {what}: {j}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn wait_job(
    c: &Client,
    srv: &TestServer,
    id: &str,
    what: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    poll_job(c, srv, id, what, Duration::from_secs(30), pred)
}

/// A server with the counting job runner, two ready mesh rows, a queue of at most two waiting jobs,
/// a 2 s request timeout and keep-alive comments every 300 ms; its settings (for a restart) and
/// directories.
fn jobs_server() -> (TestServer, Settings, (TempDir, TempDir)) {
    let (data, models) = (temp_dir("jobs-data"), temp_dir("jobs-models"));
    let mut s = settings(&data, &models);
    s.max_queued_jobs = 2;
    s.request_timeout = Duration::from_secs(2);
    s.events_keep_alive = Duration::from_millis(300);
    let srv = start_with_counting(s.clone());
    ready_mesh_row(&srv, "mesh-a");
    ready_mesh_row(&srv, "mesh-b");
    (srv, s, (data, models))
}

/// A heat-loss training request of `iterations` on the two mesh rows, t decaying halfway.
fn job_body(iterations: u64) -> Value {
    json!({"meshes": ["mesh-a", "mesh-b"], "loss": "heat", "iterations": iterations,
           "schedule": [{"from_iteration": 0, "t": 0.1}, {"from_iteration": iterations / 2, "t": 0.01}],
           "vertices_per_step": 1500, "learning_rate": 0.001, "seed": 1})
}

/// Submit `job_body(iterations)` (202); the job.
fn submit_job(c: &Client, srv: &TestServer, iterations: u64) -> Value {
    ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&job_body(iterations))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    )
}

/// What the trainer does not do is refused, not ignored: supervised training without ground truth,
/// an unknown base model.
#[test]
fn unsupported_training_requests_are_refused() {
    let (srv, _s, _dirs) = jobs_server();
    let c = client();
    let body = job_body;
    // what the trainer does not do is refused, not ignored
    let mut sup = body(100);
    sup["loss"] = json!("supervised");
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&sup)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("ground_truth"),
        "{p}"
    );
    let mut fine = body(100);
    fine["base_model"] = json!("nope");
    problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&fine)
            .send()
            .unwrap(),
        422,
    );
    srv.stop();
}

/// A short job runs to `succeeded`, followed on one connection of server-sent events (its states in
/// order, then the end); a client that saw the end is told to stop, one reconnecting from an earlier
/// state gets the newer ones only; an ended job cannot be cancelled.
#[test]
fn a_short_job_succeeds_followed_through_server_sent_events() {
    let (srv, _s, _dirs) = jobs_server();
    let c = client();
    let body = job_body;
    // a short job to succeeded, followed through server-sent events
    let r = c
        .post(srv.url("/v1/training-jobs"))
        .json(&body(400))
        .send()
        .unwrap();
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let job = ok_json(r, 202, "TrainingJob");
    assert_eq!(job["status"], "queued");
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(loc, format!("/v1/training-jobs/{id}"));
    // one connection, read as the events arrive: the job's states in order, then the end
    let mut stream = sse_open(&c, &srv, &id, None).expect("a stream");
    let first = stream.next_event().expect("the current state at once");
    assert_eq!(
        first.retry,
        Some(1000),
        "the first event sets the retry delay"
    );
    let mut events = vec![first];
    while let Some(e) = stream.next_event() {
        events.push(e);
        assert!(events.len() < 5000);
    }
    let (last, progress) = events.split_last().unwrap();
    assert_eq!(
        last.event, "end",
        "the stream closes after the terminal event"
    );
    assert_eq!(last.data["status"], "succeeded");
    assert_eq!(last.data["iteration"], 400);
    assert!(
        progress.iter().all(|e| e.event == "progress"
            && ["queued", "running"].contains(&e.data["status"].as_str().unwrap())),
        "{progress:?}"
    );
    let iterations: Vec<i64> = events
        .iter()
        .map(|e| e.data["iteration"].as_i64().unwrap())
        .collect();
    assert!(
        iterations.windows(2).all(|w| w[0] <= w[1]),
        "progress is monotone: {iterations:?}"
    );
    let running: BTreeSet<i64> = progress
        .iter()
        .filter(|e| e.data["status"] == "running")
        .map(|e| e.data["iteration"].as_i64().unwrap())
        .collect();
    assert!(
        running.len() >= 2,
        "at least two progress events with increasing iteration while running: {iterations:?}"
    );
    let ids: BTreeSet<&str> = events.iter().map(|e| e.id.as_str()).collect();
    assert_eq!(ids.len(), events.len(), "one event per state");
    // a client that saw the end is told to stop
    assert!(sse_open(&c, &srv, &id, Some(&last.id)).is_none());
    // a client reconnecting from an earlier state gets the newer ones only: here, the end
    let mut again = sse_open(&c, &srv, &id, Some(&progress[0].id)).expect("a stream");
    let e = again.next_event().unwrap();
    assert_eq!((e.event.as_str(), e.id.as_str()), ("end", last.id.as_str()));
    assert!(again.next_event().is_none());
    let done = wait_job(&c, &srv, &id, "succeeded", |j| j["status"] == "succeeded");
    assert_eq!(done["iteration"], 400);
    assert_eq!(done["t"], 0.01, "the heat schedule decayed");
    assert!(!done["loss_history"].as_array().unwrap().is_empty());
    problem(
        c.post(srv.url(&format!("/v1/training-jobs/{id}/cancel")))
            .send()
            .unwrap(),
        409,
    );
    srv.stop();
}

/// A running job cancelled stops where it is.
#[test]
fn a_running_job_is_cancelled_and_stops() {
    let (srv, _s, _dirs) = jobs_server();
    let c = client();
    // cancel a running job
    let long = submit_job(&c, &srv, 1_000_000);
    let long_id = long["id"].as_str().unwrap().to_string();
    wait_job(&c, &srv, &long_id, "running", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() > 0
    });
    let r = ok_json(
        c.post(srv.url(&format!("/v1/training-jobs/{long_id}/cancel")))
            .send()
            .unwrap(),
        200,
        "TrainingJob",
    );
    assert_eq!(r["cancel_requested"], true);
    let cancelled = wait_job(&c, &srv, &long_id, "cancelled", |j| {
        j["status"] == "cancelled"
    });
    let stopped_at = cancelled["iteration"].as_i64().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let later = wait_job(&c, &srv, &long_id, "still", |_| true);
    assert_eq!(
        later["iteration"].as_i64().unwrap(),
        stopped_at,
        "a cancelled job stops"
    );
    srv.stop();
}

/// With one job running and two queued the next is 429 with Retry-After; an event stream on a queued
/// job that does not change sends its state at once, then keep-alive comments, outliving the request
/// timeout until shutdown; a queued job is cancelled at once.
#[test]
fn the_queue_limit_quiet_streams_and_cancelling_a_queued_job() {
    let (srv, _s, _dirs) = jobs_server();
    let c = client();
    let body = job_body;
    // the queue limit: one running, two queued, the next one 429
    let running = submit_job(&c, &srv, 1_000_000);
    let running_id = running["id"].as_str().unwrap().to_string();
    wait_job(&c, &srv, &running_id, "running", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() >= 20
    });
    let q1 = submit_job(&c, &srv, 100);
    let q2 = submit_job(&c, &srv, 100);
    let r = c
        .post(srv.url("/v1/training-jobs"))
        .json(&body(100))
        .send()
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    problem(r, 429);
    // an event stream on a queued job that does not change (the running job holds the only worker):
    // its state at once, then keep-alive comments, and the stream outlives the 2 s request timeout
    let started = Instant::now();
    let mut quiet = sse_open(&c, &srv, q1["id"].as_str().unwrap(), None).expect("a stream");
    let e = quiet.next_event().unwrap();
    assert_eq!(
        (e.event.as_str(), e.data["status"].as_str()),
        ("progress", Some("queued"))
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "no waiting for a change"
    );
    let reader = std::thread::spawn(move || {
        let e = quiet.next_event();
        (e, quiet.comments)
    });
    std::thread::sleep(Duration::from_millis(2600));
    assert!(
        !reader.is_finished(),
        "the stream stays open past the request timeout"
    );
    // a queued job cancelled at once
    let r = ok_json(
        c.post(srv.url(&format!(
            "/v1/training-jobs/{}/cancel",
            q2["id"].as_str().unwrap()
        )))
        .send()
        .unwrap(),
        200,
        "TrainingJob",
    );
    assert_eq!(r["status"], "cancelled");
    srv.stop();
    let (after, comments) = reader.join().unwrap();
    assert!(after.is_none(), "shutdown ends the quiet stream: {after:?}");
    assert!(
        comments >= 3,
        "keep-alive comments on a quiet stream: {comments}"
    );
}

/// After a restart the running job resumes from its checkpoint and the queued one runs; the list
/// shows each job's end.
#[test]
fn a_restart_resumes_the_running_job_from_its_checkpoint_and_runs_the_queued_one() {
    let (srv, s, (data, _models)) = jobs_server();
    let c = client();
    let running_id = submit_job(&c, &srv, 1_000_000)["id"]
        .as_str()
        .unwrap()
        .to_string();
    wait_job(&c, &srv, &running_id, "running", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() >= 20
    });
    let q1 = submit_job(&c, &srv, 100);
    srv.stop();
    // restart: the running job resumes from its checkpoint, the queued one stays queued until run,
    // cancelled jobs stay cancelled
    let parked_at = {
        let store = records_of(&data);
        let j = store.get_job(&running_id).unwrap().unwrap();
        assert_eq!(
            j.status,
            JobStatus::Queued,
            "shutdown checkpoints a running job back into the queue"
        );
        assert!(j.checkpoint.is_some());
        assert_eq!(
            store
                .get_job(q1["id"].as_str().unwrap())
                .unwrap()
                .unwrap()
                .status,
            JobStatus::Queued
        );
        j.iteration
    };
    let srv = start_with_counting(s);
    let resumed = wait_job(&c, &srv, &running_id, "resumed", |j| {
        j["status"] == "running" && j["iteration"].as_i64().unwrap() > parked_at
    });
    assert!(
        resumed["iteration"].as_i64().unwrap() >= parked_at,
        "continues from the checkpoint"
    );
    c.post(srv.url(&format!("/v1/training-jobs/{running_id}/cancel")))
        .send()
        .unwrap();
    wait_job(
        &c,
        &srv,
        q1["id"].as_str().unwrap(),
        "queued job runs after restart",
        |j| j["status"] == "succeeded",
    );
    let list = ok_json(
        c.get(srv.url("/v1/training-jobs")).send().unwrap(),
        200,
        "TrainingJobList",
    );
    let statuses: Vec<_> = list["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["status"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(statuses, ["cancelled", "succeeded"], "{list}");
    srv.stop();
}

#[test]
fn training_job_through_the_queue_registers_a_default_model() {
    let f = train_flow();
    let list = ok_json(
        f.c.get(f.srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(list["default"], "flow-model");
    f.srv.stop();
    std::fs::remove_dir_all(&f.dirs.0).ok();
    std::fs::remove_dir_all(&f.dirs.1).ok();
}

/// A ready mesh row with the given preprocessing parameters (no shape file: only the submission
/// checks read it).
fn ready_mesh_row_with(srv: &TestServer, id: &str, params: Value) {
    ready_mesh_row(srv, id);
    let store = &srv.server.as_ref().unwrap().app().store;
    let mut row = store.get_mesh(id).unwrap().unwrap();
    row.params = params;
    // rewrite the row through the store's own API: delete and insert it again as ready
    assert!(store.delete_mesh(id).unwrap());
    row.status = MeshStatus::Preprocessing;
    store.insert_mesh_if_absent(&row).unwrap();
    store.finish_mesh(id, Ok((json!([]), json!({})))).unwrap();
}

/// || a - b ||_F / || b ||_F of two shapes' learned spectral features.
fn feature_distance(
    a: &heatcorr::correspond::SpectralFeatures,
    b: &heatcorr::correspond::SpectralFeatures,
) -> f64 {
    (&a.coefficients - &b.coefficients).norm_l2() / b.coefficients.norm_l2()
}

/// A default-model server with two ready meshes, for fine-tuning.
struct FineTune {
    srv: TestServer,
    data: TempDir,
    c: Client,
    ma: String,
    mb: String,
}

impl FineTune {
    fn start() -> FineTune {
        let models = crate::common::shipped_models();
        let data = temp_dir("finetune-data");
        let srv = default_model_server(&data, &models, |_| {});
        let c = client();
        let (ma, mb, _) = upload_lumpy_and_bent(&c, &srv);
        FineTune {
            srv,
            data,
            c,
            ma,
            mb,
        }
    }

    /// A two-step training request publishing `name`, fine-tuned from `base` if given.
    fn body(&self, name: &str, base: Option<&str>) -> Value {
        json!({"meshes": [self.ma, self.mb], "loss": "heat", "iterations": 2,
               "schedule": [{"from_iteration": 0, "t": 0.01}], "vertices_per_step": 200,
               "learning_rate": 1e-7, "seed": 3, "name": name, "base_model": base})
    }

    /// Run the training `body` to its end; the job.
    fn run(&self, body: Value) -> Value {
        let job = submit_training(&self.c, &self.srv, &body);
        let id = job["id"].as_str().unwrap().to_string();
        wait_for_job_end(&self.c, &self.srv, &id, Duration::from_secs(300))
    }
}

/// `base_model`: a job fine-tunes from the shipped default model. With two steps at a tiny learning
/// rate its network is nearly the base's (features within 1e-3, relative), while the same job from
/// scratch gives features that are nothing like the base's; the card and the job name the base; a
/// base the meshes do not fit is 422; a base model still needed by a queued job cannot be deleted.
#[test]
fn training_job_fine_tunes_from_a_base_model() {
    let f = FineTune::start();
    let ft = f.run(f.body("ft-model", Some("default")));
    assert_eq!(ft["status"], "succeeded", "{ft}");
    assert_eq!(ft["base_model"], "default");
    let scratch = f.run(f.body("scratch-model", None));
    assert_eq!(scratch["status"], "succeeded", "{scratch}");
    assert_eq!(scratch["base_model"], Value::Null);
    the_registry_names_the_base_and_what_the_run_started_from(&f);
    the_fine_tuned_weights_came_from_the_base(&f);
    f.srv.stop();
}

/// The registry names the base model, in the entry and in the card, with the base's architecture,
/// k, weights digest, run and functional-map solve; a model trained from scratch has none.
fn the_registry_names_the_base_and_what_the_run_started_from(f: &FineTune) {
    let (c, srv) = (&f.c, &f.srv);
    // the registry names the base model, in the entry and in the card
    let m = ok_json(
        c.get(srv.url("/v1/models/ft-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["base_model"], "default", "{m}");
    assert_eq!(m["card"]["base_model"], "default");
    assert_eq!(m["card"]["training"]["base_model"], "default");
    let base_card = ok_json(
        c.get(srv.url("/v1/models/default")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(
        m["card"]["config"], base_card["card"]["config"],
        "the base's architecture"
    );
    assert_eq!(m["card"]["k"], base_card["card"]["k"], "the base's k");
    // and what the run started from: the base's weights and its own run
    assert_eq!(
        m["card"]["train"]["init"]["weights_sha256"], base_card["card"]["weights_sha256"],
        "{m}"
    );
    assert_eq!(
        m["card"]["train"]["init"]["train"],
        base_card["card"]["train"]
    );
    let solve = |card: &Value| {
        card["train"]["weights"]["fmap_orientation"]
            .as_f64()
            .unwrap_or(0.0)
    };
    assert_eq!(
        solve(&m["card"]),
        solve(&base_card["card"]),
        "the base's functional-map solve: {}",
        m["card"]
    );
    eprintln!(
        "fine-tuned with the base's solve weight {}",
        solve(&m["card"])
    );
    let s = ok_json(
        c.get(srv.url("/v1/models/scratch-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(s["base_model"], Value::Null);
    assert!(s["card"]["train"].get("init").is_none(), "{s}");
}

/// The fine-tuned weights came from the base (nearly its features); from scratch, other features.
fn the_fine_tuned_weights_came_from_the_base(f: &FineTune) {
    let (data, ma) = (&f.data, &f.ma);
    // the weights came from the base: nearly its features; from scratch: other features
    let load = |id: &str| heatcorr::fmnet::load_model(&stored_model(data, id)).unwrap();
    let shape =
        heatcorr::shape::Shape::from_bytes(&stored(data, &format!("shapes/{ma}.shape"))).unwrap();
    let feats = |id: &str| heatcorr::correspond::spectral_features(&load(id), &shape).unwrap();
    let (f_base, f_ft, f_scratch) = (feats("default"), feats("ft-model"), feats("scratch-model"));
    let (d_ft, d_scratch) = (
        feature_distance(&f_ft, &f_base),
        feature_distance(&f_scratch, &f_base),
    );
    eprintln!("feature distance to the base: fine-tuned {d_ft:.2e}, from scratch {d_scratch:.2e}");
    assert!(d_ft < 1e-3, "fine-tuned features {d_ft} from the base's");
    assert!(
        d_scratch > 0.1,
        "from-scratch features {d_scratch} from the base's"
    );
}

/// A base the meshes do not fit (too few vertices a step, other preprocessing) or an unknown base is
/// a 422 with the reason.
#[test]
fn bases_the_meshes_do_not_fit_are_422() {
    let f = FineTune::start();
    let (c, srv) = (&f.c, &f.srv);
    let body = |name: &str, base: Option<&str>| f.body(name, base);
    // bases the meshes do not fit: 422 with the reason
    let mut small = body("x", Some("default"));
    small["vertices_per_step"] = json!(50);
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&small)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("vertices_per_step"),
        "{p}"
    );
    let mut other = serde_json::to_value(heatcorr::shape::PreprocessParams::default()).unwrap();
    other["shot_radius"] = json!(0.2);
    ready_mesh_row_with(srv, "other-a", other.clone());
    ready_mesh_row_with(srv, "other-b", other);
    let mut mismatch = body("x", Some("default"));
    mismatch["meshes"] = json!(["other-a", "other-b"]);
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&mismatch)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("preprocessed"),
        "{p}"
    );
    let mut unknown = body("x", Some("no-such-model"));
    unknown["name"] = Value::Null;
    let p = problem(
        c.post(srv.url("/v1/training-jobs"))
            .json(&unknown)
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("unknown base_model"),
        "{p}"
    );
    f.srv.stop();
}

/// A model that a queued job fine-tunes from cannot be deleted until the job is done.
#[test]
fn a_base_model_of_a_queued_job_cannot_be_deleted() {
    let f = FineTune::start();
    let ft = f.run(f.body("ft-model", Some("default")));
    assert_eq!(ft["status"], "succeeded", "{ft}");
    let (c, srv) = (&f.c, &f.srv);
    let body = |name: &str, base: Option<&str>| f.body(name, base);
    // a model that a queued job fine-tunes from cannot be deleted until the job is done
    let mut long = body("long", None);
    long["iterations"] = json!(100000);
    let long = submit_training(c, srv, &long);
    let queued = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .json(&body("ft2", Some("ft-model")))
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let p = problem(
        c.delete(srv.url("/v1/models/ft-model")).send().unwrap(),
        409,
    );
    assert!(p["detail"].as_str().unwrap().contains("base model"), "{p}");
    for j in [&queued, &long] {
        let id = j["id"].as_str().unwrap();
        let r = c
            .post(srv.url(&format!("/v1/training-jobs/{id}/cancel")))
            .send()
            .unwrap();
        assert_eq!(r.status(), 200);
    }
    let qid = queued["id"].as_str().unwrap();
    wait_job(c, srv, qid, "cancelled", |j| j["status"] == "cancelled");
    assert_eq!(
        c.delete(srv.url("/v1/models/ft-model"))
            .send()
            .unwrap()
            .status(),
        204
    );
    f.srv.stop();
}

/// Mean distance from the matched target vertex to the true one (the identity: the meshes are bends
/// of one mesh), over the source vertices, in units of the target's bounding-box diagonal.
fn identity_map_error(map: &[Value], target: &heatcorr::mesh::TriMesh) -> f64 {
    let p = &target.positions;
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for q in p {
        for d in 0..3 {
            lo[d] = lo[d].min(q[d]);
            hi[d] = hi[d].max(q[d]);
        }
    }
    let diag = (0..3).map(|d| (hi[d] - lo[d]).powi(2)).sum::<f64>().sqrt();
    assert_eq!(map.len(), p.len());
    let dist = |a: [f64; 3], b: [f64; 3]| (0..3).map(|d| (a[d] - b[d]).powi(2)).sum::<f64>().sqrt();
    map.iter()
        .enumerate()
        .map(|(i, j)| dist(p[j.as_u64().unwrap() as usize], p[i]))
        .sum::<f64>()
        / (p.len() as f64 * diag)
}

/// The mean error of `model`'s refined map between two held-out meshes (the identity is the truth),
/// over the target's bounding-box diagonal.
fn held_out_error(
    c: &Client,
    srv: &TestServer,
    model: &str,
    (hx_id, hy_id): (&str, &str),
    hy: &heatcorr::mesh::TriMesh,
) -> f64 {
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            // the network's own map refined (the default, zoomout-select, may answer from the
            // SHOT start, which does not depend on the model)
            .json(&json!({"source": hx_id, "target": hy_id, "model": model, "refine": "zoomout"}))
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    identity_map_error(r["map"].as_array().unwrap(), hy)
}

/// A server for supervised training on coarse meshes (SHOT radius 0.25, k = 30).
fn supervised_server() -> (TestServer, (TempDir, TempDir)) {
    let (data, models) = (temp_dir("sup-data"), temp_dir("sup-models"));
    let mut s = settings(&data, &models);
    s.max_body_bytes = 4 << 20;
    s.sync_budget_vertices = 2000;
    s.preprocess.shot_radius = 0.25;
    s.preprocess.k = 30;
    (TestServer::start(s), (data, models))
}

/// A supervised training request on `meshes` with the identity ground truth.
fn supervised_body(meshes: &[String], name: &str, iterations: u64, lr: f64) -> Value {
    json!({"meshes": meshes, "loss": "supervised", "ground_truth": "identity",
           "iterations": iterations, "schedule": [{"from_iteration": 0, "t": 0.05}],
           "vertices_per_step": 640, "learning_rate": lr, "seed": 5, "name": name})
}

/// Supervised training is refused, before any job runs, without a ground truth, on meshes of two
/// vertex counts, and on meshes whose repair changed the vertex order (an unreferenced vertex).
#[test]
fn supervised_requests_need_a_ground_truth_and_one_vertex_order() {
    let (srv, _dirs) = supervised_server();
    let c = client();
    let base = lumpy(3);
    let upload = |m: &heatcorr::mesh::TriMesh| upload_ready(&c, &srv, off_text(m));
    let ids = vec![
        upload(&base),
        upload(&heatcorr::mesh::generate::bend(&base, 0.3)),
    ];
    let body = supervised_body;
    let post = |b: &Value| c.post(srv.url("/v1/training-jobs")).json(b).send().unwrap();
    let mut none = body(&ids, "x", 10, 1e-3);
    none.as_object_mut().unwrap().remove("ground_truth");
    let p = problem(post(&none), 422);
    assert!(
        p["detail"].as_str().unwrap().contains("ground_truth"),
        "{p}"
    );
    let coarse = upload(&lumpy(2));
    let p = problem(
        post(&body(&[ids[0].clone(), coarse.clone()], "x", 10, 1e-3)),
        422,
    );
    let d = p["detail"].as_str().unwrap();
    assert!(d.contains("one vertex count") && d.contains(&coarse), "{p}");
    // an unreferenced vertex: same count on both, but repair removes it, so the order map is not
    // the identity
    let mut loose = base.clone();
    loose.positions.push([3.0, 3.0, 3.0]);
    let (la, lb) = (
        upload(&loose),
        upload(&heatcorr::mesh::generate::bend(&loose, 0.4)),
    );
    let p = problem(post(&body(&[la.clone(), lb], "x", 10, 1e-3)), 422);
    let d = p["detail"].as_str().unwrap();
    assert!(d.contains("in their order") && d.contains(&la), "{p}");

    srv.stop();
}

/// Loss `supervised` with `"ground_truth": "identity"`: bends of one mesh (vertex i the same point on
/// each, uploaded as OFF so repair keeps the order) train through the queue to `succeeded` and
/// register a model. The ground truth is used: the soft-error loss falls (to below 0.85 of its start
/// and of the same job's whose meshes carry a wrong ground truth: each vertex-permuted, so vertex i
/// is another point on every mesh, a labelling no network can fit), and on a held-out pair of bends
/// inside the training range the supervised model's mean error is below 0.8 of the same job's start
/// (the same seed's initial network, one step at a vanishing learning rate) and of the wrong-truth
/// model. Measured (2 shared cores): loss 0.390 -> 0.295 vs 0.426 -> 0.421; held-out error 0.210 vs
/// 0.363 (untrained) and 0.350 (wrong truth) of the bounding-box diagonal. A held-out bend outside
/// the training range (-0.9) did not separate after 100 steps on 4 shapes (0.32 / 0.37 / 0.30).
/// Without ground_truth, with another vertex count, or with a mesh whose preprocessing changed the
/// vertex order: 422 naming the reason.
#[test]
fn supervised_training_uses_the_identity_ground_truth() {
    let (srv, (data, models)) = supervised_server();
    let c = client();
    let t0 = Instant::now();
    let m = upload_supervised_meshes(&c, &srv, t0);
    let (sup, bad) = train_on_the_truth_from_the_start_and_on_a_wrong_truth(&c, &srv, &m);
    eprintln!("[{:.1}s] trained", t0.elapsed().as_secs_f64());
    let error = |model: &str| held_out_error(&c, &srv, model, (&m.hx_id, &m.hy_id), &m.hy);
    let (e_sup, e_start, e_wrong) = (
        error("sup-model"),
        error("start-model"),
        error("wrong-model"),
    );
    let (s0, s1) = first_and_last_20_losses(&sup);
    let (w0, w1) = first_and_last_20_losses(&bad);
    eprintln!(
        "soft-error loss, mean of the first and last 20 steps: supervised {s0:.4} -> {s1:.4}, wrong ground truth {w0:.4} -> {w1:.4}"
    );
    eprintln!(
        "held-out mean error / bbox diagonal: supervised {e_sup:.4}, untrained {e_start:.4}, wrong ground truth {e_wrong:.4}"
    );
    srv.stop();
    std::fs::remove_dir_all(&data).ok();
    std::fs::remove_dir_all(&models).ok();
    // consistent labels can be fitted, inconsistent ones cannot
    assert!(s1 < 0.85 * s0, "supervised loss {s0} -> {s1}");
    assert!(
        s1 < 0.85 * w1,
        "supervised loss {s1} vs wrong ground truth {w1}"
    );
    assert!(
        e_sup < 0.8 * e_start,
        "supervised {e_sup} vs untrained {e_start}"
    );
    assert!(
        e_sup < 0.8 * e_wrong,
        "supervised {e_sup} vs wrong ground truth {e_wrong}"
    );
}

/// The supervised test's uploads: bends of one mesh (vertex i the same point on each, as OFF so
/// repair keeps the order), the same bends each relabelled by its own permutation (a wrong ground
/// truth), and two other bends held out.
struct SupervisedMeshes {
    ids: Vec<String>,
    wrong: Vec<String>,
    hx_id: String,
    hy_id: String,
    hy: heatcorr::mesh::TriMesh,
}

fn upload_supervised_meshes(c: &Client, srv: &TestServer, t0: Instant) -> SupervisedMeshes {
    let base = lumpy(3);
    let n = base.n_vertices();
    let upload = |m: &heatcorr::mesh::TriMesh| upload_ready(c, srv, off_text(m));
    let angles = [-0.6, -0.2, 0.3, 0.7];
    let train: Vec<heatcorr::mesh::TriMesh> = angles
        .iter()
        .map(|&a| heatcorr::mesh::generate::bend(&base, a))
        .collect();
    let ids: Vec<String> = train.iter().map(upload).collect();
    // wrong ground truth: every training mesh relabelled by its own permutation
    let wrong: Vec<String> = train
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let step = [37u32, 101, 211, 307][k];
            let perm: Vec<u32> = (0..n as u32)
                .map(|i| (i * step + 5 * k as u32) % n as u32)
                .collect();
            assert_eq!(perm.iter().collect::<BTreeSet<_>>().len(), n);
            let faces: Vec<usize> = (0..m.n_faces()).collect();
            upload(&heatcorr::mesh::generate::permuted(m, &perm, &faces))
        })
        .collect();
    // held out: two other bends
    let (hx, hy) = (
        heatcorr::mesh::generate::bend(&base, -0.4),
        heatcorr::mesh::generate::bend(&base, 0.5),
    );
    let (hx_id, hy_id) = (upload(&hx), upload(&hy));
    eprintln!(
        "[{:.1}s] uploaded {n}-vertex meshes",
        t0.elapsed().as_secs_f64()
    );
    SupervisedMeshes {
        ids,
        wrong,
        hx_id,
        hy_id,
        hy,
    }
}

/// Three runs to `succeeded`: `sup-model` on the identity truth (100 steps; its job and its model's
/// card record the supervised loss and the ground truth), `start-model` (the same seed's initial
/// network: one step at a vanishing learning rate), and `wrong-model` on the wrong truth. The
/// supervised and the wrong-truth jobs' final views.
fn train_on_the_truth_from_the_start_and_on_a_wrong_truth(
    c: &Client,
    srv: &TestServer,
    m: &SupervisedMeshes,
) -> (Value, Value) {
    let body = supervised_body;
    let post = |b: &Value| c.post(srv.url("/v1/training-jobs")).json(b).send().unwrap();
    let run = |b: Value| -> Value {
        let job = ok_json(post(&b), 202, "TrainingJob");
        let id = job["id"].as_str().unwrap().to_string();
        wait_for_job_end(c, srv, &id, Duration::from_secs(600))
    };
    let iterations: u64 = 100;
    let lr = 1e-3;
    let sup = run(body(&m.ids, "sup-model", iterations, lr));
    assert_eq!(sup["status"], "succeeded", "{sup}");
    assert_eq!(sup["model"], "sup-model");
    assert_eq!(sup["spec"]["ground_truth"], "identity");
    let card = ok_json(
        c.get(srv.url("/v1/models/sup-model")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(card["card"]["training"]["loss"], "supervised");
    assert_eq!(card["card"]["training"]["ground_truth"], "identity");
    let start = run(body(&m.ids, "start-model", 1, 1e-9));
    assert_eq!(start["status"], "succeeded", "{start}");
    let bad = run(body(&m.wrong, "wrong-model", iterations, lr));
    assert_eq!(bad["status"], "succeeded", "{bad}");
    (sup, bad)
}

/// The mean loss of a job's first 20 and of its last 20 recorded steps.
fn first_and_last_20_losses(job: &Value) -> (f64, f64) {
    let mean = |h: &[Value]| h.iter().map(|p| p[1].as_f64().unwrap()).sum::<f64>() / h.len() as f64;
    let h = job["loss_history"].as_array().unwrap();
    (mean(&h[..20]), mean(&h[h.len() - 20..]))
}

#[test]
fn a_training_job_never_takes_a_published_or_reserved_name() {
    let (data, models) = (temp_dir("names-data"), temp_dir("names-models"));
    shipped_model(&models, "plain");
    let srv = start_with_counting(settings(&data, &models));
    let c = client();
    ready_mesh_row(&srv, "mesh-a");
    ready_mesh_row(&srv, "mesh-b");
    let body = |name: &str| {
        json!({"meshes": ["mesh-a", "mesh-b"], "loss": "heat", "iterations": 100000, "name": name,
               "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 1500,
               "learning_rate": 0.001, "seed": 1})
    };
    let post = |b: Value| {
        c.post(srv.url("/v1/training-jobs"))
            .json(&b)
            .send()
            .unwrap()
    };
    for taken in ["plain", "default"] {
        let p = problem(post(body(taken)), 409);
        assert!(p["detail"].as_str().unwrap().contains(taken), "{p}");
    }
    // a name a queued or running job will publish is taken too
    let job = ok_json(post(body("fresh")), 202, "TrainingJob");
    problem(post(body("fresh")), 409);
    let jobs: Value = c
        .get(srv.url("/v1/training-jobs"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(jobs["jobs"].as_array().unwrap().len(), 1, "{jobs}");
    // the published model's files are untouched
    assert_eq!(
        stored(
            &data,
            &format!("{}/weights.safetensors", model_key(&data, "plain"))
        ),
        b"not real weights"
    );
    c.post(srv.url(&format!(
        "/v1/training-jobs/{}/cancel",
        job["id"].as_str().unwrap()
    )))
    .send()
    .unwrap();
    srv.stop();
}

/// A runner that reports `spec.iterations` iterations at once (a loss each, a checkpoint every 1000),
/// then holds the job running until it is cancelled (at most 60 s).
struct BurstRunner;

impl JobRunner for BurstRunner {
    fn run(&self, ctx: &JobContext) -> Result<Outcome, String> {
        let n = ctx.job.spec["iterations"].as_u64().unwrap();
        for i in 1..=n {
            (ctx.progress)(Progress {
                iteration: i,
                t: Some(0.1),
                loss: Some(1.0 / (i as f64 + 0.37)),
                iterations_per_second: Some(1000.0),
                eta_seconds: Some((n - i) as f64 / 1000.0),
                checkpoint: (i % 1000 == 0).then(|| format!("checkpoints/{}/c{i}", ctx.job.id)),
            });
        }
        let start = Instant::now();
        while !ctx.cancel.load(Ordering::SeqCst) && start.elapsed() < Duration::from_secs(60) {
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(Outcome::Stopped)
    }
}

#[test]
fn progress_events_carry_a_bounded_loss_summary_and_the_job_the_whole_history() {
    let (data, models) = (temp_dir("summary-data"), temp_dir("summary-models"));
    let mut runners: HashMap<String, Arc<dyn JobRunner>> = HashMap::new();
    runners.insert("training".into(), Arc::new(BurstRunner));
    let srv = TestServer::start_with_runners(settings(&data, &models), runners);
    let c = client();
    ready_mesh_row(&srv, "mesh-a");
    ready_mesh_row(&srv, "mesh-b");
    let n = 10_000u64;
    let body = json!({"meshes": ["mesh-a", "mesh-b"], "loss": "heat", "iterations": n,
                      "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 1500,
                      "learning_rate": 0.001, "seed": 1});
    let job = submit_training(&c, &srv, &body);
    let id = job["id"].as_str().unwrap().to_string();
    // the job's GET: the whole history (written with the checkpoint at the last iteration)
    let j = wait_job(&c, &srv, &id, "every iteration", |j| {
        j["status"] == "running" && j["loss_history"].as_array().unwrap().len() as u64 == n
    });
    let whole = j["loss_history"].as_array().unwrap().clone();
    assert_eq!(j["loss_summary"]["points"], n);

    // a progress event: the summary only, its size bounded whatever the run's length
    let mut sse = sse_open(&c, &srv, &id, None).expect("a stream");
    let e = sse.next_event().unwrap();
    assert_eq!(e.event, "progress");
    let size = e.data.to_string().len();
    let whole_size = Value::Array(whole.clone()).to_string().len();
    assert!(
        whole_size > 200_000,
        "the whole history is {whole_size} bytes"
    );
    assert!(size < 16_000, "a progress event of {size} bytes");
    assert!(e.data.get("loss_history").is_none(), "{}", e.data);
    let summary = &e.data["loss_summary"];
    assert_eq!(summary["points"], n);
    let recent = summary["recent"].as_array().unwrap();
    assert_eq!(recent.len(), 100);
    assert_eq!(recent[..], whole[whole.len() - 100..]);
    let down = summary["downsampled"].as_array().unwrap();
    assert!(down.len() <= 200 && down.len() >= 100, "{}", down.len());
    assert_eq!(down.first(), whole.first());
    assert_eq!(down.last(), whole.last());
    let its: Vec<u64> = down.iter().map(|p| p[0].as_u64().unwrap()).collect();
    assert!(its.windows(2).all(|w| w[0] < w[1]), "{its:?}");
    drop(sse);

    // ?history=full: the events carry the whole history too; anything else is 422
    let r = c
        .get(srv.url(&format!("/v1/training-jobs/{id}/events?history=full")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    use std::io::BufRead as _;
    let mut full = SseReader {
        lines: std::io::BufReader::new(r).lines(),
        comments: 0,
    };
    let e = full.next_event().unwrap();
    assert_eq!(e.data["loss_history"].as_array().unwrap().len() as u64, n);
    drop(full);
    problem(
        c.get(srv.url(&format!("/v1/training-jobs/{id}/events?history=all")))
            .send()
            .unwrap(),
        422,
    );
    // a list carries summaries only
    let list = ok_json(
        c.get(srv.url("/v1/training-jobs")).send().unwrap(),
        200,
        "TrainingJobList",
    );
    assert!(list["jobs"][0].get("loss_history").is_none());
    assert_eq!(list["jobs"][0]["loss_summary"]["points"], n);
    ok_json(
        c.post(srv.url(&format!("/v1/training-jobs/{id}/cancel")))
            .send()
            .unwrap(),
        200,
        "TrainingJob",
    );
    wait_job(&c, &srv, &id, "cancelled", |j| j["status"] == "cancelled");
    srv.stop();
}
