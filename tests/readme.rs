//! The README's recipes, run as written.
//!
//! **The marker.** A fenced block of README.md runs when the line just before its opening fence (blank
//! lines allowed between) is the HTML comment `<!-- runnable -->` and the fence is ` ```sh `, or the
//! comment is `<!-- runnable: python -->` and the fence is ` ```python `. Every other block (the
//! container, `pip install`, the reference snippets) is only shown.
//!
//! **How they run.** All `sh` blocks, in README order, form one script that `bash -euo pipefail` runs
//! in one empty temporary directory, so a variable or file one recipe makes is there for the next,
//! as for a reader who pastes them into one shell. Then each `python` block runs there with
//! `python3`, with the client imported from `clients/python` and the literal
//! `http://127.0.0.1:8080` replaced by the test server's address. Without python3 and numpy the
//! Python blocks print a SKIP line (under `CI=true` that is a failure instead); bash, curl, awk and
//! sed are required.
//!
//! **Their environment.** `PATH` starts with the directory of this build's `heatcorr`; the test
//! starts `heatcorr serve` itself on a free loopback port with a data directory of its own
//! (`HEATCORR_ADDR`, `HEATCORR_DATA_DIR`) and the repository's `models/` (`HEATCORR_MODELS_DIR`),
//! gives the recipes its address as `HEATCORR_URL` (recipes write `${HEATCORR_URL:-http://127.0.0.1:8080}`),
//! runs the recipes' CLI without `HEATCORR_MODEL` or `HEATCORR_MODELS_DIR` (the model built into the
//! binary), and stops the server at the end.

use crate::common::TempDir;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The longest the recipes may take together (about 30 s on 2 cores with a debug build).
const LIMIT: Duration = Duration::from_secs(240);

fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1")
}

#[derive(Debug, PartialEq)]
enum Lang {
    Sh,
    Python,
}

struct Block {
    lang: Lang,
    /// 1-based line of the opening fence
    line: usize,
    code: String,
}

/// The runnable blocks of a Markdown text, in order (see the module doc for the marker).
fn runnable_blocks(md: &str) -> Vec<Block> {
    let lines: Vec<&str> = md.lines().collect();
    let mut blocks = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let want = match lines[i].trim() {
            "<!-- runnable -->" => Some(("```sh", Lang::Sh)),
            "<!-- runnable: python -->" => Some(("```python", Lang::Python)),
            _ => None,
        };
        let Some((fence, lang)) = want else {
            i += 1;
            continue;
        };
        let mut j = i + 1;
        while j < lines.len() && lines[j].trim().is_empty() {
            j += 1;
        }
        assert!(
            j < lines.len() && lines[j].trim() == fence,
            "README.md line {}: the marker must be followed by a {fence} block",
            i + 1
        );
        let start = j;
        j += 1;
        let mut code = String::new();
        while j < lines.len() && lines[j].trim() != "```" {
            code.push_str(lines[j]);
            code.push('\n');
            j += 1;
        }
        assert!(
            j < lines.len(),
            "README.md line {}: unclosed block",
            start + 1
        );
        blocks.push(Block {
            lang,
            line: start + 1,
            code,
        });
        i = j + 1;
    }
    blocks
}

/// `heatcorr serve`, killed when dropped.
struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

use crate::common::free_port;

/// Runs `cmd` to its end or to the deadline; (success, stdout, stderr).
fn run_until(cmd: Command, deadline: Instant, what: &str) -> (bool, String, String) {
    let (status, out, mut err) = crate::common::run_until(cmd, deadline, what);
    if status.is_none() {
        err.push_str(&format!("\n{what} ran past the test's limit of {LIMIT:?}"));
    }
    (status.is_some_and(|s| s.success()), out, err)
}

fn tail(s: &str, n: usize) -> &str {
    let start = s.len().saturating_sub(n);
    let start = (start..s.len())
        .find(|&i| s.is_char_boundary(i))
        .unwrap_or(s.len());
    &s[start..]
}

