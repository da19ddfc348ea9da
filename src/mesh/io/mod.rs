//! Reading and writing meshes from bytes. The format is detected from the content (magic bytes and
//! headers); a file extension or content type is only a hint, used when the content is not recognised.
//! Nothing here ever opens a path named inside a file (OBJ material libraries, glTF external URIs).
//!
//! Upload vertex order (the order in which answers are given back):
//! - OBJ: vertex i is the i-th `v` line of the file (whatever objects or groups it is in).
//! - OFF, PLY: vertex i is the i-th vertex record.
//! - glTF/GLB: the concatenation, in traversal order, of the vertices of every TRIANGLES primitive of
//!   every mesh node of the default scene (scene 0 when none is marked default). Traversal is depth
//!   first: root nodes in the scene's order, a node's own mesh (primitives in order) before its
//!   children. A mesh used by two nodes contributes two copies.
//!
//! Every reader checks a claimed vertex count against [`ReadOptions::max_vertices`] before allocating,
//! and the common checks ([`validate`]) give `NonFinite`, `IndexOutOfRange` and `NoTriangles`.
//! Face numbers in errors are 0-based triangle numbers after fan triangulation; vertex indices are
//! 0-based.

use super::{MeshError, TriMesh};

mod gltf;
mod obj;
mod off;
mod ply;

pub use self::gltf::{write_glb_scene, write_gltf_json};
pub use self::ply::write_ply_ascii;

/// Mesh file formats heatcorr reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    Obj,
    /// glTF 2.0 JSON (`.gltf`), buffers as `data:` URIs only.
    Gltf,
    /// glTF 2.0 binary container (`.glb`).
    Glb,
    Ply,
    Off,
}

impl Format {
    /// The usual file extension (without the dot).
    pub fn extension(self) -> &'static str {
        match self {
            Format::Obj => "obj",
            Format::Gltf => "gltf",
            Format::Glb => "glb",
            Format::Ply => "ply",
            Format::Off => "off",
        }
    }

    /// The format named by a file extension (case-insensitive, with or without the dot).
    pub fn from_extension(ext: &str) -> Option<Format> {
        let e = ext.trim_start_matches('.').to_ascii_lowercase();
        match e.as_str() {
            "obj" => Some(Format::Obj),
            "gltf" => Some(Format::Gltf),
            "glb" => Some(Format::Glb),
            "ply" => Some(Format::Ply),
            "off" => Some(Format::Off),
            _ => None,
        }
    }

    /// A media type for HTTP responses.
    pub fn media_type(self) -> &'static str {
        match self {
            Format::Obj => "model/obj",
            Format::Gltf => "model/gltf+json",
            Format::Glb => "model/gltf-binary",
            Format::Ply => "application/x-ply",
            Format::Off => "application/x-off",
        }
    }
}

/// Limits applied while reading, before memory is allocated for counts a file claims.
#[derive(Clone, Debug)]
pub struct ReadOptions {
    pub max_vertices: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            max_vertices: 2_000_000,
        }
    }
}

/// Recognise the format from the content alone: the GLB magic `glTF`, a JSON object with an
/// `"asset"` member (glTF), the `ply` first line, an OFF/COFF/NOFF/NCOFF header keyword (after
/// optional `#` comment lines), or text whose lines are OBJ statements with at least one `v` line.
pub fn detect_format(bytes: &[u8]) -> Option<Format> {
    if bytes.starts_with(b"glTF") {
        return Some(Format::Glb);
    }
    let body = strip_bom(bytes);
    let trimmed = trim_ascii_start(body);
    if trimmed.first() == Some(&b'{') {
        let window = &trimmed[..trimmed.len().min(1 << 20)];
        if window.windows(7).any(|w| w == b"\"asset\"") {
            return Some(Format::Gltf);
        }
        return None;
    }
    if body.starts_with(b"ply\n") || body.starts_with(b"ply\r\n") {
        return Some(Format::Ply);
    }
    if off::looks_like_off(body) {
        return Some(Format::Off);
    }
    if obj::looks_like_obj(body) {
        return Some(Format::Obj);
    }
    None
}

/// A format hint from a file name's extension (`.obj`, `.gltf`, `.glb`, `.ply`, `.off`), used only
/// when the content is not recognised.
pub fn format_from_extension(path: &std::path::Path) -> Option<Format> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    Some(match ext.as_str() {
        "obj" => Format::Obj,
        "gltf" => Format::Gltf,
        "glb" => Format::Glb,
        "ply" => Format::Ply,
        "off" => Format::Off,
        _ => return None,
    })
}

