//! Model resolution from anywhere: `match`, `preprocess --out` and `serve` run from an empty
//! directory use the default model built into the binary; `--model NAME|DIR`, `HEATCORR_MODEL` and
//! `HEATCORR_MODELS_DIR` pick models on disk; an unknown model is a one-line error. And the one
//! refinement default of `match --help` and openapi.yaml.

use crate::common::TempDir;
use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The binary run in `dir` with no model variables from the caller's environment.
fn bin_in(dir: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_heatcorr"));
    c.current_dir(dir)
        .env_remove("HEATCORR_MODEL")
        .env_remove("HEATCORR_MODELS_DIR");
    c
}

fn empty_dir(tag: &str) -> TempDir {
    TempDir::new(&format!("models-{tag}-{}", uuid::Uuid::new_v4().simple()))
}

/// Two meshes of 642 vertices with local detail, written into `dir` as a.off and b.off.
fn pair(dir: &Path) {
    let mut m = generate::icosphere(3);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.15 * (4.0 * p[0]).sin() * (3.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    std::fs::write(dir.join("a.off"), write_mesh(&m, Format::Off)).unwrap();
    let bent = generate::bend(&m, 0.4);
    std::fs::write(dir.join("b.off"), write_mesh(&bent, Format::Off)).unwrap();
}

fn ok(o: Output) -> Output {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    o
}

/// A failure whose standard error is one line, without a panic; that line.
fn one_line_error(o: Output) -> String {
    assert!(!o.status.success(), "expected a failure");
    let err = String::from_utf8_lossy(&o.stderr).trim_end().to_string();
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.lines().count(), 1, "not one line: {err}");
    err
}

/// `heatcorr match a.off b.off --out map.txt` in `dir` with `extra` arguments and environment.
fn match_map(dir: &Path, extra: &[&str], env: &[(&str, &Path)]) -> String {
    let mut c = bin_in(dir);
    c.args(["match", "a.off", "b.off", "--out", "map.txt"])
        .args(extra);
    for (k, v) in env {
        c.env(k, v);
    }
    ok(c.output().unwrap());
    std::fs::read_to_string(dir.join("map.txt")).unwrap()
}

#[test]
fn match_from_an_empty_directory_uses_the_built_in_default() {
    crate::common::shipped_models();
    let tmp = empty_dir("match");
    pair(&tmp.0);
    // the command, with no models directory anywhere near
    let built_in = match_map(&tmp.0, &[], &[]);
    assert_eq!(built_in.lines().count(), 642);
    // the same map from the model on disk, named by its directory
    let on_disk = match_map(
        &tmp.0,
        &["--model", repo().join("models/default").to_str().unwrap()],
        &[],
    );
    assert_eq!(built_in, on_disk);
    // the name `default` through HEATCORR_MODELS_DIR, and through --models-dir
    let models = repo().join("models");
    let by_env = match_map(
        &tmp.0,
        &["--model", "default"],
        &[("HEATCORR_MODELS_DIR", &models)],
    );
    assert_eq!(built_in, by_env);
    let by_flag = match_map(
        &tmp.0,
        &[
            "--model",
            "default",
            "--models-dir",
            models.to_str().unwrap(),
        ],
        &[],
    );
    assert_eq!(built_in, by_flag);
    // and with --json the report names the model it used
    let o = ok(bin_in(&tmp.0)
        .args(["match", "a.off", "b.off", "--refine", "none", "--json"])
        .output()
        .unwrap());
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["model"], "default (built in)", "{j}");
}

#[test]
fn named_models_come_from_the_models_directory_and_unknown_ones_are_one_line_errors() {
    crate::common::shipped_models();
    let tmp = empty_dir("names");
    pair(&tmp.0);
    let models = repo().join("models");
    let plain_by_name = match_map(
        &tmp.0,
        &["--model", "plain", "--refine", "none"],
        &[("HEATCORR_MODELS_DIR", &models)],
    );
    let plain_by_dir = match_map(
        &tmp.0,
        &["--refine", "none"],
        &[("HEATCORR_MODEL", &models.join("plain"))],
    );
    assert_eq!(plain_by_name, plain_by_dir);
    // `plain` is no built-in model: without a models directory it is unknown
    let err = one_line_error(
        bin_in(&tmp.0)
            .args(["match", "a.off", "b.off", "--model", "plain"])
            .output()
            .unwrap(),
    );
    assert!(err.contains("unknown model 'plain'"), "{err}");
    let err = one_line_error(
        bin_in(&tmp.0)
            .args(["match", "a.off", "b.off", "--model", "nosuch"])
            .env("HEATCORR_MODELS_DIR", &models)
            .output()
            .unwrap(),
    );
    assert!(err.contains("unknown model 'nosuch'"), "{err}");
    // a directory that holds no model
    let err = one_line_error(
        bin_in(&tmp.0)
            .args(["match", "a.off", "b.off", "--model", "./"])
            .output()
            .unwrap(),
    );
    assert!(err.contains("not a model directory"), "{err}");
    let err = one_line_error(
        bin_in(&tmp.0)
            .args(["eval", "--pairs", "p.txt", "--model", "nosuch"])
            .output()
            .unwrap(),
    );
    assert!(err.contains("unknown model 'nosuch'"), "{err}");
}

