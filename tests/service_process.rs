//! The real `heatcorr serve` process: killed (SIGKILL) during a training job and started again on the
//! same data directory, the job resumes from its last checkpoint and succeeds.

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use serde_json::{json, Value};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn spawn(port: u16, data: &std::path::Path, models: &std::path::Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .args(["serve", "--addr", &format!("127.0.0.1:{port}")])
        .arg("--data-dir")
        .arg(data)
        .arg("--models-dir")
        .arg(models)
        .args(["--k", "10", "--shot-radius", "0.25", "--job-workers", "1"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("the heatcorr binary starts")
}

fn wait_healthy(c: &reqwest::blocking::Client, base: &str) {
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(30) {
        if c.get(format!("{base}/healthz"))
            .send()
            .is_ok_and(|r| r.status().is_success())
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("the server did not become healthy");
}

/// A shape with local detail (smooth spheres give features of too low rank).
fn lumpy() -> heatcorr::mesh::TriMesh {
    let mut m = generate::icosphere(3);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.15 * (4.0 * p[0]).sin() * (3.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    m
}

fn job(c: &reqwest::blocking::Client, base: &str, id: &str) -> Option<Value> {
    c.get(format!("{base}/v1/training-jobs/{id}"))
        .send()
        .ok()?
        .json()
        .ok()
}

#[test]
fn killed_during_training_resumes_from_checkpoint_and_succeeds() {
    let root = std::env::temp_dir().join(format!("heatcorr-kill-{}", std::process::id()));
    let (data, models) = (root.join("data"), root.join("models"));
    std::fs::create_dir_all(&models).unwrap();
    let port = free_port();
    let base = format!("http://127.0.0.1:{port}");
    let c = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .unwrap();

    let mut server = spawn(port, &data, &models);
    wait_healthy(&c, &base);
    let src = lumpy();
    let tgt = generate::bend(&src, 0.2);
    let mut ids = Vec::new();
    for m in [&src, &tgt] {
        let r = c
            .post(format!("{base}/v1/meshes"))
            .body(write_mesh(m, Format::Ply))
            .send()
            .unwrap();
        assert_eq!(r.status(), 201);
        let v: Value = r.json().unwrap();
        let id = v["id"].as_str().unwrap().to_string();
        let t = Instant::now();
        loop {
            let v: Value = c
                .get(format!("{base}/v1/meshes/{id}"))
                .send()
                .unwrap()
                .json()
                .unwrap();
            if v["status"] == "ready" {
                break;
            }
            assert_ne!(v["status"], "failed", "{v}");
            assert!(t.elapsed() < Duration::from_secs(60));
            std::thread::sleep(Duration::from_millis(50));
        }
        ids.push(id);
    }
    let iterations = 160;
    let r = c
        .post(format!("{base}/v1/training-jobs"))
        .json(
            &json!({"meshes": ids, "loss": "heat", "iterations": iterations,
            // one t: this test is about the kill and the resume (a switch to t = 0.05 on these coarse
            // shapes has diverged to non-finite features; see the FM-Net issue notes)
            "schedule": [{"from_iteration": 0, "t": 0.1}],
            "vertices_per_step": 120, "learning_rate": 0.001, "seed": 3}),
        )
        .send()
        .unwrap();
    assert_eq!(r.status(), 202);
    let jid = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    // kill -9 once the job is past a checkpoint (every 25 iterations) and before it ends
    let t = Instant::now();
    let killed_at = loop {
        let v = job(&c, &base, &jid).expect("job readable");
        let it = v["iteration"].as_u64().unwrap_or(0);
        assert_ne!(
            v["status"], "succeeded",
            "the job ended before the kill: make it longer"
        );
        if it >= 60 {
            server.kill().unwrap();
            server.wait().unwrap();
            break it;
        }
        assert!(t.elapsed() < Duration::from_secs(240), "no progress: {v}");
        std::thread::sleep(Duration::from_millis(20));
    };

    let mut server = spawn(port, &data, &models);
    wait_healthy(&c, &base);
    let t = Instant::now();
    let mut min_seen = u64::MAX;
    let end = loop {
        let v = job(&c, &base, &jid).expect("the job survived the kill");
        if v["status"] == "running" || v["status"] == "succeeded" {
            min_seen = min_seen.min(v["iteration"].as_u64().unwrap_or(0));
        }
        if v["status"] == "succeeded" || v["status"] == "failed" {
            break v;
        }
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "did not finish: {v}"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    server.kill().ok();
    server.wait().ok();
    assert_eq!(end["status"], "succeeded", "{end}");
    assert_eq!(end["iteration"].as_u64().unwrap(), iterations);
    // resumed from a checkpoint at or after iteration 50, not restarted from 0
    assert!(
        min_seen >= 50 && min_seen <= killed_at + 1,
        "after the restart the job was seen at iteration {min_seen} (killed at {killed_at})"
    );
    assert!(end["model"].is_string(), "{end}");
    // the loss history covers every iteration once, in order, across the kill
    let its: Vec<u64> = end["loss_history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e[0].as_u64().unwrap())
        .collect();
    assert!(
        its.windows(2).all(|w| w[0] < w[1]),
        "history not increasing: {its:?}"
    );
    assert_eq!(its.last().copied(), Some(iterations));
    std::fs::remove_dir_all(&root).ok();
}
