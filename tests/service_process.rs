//! The real `heatcorr serve` process: killed (SIGKILL) during a training job and started again on the
//! same data directory, the job resumes from its last checkpoint and succeeds; killed at several
//! seeded random points of one job, it must end with the uninterrupted run's model, bit for bit.

use heatcorr::mesh::generate;
use serde_json::{json, Value};
use std::process::Child;
use std::time::{Duration, Instant};

use crate::common::{free_port, lumpy, upload_ready, wait_healthy};

fn spawn(port: u16, data: &std::path::Path, models: &std::path::Path) -> Child {
    let mut cmd = crate::common::serve(port, data, models);
    cmd.args(["--k", "10", "--shot-radius", "0.25"]);
    crate::common::spawn_quiet(cmd)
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

    // killed and waited for below on every path that does not fail the test
    #[allow(clippy::zombie_processes, reason = "killed and waited for below")]
    let mut server = spawn(port, &data, &models);
    wait_healthy(&c, &base);
    let src = lumpy(3, 0.0);
    let tgt = generate::bend(&src, 0.2);
    let ids: Vec<String> = [&src, &tgt]
        .iter()
        .map(|m| upload_ready(&c, &base, m))
        .collect();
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

/// A small deterministic generator for the kill points (splitmix64): the seed is printed, and
/// `HEATCORR_KILL_SEED` replays a failure.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn submit(c: &reqwest::blocking::Client, base: &str, spec: &Value) -> String {
    let r = c
        .post(format!("{base}/v1/training-jobs"))
        .json(spec)
        .send()
        .unwrap();
    assert_eq!(r.status(), 202);
    r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// Waits for the job's end (succeeded, failed or cancelled).
fn wait_job(c: &reqwest::blocking::Client, base: &str, jid: &str) -> Value {
    let t = Instant::now();
    loop {
        let v = job(c, base, jid).expect("job readable");
        if v["status"] == "succeeded" || v["status"] == "failed" || v["status"] == "cancelled" {
            return v;
        }
        assert!(
            t.elapsed() < Duration::from_secs(240),
            "did not finish: {v}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn weights_of(data: &std::path::Path, model: &str) -> Vec<u8> {
    std::fs::read(data.join("models").join(model).join("model.safetensors"))
        .expect("the published model's weights")
}

#[test]
fn killed_at_many_random_points_ends_with_the_uninterrupted_model_bit_for_bit() {
    let seed: u64 = std::env::var("HEATCORR_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        });
    println!("kill points from HEATCORR_KILL_SEED={seed}");
    let root = std::env::temp_dir().join(format!("heatcorr-kills-{}", std::process::id()));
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
    let src = lumpy(3, 0.0);
    let tgt = generate::bend(&src, 0.2);
    let ids = vec![upload_ready(&c, &base, &src), upload_ready(&c, &base, &tgt)];
    let iterations: u64 = 130;
    let spec = json!({"meshes": ids, "loss": "heat", "iterations": iterations,
        "schedule": [{"from_iteration": 0, "t": 0.1}],
        "vertices_per_step": 120, "learning_rate": 0.001, "seed": 11});

    // the reference: the same job, uninterrupted, on the same data directory (same stored shapes)
    let reference = wait_job(&c, &base, &submit(&c, &base, &spec));
    assert_eq!(reference["status"], "succeeded", "{reference}");
    let reference_model = reference["model"].as_str().unwrap().to_string();

    // five or more kill points, random but seeded, sorted, within the run
    let mut rng = seed;
    let n_kills = 5 + (splitmix(&mut rng) % 3) as usize;
    let mut points: Vec<u64> = (0..n_kills)
        .map(|_| 1 + splitmix(&mut rng) % (iterations - 5))
        .collect();
    points.sort_unstable();
    println!("kill points (iterations): {points:?}");

    let jid = submit(&c, &base, &spec);
    let t = Instant::now();
    let mut kills = Vec::new();
    for &p in &points {
        loop {
            let v = job(&c, &base, &jid).expect("the job survived the kills");
            assert_ne!(
                v["status"], "failed",
                "failed after kills at {kills:?} (seed {seed}): {v}"
            );
            let it = v["iteration"].as_u64().unwrap_or(0);
            if v["status"] == "succeeded" {
                panic!("the job ended before the kill at {p} (seed {seed}): make it longer");
            }
            if v["status"] == "running" && it >= p {
                server.kill().unwrap();
                server.wait().unwrap();
                kills.push(it);
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(240), "no progress: {v}");
            std::thread::sleep(Duration::from_millis(10));
        }
        server = spawn(port, &data, &models);
        wait_healthy(&c, &base);
    }
    println!("killed at iterations {kills:?}");
    let end = wait_job(&c, &base, &jid);
    server.kill().ok();
    server.wait().ok();
    assert_eq!(end["status"], "succeeded", "seed {seed}: {end}");
    assert_eq!(end["iteration"].as_u64().unwrap(), iterations);
    let model = end["model"].as_str().unwrap();
    let (a, b) = (
        weights_of(&data, &reference_model),
        weights_of(&data, model),
    );
    assert!(
        a == b,
        "seed {seed}, killed at {kills:?}: the resumed model's weights differ from the \
         uninterrupted run's ({} vs {} bytes)",
        a.len(),
        b.len()
    );
    // the loss history is the reference's too
    assert_eq!(
        end["loss_history"], reference["loss_history"],
        "seed {seed}"
    );
    std::fs::remove_dir_all(&root).ok();
}
