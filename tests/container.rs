//! The container image, built from the repository's `Dockerfile` and run for real with podman (the
//! commands a Docker user types take the same arguments). The image is built with
//! `BINARY_FROM=prebuilt` from this test build's own `heatcorr` binary (stripped): compiling inside
//! the image would need the network for crates and a second full build. The base is Debian bookworm
//! made by `debootstrap --variant=minbase` (with Debian's CA certificates) and imported once per
//! machine (podman keeps it).
//!
//! Checked: the service comes up as the image's non-root user with a CA bundle for TLS; the image's
//! HEALTHCHECK passes inside when `HEATCORR_ADDR` is not the default; an upload and a correspondence
//! go through the container's port; the data survives the container being replaced on the same volume; the CLI inside (`match`)
//! works with the shipped model on a bind mount owned by uid 10001. The image size is printed.
//!
//! Without podman (or not as root) the test skips with a visible line; under `CI=true` it fails
//! instead (`.ci/run` installs podman, runc and debootstrap).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use heatcorr::mesh::TriMesh;
use serde_json::{json, Value};

use crate::common::{
    free_port, lumpy, repo, running_as_root, skip, upload_ready, wait_healthy, TempDir,
};

/// The base image the test builds on (made here by debootstrap when podman has none by this name).
const BASE: &str = "localhost/heatcorr-base:bookworm-minbase-ca";
/// The image's user (the Dockerfile's `useradd --uid`).
const IMAGE_UID: u32 = 10001;

/// The limits every container of the test runs under (`podman run` and `podman build` alike).
const ULIMITS: [&str; 4] = [
    "--ulimit",
    "nofile=1024:1024",
    "--ulimit",
    "nproc=1024:1024",
];

/// podman with the runtime and cgroup manager that work on these machines (crun fails on hybrid
/// cgroups and on raising rlimits; runc does not).
fn podman() -> Command {
    let mut c = Command::new("podman");
    c.args(["--runtime", "runc", "--cgroup-manager=cgroupfs"]);
    c
}

