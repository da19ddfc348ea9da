//! `openapi.yaml` read by a YAML 1.1 parser (PyYAML, many code generators, older Java tooling) must mean
//! what it means to our YAML 1.2 reader. Two traps differ between them or silently split text:
//!
//! - plain (unquoted) scalars `y`, `n`, `yes`, `no`, `on`, `off` (any capitalisation YAML 1.1 knows) are
//!   booleans in YAML 1.1 and strings in YAML 1.2: `enum: [obj, off]` lists `false` to PyYAML;
//! - inside a flow collection (`{...}`, `[...]`) a comma ends a plain scalar: `{description: a report
//!   (residuals, timings)}` is the description `a report (residuals` and a second key `timings)`
//!   with a null value, in every YAML version.
//!
//! This test scans the document's tokens (quotes, comments, block scalars, flow collections) for
//! both, so neither can come back unnoticed.

use std::fmt;

/// Where a plain scalar stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Context {
    Block,
    FlowMap,
    FlowSeq,
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct Finding {
    line: usize,
    text: String,
    why: &'static str,
}

impl fmt::Display for Finding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: '{}': {}", self.line, self.text, self.why)
    }
}

/// YAML 1.1's boolean words (https://yaml.org/type/bool.html) that YAML 1.2's core schema reads as
/// strings; `true`/`false` are booleans in both and meant as such.
fn yaml11_only_bool(s: &str) -> bool {
    matches!(
        s,
        "y" | "Y"
            | "yes"
            | "Yes"
            | "YES"
            | "n"
            | "N"
            | "no"
            | "No"
            | "NO"
            | "on"
            | "On"
            | "ON"
            | "off"
            | "Off"
            | "OFF"
    )
}

/// One open flow collection: its kind, and for a mapping whether the current entry has had its `:`.
struct Flow {
    ctx: Context,
    entry_has_colon: bool,
    entry_has_key: bool,
    entry_key_line: usize,
    entry_key: String,
}

/// Whether the ':' at `i` ends a key: at the line's end, before a space, or (in a flow collection)
/// before ',', '}' or ']'.
fn colon_ends_key(b: &[u8], i: usize, in_flow: bool) -> bool {
    i + 1 == b.len() || b[i + 1] == b' ' || (in_flow && matches!(b[i + 1], b',' | b'}' | b']'))
}

/// The scan's state across lines: what it found so far, and the flow collections still open.
#[derive(Default)]
struct Scanner {
    out: Vec<Finding>,
    flows: Vec<Flow>,
}

impl Scanner {
    /// Notes `key` (at `line_no`) as the current entry's key when it stands before the entry's ':'
    /// in a flow mapping.
    fn note_key(&mut self, line_no: usize, key: &str) {
        if let Some(f) = self.flows.last_mut() {
            if f.ctx == Context::FlowMap && !f.entry_has_colon {
                f.entry_has_key = true;
                f.entry_key_line = line_no;
                f.entry_key = key.to_string();
            }
        }
    }

    /// Scans one line's tokens from `indent`; whether it opened a block scalar (`|`, `>`), whose
    /// lines follow.
    fn line(&mut self, line_no: usize, raw: &str, indent: usize) -> bool {
        let b = raw.as_bytes();
        let mut i = indent;
        while i < b.len() {
            let c = b[i];
            let in_flow = !self.flows.is_empty();
            match c {
                b' ' | b'\t' => i += 1,
                b'#' => break,
                b'"' | b'\'' => match self.quoted(line_no, raw, i) {
                    Some(next) => i = next,
                    None => break,
                },
                b'{' | b'[' => {
                    let ctx = if c == b'{' {
                        Context::FlowMap
                    } else {
                        Context::FlowSeq
                    };
                    self.open(ctx, line_no);
                    i += 1;
                }
                b'}' | b']' | b',' if in_flow => {
                    self.end_entry(c);
                    i += 1;
                }
                b':' if colon_ends_key(b, i, in_flow) => {
                    if let Some(f) = self.flows.last_mut() {
                        f.entry_has_colon = true;
                    }
                    i += 1;
                }
                b'-' if !in_flow && (i + 1 == b.len() || b[i + 1] == b' ') => i += 1,
                // a block scalar header: the rest of the line is indicators and a comment
                b'|' | b'>' if !in_flow => return true,
                b'&' | b'*' | b'!' => {
                    // anchor, alias or tag: a word, not a scalar
                    while i < b.len()
                        && b[i] != b' '
                        && !(in_flow && matches!(b[i], b',' | b'}' | b']'))
                    {
                        i += 1;
                    }
                }
                _ => i = self.plain(line_no, raw, i),
            }
        }
        false
    }

    /// A quoted scalar opening at `i`: skipped to its end (on this line; this document has no
    /// multi-line quoted scalars, and one shows up as an unterminated quote); the index after it,
    /// `None` (with a finding) when it does not close on this line.
    fn quoted(&mut self, line_no: usize, raw: &str, i: usize) -> Option<usize> {
        let b = raw.as_bytes();
        let q = b[i];
        let mut j = i + 1;
        let mut closed = false;
        while j < b.len() {
            if q == b'"' && b[j] == b'\\' {
                j += 2;
                continue;
            }
            if b[j] == q {
                if q == b'\'' && j + 1 < b.len() && b[j + 1] == b'\'' {
                    j += 2;
                    continue;
                }
                closed = true;
                break;
            }
            j += 1;
        }
        if !closed {
            self.out.push(Finding {
                line: line_no,
                text: raw[i..].to_string(),
                why: "unterminated quoted scalar (multi-line quotes are not scanned)",
            });
            return None;
        }
        self.note_key(line_no, &raw[i..=j]);
        Some(j + 1)
    }

