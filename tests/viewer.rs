//! The viewer page in a real browser: `heatcorr match --view` writes it, headless Chromium (software
//! WebGL) opens it from a file with no network, the page must report `ready` (no script error), and
//! its screenshot must show two coloured meshes, one in each half.
//!
//! Chromium: `HEATCORR_CHROMIUM`, else `/usr/bin/chromium` (Debian's `chromium`, which `.ci/run`
//! installs). Without it the test prints a SKIP line, and fails under `CI=true`.

use crate::common::TempDir;
use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The page's background, `scene.background` in `src/service/viewer/mod.rs`.
const BACKGROUND: [u8; 3] = [0x20, 0x24, 0x28];

fn chromium() -> Option<PathBuf> {
    let p = std::env::var_os("HEATCORR_CHROMIUM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    p.is_file().then_some(p)
}

/// Run Chromium headless on `url` with `extra` flags; its standard output, or a panic with its
/// standard error after 90 s or on failure.
fn run_chromium(exe: &Path, profile: &Path, url: &str, extra: &[String]) -> String {
    // standard output to a file: the dumped DOM (over a megabyte) would fill a pipe nobody reads
    // while we wait
    std::fs::create_dir_all(profile).unwrap();
    let stdout_path = profile.join("stdout");
    let mut child = Command::new(exe)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            "--no-first-run",
            "--no-default-browser-check",
            "--window-size=800,400",
            "--hide-scrollbars",
            "--virtual-time-budget=10000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(url)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&stdout_path).unwrap())
        .stderr(std::fs::File::create(profile.join("stderr")).unwrap())
        .spawn()
        .expect("start chromium");
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if start.elapsed() > Duration::from_secs(90) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "chromium ran past 90 s: {}",
                std::fs::read_to_string(profile.join("stderr")).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = child.wait().unwrap();
    assert!(
        status.success(),
        "chromium failed ({status}): {}",
        std::fs::read_to_string(profile.join("stderr")).unwrap_or_default()
    );
    String::from_utf8_lossy(&std::fs::read(&stdout_path).unwrap()).into_owned()
}

/// Per half of the image: pixels of a clearly saturated colour (the meshes; the text overlay is
/// grey), and how many distinct coarse colours they have.
fn coloured_pixels(png_bytes: &[u8]) -> [(usize, usize, usize); 2] {
    let decoder = png::Decoder::new(std::io::Cursor::new(png_bytes));
    let mut reader = decoder.read_info().expect("a PNG");
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    let channels = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        other => panic!("unexpected PNG colour type {other:?}"),
    };
    let (w, h) = (info.width as usize, info.height as usize);
    assert!(w >= 400 && h >= 200, "screenshot {w}x{h}");
    let mut halves: [(usize, std::collections::HashSet<[u8; 3]>, usize); 2] = Default::default();
    for y in 0..h {
        for x in 0..w {
            let o = y * info.line_size + x * channels;
            let p = [buf[o], buf[o + 1], buf[o + 2]];
            let half = &mut halves[usize::from(x >= w / 2)];
            half.2 += 1;
            let spread = p.iter().max().unwrap() - p.iter().min().unwrap();
            let off_background = p
                .iter()
                .zip(BACKGROUND)
                .map(|(&a, b)| a.abs_diff(b) as u32)
                .sum::<u32>();
            if spread > 40 && off_background > 60 {
                half.0 += 1;
                half.1.insert([p[0] >> 5, p[1] >> 5, p[2] >> 5]);
            }
        }
    }
    halves.map(|(n, colours, total)| (n, colours.len(), total))
}

#[test]
fn the_viewer_page_draws_both_meshes_in_a_headless_browser() {
    let dir = TempDir::new("viewer");
    // a bumpy ellipsoid and its bent pose (642 vertices each)
    let mut m = generate::icosphere(3);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.15 * (4.0 * p[0]).sin() * (3.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    let (a, b) = (dir.0.join("a.off"), dir.0.join("b.off"));
    std::fs::write(&a, write_mesh(&m, Format::Off)).unwrap();
    std::fs::write(&b, write_mesh(&generate::bend(&m, 0.4), Format::Off)).unwrap();
    let page = dir.0.join("view.html");
    let out = Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("HEATCORR_MODEL")
        .arg("match")
        .args([&a, &b])
        .args(["--refine", "none", "--out"])
        .arg(dir.0.join("map.txt"))
        .arg("--view")
        .arg(&page)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.contains(r#"<body data-status="loading">"#));
    assert_eq!(html.matches(r#""vertices":642"#).count(), 2);
    // self-contained: nothing in it would be fetched
    assert!(!html.contains(" src="));

    let Some(exe) = chromium() else {
        let why = "SKIP the_viewer_page_draws_both_meshes_in_a_headless_browser: no Chromium at \
                   /usr/bin/chromium (apt-get install chromium, or set HEATCORR_CHROMIUM)";
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("{why}, and CI=true");
        }
        eprintln!("{why}");
        return;
    };
    let url = format!("file://{}", page.display());
    let dom = run_chromium(
        &exe,
        &dir.0.join("profile-dom"),
        &url,
        &["--dump-dom".into()],
    );
    assert!(
        dom.contains(r#"data-status="ready""#),
        "the page did not report ready: {}",
        dom.lines()
            .find(|l| l.contains("data-status"))
            .unwrap_or("(no body element in the dumped DOM)")
    );
    let shot = dir.0.join("shot.png");
    run_chromium(
        &exe,
        &dir.0.join("profile-shot"),
        &url,
        &[format!("--screenshot={}", shot.display())],
    );
    let png_bytes = std::fs::read(&shot).expect("chromium wrote no screenshot");
    if let Some(keep) = std::env::var_os("HEATCORR_VIEWER_SCREENSHOT") {
        std::fs::write(keep, &png_bytes).unwrap();
    }
    for (half, (n, colours, total)) in ["left (source)", "right (target)"]
        .iter()
        .zip(coloured_pixels(&png_bytes))
    {
        assert!(
            n * 20 > total,
            "{half} half: only {n} of {total} pixels coloured"
        );
        assert!(colours >= 8, "{half} half: only {colours} coarse colours");
    }
}
