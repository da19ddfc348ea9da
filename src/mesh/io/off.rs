//! Object File Format (OFF) and its COFF / NOFF / NCOFF variants: a small line-based reader of our own
//! and a writer.
//!
//! Layout: header keyword (`[C][N]OFF`, or `CNOFF`), then `n_vertices n_faces n_edges` (on the same
//! line or the next), then one vertex record per line (`x y z`, then `nx ny nz` when N, then a colour
//! when C), then one face per line (`n i_1 .. i_n`, optionally followed by a face colour, ignored).
//! `#` starts a comment. Vertex colours are read: integer tokens as 0..255, otherwise as floats in
//! [0, 1]. Binary OFF is refused.
//!
//! Robustness: counts are checked against `max_vertices` and against the length of the file (a
//! vertex record needs at least 6 bytes, a face 8) before anything is allocated for them.

use super::{check_vertex_count, fan_triangulate, lines, ReadOptions};
use crate::mesh::{MeshError, TriMesh};
use std::fmt::Write as _;

const FORMAT: &str = "OFF";

/// Header keyword: (has normals, has colours).
fn keyword(token: &str) -> Option<(bool, bool)> {
    match token {
        "OFF" => Some((false, false)),
        "COFF" => Some((false, true)),
        "NOFF" => Some((true, false)),
        "NCOFF" | "CNOFF" => Some((true, true)),
        _ => None,
    }
}

/// Content lines: comment removed, trimmed, non-empty; with their 1-based line number.
fn content_lines(bytes: &[u8]) -> impl Iterator<Item = (usize, &[u8])> {
    lines(bytes).enumerate().filter_map(|(no, l)| {
        let l = match l.iter().position(|&b| b == b'#') {
            Some(k) => &l[..k],
            None => l,
        };
        let l = l.trim_ascii();
        (!l.is_empty()).then_some((no + 1, l))
    })
}

fn tokens(line: &[u8]) -> impl Iterator<Item = &str> {
    line.split(|b| b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| std::str::from_utf8(t).unwrap_or("\u{fffd}"))
}

pub(crate) fn looks_like_off(bytes: &[u8]) -> bool {
    let window = &bytes[..bytes.len().min(4096)];
    match content_lines(window).next() {
        Some((_, line)) => tokens(line).next().and_then(keyword).is_some(),
        None => false,
    }
}