/// Read a triangle mesh from bytes. The format detected from the content wins over `hint`; the hint
/// is used only when the content is not recognised. Polygons are fan-triangulated.
pub fn read_mesh(
    bytes: &[u8],
    hint: Option<Format>,
    opts: &ReadOptions,
) -> Result<TriMesh, MeshError> {
    if bytes.is_empty() {
        return Err(MeshError::UnknownFormat);
    }
    let format = detect_format(bytes)
        .or(hint)
        .ok_or(MeshError::UnknownFormat)?;
    // A UTF-8 byte order mark before a text format is not part of its first line (an OBJ lost its
    // first vertex to it, an OFF its header keyword, a glTF its JSON).
    let text = strip_bom(bytes);
    let mesh = match format {
        Format::Obj => obj::read_obj(text, opts)?,
        Format::Gltf => self::gltf::read_gltf(text, opts)?,
        Format::Glb => self::gltf::read_gltf(bytes, opts)?,
        Format::Ply => ply::read_ply(bytes, opts)?,
        Format::Off => off::read_off(text, opts)?,
    };
    validate(&mesh)?;
    Ok(mesh)
}

/// Write a mesh in `format`, with per-vertex colours when `mesh.colors` is `Some`: OBJ `v x y z r g b`,
/// PLY (binary little endian, double positions) uchar `red green blue`, OFF as COFF, glTF `COLOR_0`.
/// Positions are written to round-trip f64 exactly in OBJ, OFF and PLY; glTF stores f32.
/// `Format::Gltf` gives a `.gltf` JSON with the buffer as a `data:` URI; `Format::Glb` a GLB.
pub fn write_mesh(mesh: &TriMesh, format: Format) -> Vec<u8> {
    match format {
        Format::Obj => obj::write_obj(mesh),
        Format::Ply => ply::write_ply_binary(mesh),
        Format::Off => off::write_off(mesh),
        Format::Glb => write_glb_scene(&[mesh]),
        Format::Gltf => write_gltf_json(&[mesh]),
    }
}

/// The checks every reader ends with: finite coordinates, indices in range, at least one triangle.
pub fn validate(mesh: &TriMesh) -> Result<(), MeshError> {
    if let Some(vertex) = mesh
        .positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(MeshError::NonFinite { vertex });
    }
    let n = mesh.positions.len();
    for (face, f) in mesh.faces.iter().enumerate() {
        for &i in f {
            if i as usize >= n {
                return Err(MeshError::IndexOutOfRange {
                    face,
                    index: i as i64,
                    vertices: n,
                });
            }
        }
    }
    if mesh.faces.is_empty() {
        return Err(MeshError::NoTriangles);
    }
    if let Some(c) = &mesh.colors {
        if c.len() != n {
            return Err(MeshError::Malformed {
                format: "mesh",
                detail: format!("{} colours for {} vertices", c.len(), n),
            });
        }
    }
    Ok(())
}

/// Refuse a claimed vertex count above the limit (called before anything is allocated for it).
pub(crate) fn check_vertex_count(count: u64, opts: &ReadOptions) -> Result<usize, MeshError> {
    if count > opts.max_vertices as u64 {
        return Err(MeshError::TooManyVertices {
            count: usize::try_from(count).unwrap_or(usize::MAX),
            limit: opts.max_vertices,
        });
    }
    Ok(count as usize)
}

/// Fan triangulation of a polygon (v0, v1, v2), (v0, v2, v3), ...; `out` receives the triangles.
pub(crate) fn fan_triangulate(poly: &[u32], out: &mut Vec<[u32; 3]>) {
    for k in 1..poly.len().saturating_sub(1) {
        out.push([poly[0], poly[k], poly[k + 1]]);
    }
}

/// An error detail as one short line: line breaks, tabs and other control characters (from a
/// parser's multi-line message or from the file itself) become single spaces, and the text is cut
/// at 300 characters, so that a message is one line on a terminal and in a log.
pub(crate) fn one_line(detail: &str) -> String {
    const MAX: usize = 300;
    let mut out = String::with_capacity(detail.len().min(MAX + 4));
    let mut space = false;
    for (n, c) in detail.chars().enumerate() {
        if n >= MAX {
            out.push_str(" ...");
            break;
        }
        if c.is_control() || c.is_whitespace() {
            if !space && !out.is_empty() {
                out.push(' ');
            }
            space = true;
        } else {
            out.push(c);
            space = false;
        }
    }
    out.truncate(out.trim_end().len());
    out
}

