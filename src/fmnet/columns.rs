//! Column-major f32 batches and the lane-wise scalar helpers that the host network's kernels
//! (`host_net`, `tile_net`) and the host soft map (`soft_map`) share.

use faer::{MatMut, MatRef};
use rayon::prelude::*;

/// An `n x w` f32 matrix, column-major without padding (column j is `v[j n .. (j + 1) n]`).
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    pub n: usize,
    pub w: usize,
    pub v: Vec<f32>,
}

impl Batch {
    pub fn zeros(n: usize, w: usize) -> Self {
        Self {
            n,
            w,
            v: vec![0.0; n * w],
        }
    }

    /// From row-major values (rows = vertices), as burn tensors and `TrainingShape::desc` hold them.
    pub fn from_rows(rows: &[f32], n: usize, w: usize) -> Self {
        assert_eq!(rows.len(), n * w, "row-major data of the wrong length");
        let mut v = vec![0.0; n * w];
        v.par_chunks_mut(n.max(1)).enumerate().for_each(|(j, col)| {
            for (i, c) in col.iter_mut().enumerate() {
                *c = rows[i * w + j];
            }
        });
        Self { n, w, v }
    }

    /// Row-major values.
    pub fn to_rows(&self) -> Vec<f32> {
        let (n, w) = (self.n, self.w);
        let mut out = vec![0.0; n * w];
        out.par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(i, row)| {
                for (j, r) in row.iter_mut().enumerate() {
                    *r = self.v[j * n + i];
                }
            });
        out
    }

    pub fn as_ref(&self) -> MatRef<'_, f32> {
        MatRef::from_column_major_slice(&self.v, self.n, self.w)
    }

    pub fn as_mut(&mut self) -> MatMut<'_, f32> {
        MatMut::from_column_major_slice_mut(&mut self.v, self.n, self.w)
    }
}

/// `sum f(v)` over a slice in f64 with eight independent accumulators: one running sum is a chain of
/// dependent additions (4 cycles each), which made batch norm's statistics a tenth of inference.
#[inline(always)]
pub(crate) fn lane_sum(col: &[f32], f: impl Fn(f32) -> f64) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = col.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            acc[l] += f(c[l]);
        }
    }
    rest.iter().map(|&v| f(v)).sum::<f64>() + acc.iter().sum::<f64>()
}

/// `sum a_i b_i` in f64, with the accumulators of [`lane_sum`].
#[inline(always)]
pub(crate) fn lane_dot(a: &[f32], b: &[f32]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let rest: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(&x, &y)| x as f64 * y as f64)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] as f64 * y[l] as f64;
        }
    }
    rest + acc.iter().sum::<f64>()
}

/// `exp(x)` for `x <= 0`, branch-free so that loops over it vectorise: `x = n ln2 + r` with
/// `|r| <= ln2 / 2` (n by the 1.5 * 2^23 rounding trick, ln2 split in two for an exact `n ln2`),
/// a degree-6 polynomial for `exp(r)` (Cephes' expf coefficients), and `2^n` by the exponent bits.
/// Below -87.3 the result would be subnormal; it is clamped there (ELU's `exp - 1` is then -1 in f32).
/// Relative error below 2e-7 (test `exp_nonpositive_is_accurate`).
#[allow(
    clippy::excessive_precision,
    reason = "the constants as published (Cephes) and the ln2 split as an exact binary fraction, \
              though f32 rounds two of them"
)]
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_375;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    let x = x.clamp(-87.3, 0.0);
    // v = 1.5 * 2^23 + round(x log2 e): its low mantissa bits hold the integer n (+ 2^22)
    let v = x * LOG2E + ROUND;
    let n = v - ROUND;
    let ni = v.to_bits() as i32 - 0x4b40_0000;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_2e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 5.000_000_1e-1;
    let e = p * r * r + r + 1.0;
    let scale = f32::from_bits(((ni + 127) as u32) << 23);
    e * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_nonpositive_is_accurate() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -(i as f32) * 87.0 / 200_000.0;
            let want = (x as f64).exp();
            let got = exp_nonpositive(x) as f64;
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 2e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) < 1e-37);
    }
}
