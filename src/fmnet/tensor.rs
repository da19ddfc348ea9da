//! Host copies between burn tensors and faer matrices (constants: nothing is tracked for gradients).

use burn::tensor::{Device, Tensor, TensorData};
use faer::{Mat, MatRef};

/// A 2-D tensor's values as an f64 matrix (host copy, no gradient).
pub fn tensor_to_mat(t: &Tensor<2>) -> Mat<f64> {
    let [r, c] = t.dims();
    let v = tensor_values(t);
    Mat::from_fn(r, c, |i, j| v[i * c + j] as f64)
}

/// An f64 matrix as an f32 tensor (a constant: not tracked).
pub fn mat_to_tensor(m: MatRef<'_, f64>, device: &Device) -> Tensor<2> {
    let (r, c) = (m.nrows(), m.ncols());
    let mut v = Vec::with_capacity(r * c);
    for i in 0..r {
        for j in 0..c {
            v.push(m[(i, j)] as f32);
        }
    }
    Tensor::from_data(TensorData::new(v, [r, c]), device)
}

/// A tensor's values as f32 (host copy).
pub fn tensor_values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data().try_into_vec_as::<f32>().unwrap_or_default()
}