pub(crate) fn read_off(bytes: &[u8], opts: &ReadOptions) -> Result<TriMesh, MeshError> {
    let mut it = content_lines(bytes).peekable();
    let (_, head) = it.next().ok_or_else(|| truncated("no header"))?;
    let mut head_tokens = tokens(head);
    let kw = head_tokens.next().unwrap_or("");
    let (has_normals, has_colours) =
        keyword(kw).ok_or_else(|| malformed(1, &format!("'{kw}' is not an OFF header")))?;
    let mut counts: Vec<&str> = head_tokens.collect();
    if counts.first() == Some(&"BINARY") {
        return Err(malformed(1, "binary OFF is not supported"));
    }
    let mut count_line_end = head.as_ptr() as usize + head.len() - bytes.as_ptr() as usize;
    if counts.is_empty() {
        let (no, line) = it
            .next()
            .ok_or_else(|| truncated("no vertex and face counts"))?;
        counts = tokens(line).collect();
        if counts.len() < 2 {
            return Err(malformed(no, "expected 'n_vertices n_faces n_edges'"));
        }
        count_line_end = line.as_ptr() as usize + line.len() - bytes.as_ptr() as usize;
    }
    if counts.len() < 2 {
        return Err(malformed(1, "expected 'n_vertices n_faces n_edges'"));
    }
    let parse_count = |s: &str| {
        s.parse::<u64>()
            .map_err(|_| malformed(1, &format!("'{s}' is not a count")))
    };
    let nv = parse_count(counts[0])?;
    let nf = parse_count(counts[1])?;
    let nv = check_vertex_count(nv, opts)?;
    // Every vertex record takes at least "0 0 0\n" and every face "3 0 1 2\n".
    let remaining = (bytes.len() - count_line_end) as u64;
    let needed = (nv as u64)
        .saturating_mul(6)
        .saturating_add(nf.saturating_mul(8));
    if needed > remaining.saturating_add(1) {
        return Err(truncated(&format!(
            "the header claims {nv} vertices and {nf} faces, which need at least {needed} bytes, but only {remaining} follow"
        )));
    }
    let nf = nf as usize;

    let mut positions = Vec::with_capacity(nv);
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let colour_at = if has_normals { 6 } else { 3 };
    for k in 0..nv {
        let (no, line) = it
            .next()
            .ok_or_else(|| truncated(&format!("expected {nv} vertices, found {k}")))?;
        let vals: Vec<&str> = tokens(line).collect();
        let last = it.peek().is_none();
        if vals.len() < 3 {
            return Err(if last {
                truncated("the last vertex record is incomplete")
            } else {
                malformed(no, "a vertex needs three coordinates")
            });
        }
        let mut p = [0.0; 3];
        for c in 0..3 {
            p[c] = vals[c]
                .parse::<f64>()
                .map_err(|_| malformed(no, &format!("'{}' is not a number", vals[c])))?;
        }
        positions.push(p);
        if has_colours {
            if vals.len() < colour_at + 3 {
                return Err(if last {
                    truncated("the last vertex record is incomplete")
                } else {
                    malformed(no, "a COFF vertex needs a colour")
                });
            }
            let cs = &vals[colour_at..colour_at + 3];
            let integer = cs.iter().all(|s| s.bytes().all(|b| b.is_ascii_digit()));
            let mut c = [0f32; 3];
            for j in 0..3 {
                let v = cs[j]
                    .parse::<f32>()
                    .map_err(|_| malformed(no, "bad vertex colour"))?;
                c[j] = if integer { v / 255.0 } else { v };
            }
            colors.push(c);
        }
    }
    let mut faces = Vec::with_capacity(nf.min(4 * nv + 16));
    let mut poly = Vec::new();
    for k in 0..nf {
        let (no, line) = it
            .next()
            .ok_or_else(|| truncated(&format!("expected {nf} faces, found {k}")))?;
        let last = it.peek().is_none();
        let mut t = tokens(line);
        let n: usize = t
            .next()
            .unwrap_or("")
            .parse()
            .map_err(|_| malformed(no, "a face starts with its number of vertices"))?;
        poly.clear();
        for _ in 0..n {
            let Some(s) = t.next() else {
                return Err(if last {
                    truncated("the last face is incomplete")
                } else {
                    malformed(no, "a face has fewer indices than it claims")
                });
            };
            let i: i64 = s
                .parse()
                .map_err(|_| malformed(no, &format!("'{s}' is not a vertex index")))?;
            if i < 0 || i as u64 >= nv as u64 {
                return Err(MeshError::IndexOutOfRange {
                    face: faces.len(),
                    index: i,
                    vertices: nv,
                });
            }
            poly.push(i as u32);
        }
        if n < 3 {
            return Err(malformed(no, "a face needs at least three vertices"));
        }
        fan_triangulate(&poly, &mut faces);
    }
    let colors = if has_colours { Some(colors) } else { None };
    Ok(TriMesh {
        positions,
        faces,
        colors,
    })
}

fn malformed(line_no: usize, what: &str) -> MeshError {
    MeshError::Malformed {
        format: FORMAT,
        detail: super::one_line(&format!("line {line_no}: {what}")),
    }
}

fn truncated(what: &str) -> MeshError {
    MeshError::Truncated {
        format: FORMAT,
        detail: super::one_line(what),
    }
}

