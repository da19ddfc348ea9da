//! Per-vertex normals of a triangle mesh, oriented by the face winding (counter-clockwise seen from
//! outside gives an outward normal).

use crate::geometry::{cross, sub};
/// How the normals of the faces around a vertex are combined.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
pub enum NormalWeighting {
    /// Sum of the unnormalised face normals (twice each face's area times its unit normal): faces
    /// weigh by their area, so slivers hardly tilt the result (METHOD.md section 4).
    #[default]
    Area,
    /// Sum of unit face normals, every incident face counting the same: what the original SHOT code
    /// (`mesh_t::calc_normals` of Tombari and Salti's implementation) used for the reference descriptors.
    UnitFaceSum,
}

/// Unit vertex normals, one per position. Each is the normalised weighted sum of the normals of the
/// faces that use the vertex. Where that sum vanishes (no incident face, only degenerate faces, or faces
/// that cancel), the other weighting is tried; if that vanishes too the normal is the zero vector, which
/// is finite and rotation-invariant (never NaN). Faces with an out-of-range index are skipped.
pub fn vertex_normals(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    weighting: NormalWeighting,
) -> Vec<[f64; 3]> {
    let n = positions.len();
    let mut area_sum = vec![[0.0f64; 3]; n];
    let mut unit_sum = vec![[0.0f64; 3]; n];
    for f in faces {
        let [a, b, c] = f.map(|i| i as usize);
        if a >= n || b >= n || c >= n {
            continue;
        }
        let cr = cross(
            sub(positions[b], positions[a]),
            sub(positions[c], positions[a]),
        );
        if !cr.iter().all(|v| v.is_finite()) {
            continue;
        }
        let unit = normalized(cr).unwrap_or([0.0; 3]);
        for v in [a, b, c] {
            for k in 0..3 {
                area_sum[v][k] += cr[k];
                unit_sum[v][k] += unit[k];
            }
        }
    }
    (0..n)
        .map(|v| {
            let (first, second) = match weighting {
                NormalWeighting::Area => (area_sum[v], unit_sum[v]),
                NormalWeighting::UnitFaceSum => (unit_sum[v], area_sum[v]),
            };
            normalized(first)
                .or_else(|| normalized(second))
                .unwrap_or([0.0; 3])
        })
        .collect()
}

/// The unit vector along `v`, or None when `v` is (numerically) zero or not finite.
fn normalized(v: [f64; 3]) -> Option<[f64; 3]> {
    let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if len > 0.0 && len.is_finite() && (1.0 / len).is_finite() {
        Some([v[0] / len, v[1] / len, v[2] / len])
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate::icosphere;

    #[test]
    fn sphere_normals_are_radial_and_outward() {
        let m = icosphere(3);
        for w in [NormalWeighting::Area, NormalWeighting::UnitFaceSum] {
            let ns = vertex_normals(&m.positions, &m.faces, w);
            for (p, nrm) in m.positions.iter().zip(&ns) {
                let dot = p[0] * nrm[0] + p[1] * nrm[1] + p[2] * nrm[2];
                assert!(dot > 0.999, "{w:?}: normal not radial: dot {dot}");
            }
        }
    }

    #[test]
    fn weightings_differ_as_defined() {
        // one vertex shared by a large face in the xy plane and a small face in the xz plane
        let p = vec![
            [0.0, 0.0, 0.0],
            [10.0, 0.0, 0.0],
            [0.0, 10.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        let f = vec![[0, 1, 2], [0, 3, 4]];
        let area = vertex_normals(&p, &f, NormalWeighting::Area)[0];
        let unit = vertex_normals(&p, &f, NormalWeighting::UnitFaceSum)[0];
        // face 0 normal +z (area 50), face 1 normal: (-1,0,0)x(0,0,1) = (0,1,0) (area 0.5)
        let s = 1.0 / 2f64.sqrt();
        assert!(
            (unit[0]).abs() < 1e-15 && (unit[1] - s).abs() < 1e-15 && (unit[2] - s).abs() < 1e-15
        );
        let l = (100f64 * 100.0 + 1.0).sqrt();
        assert!((area[1] - 1.0 / l).abs() < 1e-15 && (area[2] - 100.0 / l).abs() < 1e-15);
    }

    #[test]
    fn vanishing_sums_never_give_nan() {
        // vertex 3 has no face; vertices of the degenerate face 1 fall back to face 0 or to zero
        let p = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [5.0, 5.0, 5.0],
            [2.0, 0.0, 0.0],
        ];
        let f = vec![[0, 1, 2], [1, 4, 1], [0, 1, 9]];
        for w in [NormalWeighting::Area, NormalWeighting::UnitFaceSum] {
            let ns = vertex_normals(&p, &f, w);
            assert!(ns.iter().flatten().all(|v| v.is_finite()));
            assert_eq!(ns[3], [0.0; 3]);
            assert_eq!(ns[4], [0.0; 3]);
            assert!((ns[1][2] - 1.0).abs() < 1e-15);
        }
        // two opposite faces cancel exactly
        let f2 = vec![[0, 1, 2], [0, 2, 1]];
        let ns = vertex_normals(&p, &f2, NormalWeighting::Area);
        assert_eq!(ns[0], [0.0; 3]);
    }
}
