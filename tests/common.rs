//! Fixtures shared by the test modules.

use std::io::Write;
use std::path::{Path, PathBuf};

/// The repository's root.
pub fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `../shared/data/<rel>` (`rel` empty: the folder itself) when it exists. When it does not, the
/// test skips with a visible line ([`skip`]) and gets `None`; but when `../shared/data` exists
/// and lacks `rel`, the data is broken, and the test fails instead of skipping.
pub fn shared_data(rel: &str) -> Option<PathBuf> {
    let root = repo().join("../shared/data");
    let p = if rel.is_empty() {
        root.clone()
    } else {
        root.join(rel)
    };
    if p.exists() {
        return Some(p);
    }
    assert!(
        !root.is_dir(),
        "../shared/data exists but has no {rel}: the test would skip instead of running"
    );
    skip(&format!("../shared/data/{rel} is absent"));
    None
}

/// Say that the running test is skipped, on the process's standard error itself: the test
/// harness captures `eprintln!`, which would hide the line of a test that then passes.
pub fn skip(why: &str) {
    let name = std::thread::current().name().unwrap_or("?").to_string();
    let _ = writeln!(std::io::stderr(), "skipped: {name}: {why}");
}

/// The models shipped in `models/` (committed with the repository, so never absent in a checkout).
pub fn shipped_models() -> PathBuf {
    let dir = repo().join("models");
    for m in ["default", "plain", "oriented"] {
        assert!(
            dir.join(m).join("card.json").is_file(),
            "models/{m} ships with the repository but is missing"
        );
    }
    dir
}
