//! CLI arguments checked before the work: `--out` (and `--view`, `--plot`, `--save-model`) in a
//! directory that is missing or not writable fails at once with one line (before the inputs are even
//! read), and `serve --addr` takes host names.

use crate::common::TempDir;
use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_heatcorr"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("HEATCORR_MODEL")
        .env_remove("HEATCORR_ADDR");
    c
}

fn temp(tag: &str) -> TempDir {
    TempDir::new(&format!("cli-{tag}"))
}

/// The command fails with exactly one line on standard error that contains each of `wanted`.
fn fails_with_one_line(c: &mut Command, wanted: &[&str]) -> String {
    let t = Instant::now();
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "succeeded: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for w in wanted {
        assert!(err.contains(w), "'{w}' not in: {err}");
    }
    assert!(t.elapsed() < Duration::from_secs(20), "{:?}", t.elapsed());
    err
}

#[test]
fn out_in_a_missing_directory_fails_before_any_work() {
    let d = temp("out");
    let mesh = d.0.join("a.off");
    std::fs::write(&mesh, write_mesh(&generate::icosphere(3), Format::Off)).unwrap();
    let missing = d.0.join("no-such-dir").join("x.npy");
    let m = missing.to_str().unwrap();
    // the inputs need not even exist: --out is checked first
    fails_with_one_line(
        bin().args(["match", "nowhere-a.off", "nowhere-b.off", "--out", m]),
        &["no-such-dir"],
    );
    fails_with_one_line(
        bin()
            .args(["match"])
            .arg(&mesh)
            .arg(&mesh)
            .args(["--out", m]),
        &["no-such-dir"],
    );
    fails_with_one_line(
        bin().args(["preprocess"]).arg(&mesh).args(["--out", m]),
        &["no-such-dir"],
    );
    // a file where the directory should be, and a directory as the output
    let file_dir = mesh.join("x.npy");
    fails_with_one_line(
        bin()
            .args(["preprocess"])
            .arg(&mesh)
            .arg("--out")
            .arg(&file_dir),
        &["not a directory"],
    );
    fails_with_one_line(
        bin().args(["preprocess"]).arg(&mesh).arg("--out").arg(&d.0),
        &["is a directory"],
    );
    // the other outputs: the viewer page, the plot, a trained or fine-tuned model's directory
    fails_with_one_line(
        bin().args(["match", "nowhere-a.off", "nowhere-b.off", "--view", m]),
        &["no-such-dir"],
    );
    fails_with_one_line(
        bin().args(["eval", "--pairs", "nowhere.txt", "--plot", m]),
        &["no-such-dir"],
    );
    let under_file = mesh.join("model");
    let u = under_file.to_str().unwrap();
    fails_with_one_line(
        bin().args(["train", "--data", "nowhere.off", "--out", u]),
        &[u],
    );
    fails_with_one_line(
        bin()
            .args(["match", "nowhere-a.off", "nowhere-b.off", "--optimize", "5"])
            .args(["--save-model", u]),
        &[u],
    );
    assert!(!missing.parent().unwrap().exists());
}

#[test]
fn serve_addr_takes_a_host_name() {
    let d = temp("addr");
    fails_with_one_line(
        bin()
            .args(["serve", "--addr", "localhost"])
            .arg("--data-dir")
            .arg(d.0.join("data")),
        &["localhost", "HOST:PORT"],
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut child = bin()
        .args(["serve", "--addr", &format!("localhost:{port}")])
        .arg("--data-dir")
        .arg(d.0.join("data"))
        .arg("--models-dir")
        .arg(d.0.join("models"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let c = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(5))
        .build()
        .unwrap();
    let t = Instant::now();
    let mut up = false;
    while t.elapsed() < Duration::from_secs(30) && !up {
        // localhost may resolve to ::1 or 127.0.0.1 first: the server listens on one of them
        up = ["127.0.0.1", "[::1]"].iter().any(|h| {
            c.get(format!("http://{h}:{port}/healthz"))
                .send()
                .is_ok_and(|r| r.status().is_success())
        });
        if !up {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    child.kill().ok();
    child.wait().ok();
    assert!(up, "serve --addr localhost:{port} did not answer");
}
