//! Stanford PLY, ascii and binary (little and big endian), read through ply-rs-bw with element types
//! of our own (no per-element hash maps); written by hand.
//!
//! Read: element `vertex` with `x y z` (any scalar type, float or double usually) and optional
//! `red green blue` (uchar, or float in [0, 1]); element `face` with a `vertex_indices` or
//! `vertex_index` list, polygons fan-triangulated; other elements are skipped. The vertex count of the
//! header is checked against `max_vertices`, and for binary files the payload's minimum size against
//! the length of the file, before the payload is read.

use super::{check_vertex_count, colour_to_u8, fan_triangulate, one_line, ReadOptions};
use crate::mesh::{MeshError, TriMesh};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    Encoding, Property, PropertyAccess, PropertyAccessResult, PropertyType, ScalarType,
};
use std::fmt::Write as _;
use std::io::Cursor;

const FORMAT: &str = "PLY";

#[derive(Default)]
struct PlyVertex {
    p: [f64; 3],
    set: u8,
    rgb: [f32; 3],
    rgb_set: u8,
}

fn scalar_f64(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

impl PropertyAccess for PlyVertex {
    fn new() -> Self {
        PlyVertex::default()
    }
    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        let axis = match name {
            "x" => Some(0),
            "y" => Some(1),
            "z" => Some(2),
            _ => None,
        };
        if let Some(k) = axis {
            return match scalar_f64(&property) {
                Some(v) => {
                    self.p[k] = v;
                    self.set |= 1 << k;
                    PropertyAccessResult::Set
                }
                None => PropertyAccessResult::UnsupportedType,
            };
        }
        let channel = match name {
            "red" | "r" | "diffuse_red" => Some(0),
            "green" | "g" | "diffuse_green" => Some(1),
            "blue" | "b" | "diffuse_blue" => Some(2),
            _ => None,
        };
        if let Some(k) = channel {
            let v = match property {
                Property::UChar(v) => v as f32 / 255.0,
                Property::Float(v) => v,
                Property::Double(v) => v as f32,
                _ => return PropertyAccessResult::Ignored,
            };
            self.rgb[k] = v;
            self.rgb_set |= 1 << k;
            return PropertyAccessResult::Set;
        }
        PropertyAccessResult::Ignored
    }
}

#[derive(Default)]
struct PlyFace {
    indices: Vec<i64>,
    set: bool,
}

impl PropertyAccess for PlyFace {
    fn new() -> Self {
        PlyFace::default()
    }
    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        if name != "vertex_indices" && name != "vertex_index" {
            return PropertyAccessResult::Ignored;
        }
        self.indices = match property {
            Property::ListChar(v) => v.into_iter().map(i64::from).collect(),
            Property::ListUChar(v) => v.into_iter().map(i64::from).collect(),
            Property::ListShort(v) => v.into_iter().map(i64::from).collect(),
            Property::ListUShort(v) => v.into_iter().map(i64::from).collect(),
            Property::ListInt(v) => v.into_iter().map(i64::from).collect(),
            Property::ListUInt(v) => v.into_iter().map(i64::from).collect(),
            _ => return PropertyAccessResult::UnsupportedType,
        };
        self.set = true;
        PropertyAccessResult::Set
    }
}

/// An element we do not need: every property ignored.
struct Skip;
impl PropertyAccess for Skip {
    fn new() -> Self {
        Skip
    }
}

fn scalar_size(t: &ScalarType) -> u64 {
    match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    }
}

/// The work bound of a PLY payload, checked before any record is read: every element's records must
/// fit in the bytes that follow the header. A record takes at least the sizes of its scalars and list
/// counts in binary, and at least two characters a property (a digit and a separator) in ASCII, less
/// the final newline. An element with records but no properties is refused: its records carry nothing
/// and take no bytes, so no size check could bound a loop over them.
fn check_payload_size(header: &ply_rs_bw::ply::Header, remaining: u64) -> Result<(), MeshError> {
    let ascii = matches!(header.encoding, Encoding::Ascii);
    let mut needed: u64 = 0;
    for (name, e) in &header.elements {
        if e.count > 0 && e.properties.is_empty() {
            return Err(MeshError::Malformed {
                format: FORMAT,
                detail: format!("element '{name}' has {} records but no properties", e.count),
            });
        }
        let per: u64 = if ascii {
            2 * e.properties.len() as u64
        } else {
            e.properties
                .values()
                .map(|p| match &p.data_type {
                    PropertyType::Scalar(t) => scalar_size(t),
                    PropertyType::List(c, _) => scalar_size(c),
                })
                .sum()
        };
        needed = needed.saturating_add((e.count as u64).saturating_mul(per));
    }
    if ascii {
        needed = needed.saturating_sub(1);
    }
    if needed > remaining {
        return Err(MeshError::Truncated {
            format: FORMAT,
            detail: format!(
                "the header's elements need at least {needed} bytes, but only {remaining} follow"
            ),
        });
    }
    Ok(())
}

