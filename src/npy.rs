//! A small reader and writer for NumPy's `.npy` format (format versions 1.0, 2.0 and 3.0), enough for the
//! arrays this crate exchanges: little-endian `f32` in (reference descriptors) and `u32` in (vertex maps,
//! as `match --out m.npy` and the service write them), and `f32`, `i64` and `u32` out (the service
//! answers maps and descriptors as `.npy`).
//!
//! Layout (NumPy's `numpy.lib.format` documentation): the magic `\x93NUMPY`, a major and a minor version
//! byte, the header length (little-endian u16 for version 1, u32 for versions 2 and 3), then an ASCII
//! (version 3: UTF-8) Python dict literal `{'descr': '<f4', 'fortran_order': False, 'shape': (r, c), }`
//! padded with spaces and ended by `\n` so that the data starts on a 64-byte boundary, then the raw data.
//! Only C order is read; anything else is refused with a typed error rather than misread.
//!
//! Why not npyz or ndarray-npy: the three dtypes exchanged fit in these few hundred lines, with a
//! typed error for each way a file (reference descriptors, a map read back) can be wrong and the
//! shape checked against the bytes present before anything is allocated, and no ndarray dependency.

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Everything that can be wrong with a `.npy` file given to [`read_npy_f32`].
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum NpyError {
    #[error("not a .npy file: the magic string \\x93NUMPY is missing")]
    BadMagic,
    #[error("unsupported .npy format version {major}.{minor} (1.0, 2.0 and 3.0 are supported)")]
    UnsupportedVersion { major: u8, minor: u8 },
    #[error("the .npy file is truncated: {detail}")]
    Truncated { detail: String },
    #[error("malformed .npy header: {detail}")]
    MalformedHeader { detail: String },
    #[error("unsupported .npy dtype '{descr}': expected {expected}")]
    UnsupportedDtype {
        descr: String,
        /// What the reader takes, e.g. `'<f4' (little-endian float32)`.
        expected: &'static str,
    },
    #[error("the .npy array is stored in Fortran (column-major) order; only C order is read")]
    FortranOrder,
    #[error("the .npy data has {found} bytes, but shape {shape:?} of {item_size}-byte items needs {expected}")]
    DataLength {
        shape: Vec<usize>,
        item_size: usize,
        expected: usize,
        found: usize,
    },
}

/// Parsed `.npy` header: the dtype descriptor, the order flag and the shape.
#[derive(Debug, Clone, PartialEq)]
struct Header {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

/// Read a C-order little-endian float32 `.npy` array: returns its shape and its data in row-major order.
/// A 0-dimensional array has shape `[]` and one element.
pub fn read_npy_f32(bytes: &[u8]) -> Result<(Vec<usize>, Vec<f32>), NpyError> {
    read_npy::<4, f32>(
        bytes,
        ("<f4", "'<f4' (little-endian float32)"),
        f32::from_le_bytes,
    )
}

/// Read a C-order little-endian uint32 `.npy` array (`'<u4'`, a vertex map as `heatcorr match --out
/// m.npy` and `GET /v1/correspondences/{id}` with `Accept: application/x-npy` write it): its shape and
/// its data in row-major order.
pub fn read_npy_u32(bytes: &[u8]) -> Result<(Vec<usize>, Vec<u32>), NpyError> {
    read_npy::<4, u32>(
        bytes,
        ("<u4", "'<u4' (little-endian uint32)"),
        u32::from_le_bytes,
    )
}

/// Read a C-order array of `N`-byte items of dtype `descr` (its descriptor and how errors name it),
/// each decoded by `decode`.
fn read_npy<const N: usize, T>(
    bytes: &[u8],
    (descr, named): (&'static str, &'static str),
    decode: impl Fn([u8; N]) -> T,
) -> Result<(Vec<usize>, Vec<T>), NpyError> {
    let (header, data) = split_header(bytes)?;
    if header.descr != descr {
        return Err(NpyError::UnsupportedDtype {
            descr: header.descr,
            expected: named,
        });
    }
    if header.fortran_order {
        return Err(NpyError::FortranOrder);
    }
    let count = element_count(&header.shape)?;
    let expected = count
        .checked_mul(N)
        .ok_or_else(|| NpyError::MalformedHeader {
            detail: format!("shape {:?} is too large", header.shape),
        })?;
    if data.len() != expected {
        return Err(NpyError::DataLength {
            shape: header.shape,
            item_size: N,
            expected,
            found: data.len(),
        });
    }
    let values = data
        .chunks_exact(N)
        .map(|c| decode(c.try_into().expect("chunks of N bytes")))
        .collect();
    Ok((header.shape, values))
}

/// Write a C-order little-endian float32 array of the given shape. Panics only on a programming error:
/// `data.len()` must equal the product of `shape`.
pub fn write_npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    write_npy("<f4", shape, data.len(), |out| {
        for v in data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    })
}