    /// A flow collection opens on line `line_no`.
    fn open(&mut self, ctx: Context, line_no: usize) {
        self.flows.push(Flow {
            ctx,
            entry_has_colon: false,
            entry_has_key: false,
            entry_key_line: line_no,
            entry_key: String::new(),
        });
    }

    /// A flow entry ends at `c` (`,`, or `}` / `]`, which also close the collection): a mapping
    /// entry that had a key but no ':' is a finding.
    fn end_entry(&mut self, c: u8) {
        let f = self.flows.last_mut().expect("in a flow collection");
        if f.ctx == Context::FlowMap && f.entry_has_key && !f.entry_has_colon {
            self.out.push(Finding {
                line: f.entry_key_line,
                text: f.entry_key.clone(),
                why: "a flow-mapping entry without ':' (a comma inside an unquoted \
                      value split it: quote the value)",
            });
        }
        f.entry_has_colon = false;
        f.entry_has_key = false;
        f.entry_key.clear();
        if c != b',' {
            self.flows.pop();
        }
    }

    /// A plain scalar starting at `start`: up to ': ' (a key), ' #' (a comment), the line's end, and
    /// in a flow collection also ',', '}' and ']'; checked for both traps. The index after it.
    fn plain(&mut self, line_no: usize, raw: &str, start: usize) -> usize {
        let b = raw.as_bytes();
        let in_flow = !self.flows.is_empty();
        let mut j = start;
        while j < b.len() {
            let d = b[j];
            if d == b':' && colon_ends_key(b, j, in_flow) {
                break;
            }
            if d == b'#' && b[j - 1] == b' ' {
                break;
            }
            if in_flow && matches!(d, b',' | b'}' | b']' | b'{' | b'[') {
                break;
            }
            j += 1;
        }
        let word = raw[start..j].trim_end();
        let ctx = self.flows.last().map_or(Context::Block, |f| f.ctx);
        if yaml11_only_bool(word) {
            self.out.push(Finding {
                line: line_no,
                text: word.to_string(),
                why: "a YAML 1.1 boolean when unquoted (PyYAML reads true/false): quote it",
            });
        }
        if ctx != Context::Block {
            let opens = word.matches(['(', '[', '{']).count();
            let closes = word.matches([')', ']', '}']).count();
            if word.contains('(') != word.contains(')') || opens != closes {
                self.out.push(Finding {
                    line: line_no,
                    text: word.to_string(),
                    why: "unbalanced brackets in an unquoted flow scalar (a comma \
                          inside it ended it early: quote it)",
                });
            }
        }
        self.note_key(line_no, word);
        j
    }
}

/// Scan YAML text; every trap found.
fn scan(text: &str) -> Vec<Finding> {
    let mut s = Scanner::default();
    // a block scalar (`|`, `>`, with chomping/indent indicators) runs over the lines indented deeper
    // than the line that opened it
    let mut block_scalar_parent: Option<usize> = None;
    let lines: Vec<&str> = text.lines().collect();
    for (ln, raw) in lines.iter().enumerate() {
        let indent = raw.len() - raw.trim_start_matches(' ').len();
        if let Some(parent) = block_scalar_parent {
            if raw.trim().is_empty() || indent > parent {
                continue;
            }
            block_scalar_parent = None;
        }
        // a document marker or directive line
        if s.flows.is_empty()
            && (raw.starts_with("---") || raw.starts_with("...") || raw.starts_with('%'))
        {
            continue;
        }
        if s.line(ln + 1, raw, indent) {
            block_scalar_parent = Some(indent);
        }
    }
    if !s.flows.is_empty() {
        s.out.push(Finding {
            line: lines.len(),
            text: String::new(),
            why: "a flow collection is not closed at the end of the document",
        });
    }
    s.out
}

#[test]
fn the_scanner_finds_the_traps_and_passes_quoted_text() {
    let bad = [
        ("format: {type: string, enum: [obj, off, null]}", "off"),
        ("enabled: yes", "yes"),
        ("x: [On, b]", "On"),
        ("- n", "n"),
        (
            "report: {type: object, description: preprocessing report (residuals, timings)}",
            "preprocessing report (residuals",
        ),
        ("a: {description: one, two}", "two"),
        ("y: 1", "y"),
    ];
    for (text, what) in bad {
        let found = scan(text);
        assert!(
            found.iter().any(|f| f.text == what),
            "{text}: expected '{what}' among {found:?}"
        );
    }
    let good = [
        "format: {type: [string, \"null\"], enum: [\"obj\", \"off\", null]}",
        "report: {type: object, description: \"preprocessing report (residuals, timings)\"}",
        "a: {description: 'one, it''s two'}",
        "required: true",
        "description: the weight used (0 when off)",
        "description: plain text, with commas (in block context) and the word off",
        "# a comment: off, yes",
        "x: {a: 1} # off",
        "description: |\n  off\n  yes, (unbalanced\nnext: 1",
        "description: >-\n  on\n    no\nnext: [a, b]",
        "k: [\"y\", 'n']",
        "type: {type: string, description: \"urn:heatcorr:problem:<kind>\"}",
        "c: {application/problem+json: {schema: {$ref: \"#/components/schemas/Problem\"}}}",
    ];
    for text in good {
        let found = scan(text);
        assert!(found.is_empty(), "{text}: {found:?}");
    }
}

#[test]
fn openapi_yaml_has_no_yaml11_booleans_nor_split_flow_values() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml");
    let text = std::fs::read_to_string(path).unwrap();
    let found = scan(&text);
    assert!(
        found.is_empty(),
        "openapi.yaml:\n{}",
        found
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join("\n")
    );
}
