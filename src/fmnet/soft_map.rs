//! Soft correspondence from a functional map (Litany et al. 2017; Aygün et al. 2020, sec. 3).

use super::columns::{lane_dot, lane_sum};
use burn::tensor::Tensor;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Soft correspondence `Q = P o P`, `P = |Phi_Y C Phi_X^T M_X|` with every COLUMN normalised to unit
/// L2 norm, so column x of Q (n_Y x n_X) is a probability distribution over Y for the source vertex x.
///
/// Computed as `Q = G^2 / colsum(G^2)`, `G = Phi_Y (C Phi_X^T)`: identical to the formula because
/// |.| disappears under the square, and the positive column scale M_X(x, x) cancels in the
/// normalisation (so `M_X` is not needed here). Cost: one m_Y x k x m_X product; C Phi_X^T is formed
/// first (k x m_X).
pub fn soft_correspondence(phi_y: Tensor<2>, c: Tensor<2>, phi_x: Tensor<2>) -> Tensor<2> {
    let g = phi_y.matmul(c.matmul(phi_x.transpose()));
    let g2 = g.square();
    let norm = g2.clone().sum_dim(0).clamp_min(1e-30);
    g2 / norm
}

/// Columns whose sum of squares is below this are not normalised further (the clamp of
/// [`soft_correspondence`]).
const NORM_FLOOR: f64 = 1e-30;

/// [`soft_correspondence`] on the host, kept with what its backward pass needs. WHY: on the CPU,
/// burn's flex backend runs the m_Y x m_X element-wise parts of the tensor form (and of the losses
/// after it) one op and one pass at a time, about a quarter of a training step; here they are two
/// fused column passes around faer products.
///
/// G = Phi_Y C Phi_X^T, Q and the m_Y x m_X products are f32, as in the tensor form; C Phi_X^T,
/// the column sums and everything k x k are f64. Column-major: a column of Q (one source vertex)
/// is contiguous.
pub struct SoftMapHost {
    m_y: usize,
    m_x: usize,
    /// Q, m_Y x m_X column-major: column x is a probability distribution over Y.
    q: Vec<f32>,
    g: Vec<f32>,
    /// Column sums of G^2, before the floor.
    sums: Vec<f64>,
    phi_x: Mat<f32>,
}

fn to_f32(m: MatRef<'_, f64>) -> Mat<f32> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] as f32)
}

impl SoftMapHost {
    /// Q from C (k_Y x k_X) and the rows `phi_x` (m_X x k_X), `phi_y` (m_Y x k_Y) of the bases.
    pub fn new(phi_y: MatRef<'_, f64>, c: MatRef<'_, f64>, phi_x: MatRef<'_, f64>) -> SoftMapHost {
        let (m_y, m_x) = (phi_y.nrows(), phi_x.nrows());
        // (C Phi_X^T)^T = Phi_X C^T, m_X x k_Y, in f64 (m_X k^2 flops)
        let kt = to_f32((phi_x * c.transpose()).as_ref());
        let mut g = vec![0f32; m_y * m_x];
        matmul(
            MatMut::from_column_major_slice_mut(&mut g, m_y, m_x),
            Accum::Replace,
            to_f32(phi_y).as_ref(),
            kt.transpose(),
            1.0f32,
            Par::rayon(0),
        );
        let mut q = vec![0f32; m_y * m_x];
        let mut sums = vec![0f64; m_x];
        let col = m_y.max(1);
        q.par_chunks_mut(col)
            .zip(g.par_chunks(col))
            .zip(sums.par_iter_mut())
            .for_each(|((qc, gc), sum)| {
                crate::simd_state::clear_upper();
                *sum = lane_sum(gc, |v| v as f64 * v as f64);
                let inv = (1.0 / sum.max(NORM_FLOOR)) as f32;
                for (qv, &gv) in qc.iter_mut().zip(gc) {
                    *qv = gv * gv * inv;
                }
            });
        SoftMapHost {
            m_y,
            m_x,
            q,
            g,
            sums,
            phi_x: to_f32(phi_x),
        }
    }

    /// Q (m_Y x m_X).
    pub fn q(&self) -> MatRef<'_, f32> {
        MatRef::from_column_major_slice(&self.q, self.m_y, self.m_x)
    }

    /// dL/dC (k_Y x k_X) from `dq` = dL/dQ (m_Y x m_X column-major; overwritten), with the `phi_y`
    /// given to [`SoftMapHost::new`]. With Q = S / s (S = G o G, s its column sums):
    /// `dS = (dQ - <dQ, Q>_column) / s` (without the second term where the floor holds s),
    /// `dG = 2 G o dS`, `dC = Phi_Y^T (dG Phi_X)`.
    pub fn pullback(&self, mut dq: Vec<f32>, phi_y: MatRef<'_, f64>) -> Mat<f64> {
        assert_eq!(dq.len(), self.q.len(), "dL/dQ has the shape of Q");
        let col = self.m_y.max(1);
        dq.par_chunks_mut(col)
            .zip(self.q.par_chunks(col))
            .zip(self.g.par_chunks(col))
            .zip(self.sums.par_iter())
            .for_each(|(((dc, qc), gc), &sum)| {
                crate::simd_state::clear_upper();
                let through_sum = if sum >= NORM_FLOOR {
                    lane_dot(dc, qc)
                } else {
                    0.0
                } as f32;
                let scale = (2.0 / sum.max(NORM_FLOOR)) as f32;
                for (d, &gv) in dc.iter_mut().zip(gc) {
                    *d = gv * (*d - through_sum) * scale;
                }
            });
        let k_x = self.phi_x.ncols();
        let mut t = Mat::<f32>::zeros(self.m_y, k_x);
        matmul(
            t.as_mut(),
            Accum::Replace,
            MatRef::from_column_major_slice(&dq, self.m_y, self.m_x),
            self.phi_x.as_ref(),
            1.0f32,
            Par::rayon(0),
        );
        let t = Mat::<f64>::from_fn(self.m_y, k_x, |i, j| t[(i, j)] as f64);
        phi_y.transpose() * t
    }
}
