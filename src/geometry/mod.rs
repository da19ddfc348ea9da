//! The small geometry the other modules share: 3-vector arithmetic, a triangle's area from its side
//! lengths, the cotangent's floor, and one intrinsic triangulation with Delaunay edge flips
//! ([`intrinsic`]), which the tufted Laplacian (on the tufted cover, [`tufted`]) and the heat method
//! (on the mesh itself) both flip.

pub(crate) mod intrinsic;
pub(crate) mod tufted;

/// `a - b`.
#[inline(always)]
pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `a . b`.
#[inline(always)]
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `a x b`.
#[inline(always)]
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `|a|`.
#[inline(always)]
pub fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// A triangle's area from its side lengths: Heron's formula in Kahan's ordering (sides sorted
/// descending, brackets as written), which stays accurate for needle triangles where the textbook
/// `sqrt(s (s-a) (s-b) (s-c))` cancels; never negative (0 for lengths that violate the triangle
/// inequality).
pub fn heron(a: f64, b: f64, c: f64) -> f64 {
    let mut s = [a, b, c];
    s.sort_by(|x, y| y.total_cmp(x));
    let [a, b, c] = s;
    let p = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c));
    0.25 * p.max(0.0).sqrt()
}

/// Smallest admissible |e1 x e2| relative to |e1| |e2| (i.e. |sin angle|) in a cotangent, extrinsic
/// or from lengths: keeps the weight of a needle or zero-area triangle finite (|cot| <= 1e10)
/// without touching healthy triangles.
pub const MIN_SIN: f64 = 1e-10;

/// An edge of an intrinsic triangulation is flipped while its cotangent weight
/// `(cot a + cot b) / 2` is below `-DELAUNAY_EPS` (geometry-central's default tolerance).
pub const DELAUNAY_EPS: f64 = 1e-6;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heron_is_accurate_for_a_needle_and_zero_for_impossible_sides() {
        // the 3-4-5 right triangle
        assert_eq!(heron(3.0, 4.0, 5.0), 6.0);
        assert_eq!(heron(5.0, 3.0, 4.0), 6.0);
        // a needle: sides 1, 1, 1e-9 (height ~1, base 1e-9): area 5e-10 to 1e-15 relative
        let needle = heron(1.0, 1.0, 1e-9);
        assert!((needle - 5e-10).abs() < 5e-25, "{needle}");
        assert_eq!(heron(1.0, 1.0, 3.0), 0.0);
        assert_eq!(norm(cross([1.0, 0.0, 0.0], [0.0, 2.0, 0.0])), 2.0);
        assert_eq!(
            dot(sub([3.0, 2.0, 1.0], [1.0, 1.0, 1.0]), [1.0, 1.0, 1.0]),
            3.0
        );
    }
}
