//! The CLI on a real terminal (a pseudo-terminal from util-linux's `script`, 80 columns): `train` and
//! `eval` draw a bar and `preprocess` a spinner; none is wider than the terminal (a wider one wraps,
//! and erasing the line at each redraw and at the end leaves its first part on the screen), and what
//! the command prints at its end starts on a line of its own (the bar is cleared first). The output
//! is replayed through a small terminal model (autowrap at the width, carriage return, newline,
//! erase-in-line, cursor up and column) to see what the screen shows.

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{write_mesh, Format};
use std::path::Path;
use std::process::Command;

use crate::common::{lumpy, skip, TempDir};

const COLUMNS: usize = 80;

/// What a terminal `COLUMNS` wide shows after `raw`, line by line (a character written past the
/// last column goes to the start of the next line, as on a terminal with autowrap).
fn screen(raw: &str) -> Vec<String> {
    let mut lines: Vec<Vec<char>> = vec![Vec::new()];
    let (mut row, mut col) = (0usize, 0usize);
    let mut it = raw.chars().peekable();
    while let Some(ch) = it.next() {
        match ch {
            '\r' => col = 0,
            '\n' => {
                row += 1;
                col = 0;
            }
            '\x1b' => {
                if it.peek() != Some(&'[') {
                    it.next();
                    continue;
                }
                it.next();
                let mut param = String::new();
                let mut fin = ' ';
                for c in it.by_ref() {
                    if ('\x40'..='\x7e').contains(&c) {
                        fin = c;
                        break;
                    }
                    param.push(c);
                }
                let n: usize = param.parse().unwrap_or(0);
                let line = &mut lines[row];
                match fin {
                    // erase in line: 0 (or none) from the cursor, 1 to the cursor, 2 all
                    'K' => match n {
                        0 => line.truncate(col),
                        1 => (0..col.min(line.len())).for_each(|i| line[i] = ' '),
                        _ => line.clear(),
                    },
                    'A' => row = row.saturating_sub(n.max(1)),
                    'G' => col = (n.max(1) - 1).min(COLUMNS - 1),
                    _ => {}
                }
            }
            c if c.is_control() => {}
            c => {
                if col == COLUMNS {
                    row += 1;
                    col = 0;
                }
                if row >= lines.len() {
                    lines.resize(row + 1, Vec::new());
                }
                let line = &mut lines[row];
                if line.len() <= col {
                    line.resize(col + 1, ' ');
                }
                line[col] = c;
                col += 1;
            }
        }
        if row >= lines.len() {
            lines.resize(row + 1, Vec::new());
        }
    }
    lines
        .into_iter()
        .map(|l| l.into_iter().collect::<String>().trim_end().to_string())
        .collect()
}

#[test]
fn the_terminal_model_wraps_at_the_width_and_erases_what_it_is_told() {
    assert_eq!(
        screen("abc\r\x1b[2Kxy\nline two\x1b[1A\rZ"),
        vec!["Zy", "line two"]
    );
    assert_eq!(screen("0123456789\r\x1b[5G\x1b[K!"), vec!["0123!"]);
    // 85 characters: the last 5 wrap, and erasing the line then leaves the first 80
    let long = "x".repeat(85);
    assert_eq!(
        screen(&format!("{long}\r\x1b[2Kdone")),
        vec!["x".repeat(80), "done".to_string()]
    );
    assert_eq!(
        screen(&format!("{}\r\x1b[2Kdone", "x".repeat(80))),
        vec!["done"]
    );
}

/// `heatcorr ARGS` on a pseudo-terminal 80 columns wide (standard output and error both on it),
/// run in `dir`; its exit status and what it wrote. `None` where `script` is missing (a skip; a
/// failure under CI=true).
fn on_terminal(dir: &Path, args: &[&str]) -> Option<(bool, String)> {
    if Command::new("script").arg("--version").output().is_err() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "util-linux's script is missing under CI=true"
        );
        skip("util-linux's script is not installed");
        return None;
    }
    let quoted: Vec<String> = std::iter::once(env!("CARGO_BIN_EXE_heatcorr"))
        .chain(args.iter().copied())
        .map(|a| format!("'{}'", a.replace('\'', r"'\''")))
        .collect();
    let cmd = format!("stty cols {COLUMNS} rows 24; exec {}", quoted.join(" "));
    let out = Command::new("script")
        .args(["-q", "-e", "-c", &cmd, "/dev/null"])
        .current_dir(dir)
        .env_remove("CI")
        .env("TERM", "xterm")
        .output()
        .unwrap();
    Some((
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
    ))
}