#[test]
fn the_marker_selects_the_blocks_it_precedes() {
    let md = "text\n<!-- runnable -->\n\n```sh\necho a\n```\n```sh\nnot this\n```\n\
              <!-- runnable: python -->\n```python\nprint(1)\n```\n";
    let b = runnable_blocks(md);
    assert_eq!(b.len(), 2);
    assert_eq!(
        (&b[0].lang, b[0].line, b[0].code.as_str()),
        (&Lang::Sh, 4, "echo a\n")
    );
    assert_eq!(
        (&b[1].lang, b[1].code.as_str()),
        (&Lang::Python, "print(1)\n")
    );
}

/// `heatcorr serve` for the recipes, on a free loopback port, its output in a log file; started and
/// ready (or the test fails with the log).
struct RecipeServer {
    server: std::cell::RefCell<Server>,
    url: String,
    log_path: std::path::PathBuf,
}

impl RecipeServer {
    fn start(bin: &Path, models: &Path, server_dir: &Path, log_path: &Path) -> RecipeServer {
        let addr = format!("127.0.0.1:{}", free_port());
        let url = format!("http://{addr}");
        let log = std::fs::File::create(log_path).unwrap();
        let mut server = Server(
            Command::new(bin)
                .arg("serve")
                .current_dir(server_dir)
                .env("HEATCORR_ADDR", &addr)
                .env("HEATCORR_DATA_DIR", server_dir.join("data"))
                .env("HEATCORR_MODELS_DIR", models)
                .env_remove("HEATCORR_CONFIG")
                .env_remove("HEATCORR_API_TOKENS")
                .env("RUST_LOG", "warn")
                .stdout(log.try_clone().unwrap())
                .stderr(log)
                .spawn()
                .expect("heatcorr serve starts"),
        );
        let client = reqwest::blocking::Client::new();
        let ready_by = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(s) = server.0.try_wait().unwrap() {
                panic!(
                    "heatcorr serve exited ({s}):\n{}",
                    std::fs::read_to_string(log_path).unwrap_or_default()
                );
            }
            let ready = client
                .get(format!("{url}/readyz"))
                .timeout(Duration::from_secs(2))
                .send()
                .is_ok_and(|r| r.status().is_success());
            if ready {
                break;
            }
            assert!(
                Instant::now() < ready_by,
                "the server was not ready in 60 s:\n{}",
                std::fs::read_to_string(log_path).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(100));
        }

        RecipeServer {
            server: std::cell::RefCell::new(server),
            url,
            log_path: log_path.to_path_buf(),
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }
}

