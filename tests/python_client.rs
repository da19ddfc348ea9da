//! The Python client (`clients/python`) against the real `heatcorr serve` built with this test: its own
//! tests (`clients/python/tests`, pytest) run with HEATCORR_BIN set to this build's binary and the
//! client imported from the source tree. Without python3, numpy or pytest the test prints a SKIP line;
//! under CI (`CI=true`) it fails instead (.ci/run installs them).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The longest the Python tests may take (they need well under a minute on 2 cores).
const LIMIT: Duration = Duration::from_secs(300);

fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1")
}

#[test]
fn python_client_tests_pass_against_the_real_server() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let client = root.join("clients").join("python");
    let probe = Command::new("python3")
        .args(["-c", "import numpy, pytest"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output();
    let missing = match &probe {
        Err(e) => Some(format!("python3 cannot be run ({e})")),
        Ok(o) if !o.status.success() => Some(format!(
            "python3 lacks numpy or pytest: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Ok(_) => None,
    };
    if let Some(why) = missing {
        if in_ci() {
            panic!("{why}; CI must install them (python3 -m pip install numpy pytest ./clients/python)");
        }
        eprintln!(
            "SKIP python_client: {why} (python3 -m pip install numpy pytest ./clients/python)"
        );
        return;
    }
    let python_path = match std::env::var_os("PYTHONPATH") {
        Some(p) if !p.is_empty() => {
            let mut paths = vec![client.clone()];
            paths.extend(std::env::split_paths(&p));
            std::env::join_paths(paths).unwrap()
        }
        _ => client.clone().into_os_string(),
    };
    let start = Instant::now();
    let mut cmd = Command::new("python3");
    cmd.args(["-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider"])
        .arg(client.join("tests"))
        .current_dir(root)
        .env("HEATCORR_BIN", env!("CARGO_BIN_EXE_heatcorr"))
        .env("HEATCORR_MODELS_DIR", root.join("models"))
        // the client under test is the source tree's, not one installed earlier
        .env("PYTHONPATH", python_path)
        .env("PYTHONDONTWRITEBYTECODE", "1");
    let (status, out, err) = crate::common::run_until(cmd, start + LIMIT, "python3");
    let Some(status) = status else {
        panic!("the Python client's tests ran past {LIMIT:?}:\n{out}\n{err}");
    };
    eprintln!(
        "python client tests: {:.1} s\n{out}{err}",
        start.elapsed().as_secs_f64()
    );
    assert!(status.success(), "pytest failed ({status}):\n{out}\n{err}");
    // a skipped test here would be a test that did not run (HEATCORR_BIN is set)
    assert!(
        !out.contains("skipped"),
        "the Python client's tests skipped something:\n{out}"
    );
    assert!(out.contains("passed"), "no test ran:\n{out}");
}