/// Checks a command's terminal output: it succeeded, `drawn` shows that progress was drawn, nothing
/// of the progress is left on the screen (a bar wider than the terminal would leave its wrapped first
/// part), and the line where `last` begins holds nothing before it.
fn assert_fits(what: &str, result: (bool, String), drawn: &str, last: &str) {
    let (ok, raw) = result;
    assert!(ok, "{what} failed:\n{raw}");
    assert!(
        raw.contains(drawn),
        "{what}: no progress was drawn ({drawn:?} never appeared):\n{raw:?}"
    );
    let lines = screen(&raw);
    assert!(
        !lines.iter().any(|l| l.contains(drawn)),
        "{what}: the progress is still on the screen:\n{lines:#?}\n{raw:?}"
    );
    let line = lines
        .iter()
        .find(|l| l.contains(last))
        .unwrap_or_else(|| panic!("{what}: {last:?} is not on the screen:\n{lines:#?}"));
    assert!(
        line.starts_with(last),
        "{what}: {last:?} does not start its line: {line:?}\n{lines:#?}"
    );
}

#[test]
fn train_shows_a_bar_that_fits_and_ends_on_a_clean_line() {
    let tmp = TempDir::new("tty-train");
    let dir = tmp.path();
    let a = lumpy(3, 0.0);
    let b = generate::bend(&a, 0.3);
    std::fs::write(dir.join("a.off"), write_mesh(&a, Format::Off)).unwrap();
    std::fs::write(dir.join("b.off"), write_mesh(&b, Format::Off)).unwrap();
    let args = [
        "train",
        "--data",
        "a.off",
        "b.off",
        "--iterations",
        "40",
        "--vertices",
        "64",
        "--k",
        "24",
        "--fmap-k",
        "16",
        "--blocks",
        "1",
        "--checkpoint-every",
        "0",
        "--out",
        "model",
    ];
    let Some(r) = on_terminal(dir, &args) else {
        return;
    };
    let lines = screen(&r.1);
    // the summary is one JSON line, wrapped by the terminal's width: read from its first row on
    let summary: String = lines
        .iter()
        .skip_while(|l| !l.starts_with('{'))
        .map(String::as_str)
        .collect();
    assert!(
        summary.contains("\"iterations\":40,"),
        "the summary is missing: {lines:#?}"
    );
    assert!(
        !lines.iter().any(|l| l.contains("preprocessing")),
        "the preprocessing bar is still on the screen: {lines:#?}"
    );
    assert_fits("train", r, "/40 ", "trained 40 iterations");
}

#[test]
fn preprocess_and_eval_show_progress_that_fits_and_end_on_a_clean_line() {
    let tmp = TempDir::new("tty-eval");
    let dir = tmp.path();
    let a = lumpy(4, 0.0);
    let b = generate::bend(&a, 0.2);
    std::fs::write(dir.join("a.off"), write_mesh(&a, Format::Off)).unwrap();
    std::fs::write(dir.join("b.off"), write_mesh(&b, Format::Off)).unwrap();
    let Some(r) = on_terminal(dir, &["preprocess", "a.off", "--out", "a.shape"]) else {
        return;
    };
    assert_fits(
        "preprocess",
        r,
        "preprocessing: Laplacian",
        "a.off: 2562 vertices",
    );

    std::fs::write(dir.join("pairs.txt"), "a.off b.off\nb.off a.off\n").unwrap();
    let r = on_terminal(
        dir,
        &[
            "eval",
            "--pairs",
            "pairs.txt",
            "--method",
            "network",
            "--sample",
            "200",
        ],
    )
    .unwrap();
    assert_fits("eval", r, "/2 ", "{");
}
