//! The load bench's last phase: how long a training job waits in the queue before a server claims
//! it (the job's `started_at` less its `created_at`, both stamped by the servers in milliseconds).
//! Two cases: every server idle, where the submitting server wakes its own worker at once; and,
//! with several servers, the submitting server's worker busy with a long job, where another server
//! claims the job from the shared queue at its next poll.

use super::{exchange, json_body, latency_summary, Phase};
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::time::{Duration, Instant};

/// A job that ends after one step: what it waited for is the claim, not the work.
fn short_job(meshes: &[String; 2], seed: usize) -> Value {
    json!({"meshes": meshes, "loss": "heat", "iterations": 1, "vertices_per_step": 120,
           "schedule": [{"from_iteration": 0, "t": 0.1}], "seed": seed})
}

/// Milliseconds since the epoch of a timestamp in the store's form (`YYYY-MM-DDThh:mm:ss.sssZ`).
fn epoch_ms(t: &str) -> Option<i64> {
    let num = |r: std::ops::Range<usize>| t.get(r)?.parse::<i64>().ok();
    let (y, m, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    let (hh, mm, ss, ms) = (num(11..13)?, num(14..16)?, num(17..19)?, num(20..23)?);
    // days from the civil date (Howard Hinnant's algorithm)
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some((((days * 24 + hh) * 60 + mm) * 60 + ss) * 1000 + ms)
}

fn submit(addr: SocketAddr, body: &Value) -> Result<String, String> {
    let a = exchange(
        addr,
        "POST",
        "/v1/training-jobs",
        Some("application/json"),
        body.to_string().as_bytes(),
        Duration::from_secs(60),
    )?;
    if a.status != 202 {
        return Err(format!(
            "submitting a job to {addr}: HTTP {}: {}",
            a.status,
            String::from_utf8_lossy(&a.body)
        ));
    }
    json_body(&a, "the job")?["id"]
        .as_str()
        .map(String::from)
        .ok_or_else(|| "the job has no id".into())
}

fn job(addr: SocketAddr, id: &str) -> Result<Value, String> {
    let path = format!("/v1/training-jobs/{id}");
    let a = exchange(addr, "GET", &path, None, b"", Duration::from_secs(30))?;
    json_body(&a, "the job")
}

/// Poll job `id` through `addr` until `done` holds of it (at most `limit`).
fn wait_job(
    addr: SocketAddr,
    id: &str,
    limit: Duration,
    done: impl Fn(&Value) -> bool,
) -> Result<Value, String> {
    let start = Instant::now();
    loop {
        let j = job(addr, id)?;
        if done(&j) {
            return Ok(j);
        }
        if start.elapsed() > limit {
            return Err(format!("job {id} after {limit:?}: {}", j["status"]));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn ended(j: &Value) -> bool {
    matches!(
        j["status"].as_str(),
        Some("succeeded" | "failed" | "cancelled")
    )
}

/// How many jobs the server at `addr` runs now (its `/metrics`).
fn running_here(addr: SocketAddr) -> Result<u64, String> {
    let a = exchange(addr, "GET", "/metrics", None, b"", Duration::from_secs(30))?;
    String::from_utf8_lossy(&a.body)
        .lines()
        .find_map(|l| l.strip_prefix("heatcorr_jobs_running_here "))
        .and_then(|n| n.trim().parse::<f64>().ok())
        .map(|n| n as u64)
        .ok_or_else(|| format!("{addr}/metrics has no heatcorr_jobs_running_here"))
}

/// `count` short jobs, one after another, each submitted through `submit_to(i)` once the previous
/// one has ended: each one's wait for its claim, in milliseconds.
fn claim_waits(
    addrs: &[SocketAddr],
    meshes: &[String; 2],
    count: usize,
    submit_to: impl Fn(usize) -> usize,
    failures: &mut Vec<String>,
) -> Vec<f64> {
    let mut waits = Vec::new();
    for i in 0..count {
        let addr = addrs[submit_to(i)];
        let outcome = submit(addr, &short_job(meshes, i))
            .and_then(|id| wait_job(addr, &id, Duration::from_secs(300), ended));
        match outcome {
            Ok(j) if j["status"] == "succeeded" => {
                let t = |k: &str| j[k].as_str().and_then(epoch_ms);
                match (t("created_at"), t("started_at")) {
                    (Some(c), Some(s)) => waits.push((s - c) as f64),
                    _ => failures.push(format!("claims: job {} has no times", j["id"])),
                }
            }
            Ok(j) => failures.push(format!(
                "claims: a job ended {}: {}",
                j["status"], j["error"]
            )),
            Err(e) => failures.push(format!("claims: {e}")),
        }
    }
    waits
}

/// The phase: `count` jobs on an idle set of servers (submitted through each in turn), then, with
/// several servers, `count` jobs submitted through the one that runs a long job.
pub(super) fn claims_phase(addrs: &[SocketAddr], meshes: &[String; 2], count: usize) -> Phase {
    let mut failures = Vec::new();
    let idle = claim_waits(addrs, meshes, count, |i| i % addrs.len(), &mut failures);
    let busy = if addrs.len() > 1 {
        busy_claims(addrs, meshes, count, &mut failures)
    } else {
        json!("one server: a job waits for its only worker")
    };
    Phase {
        report: json!({
            "jobs": count,
            "what": "started_at - created_at of one-step training jobs, each submitted once the previous ended",
            "idle_servers": {"claim_wait_ms": latency_summary(&idle),
                             "submitted_through": "each server in turn"},
            "submitting_server_busy": busy,
        }),
        failures,
    }
}

/// Occupy one server's worker with a long job, submit the short jobs through that server, cancel
/// the long job.
fn busy_claims(
    addrs: &[SocketAddr],
    meshes: &[String; 2],
    count: usize,
    failures: &mut Vec<String>,
) -> Value {
    let mut long = short_job(meshes, 0);
    long["iterations"] = json!(1_000_000);
    let started = submit(addrs[0], &long).and_then(|id| {
        wait_job(addrs[0], &id, Duration::from_secs(300), |j| {
            j["status"] == "running" || ended(j)
        })
        .map(|_| id)
    });
    let id = match started {
        Ok(id) => id,
        Err(e) => {
            failures.push(format!("claims: the long job: {e}"));
            return Value::Null;
        }
    };
    let runner = addrs
        .iter()
        .position(|&a| running_here(a).is_ok_and(|n| n == 1));
    let waits = match runner {
        Some(r) => claim_waits(addrs, meshes, count, |_| r, failures),
        None => {
            failures.push("claims: no server says it runs the long job".into());
            Vec::new()
        }
    };
    let cancel = format!("/v1/training-jobs/{id}/cancel");
    let _ = exchange(
        addrs[0],
        "POST",
        &cancel,
        None,
        b"",
        Duration::from_secs(30),
    );
    if let Err(e) = wait_job(addrs[0], &id, Duration::from_secs(120), ended) {
        failures.push(format!("claims: cancelling the long job: {e}"));
    }
    json!({"claim_wait_ms": latency_summary(&waits),
           "submitted_through": "the server running a long job (claimed by another at its poll of the queue)"})
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, UNIX_EPOCH};

    /// The inverse of the store's own timestamps, over instants from the epoch to past 2100 (leap
    /// years and centuries included), each to the millisecond.
    #[test]
    fn store_timestamps_read_as_epoch_milliseconds() {
        let mut ms: i64 = 0;
        while ms < 4_200_000_000_000 {
            let t =
                heatcorr::service::store::rfc3339(UNIX_EPOCH + Duration::from_millis(ms as u64));
            assert_eq!(super::epoch_ms(&t), Some(ms), "{t}");
            ms += ms / 10 + 3_600_001;
        }
        assert_eq!(super::epoch_ms("not a time"), None);
    }
}