fn run(mut c: Command, what: &str) -> Output {
    let o = c
        .output()
        .unwrap_or_else(|e| panic!("{what}: does not start: {e}"));
    assert!(
        o.status.success(),
        "{what}: {}\n{}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// `podman ARGS`, which must succeed; its standard output, trimmed.
fn podman_ok(args: &[&str], what: &str) -> String {
    let mut c = podman();
    c.args(args);
    stdout(&run(c, what))
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

/// Why this machine cannot run the test (`None`: it can).
fn unavailable() -> Option<String> {
    let v = Command::new("podman").arg("--version").output();
    if !v.is_ok_and(|o| o.status.success()) {
        return Some("podman is not installed".into());
    }
    if !running_as_root() {
        return Some("not root (the test runs podman with runc as root)".into());
    }
    None
}

/// Imports the Debian bookworm base into podman unless it is there from an earlier run.
fn ensure_base(work: &Path) {
    let exists = podman().args(["image", "exists", BASE]).status();
    if exists.is_ok_and(|s| s.success()) {
        return;
    }
    let root = work.join("rootfs");
    let mut d = Command::new("debootstrap");
    // ca-certificates: the base stands in for the build image too, whose CA bundle the image takes
    d.args(["--variant=minbase", "--include=ca-certificates", "bookworm"])
        .arg(&root)
        .arg("http://deb.debian.org/debian");
    run(d, "debootstrap of Debian bookworm");
    // what a slim image leaves out: the package cache and lists, documentation, locales
    for p in [
        "var/cache/apt/archives",
        "var/lib/apt/lists",
        "usr/share/doc",
        "usr/share/man",
        "usr/share/locale",
        "usr/share/info",
    ] {
        let _ = std::fs::remove_dir_all(root.join(p));
    }
    let mut imp = Command::new("sh");
    imp.arg("-c").arg(format!(
        "tar -C '{}' -c . | podman --runtime runc --cgroup-manager=cgroupfs import - {BASE}",
        root.display()
    ));
    run(imp, "podman import of the base");
    let _ = std::fs::remove_dir_all(&root);
}

/// The build context: the Dockerfile, the shipped models and this build's binary, stripped.
fn context(work: &Path) -> PathBuf {
    let ctx = work.join("context");
    std::fs::create_dir_all(ctx.join("prebuilt")).unwrap();
    std::fs::copy(repo().join("Dockerfile"), ctx.join("Dockerfile")).unwrap();
    let mut cp = Command::new("cp");
    cp.arg("-r").arg(repo().join("models")).arg(&ctx);
    run(cp, "copy of models/");
    let bin = ctx.join("prebuilt/heatcorr");
    std::fs::copy(env!("CARGO_BIN_EXE_heatcorr"), &bin).unwrap();
    let mut strip = Command::new("strip");
    strip.arg(&bin);
    run(strip, "strip of the binary");
    ctx
}

/// Removes what the test made in podman (containers, the volume, the image and the build's stage
/// images: every image not there before the build; the base stays).
struct Cleanup {
    names: Vec<String>,
    volume: String,
    images_before: Vec<String>,
}

/// The ids of every image podman has, intermediate ones included.
fn image_ids() -> Vec<String> {
    let o = podman()
        .args(["images", "-a", "-q", "--no-trunc"])
        .output()
        .unwrap();
    stdout(&o).lines().map(str::to_string).collect()
}

impl Drop for Cleanup {
    fn drop(&mut self) {
        for n in &self.names {
            let _ = podman().args(["rm", "-f", "-t", "2", n]).output();
        }
        let _ = podman().args(["volume", "rm", "-f", &self.volume]).output();
        for id in image_ids() {
            if !self.images_before.contains(&id) {
                let _ = podman().args(["rmi", "-f", &id]).output();
            }
        }
    }
}

/// `podman run -d` of the service on `port` (host network) with the data volume.
fn start(image: &str, name: &str, volume: &str, port: u16) {
    let mut c = podman();
    c.args(["run", "-d", "--name", name, "--network=host"])
        .args(ULIMITS)
        .args(["-e", &format!("HEATCORR_ADDR=127.0.0.1:{port}")])
        .args(["-v", &format!("{volume}:/var/lib/heatcorr"), image]);
    run(c, "podman run of the service");
}

/// `podman healthcheck run` until it passes (the image's HEALTHCHECK command, run inside), at most 30 s.
fn wait_container_healthy(name: &str) {
    let t = Instant::now();
    loop {
        let o = podman()
            .args(["healthcheck", "run", name])
            .output()
            .unwrap();
        if o.status.success() {
            return;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the image's HEALTHCHECK never passed: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// What one run of the test made: the image, the data volume, the two containers' names, the port.
struct Scenario {
    image: String,
    volume: String,
    first: String,
    second: String,
    port: u16,
    base: String,
    c: reqwest::blocking::Client,
}

#[test]
fn the_image_builds_serves_as_non_root_keeps_its_data_and_runs_the_cli() {
    if let Some(why) = unavailable() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "the container test cannot run under CI=true: {why}"
        );
        skip(&why);
        return;
    }
    let t0 = Instant::now();
    let tag = format!("heatcorr-test-{}", std::process::id());
    let dir = TempDir::new("container");
    let work = dir.path();
    let port = free_port();
    let s = Scenario {
        image: format!("localhost/{tag}:latest"),
        volume: format!("{tag}-data"),
        first: format!("{tag}-1"),
        second: format!("{tag}-2"),
        port,
        base: format!("http://127.0.0.1:{port}"),
        c: reqwest::blocking::Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .unwrap(),
    };
    ensure_base(work);
    let _cleanup = Cleanup {
        names: vec![s.first.clone(), s.second.clone()],
        volume: s.volume.clone(),
        images_before: image_ids(),
    };
    build_image(&context(work), &s.image);
    note_the_image_size(&s.image, t0);
    serves_as_its_user_with_a_ca_bundle(&s);
    let src = lumpy(3, 0.0);
    let tgt = generate::bend(&src, 0.2);
    let (ids, corr) = a_correspondence_goes_through_the_port(&s, &src, &tgt);
    keeps_its_data_when_replaced_on_the_same_volume(&s, &ids, &corr);
    the_cli_matches_on_a_bind_mount_of_its_user(&s, work, &src, &tgt);
    crate::common::note(&format!(
        "container test: {:.1} s in all",
        t0.elapsed().as_secs_f64()
    ));
}

/// `podman build` of the image from the context, on the base, with the prebuilt binary.
fn build_image(ctx: &Path, image: &str) {
    let mut b = podman();
    // --format docker: the OCI format has no HEALTHCHECK
    b.args([
        "build",
        "--format",
        "docker",
        "--layers=false",
        "--network=none",
    ])
    .args(ULIMITS)
    .args(["--build-arg", &format!("RUNTIME_IMAGE={BASE}")])
    .args(["--build-arg", &format!("RUST_IMAGE={BASE}")])
    .args(["--build-arg", "BINARY_FROM=prebuilt", "-t", image])
    .arg(ctx);
    run(b, "podman build");
}

fn note_the_image_size(image: &str, t0: Instant) {
    let size: f64 = podman_ok(
        &["image", "inspect", "--format", "{{.Size}}", image],
        "podman image inspect",
    )
    .parse()
    .unwrap();
    crate::common::note(&format!(
        "container image (this test build's binary, stripped): {:.1} MB, built in {:.1} s",
        size / 1e6,
        t0.elapsed().as_secs_f64()
    ));
}

/// The service, on an address that is not the image's default, comes up healthy (the image's
/// HEALTHCHECK too) as the image's user, with the CA bundle that TLS to an object store or to
/// PostgreSQL verifies against.
fn serves_as_its_user_with_a_ca_bundle(s: &Scenario) {
    start(&s.image, &s.first, &s.volume, s.port);
    wait_healthy(&s.c, &s.base);
    wait_container_healthy(&s.first);
    let uid = podman_ok(&["exec", &s.first, "id", "-u"], "podman exec id");
    assert_eq!(uid, IMAGE_UID.to_string(), "the service runs as root");
    let cas = podman_ok(
        &[
            "exec",
            &s.first,
            "grep",
            "-c",
            "BEGIN CERTIFICATE",
            "/etc/ssl/certs/ca-certificates.crt",
        ],
        "podman exec grep",
    );
    assert!(
        cas.parse::<usize>().unwrap() > 50,
        "CA certificates in the image: {cas}"
    );
}

/// Two uploads and a correspondence through the container's port: the mesh ids and the map.
fn a_correspondence_goes_through_the_port(
    s: &Scenario,
    src: &TriMesh,
    tgt: &TriMesh,
) -> ([String; 2], Value) {
    let (c, base) = (&s.c, &s.base);
    let ids = [upload_ready(c, base, src), upload_ready(c, base, tgt)];
    let r = c
        .post(format!("{base}/v1/correspondences"))
        .json(&json!({"source": ids[0], "target": ids[1], "refine": "none"}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    let corr: Value = r.json().unwrap();
    assert_eq!(corr["map"].as_array().unwrap().len(), src.positions.len());
    (ids, corr)
}

/// The first container replaced by a new one on the same volume: what was stored is still there.
fn keeps_its_data_when_replaced_on_the_same_volume(s: &Scenario, ids: &[String], corr: &Value) {
    let (c, base) = (&s.c, &s.base);
    let corr_id = corr["id"].as_str().unwrap().to_string();
    podman_ok(&["stop", "-t", "10", &s.first], "podman stop");
    start(&s.image, &s.second, &s.volume, s.port);
    wait_healthy(c, base);
    for id in ids {
        let v: Value = c
            .get(format!("{base}/v1/meshes/{id}"))
            .send()
            .unwrap()
            .json()
            .unwrap();
        assert_eq!(v["status"], "ready", "mesh {id} after the restart: {v}");
    }
    let again: Value = c
        .get(format!("{base}/v1/correspondences/{corr_id}"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(again["map"], corr["map"], "the stored map changed");
}

/// The CLI inside (`match`), on a bind mount owned by the image's user (as the README says it must
/// be), writes a map of the source's length.
fn the_cli_matches_on_a_bind_mount_of_its_user(
    s: &Scenario,
    work: &Path,
    src: &TriMesh,
    tgt: &TriMesh,
) {
    let files = work.join("files");
    std::fs::create_dir_all(&files).unwrap();
    std::fs::write(files.join("a.off"), write_mesh(src, Format::Off)).unwrap();
    std::fs::write(files.join("b.off"), write_mesh(tgt, Format::Off)).unwrap();
    std::os::unix::fs::chown(&files, Some(IMAGE_UID), Some(IMAGE_UID)).unwrap();
    let mut m = podman();
    m.args(["run", "--rm", "--network=none"])
        .args(ULIMITS)
        .args(["-v", &format!("{}:/meshes", files.display()), &s.image])
        .args([
            "match",
            "/meshes/a.off",
            "/meshes/b.off",
            "--out",
            "/meshes/map.txt",
        ]);
    run(m, "heatcorr match inside the container");
    let map = std::fs::read_to_string(files.join("map.txt")).unwrap();
    assert_eq!(map.lines().count(), src.positions.len(), "{map}");
}