/// OFF text (COFF with float RGBA colours when the mesh has colours); positions in f64 shortest
/// round-trip form.
pub(crate) fn write_off(mesh: &TriMesh) -> Vec<u8> {
    let mut s = String::with_capacity(mesh.positions.len() * 60 + mesh.faces.len() * 24);
    s.push_str(if mesh.colors.is_some() {
        "COFF\n"
    } else {
        "OFF\n"
    });
    let _ = writeln!(s, "{} {} 0", mesh.positions.len(), mesh.faces.len());
    for (i, p) in mesh.positions.iter().enumerate() {
        let _ = write!(s, "{:?} {:?} {:?}", p[0], p[1], p[2]);
        if let Some(c) = mesh.colors.as_ref() {
            let c = c.get(i).copied().unwrap_or([1.0; 3]);
            let _ = write!(s, " {:?} {:?} {:?} 1.0", c[0], c[1], c[2]);
        }
        s.push('\n');
    }
    for f in &mesh.faces {
        let _ = writeln!(s, "3 {} {} {}", f[0], f[1], f[2]);
    }
    s.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::io::read_mesh;

    const QUAD: &str =
        "OFF\n# a comment\n4 1 0\n0 0 0\n1 0 0 # trailing\n1 1 0\n0 1 0\n4 0 1 2 3 255 0 0\n";

    #[test]
    fn reads_polygons_comments_and_face_colours() {
        let m = read_off(QUAD.as_bytes(), &ReadOptions::default()).unwrap();
        assert_eq!(m.positions.len(), 4);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert!(m.colors.is_none());
    }

    #[test]
    fn variants() {
        let coff = "COFF 3 1 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n0 1 0 0 0 255 255\n3 0 1 2\n";
        let m = read_off(coff.as_bytes(), &ReadOptions::default()).unwrap();
        assert_eq!(m.colors.unwrap()[1], [0.0, 1.0, 0.0]);
        let noff = "NOFF\n3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n";
        assert_eq!(
            read_off(noff.as_bytes(), &ReadOptions::default())
                .unwrap()
                .positions[1],
            [1.0, 0.0, 0.0]
        );
        let ncoff = "NCOFF\n3 1 0\n0 0 0 0 0 1 0.5 0.5 0.5 1\n1 0 0 0 0 1 1.0 0 0 1\n0 1 0 0 0 1 0 0 1.0 1\n3 0 1 2\n";
        assert_eq!(
            read_off(ncoff.as_bytes(), &ReadOptions::default())
                .unwrap()
                .colors
                .unwrap()[0],
            [0.5; 3]
        );
    }

    #[test]
    fn errors() {
        let o = ReadOptions::default();
        let cut = &QUAD.as_bytes()[..QUAD.len() - 30];
        assert!(
            matches!(read_off(cut, &o), Err(MeshError::Truncated { .. })),
            "{:?}",
            read_off(cut, &o)
        );
        let oor = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n";
        assert_eq!(
            read_off(oor.as_bytes(), &o),
            Err(MeshError::IndexOutOfRange {
                face: 0,
                index: 3,
                vertices: 3
            })
        );
        let huge = "OFF\n1000000000000 1 0\n0 0 0\n";
        let t = std::time::Instant::now();
        assert_eq!(
            read_off(huge.as_bytes(), &o),
            Err(MeshError::TooManyVertices {
                count: 1_000_000_000_000,
                limit: o.max_vertices
            })
        );
        let big_limit = ReadOptions {
            max_vertices: usize::MAX,
        };
        assert!(matches!(
            read_off(huge.as_bytes(), &big_limit),
            Err(MeshError::Truncated { .. })
        ));
        assert!(t.elapsed().as_millis() < 100);
        let inf = "OFF\n3 1 0\n0 0 0\n1 inf 0\n0 1 0\n3 0 1 2\n";
        assert_eq!(
            read_mesh(inf.as_bytes(), None, &o),
            Err(MeshError::NonFinite { vertex: 1 })
        );
        let nofaces = "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n";
        assert_eq!(
            read_mesh(nofaces.as_bytes(), None, &o),
            Err(MeshError::NoTriangles)
        );
        assert!(matches!(
            read_off(b"OFF BINARY\n", &o),
            Err(MeshError::Malformed { .. })
        ));
    }

    #[test]
    fn writer_round_trips() {
        let mut m = crate::mesh::generate::torus(1.0, 0.3, 12, 8);
        assert_eq!(
            read_off(&write_off(&m), &ReadOptions::default()).unwrap(),
            m
        );
        m.colors = Some(
            (0..m.n_vertices())
                .map(|i| [0.5, i as f32 / 96.0, 0.125])
                .collect(),
        );
        assert_eq!(
            read_off(&write_off(&m), &ReadOptions::default()).unwrap(),
            m
        );
    }
}