fn map_err(e: ply_rs_bw::parser::ParseError) -> MeshError {
    if e.kind() == std::io::ErrorKind::UnexpectedEof {
        MeshError::Truncated {
            format: FORMAT,
            detail: one_line(&e.to_string()),
        }
    } else {
        MeshError::Malformed {
            format: FORMAT,
            detail: one_line(&e.to_string()),
        }
    }
}

pub(crate) fn read_ply(bytes: &[u8], opts: &ReadOptions) -> Result<TriMesh, MeshError> {
    let mut reader = Reader::new(Cursor::new(bytes));
    let header = Parser::<Skip>::new()
        .read_header(&mut reader)
        .map_err(|e| {
            // a header without `end_header` is a cut file
            if e.kind() == std::io::ErrorKind::UnexpectedEof
                || !bytes.windows(10).any(|w| w == b"end_header")
            {
                MeshError::Truncated {
                    format: FORMAT,
                    detail: one_line(&format!("header: {e}")),
                }
            } else {
                MeshError::Malformed {
                    format: FORMAT,
                    detail: one_line(&format!("header: {e}")),
                }
            }
        })?;
    let vdef = header
        .elements
        .get("vertex")
        .ok_or_else(|| MeshError::Malformed {
            format: FORMAT,
            detail: "no 'vertex' element".into(),
        })?;
    let nv = check_vertex_count(vdef.count as u64, opts)?;
    for axis in ["x", "y", "z"] {
        match vdef.properties.get(axis).map(|p| &p.data_type) {
            Some(PropertyType::Scalar(_)) => {}
            _ => {
                return Err(MeshError::Malformed {
                    format: FORMAT,
                    detail: format!("vertex property '{axis}' missing or a list"),
                })
            }
        }
    }
    let fdef = header.elements.get("face");
    if let Some(f) = fdef {
        if !f.properties.contains_key("vertex_indices")
            && !f.properties.contains_key("vertex_index")
        {
            return Err(MeshError::Malformed {
                format: FORMAT,
                detail: "face element without 'vertex_indices'".into(),
            });
        }
    }
    let payload_start = reader.get_ref().position();
    let remaining = bytes.len() as u64 - payload_start.min(bytes.len() as u64);
    check_payload_size(&header, remaining)?;

    let mut positions = Vec::new();
    let mut colors = Vec::new();
    let mut all_coloured = true;
    let mut faces = Vec::new();
    let mut poly = Vec::new();
    for (name, def) in &header.elements {
        match name.as_str() {
            "vertex" => {
                let verts = Parser::<PlyVertex>::new()
                    .read_payload_for_element(&mut reader, def, &header)
                    .map_err(map_err)?;
                positions.reserve_exact(nv);
                for v in &verts {
                    positions.push(v.p);
                    if v.rgb_set == 7 {
                        colors.push(v.rgb);
                    } else {
                        all_coloured = false;
                    }
                }
            }
            "face" => {
                let fs = Parser::<PlyFace>::new()
                    .read_payload_for_element(&mut reader, def, &header)
                    .map_err(map_err)?;
                faces.reserve(fs.len());
                for f in &fs {
                    poly.clear();
                    for &i in &f.indices {
                        if i < 0 || i as u64 >= nv as u64 {
                            return Err(MeshError::IndexOutOfRange {
                                face: faces.len(),
                                index: i,
                                vertices: nv,
                            });
                        }
                        poly.push(i as u32);
                    }
                    if f.indices.len() < 3 {
                        return Err(MeshError::Malformed {
                            format: FORMAT,
                            detail: format!("a face with {} vertices", f.indices.len()),
                        });
                    }
                    fan_triangulate(&poly, &mut faces);
                }
            }
            _ => {
                Parser::<Skip>::new()
                    .read_payload_for_element(&mut reader, def, &header)
                    .map_err(map_err)?;
            }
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

fn header(mesh: &TriMesh, encoding: &str) -> String {
    let mut h = String::new();
    let _ = writeln!(h, "ply\nformat {encoding} 1.0\ncomment written by heatcorr");
    let _ = writeln!(h, "element vertex {}", mesh.positions.len());
    h.push_str("property double x\nproperty double y\nproperty double z\n");
    if mesh.colors.is_some() {
        h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    let _ = writeln!(h, "element face {}", mesh.faces.len());
    h.push_str("property list uchar uint vertex_indices\nend_header\n");
    h
}

fn colour_bytes(mesh: &TriMesh, i: usize) -> [u8; 3] {
    let c = mesh
        .colors
        .as_ref()
        .and_then(|c| c.get(i).copied())
        .unwrap_or([1.0; 3]);
    [colour_to_u8(c[0]), colour_to_u8(c[1]), colour_to_u8(c[2])]
}

/// Binary little-endian PLY: double positions, uchar colours, uint face indices.
pub(crate) fn write_ply_binary(mesh: &TriMesh) -> Vec<u8> {
    let mut out = header(mesh, "binary_little_endian").into_bytes();
    out.reserve(mesh.positions.len() * 27 + mesh.faces.len() * 13);
    for (i, p) in mesh.positions.iter().enumerate() {
        for c in p {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if mesh.colors.is_some() {
            out.extend_from_slice(&colour_bytes(mesh, i));
        }
    }
    for f in &mesh.faces {
        out.push(3);
        for i in f {
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
    out
}

/// Ascii PLY: positions in f64 shortest round-trip form, uchar colours.
pub fn write_ply_ascii(mesh: &TriMesh) -> Vec<u8> {
    let mut s = header(mesh, "ascii");
    for (i, p) in mesh.positions.iter().enumerate() {
        let _ = write!(s, "{:?} {:?} {:?}", p[0], p[1], p[2]);
        if mesh.colors.is_some() {
            let c = colour_bytes(mesh, i);
            let _ = write!(s, " {} {} {}", c[0], c[1], c[2]);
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

    fn coloured_torus() -> TriMesh {
        let mut m = crate::mesh::generate::torus(1.0, 0.25, 10, 6);
        m.positions[0][2] = 0.1 + 0.2;
        // colours that are exact in u8
        m.colors = Some(
            (0..m.n_vertices())
                .map(|i| [(i % 256) as f32 / 255.0, 1.0, 0.0])
                .collect(),
        );
        m
    }

    #[test]
    fn binary_and_ascii_round_trip() {
        let m = coloured_torus();
        let o = ReadOptions::default();
        assert_eq!(read_ply(&write_ply_binary(&m), &o).unwrap(), m);
        assert_eq!(read_ply(&write_ply_ascii(&m), &o).unwrap(), m);
        let plain = crate::mesh::generate::icosphere(1);
        assert_eq!(read_ply(&write_ply_binary(&plain), &o).unwrap(), plain);
    }

    #[test]
    fn big_endian_float_polygons_and_extra_elements() {
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_index\nelement edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n".to_vec();
        for p in [[0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]] {
            for c in p {
                b.extend_from_slice(&c.to_be_bytes());
            }
        }
        b.push(4);
        for i in 0i32..4 {
            b.extend_from_slice(&i.to_be_bytes());
        }
        b.extend_from_slice(&0i32.to_be_bytes());
        b.extend_from_slice(&1i32.to_be_bytes());
        let m = read_ply(&b, &ReadOptions::default()).unwrap();
        assert_eq!(m.positions[2], [1.0, 1.0, 0.0]);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert!(m.colors.is_none());
    }

    #[test]
    fn errors() {
        let m = coloured_torus();
        let o = ReadOptions::default();
        let bin = write_ply_binary(&m);
        for cut in [bin.len() - 1, bin.len() / 2, 60] {
            let r = read_ply(&bin[..cut], &o);
            assert!(
                matches!(r, Err(MeshError::Truncated { .. })),
                "cut {cut}: {r:?}"
            );
        }
        assert!(matches!(
            read_ply(&bin, &ReadOptions { max_vertices: 10 }),
            Err(MeshError::TooManyVertices {
                count: 60,
                limit: 10
            })
        ));
        let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(matches!(
            read_ply(
                huge,
                &ReadOptions {
                    max_vertices: usize::MAX
                }
            ),
            Err(MeshError::Truncated { .. })
        ));
        // records without properties: 2^64-1 of them took no bytes and the reader looped over them
        for enc in ["binary_little_endian", "binary_big_endian", "ascii"] {
            let empty = format!("ply\nformat {enc} 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement nothing 18446744073709551615\nend_header\n");
            let r = read_ply(empty.as_bytes(), &o);
            assert!(
                matches!(&r, Err(MeshError::Malformed { detail, .. }) if detail.contains("no properties")),
                "{enc}: {r:?}"
            );
        }
        // an ASCII element whose records cannot fit in what follows the header
        let many = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement extra 4000000000\nproperty uchar a\nend_header\n0 0 0\n1 0 0\n0 1 0\n";
        assert!(matches!(
            read_ply(many, &o),
            Err(MeshError::Truncated { .. })
        ));
        let oor = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
        assert_eq!(
            read_ply(oor, &o),
            Err(MeshError::IndexOutOfRange {
                face: 0,
                index: 7,
                vertices: 3
            })
        );
        // ascii PLY's grammar refuses "nan"; a binary file carries one
        let mut with_nan = crate::mesh::generate::icosphere(0);
        with_nan.positions[1][2] = f64::NAN;
        let nan = write_ply_binary(&with_nan);
        assert!(matches!(read_ply(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 nan 0\n", &o), Err(MeshError::Malformed { .. })));
        assert_eq!(
            crate::mesh::io::read_mesh(&nan, None, &o),
            Err(MeshError::NonFinite { vertex: 1 })
        );
    }
}
