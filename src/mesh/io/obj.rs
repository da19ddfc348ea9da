//! Wavefront OBJ: a small reader of our own and a writer.
//!
//! Why not tobj: tobj (4.0.5) splits the file into one model per object/group and renumbers each
//! model's vertices by first use, dropping unreferenced ones, so vertex i of its result is not the
//! i-th `v` line; and without its `use_f64` feature it stores positions as f32. Answers are given in
//! upload vertex order, so this reader keeps one global vertex list: vertex i = i-th `v` line.
//!
//! Read: `v x y z [w]` and the colour extension `v x y z r g b`; `f` with `v`, `v/vt`, `v//vn`,
//! `v/vt/vn` references, positive (1-based) and negative (relative) indices, polygons
//! fan-triangulated; `\` line continuations. Everything else (`vt`, `vn`, `l`, `p`, `o`, `g`, `s`,
//! `usemtl`, `mtllib`, ...) is ignored: material libraries are never opened.

use super::{check_vertex_count, fan_triangulate, lines, ReadOptions};
use crate::mesh::{MeshError, TriMesh};
use std::fmt::Write as _;

const FORMAT: &str = "OBJ";

/// OBJ statements that may appear in a file (for content detection).
const KEYWORDS: &[&str] = &[
    "v",
    "vt",
    "vn",
    "vp",
    "f",
    "l",
    "p",
    "o",
    "g",
    "s",
    "mg",
    "usemtl",
    "mtllib",
    "cstype",
    "deg",
    "bmat",
    "step",
    "curv",
    "curv2",
    "surf",
    "parm",
    "trim",
    "hole",
    "scrv",
    "sp",
    "end",
    "con",
    "bevel",
    "c_interp",
    "d_interp",
    "lod",
    "shadow_obj",
    "trace_obj",
    "ctech",
    "stech",
    "call",
    "csh",
    "maplib",
    "usemap",
];

/// True when the first 64 KiB consist of OBJ statements (or comments and blank lines) and contain at
/// least one `v` line.
pub(crate) fn looks_like_obj(bytes: &[u8]) -> bool {
    // Every statement line must start with an OBJ keyword, and one must be a `v` line. Comment
    // lines are skipped as bytes (any encoding), as are the continuations of a line ending in `\`.
    // The scan stops at the first line that is not OBJ, or at the first statement line past 64 KiB
    // once a `v` line has been seen (a long comment before the vertices does not hide them).
    let mut has_vertex = false;
    let mut continued = false;
    let mut offset = 0usize;
    for line in lines(bytes) {
        let start = offset;
        offset += line.len() + 1;
        let was_continued = continued;
        continued = line.trim_ascii_end().ends_with(b"\\");
        let t = line.trim_ascii_start();
        if t.is_empty() || t[0] == b'#' || was_continued {
            continue;
        }
        if has_vertex && start >= 1 << 16 {
            return true;
        }
        let first = t.split(|b| b.is_ascii_whitespace()).next().unwrap_or(&[]);
        if !KEYWORDS.iter().any(|k| k.as_bytes() == first) {
            return false;
        }
        if first == b"v" {
            has_vertex = true;
        }
    }
    has_vertex
}

fn logical_lines(bytes: &[u8]) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut acc = String::new();
    let mut start = 0usize;
    for (no, line) in lines(bytes).enumerate() {
        let text = String::from_utf8_lossy(line);
        if acc.is_empty() {
            start = no;
        }
        if let Some(stripped) = text.strip_suffix('\\') {
            acc.push_str(stripped);
            acc.push(' ');
            continue;
        }
        acc.push_str(&text);
        out.push((start + 1, std::mem::take(&mut acc)));
    }
    if !acc.is_empty() {
        out.push((start + 1, acc));
    }
    out
}

fn is_vertex_line(line: &[u8]) -> bool {
    let t = line
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .map(|k| &line[k..])
        .unwrap_or(&[]);
    t.len() >= 2 && t[0] == b'v' && (t[1] == b' ' || t[1] == b'\t')
}

pub(crate) fn read_obj(bytes: &[u8], opts: &ReadOptions) -> Result<TriMesh, MeshError> {
    // Count `v` lines first so that the limit is checked before the position list is allocated.
    let claimed = lines(bytes).filter(|l| is_vertex_line(l)).count();
    let n_claimed = check_vertex_count(claimed as u64, opts)?;
    let mut positions: Vec<[f64; 3]> = Vec::with_capacity(n_claimed);
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let mut all_coloured = true;
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut poly: Vec<u32> = Vec::new();
    // Indices are resolved against the vertices seen so far (negative ones must be); positive ones
    // may refer forward and are checked at the end, in `validate`.
    for (line_no, line) in logical_lines(bytes) {
        let line = line.split('#').next().unwrap_or("");
        let mut tokens = line.split_ascii_whitespace();
        match tokens.next() {
            Some("v") => {
                let vals: Vec<&str> = tokens.collect();
                if vals.len() < 3 {
                    return Err(malformed(line_no, "a vertex needs three coordinates"));
                }
                let mut p = [0.0; 3];
                for k in 0..3 {
                    p[k] = parse_f64(vals[k], line_no)?;
                }
                positions.push(p);
                if vals.len() >= 6 {
                    let mut c = [0f32; 3];
                    for k in 0..3 {
                        c[k] = vals[3 + k]
                            .parse::<f32>()
                            .map_err(|_| malformed(line_no, "bad vertex colour"))?;
                    }
                    colors.push(c);
                } else {
                    all_coloured = false;
                }
            }
            Some("f") => {
                poly.clear();
                let n_seen = positions.len() as i64;
                for tok in tokens {
                    let vref = tok.split('/').next().unwrap_or("");
                    let raw: i64 = vref.parse().map_err(|_| {
                        malformed(line_no, &format!("bad vertex reference '{tok}'"))
                    })?;
                    let index = match raw {
                        r if r > 0 => r - 1,
                        r if r < 0 => n_seen + r,
                        _ => -1,
                    };
                    if index < 0 || index > u32::MAX as i64 {
                        return Err(MeshError::IndexOutOfRange {
                            face: faces.len(),
                            index,
                            vertices: positions.len(),
                        });
                    }
                    poly.push(index as u32);
                }
                if poly.len() < 3 {
                    return Err(malformed(line_no, "a face needs at least three vertices"));
                }
                fan_triangulate(&poly, &mut faces);
            }
            _ => {}
        }
    }
    let colors = if all_coloured && !positions.is_empty() {
        Some(colors)
    } else {
        None
    };
    Ok(TriMesh {
        positions,
        faces,
        colors,
    })
}

