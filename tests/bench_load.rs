//! `heatcorr bench load` with tiny settings: the command starts its own server, runs the four phases
//! and prints one JSON object of the documented shape, with no 5xx other than 503 with Retry-After.
//! No timing is asserted (docs/RESULTS.md has the full-size run).

use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn assert_phase_counts(name: &str, p: &Value) {
    let requests = p["requests"].as_u64().unwrap_or(0);
    assert!(requests > 0, "{name}: no requests: {p}");
    let statuses: u64 = p["statuses"]
        .as_object()
        .unwrap_or_else(|| panic!("{name}: no statuses: {p}"))
        .values()
        .map(|n| n.as_u64().unwrap())
        .sum();
    assert_eq!(statuses, requests, "{name}: {p}");
    for key in ["throughput_per_s", "ok_per_s", "wall_s"] {
        assert!(p[key].is_number(), "{name}: no {key}: {p}");
    }
    for key in ["min", "p50", "p99", "max"] {
        assert!(p["latency_ms"][key].is_number(), "{name}: no {key}: {p}");
    }
    for status in p["statuses"].as_object().unwrap().keys() {
        if status != "transport_error" {
            assert!(
                p["latency_ms_by_status"][status]["p50"].is_number(),
                "{name}: {p}"
            );
        }
    }
}

#[test]
fn bench_load_runs_its_four_phases_and_reports_them() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let out = Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .args(["bench", "load", "--vertices", "600", "--clients", "2"])
        .args(["--seconds", "2", "--uploads", "3", "--idle", "20"])
        .args(["--idle-seconds", "2", "--jobs", "2"])
        .arg("--models-dir")
        .arg(&models)
        .output()
        .expect("the heatcorr binary runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bench load failed: {stderr}");
    let v: Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(v["benchmark"], "load");
    assert_eq!(v["ok"], true, "{v}");
    assert_eq!(v["failures"].as_array().map(Vec::len), Some(0), "{v}");
    assert!(v["command"].as_str().unwrap().contains("bench load"));
    assert!(v["machine"]["cores"].as_u64().unwrap() >= 1);
    // the server is a child process: its own peak memory, above a few MB
    assert!(v["server"]["peak_rss_mb"].as_f64().unwrap() > 5.0, "{v}");
    let phases = &v["phases"];
    let corr = &phases["correspondences"];
    assert_phase_counts("correspondences", corr);
    assert!(corr["statuses"]["200"].as_u64().unwrap_or(0) > 0, "{corr}");
    assert_eq!(corr["clients"], 2);
    let up = &phases["uploads"];
    assert_phase_counts("uploads", up);
    assert_eq!(up["requests"], 3);
    assert_eq!(up["distinct_ids"], 3, "{up}");
    assert_eq!(up["preprocessing"]["ready"], 3, "{up}");
    let idle = &phases["idle"];
    assert_eq!(idle["opened"], 20, "{idle}");
    assert_eq!(idle["open_errors"], 0, "{idle}");
    assert_phase_counts("idle client", &idle["concurrent_client"]);
    let claims = &phases["claims"];
    assert_eq!(claims["jobs"], 2, "{claims}");
    assert!(
        claims["idle_servers"]["claim_wait_ms"]["p50"]
            .as_f64()
            .unwrap()
            >= 0.0,
        "{claims}"
    );
    assert!(claims["submitting_server_busy"].is_string(), "{claims}");
    for p in ["correspondences", "uploads", "idle"] {
        assert!(
            phases[p]["server_peak_rss_mb"].as_f64().unwrap() > 0.0,
            "{p}"
        );
    }
}