fn strip_bom(bytes: &[u8]) -> &[u8] {
    bytes
        .strip_prefix(b"\xEF\xBB\xBF".as_slice())
        .unwrap_or(bytes)
}

fn trim_ascii_start(bytes: &[u8]) -> &[u8] {
    let k = bytes
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(bytes.len());
    &bytes[k..]
}

/// Text lines of a byte buffer, split at `\n`, with a trailing `\r` removed.
pub(crate) fn lines(bytes: &[u8]) -> impl Iterator<Item = &[u8]> {
    bytes
        .split(|&b| b == b'\n')
        .map(|l| l.strip_suffix(b"\r").unwrap_or(l))
}

/// A float colour in [0, 1] to a byte.
pub(crate) fn colour_to_u8(c: f32) -> u8 {
    if c.is_nan() {
        return 0;
    }
    (c.clamp(0.0, 1.0) * 255.0).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn detect_each_format() {
        assert_eq!(detect_format(b"glTF\x02\0\0\0"), Some(Format::Glb));
        assert_eq!(
            detect_format(b" {\"asset\":{\"version\":\"2.0\"}}"),
            Some(Format::Gltf)
        );
        assert_eq!(detect_format(b"{\"a\":1}"), None);
        assert_eq!(detect_format(b"ply\nformat ascii 1.0\n"), Some(Format::Ply));
        assert_eq!(detect_format(b"# c\nOFF\n3 1 0\n"), Some(Format::Off));
        assert_eq!(detect_format(b"COFF 3 1 0\n"), Some(Format::Off));
        assert_eq!(detect_format(b"NCOFF\n"), Some(Format::Off));
        assert_eq!(
            detect_format(b"# x\nv 0 0 0\nv 1 0 0\nf 1 2 3\n"),
            Some(Format::Obj)
        );
        assert_eq!(detect_format(b"hello world\n"), None);
        assert_eq!(detect_format(b""), None);
    }

    #[test]
    fn detection_wins_over_hint_and_hint_used_otherwise() {
        let off = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
        let m = read_mesh(off, Some(Format::Obj), &ReadOptions::default()).unwrap();
        assert_eq!(m.n_faces(), 1);
        // An OBJ with only face lines first is not recognised; the hint makes it readable.
        let mut obj = String::new();
        obj.push_str("f 1 2 3\n");
        obj.push_str("v 0 0 0\nv 1 0 0\nv 0 1 0\n");
        assert_eq!(detect_format(obj.as_bytes()), Some(Format::Obj));
        let weird = b"\nvertices follow\n";
        assert_eq!(
            read_mesh(weird, None, &ReadOptions::default()),
            Err(MeshError::UnknownFormat)
        );
    }

    #[test]
    fn one_line_details() {
        assert_eq!(one_line("a\n\tb  c\r\n"), "a b c");
        let long = "x".repeat(1000);
        assert_eq!(one_line(&long).chars().count(), 304);
    }

    #[test]
    fn bom_and_long_comments_before_text_formats() {
        let o = ReadOptions::default();
        let obj = b"\xEF\xBB\xBFv 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n";
        assert_eq!(read_mesh(obj, None, &o).unwrap().n_vertices(), 3);
        let off = b"\xEF\xBB\xBFOFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
        assert_eq!(read_mesh(off, None, &o).unwrap().n_faces(), 1);
        let mut long = format!("#{}\n", "c".repeat(100_000)).into_bytes();
        long.extend_from_slice(b"# \xff\xfe\nv 0 0 \\\n0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
        assert_eq!(detect_format(&long), Some(Format::Obj));
        assert_eq!(read_mesh(&long, None, &o).unwrap().n_vertices(), 3);
    }

    #[test]
    fn empty_and_random_bytes_are_unknown() {
        assert_eq!(
            read_mesh(b"", Some(Format::Obj), &ReadOptions::default()),
            Err(MeshError::UnknownFormat)
        );
        let random: Vec<u8> = (0..4096u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        assert_eq!(
            read_mesh(&random, None, &ReadOptions::default()),
            Err(MeshError::UnknownFormat)
        );
    }
}