#[test]
fn preprocess_out_keeps_the_built_in_models_features_or_fails() {
    crate::common::shipped_models();
    let tmp = empty_dir("preprocess");
    pair(&tmp.0);
    let o = ok(bin_in(&tmp.0)
        .args(["preprocess", "a.off", "--json", "--out", "a.hcs"])
        .output()
        .unwrap());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["network_features"], "default (built in)", "{v}");
    let shape =
        heatcorr::shape::Shape::from_bytes(&std::fs::read(tmp.0.join("a.hcs")).unwrap()).unwrap();
    assert!(shape.network_features.is_some());
    // features that cannot be computed are an error, not a shape written without them
    let err = one_line_error(
        bin_in(&tmp.0)
            .args(["preprocess", "a.off", "--k", "40", "--out", "small.hcs"])
            .output()
            .unwrap(),
    );
    assert!(err.contains("--no-features"), "{err}");
    assert!(!tmp.0.join("small.hcs").exists());
    let err = one_line_error(
        bin_in(&tmp.0)
            .args(["preprocess", "a.off", "--out", "x.hcs"])
            .env("HEATCORR_MODEL", "nosuch")
            .output()
            .unwrap(),
    );
    assert!(err.contains("unknown model 'nosuch'"), "{err}");
    assert!(!tmp.0.join("x.hcs").exists());
}

#[test]
fn serve_from_an_empty_directory_lists_the_built_in_default() {
    let tmp = empty_dir("serve");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = bin_in(&tmp.0)
        .args(["serve", "--addr", &format!("127.0.0.1:{port}")])
        .env_remove("HEATCORR_DATA_DIR")
        .env_remove("HEATCORR_CONFIG")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let c = reqwest::blocking::Client::new();
    let base = format!("http://127.0.0.1:{port}");
    let t = Instant::now();
    let mut models = None;
    while t.elapsed() < Duration::from_secs(60) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("serve exited early: {status}");
        }
        if let Ok(r) = c.get(format!("{base}/v1/models")).send() {
            if r.status().is_success() {
                models = r.json::<serde_json::Value>().ok();
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    // the container's HEALTHCHECK: readiness at the address the server was given (an unspecified
    // host probed on loopback), and a clear failure where nothing listens
    let health = |addr: &str| {
        bin_in(&tmp.0)
            .arg("healthcheck")
            .env("HEATCORR_ADDR", addr)
            .env_remove("HEATCORR_HEALTHCHECK_URL")
            .output()
            .unwrap()
    };
    let start = Instant::now();
    while !health(&format!("0.0.0.0:{port}")).status.success() {
        assert!(start.elapsed() < Duration::from_secs(30), "never ready");
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = child.kill();
    let _ = child.wait();
    let down = health(&format!("127.0.0.1:{port}"));
    assert!(!down.status.success());
    assert_eq!(
        String::from_utf8_lossy(&down.stderr).trim().lines().count(),
        1
    );
    let models = models.expect("the server answers GET /v1/models");
    let list = models["models"].as_array().expect("a model list");
    let ids: Vec<&str> = list.iter().filter_map(|m| m["id"].as_str()).collect();
    assert_eq!(ids, ["default"], "{models}");
    // written into the data directory as a shipped model's files are
    let copy = tmp.0.join("heatcorr-data/models/default");
    assert!(copy.join("card.json").is_file() && copy.join("model.safetensors").is_file());
    heatcorr::fmnet::load_model(&copy).unwrap();
}

#[test]
fn match_and_the_service_default_to_the_same_refinement() {
    let name = heatcorr::correspond::DEFAULT_REFINE.name();
    let o = ok(bin_in(repo()).args(["match", "--help"]).output().unwrap());
    let help = String::from_utf8_lossy(&o.stdout);
    let at = help
        .find("--refine <REFINE>")
        .expect("--refine in the help");
    let next = help[at + 2..]
        .find("\n      --")
        .map_or(help.len(), |i| at + 2 + i);
    assert!(
        help[at..next].contains(&format!("[default: {name}]")),
        "{}",
        &help[at..next]
    );
    // openapi.yaml: every refine property that states a default states this one
    let spec: serde_json::Value =
        serde_yaml_ng::from_str(&std::fs::read_to_string(repo().join("openapi.yaml")).unwrap())
            .unwrap();
    let mut defaults = Vec::new();
    fn walk(v: &serde_json::Value, out: &mut Vec<serde_json::Value>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, x) in m {
                    if k == "refine" {
                        if let Some(d) = x.get("default") {
                            out.push(d.clone());
                        }
                    }
                    walk(x, out);
                }
            }
            serde_json::Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
            _ => {}
        }
    }
    walk(&spec, &mut defaults);
    assert!(
        !defaults.is_empty(),
        "openapi.yaml states no refine default"
    );
    assert!(
        defaults.iter().all(|d| d == name),
        "openapi.yaml's refine defaults {defaults:?}, the code's {name}"
    );
}
