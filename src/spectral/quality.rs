//! Triangle quality figures that predict whether the cotangent Laplacian's eigenproblem is
//! numerically tractable (see `crate::pipeline`'s escalation and docs/RESULTS.md for the measurement).

use super::laplacian::{corner_cotangent, cross, dot, norm, sub};
use serde::{Deserialize, Serialize};

/// Shape figures of a triangle mesh (degrees, ratios of largest to smallest).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TriangleQuality {
    /// Largest corner angle (180 for a cap flattened to a segment).
    pub max_angle_deg: f64,
    /// Smallest corner angle.
    pub min_angle_deg: f64,
    /// Largest over smallest positive triangle area.
    pub face_area_ratio: f64,
    /// Largest absolute corner cotangent (the size of the stiffness entries).
    pub max_abs_cotangent: f64,
}

/// The figures of `faces` over `positions` (indices assumed valid); zero-area triangles are left
/// out of the area ratio.
pub fn triangle_quality(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> TriangleQuality {
    let mut q = TriangleQuality {
        max_angle_deg: 0.0,
        min_angle_deg: 180.0,
        face_area_ratio: 1.0,
        max_abs_cotangent: 0.0,
    };
    let (mut amin, mut amax) = (f64::INFINITY, 0.0f64);
    for f in faces {
        let p = f.map(|i| positions[i as usize]);
        for c in 0..3 {
            let (e1, e2) = (sub(p[(c + 1) % 3], p[c]), sub(p[(c + 2) % 3], p[c]));
            let angle = norm(cross(e1, e2)).atan2(dot(e1, e2)).to_degrees();
            q.max_angle_deg = q.max_angle_deg.max(angle);
            q.min_angle_deg = q.min_angle_deg.min(angle);
            q.max_abs_cotangent = q.max_abs_cotangent.max(corner_cotangent(e1, e2).abs());
        }
        let area = 0.5 * norm(cross(sub(p[1], p[0]), sub(p[2], p[0])));
        if area > 0.0 {
            amin = amin.min(area);
            amax = amax.max(area);
        }
    }
    if amax > 0.0 {
        q.face_area_ratio = amax / amin;
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_of_known_triangles() {
        // an equilateral triangle and a right isosceles one of a quarter of its area... by hand
        let s3 = 3f64.sqrt();
        let pos = [
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [1.0, s3, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        let q = triangle_quality(&pos, &[[0, 1, 2]]);
        assert!((q.max_angle_deg - 60.0).abs() < 1e-12 && (q.min_angle_deg - 60.0).abs() < 1e-12);
        assert!((q.max_abs_cotangent - 1.0 / s3).abs() < 1e-14);
        assert_eq!(q.face_area_ratio, 1.0);
        let q = triangle_quality(&pos, &[[0, 1, 2], [3, 4, 5]]);
        assert!((q.max_angle_deg - 90.0).abs() < 1e-12 && (q.min_angle_deg - 45.0).abs() < 1e-12);
        // areas sqrt(3) and 1/2
        assert!((q.face_area_ratio - 2.0 * s3).abs() < 1e-12);
        // a cap: apex 1e-3 above the midpoint of a unit base, angle 180 - 2 atan(2e-3) degrees
        let cap = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1e-3, 0.0]];
        let q = triangle_quality(&cap, &[[0, 1, 2]]);
        let want = 180.0 - 2.0 * (2e-3f64).atan().to_degrees();
        assert!((q.max_angle_deg - want).abs() < 1e-9);
    }
}