/// The README's python blocks against the server at `url` (its address in them replaced), each with
/// `env` applied; skipped with a visible line where python3 has no numpy, never in CI.
fn run_python_blocks(
    py: &[&Block],
    env: &dyn Fn(&mut Command),
    url: &str,
    deadline: Instant,
    server_log: &dyn Fn() -> String,
) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let probe = Command::new("python3")
        .args(["-c", "import numpy"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    if !probe.is_ok_and(|s| s.success()) {
        let why = "python3 with numpy is missing";
        if in_ci() {
            panic!("{why}; CI must install it (python3 -m pip install numpy ./clients/python)");
        }
        eprintln!("SKIP README python blocks: {why} (python3 -m pip install numpy)");
    } else {
        for b in py {
            let code = b.code.replace("http://127.0.0.1:8080", url);
            let mut cmd = Command::new("python3");
            cmd.arg("-c")
                .arg(&code)
                .env("PYTHONPATH", root.join("clients").join("python"))
                .env("PYTHONDONTWRITEBYTECODE", "1");
            env(&mut cmd);
            let (ok, out, err) = run_until(cmd, deadline, "a python block");
            eprintln!(
                "README python block (line {}):\n{}{}",
                b.line,
                tail(&out, 2000),
                tail(&err, 2000)
            );
            assert!(
                ok,
                "the python block at README.md line {} failed:\n{}\n{}\nserver log:\n{}",
                b.line,
                tail(&out, 4000),
                tail(&err, 6000),
                tail(&server_log(), 4000)
            );
        }
    }
}

#[test]
fn readme_recipes_run_as_written() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let blocks = runnable_blocks(&readme);
    let sh: Vec<&Block> = blocks.iter().filter(|b| b.lang == Lang::Sh).collect();
    let py: Vec<&Block> = blocks.iter().filter(|b| b.lang == Lang::Python).collect();
    // a lost marker would silently test less: the README has this many recipes
    assert!(
        sh.len() >= 5,
        "only {} runnable sh blocks in README.md",
        sh.len()
    );
    assert!(!py.is_empty(), "no runnable python block in README.md");

    for tool in ["bash", "curl", "awk", "sed"] {
        let ok = Command::new(tool)
            .arg("--version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok();
        assert!(ok, "the README's recipes need {tool}");
    }

    let bin = Path::new(env!("CARGO_BIN_EXE_heatcorr"));
    let bin_dir = bin.parent().unwrap();
    let models = root.join("models");
    let tmp = TempDir::new("readme");
    let work = tmp.0.join("work");
    let server_dir = tmp.0.join("server");
    std::fs::create_dir_all(&work).unwrap();
    std::fs::create_dir_all(&server_dir).unwrap();

    let srv = RecipeServer::start(bin, &models, &server_dir, &tmp.0.join("server.log"));
    let (url, server_log) = (srv.url.clone(), || srv.log());
    let path = {
        let mut p = vec![bin_dir.to_path_buf()];
        if let Some(old) = std::env::var_os("PATH") {
            p.extend(std::env::split_paths(&old));
        }
        std::env::join_paths(p).unwrap()
    };
    let env = |cmd: &mut Command| {
        cmd.current_dir(&work)
            .env("PATH", &path)
            .env("HEATCORR_URL", &url)
            // the recipes' CLI uses the model built into the binary, as a copied binary would
            .env_remove("HEATCORR_MODELS_DIR")
            .env_remove("HEATCORR_MODEL")
            .env_remove("HEATCORR_ADDR")
            .env_remove("HEATCORR_DATA_DIR");
    };
    let start = Instant::now();
    let deadline = start + LIMIT;

    let mut script = String::new();
    for b in &sh {
        script.push_str(&format!("echo '--- README.md line {}' >&2\n", b.line));
        script.push_str(&b.code);
    }
    let script_path = tmp.0.join("recipes.sh");
    std::fs::write(&script_path, &script).unwrap();
    let mut cmd = Command::new("bash");
    cmd.args(["-euo", "pipefail"]).arg(&script_path);
    env(&mut cmd);
    let (ok, out, err) = run_until(cmd, deadline, "the sh recipes");
    eprintln!(
        "README sh recipes: {:.1} s\n{}\n{}",
        start.elapsed().as_secs_f64(),
        tail(&out, 4000),
        tail(&err, 4000)
    );
    assert!(
        ok,
        "a README recipe failed (the last '--- README.md line N' names its block):\n{}\n{}\nserver log:\n{}",
        tail(&out, 4000),
        tail(&err, 6000),
        tail(&server_log(), 4000)
    );

    run_python_blocks(&py, &|cmd| env(cmd), &url, deadline, &server_log);
    if let Some(s) = srv.server.borrow_mut().0.try_wait().unwrap() {
        panic!(
            "heatcorr serve exited during the recipes ({s}):\n{}",
            server_log()
        );
    }
    let log = server_log();
    assert!(!log.contains("panicked"), "the server panicked:\n{log}");
    eprintln!(
        "README recipes: {:.1} s in all",
        start.elapsed().as_secs_f64()
    );
}