/// Write a C-order little-endian int64 array of the given shape (`data.len()` must equal the product of `shape`).
pub fn write_npy_i64(shape: &[usize], data: &[i64]) -> Vec<u8> {
    write_npy("<i8", shape, data.len(), |out| {
        for v in data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    })
}

/// Write a C-order little-endian uint32 array of the given shape (`data.len()` must equal the product of `shape`).
pub fn write_npy_u32(shape: &[usize], data: &[u32]) -> Vec<u8> {
    write_npy("<u4", shape, data.len(), |out| {
        for v in data {
            out.extend_from_slice(&v.to_le_bytes());
        }
    })
}

fn write_npy(
    descr: &str,
    shape: &[usize],
    len: usize,
    write_data: impl FnOnce(&mut Vec<u8>),
) -> Vec<u8> {
    let count: usize = shape.iter().product();
    assert_eq!(
        count, len,
        "write_npy: shape {shape:?} does not match {len} values"
    );
    let shape_text = match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Version 1 has a u16 header length; fall back to version 2 (u32) for enormous shapes.
    let version: u8 = if dict.len() + 1 + 10 <= u16::MAX as usize {
        1
    } else {
        2
    };
    let prefix = if version == 1 { 10 } else { 12 };
    let total = (prefix + dict.len() + 1).div_ceil(64) * 64;
    while prefix + dict.len() + 1 < total {
        dict.push(' ');
    }
    dict.push('\n');
    let item = descr[2..].parse::<usize>().unwrap_or(1);
    let mut out = Vec::with_capacity(total + count * item);
    out.extend_from_slice(MAGIC);
    out.push(version);
    out.push(0);
    if version == 1 {
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(dict.as_bytes());
    write_data(&mut out);
    out
}

fn element_count(shape: &[usize]) -> Result<usize, NpyError> {
    shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| NpyError::MalformedHeader {
            detail: format!("shape {shape:?} is too large"),
        })
}

