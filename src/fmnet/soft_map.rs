//! Soft correspondence from a functional map (Litany et al. 2017; Aygün et al. 2020, sec. 3).

use burn::tensor::Tensor;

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