fn parse_f64(s: &str, line_no: usize) -> Result<f64, MeshError> {
    s.parse::<f64>()
        .map_err(|_| malformed(line_no, &format!("'{s}' is not a number")))
}

fn malformed(line_no: usize, what: &str) -> MeshError {
    MeshError::Malformed {
        format: FORMAT,
        detail: super::one_line(&format!("line {line_no}: {what}")),
    }
}

/// OBJ text: `v x y z` (f64 shortest round-trip form) or `v x y z r g b`, then 1-based `f a b c`.
pub(crate) fn write_obj(mesh: &TriMesh) -> Vec<u8> {
    let mut s = String::with_capacity(mesh.positions.len() * 60 + mesh.faces.len() * 24);
    s.push_str("# written by heatcorr\n");
    for (i, p) in mesh.positions.iter().enumerate() {
        let _ = write!(s, "v {:?} {:?} {:?}", p[0], p[1], p[2]);
        if let Some(c) = mesh.colors.as_ref().and_then(|c| c.get(i)) {
            let _ = write!(s, " {:?} {:?} {:?}", c[0], c[1], c[2]);
        }
        s.push('\n');
    }
    for f in &mesh.faces {
        let _ = writeln!(
            s,
            "f {} {} {}",
            f[0] as u64 + 1,
            f[1] as u64 + 1,
            f[2] as u64 + 1
        );
    }
    s.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::io::{read_mesh, validate, Format};

    fn opts() -> ReadOptions {
        ReadOptions::default()
    }

    #[test]
    fn vertex_order_is_file_order_across_objects_and_groups() {
        let text = "o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\no b\nv 5 5 5\ng g1\nv 6 5 5\nv 5 6 5\nf 4 5 6\nf 1 2 3\n";
        let m = read_obj(text.as_bytes(), &opts()).unwrap();
        assert_eq!(m.positions.len(), 6);
        assert_eq!(m.positions[3], [5.0, 5.0, 5.0]);
        assert_eq!(m.faces, vec![[3, 4, 5], [0, 1, 2]]);
    }

    #[test]
    fn slash_forms_negative_indices_and_polygons() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0 # c\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2//1 3/1 4\nf -4 -3 \\\n -2 # comment\n";
        let m = read_obj(text.as_bytes(), &opts()).unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
    }

    #[test]
    fn mtllib_is_ignored_and_colours_are_read() {
        let text =
            "mtllib /etc/passwd\nusemtl x\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n";
        let m = read_obj(text.as_bytes(), &opts()).unwrap();
        assert_eq!(m.colors.unwrap()[1], [0.0, 1.0, 0.0]);
    }

    #[test]
    fn errors() {
        let nan = "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n";
        assert_eq!(
            read_mesh(nan.as_bytes(), None, &opts()),
            Err(MeshError::NonFinite { vertex: 1 })
        );
        let oor = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n";
        assert!(matches!(
            read_mesh(oor.as_bytes(), None, &opts()),
            Err(MeshError::IndexOutOfRange {
                face: 0,
                index: 3,
                vertices: 3
            })
        ));
        let neg = "v 0 0 0\nf -1 -2 -3\n";
        assert!(matches!(
            read_obj(neg.as_bytes(), &opts()),
            Err(MeshError::IndexOutOfRange { index: -1, .. })
        ));
        let zero = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n";
        assert!(matches!(
            read_obj(zero.as_bytes(), &opts()),
            Err(MeshError::IndexOutOfRange { .. })
        ));
        let none = "v 0 0 0\nv 1 0 0\nv 0 1 0\n";
        assert_eq!(
            read_mesh(none.as_bytes(), None, &opts()),
            Err(MeshError::NoTriangles)
        );
        let many = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        assert_eq!(
            read_mesh(many.as_bytes(), None, &ReadOptions { max_vertices: 2 }),
            Err(MeshError::TooManyVertices { count: 3, limit: 2 })
        );
        let bad = "v 0 0\nf 1 2 3\n";
        assert!(matches!(
            read_obj(bad.as_bytes(), &opts()),
            Err(MeshError::Malformed { .. })
        ));
    }

    #[test]
    fn writer_round_trips_exactly() {
        let mut m = crate::mesh::generate::icosphere(2);
        m.positions[0][0] = 0.1 + 0.2; // not a short decimal
        m.positions[1][1] = 1e-300;
        m.colors = Some(
            (0..m.n_vertices())
                .map(|i| [i as f32 / 7.0, 0.25, 1.0])
                .collect(),
        );
        let back = read_mesh(&write_obj(&m), Some(Format::Obj), &opts()).unwrap();
        validate(&back).unwrap();
        assert_eq!(back, m);
    }
}