/// Split a `.npy` byte string into its parsed header and its data bytes.
fn split_header(bytes: &[u8]) -> Result<(Header, &[u8]), NpyError> {
    if bytes.len() < 8 {
        if bytes.len() < MAGIC.len() || &bytes[..6] != MAGIC {
            return Err(NpyError::BadMagic);
        }
        return Err(NpyError::Truncated {
            detail: "missing version bytes".into(),
        });
    }
    if &bytes[..6] != MAGIC {
        return Err(NpyError::BadMagic);
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (len, start): (usize, usize) = match (major, minor) {
        (1, 0) => {
            if bytes.len() < 10 {
                return Err(NpyError::Truncated {
                    detail: "missing header length".into(),
                });
            }
            (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
        }
        (2, 0) | (3, 0) => {
            if bytes.len() < 12 {
                return Err(NpyError::Truncated {
                    detail: "missing header length".into(),
                });
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(NpyError::UnsupportedVersion { major, minor }),
    };
    let end = start
        .checked_add(len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| NpyError::Truncated {
            detail: format!(
                "header of {len} bytes declared, {} available",
                bytes.len().saturating_sub(start)
            ),
        })?;
    let text = std::str::from_utf8(&bytes[start..end]).map_err(|_| NpyError::MalformedHeader {
        detail: "header is not valid text".into(),
    })?;
    Ok((parse_header_dict(text)?, &bytes[end..]))
}

/// Parse the Python dict literal of a `.npy` header (keys `descr`, `fortran_order`, `shape`, any order).
fn parse_header_dict(text: &str) -> Result<Header, NpyError> {
    let bad = |detail: &str| NpyError::MalformedHeader {
        detail: detail.to_string(),
    };
    let t = text.trim();
    let inner = t
        .strip_prefix('{')
        .and_then(|s| s.strip_suffix('}'))
        .ok_or_else(|| bad("header is not a dict literal"))?;
    let mut descr = None;
    let mut fortran = None;
    let mut shape = None;
    let mut rest = inner.trim_start();
    while !rest.is_empty() {
        let quote = rest.chars().next().unwrap();
        if quote != '\'' && quote != '"' {
            return Err(bad("expected a quoted key"));
        }
        let close = rest[1..]
            .find(quote)
            .ok_or_else(|| bad("unterminated key"))?
            + 1;
        let key = &rest[1..close];
        rest = rest[close + 1..].trim_start();
        rest = rest
            .strip_prefix(':')
            .ok_or_else(|| bad("expected ':' after a key"))?
            .trim_start();
        match key {
            "descr" => {
                let q = rest
                    .chars()
                    .next()
                    .ok_or_else(|| bad("missing descr value"))?;
                if q != '\'' && q != '"' {
                    // structured dtypes are lists: refuse them as unsupported, not malformed
                    let end = rest.find(['}', ',']).unwrap_or(rest.len());
                    return Err(NpyError::UnsupportedDtype {
                        descr: rest[..end].trim().to_string(),
                        expected: "a plain (not structured) dtype",
                    });
                }
                let close = rest[1..].find(q).ok_or_else(|| bad("unterminated descr"))? + 1;
                descr = Some(rest[1..close].to_string());
                rest = &rest[close + 1..];
            }
            "fortran_order" => {
                if let Some(r) = rest.strip_prefix("True") {
                    fortran = Some(true);
                    rest = r;
                } else if let Some(r) = rest.strip_prefix("False") {
                    fortran = Some(false);
                    rest = r;
                } else {
                    return Err(bad("fortran_order is neither True nor False"));
                }
            }
            "shape" => {
                let r = rest
                    .strip_prefix('(')
                    .ok_or_else(|| bad("shape is not a tuple"))?;
                let close = r.find(')').ok_or_else(|| bad("unterminated shape tuple"))?;
                let mut dims = Vec::new();
                for part in r[..close].split(',') {
                    let p = part.trim();
                    if p.is_empty() {
                        continue;
                    }
                    // NumPy on some platforms writes Python 2 longs as '3L'
                    let p = p.strip_suffix('L').unwrap_or(p);
                    dims.push(
                        p.parse::<usize>()
                            .map_err(|_| bad("shape has a non-integer dimension"))?,
                    );
                }
                shape = Some(dims);
                rest = &r[close + 1..];
            }
            other => return Err(bad(&format!("unexpected key '{other}'"))),
        }
        rest = rest.trim_start();
        if let Some(r) = rest.strip_prefix(',') {
            rest = r.trim_start();
        } else if !rest.is_empty() {
            return Err(bad("expected ',' between entries"));
        }
    }
    Ok(Header {
        descr: descr.ok_or_else(|| bad("missing 'descr'"))?,
        fortran_order: fortran.ok_or_else(|| bad("missing 'fortran_order'"))?,
        shape: shape.ok_or_else(|| bad("missing 'shape'"))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_round_trip_and_alignment() {
        for shape in [vec![], vec![0], vec![5], vec![3, 4], vec![2, 3, 2]] {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 1.25).collect();
            let bytes = write_npy_f32(&shape, &data);
            let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            assert_eq!((10 + header_len) % 64, 0, "data must start 64-byte aligned");
            assert_eq!(bytes[10 + header_len - 1], b'\n');
            let (s, d) = read_npy_f32(&bytes).unwrap();
            assert_eq!(s, shape);
            assert_eq!(d, data);
        }
    }

    #[test]
    fn writes_the_header_numpy_writes() {
        let bytes = write_npy_f32(&[6890, 352], &vec![0.0; 6890 * 352]);
        let text = std::str::from_utf8(&bytes[10..128]).unwrap();
        assert_eq!(
            text.trim_end(),
            "{'descr': '<f4', 'fortran_order': False, 'shape': (6890, 352), }"
        );
        let start = |b: &[u8]| 10 + u16::from_le_bytes([b[8], b[9]]) as usize;
        let one = write_npy_u32(&[3], &[1, 2, u32::MAX]);
        let s = start(&one);
        assert_eq!(s % 64, 0);
        let head = std::str::from_utf8(&one[10..s]).unwrap();
        assert!(
            head.contains("'descr': '<u4'") && head.contains("'shape': (3,)"),
            "{head}"
        );
        assert_eq!(&one[s..], &[1, 0, 0, 0, 2, 0, 0, 0, 255, 255, 255, 255]);
        let long = write_npy_i64(&[2], &[-1, 7]);
        let s = start(&long);
        assert!(std::str::from_utf8(&long[10..s])
            .unwrap()
            .contains("'descr': '<i8'"));
        assert_eq!(&long[s..s + 8], &(-1i64).to_le_bytes());
        assert_eq!(&long[s + 8..], &7i64.to_le_bytes());
    }

    #[test]
    fn u32_round_trip_and_dtype_checked() {
        let map = vec![0u32, 7, u32::MAX, 41];
        let bytes = write_npy_u32(&[4], &map);
        assert_eq!(read_npy_u32(&bytes).unwrap(), (vec![4], map));
        let (shape, empty) = read_npy_u32(&write_npy_u32(&[0], &[])).unwrap();
        assert_eq!((shape, empty.len()), (vec![0], 0));
        // a float32 file is not read as a map, nor a map as float32
        let e = read_npy_u32(&write_npy_f32(&[1], &[1.0])).unwrap_err();
        assert!(
            matches!(&e, NpyError::UnsupportedDtype { descr, .. } if descr == "<f4"),
            "{e}"
        );
        assert!(e.to_string().contains("'<u4'"), "{e}");
        assert!(matches!(
            read_npy_f32(&write_npy_u32(&[1], &[1])),
            Err(NpyError::UnsupportedDtype { .. })
        ));
        assert!(matches!(
            read_npy_u32(&write_npy_i64(&[1], &[1])),
            Err(NpyError::UnsupportedDtype { .. })
        ));
    }

    fn with_header(major: u8, dict: &str, data: &[u8]) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.push(major);
        out.push(0);
        if major == 1 {
            out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(dict.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn reads_version_2_and_reordered_keys() {
        let data: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let bytes = with_header(
            2,
            "{'shape': (2,), 'fortran_order': False, 'descr': '<f4'}\n",
            &data,
        );
        assert_eq!(read_npy_f32(&bytes).unwrap(), (vec![2], vec![1.5, -2.0]));
        let bytes = with_header(
            3,
            "{\"descr\": \"<f4\", \"fortran_order\": False, \"shape\": (1, 2)}",
            &data,
        );
        assert_eq!(read_npy_f32(&bytes).unwrap(), (vec![1, 2], vec![1.5, -2.0]));
    }

    #[test]
    fn refuses_what_it_cannot_read() {
        let four = [0u8; 4];
        assert_eq!(read_npy_f32(b"PK\x03\x04 not npy"), Err(NpyError::BadMagic));
        assert_eq!(read_npy_f32(b""), Err(NpyError::BadMagic));
        assert!(matches!(
            read_npy_f32(&with_header(1, "{'descr': '>f4', 'fortran_order': False, 'shape': (1,), }", &four)),
            Err(NpyError::UnsupportedDtype { descr, .. }) if descr == ">f4"
        ));
        assert!(matches!(
            read_npy_f32(&with_header(
                1,
                "{'descr': '<f8', 'fortran_order': False, 'shape': (1,), }",
                &[0; 8]
            )),
            Err(NpyError::UnsupportedDtype { .. })
        ));
        assert_eq!(
            read_npy_f32(&with_header(
                1,
                "{'descr': '<f4', 'fortran_order': True, 'shape': (1,), }",
                &four
            )),
            Err(NpyError::FortranOrder)
        );
        assert!(matches!(
            read_npy_f32(&with_header(
                1,
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2,), }",
                &four
            )),
            Err(NpyError::DataLength {
                expected: 8,
                found: 4,
                ..
            })
        ));
        assert!(matches!(
            read_npy_f32(&with_header(1, "{'descr': '<f4', 'shape': (1,), }", &four)),
            Err(NpyError::MalformedHeader { .. })
        ));
        assert!(matches!(
            read_npy_f32(&with_header(
                1,
                "{'descr': '<f4', 'fortran_order': False, 'shape': (a,), }",
                &four
            )),
            Err(NpyError::MalformedHeader { .. })
        ));
        let mut v9 = with_header(1, "{}", &[]);
        v9[6] = 9;
        assert_eq!(
            read_npy_f32(&v9),
            Err(NpyError::UnsupportedVersion { major: 9, minor: 0 })
        );
        let full = write_npy_f32(&[2], &[1.0, 2.0]);
        assert!(matches!(
            read_npy_f32(&full[..40]),
            Err(NpyError::Truncated { .. })
        ));
        assert!(matches!(
            read_npy_f32(&full[..full.len() - 1]),
            Err(NpyError::DataLength { .. })
        ));
        assert!(matches!(
            read_npy_f32(&with_header(
                1,
                "{'descr': '<f4', 'fortran_order': False, 'shape': (18446744073709551615, 2), }",
                &four
            )),
            Err(NpyError::MalformedHeader { .. })
        ));
    }
}
