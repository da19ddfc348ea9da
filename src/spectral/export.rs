//! Matrix Market export of the stiffness and mass matrices for external tools (MATLAB, scipy,
//! Julia): the one place sprs serves; the numerics themselves run on faer.

use faer::sparse::SparseColMat;

/// The matrix in Matrix Market coordinate format (`%%MatrixMarket matrix coordinate real general`).
pub fn matrix_market(m: &SparseColMat<usize, f64>) -> Vec<u8> {
    let sym = m.symbolic();
    let csc = sprs::CsMat::new_csc(
        (m.nrows(), m.ncols()),
        sym.col_ptr().to_vec(),
        sym.row_idx().to_vec(),
        m.val().to_vec(),
    );
    let mut out = Vec::new();
    sprs::io::write_matrix_market_to_bufwrite(&mut out, &csc)
        .expect("writing to a Vec cannot fail");
    out
}

/// A diagonal matrix (the lumped mass) in Matrix Market coordinate format.
pub fn diagonal_matrix_market(d: &[f64]) -> Vec<u8> {
    let n = d.len();
    let csc = sprs::CsMat::new_csc((n, n), (0..=n).collect(), (0..n).collect(), d.to_vec());
    let mut out = Vec::new();
    sprs::io::write_matrix_market_to_bufwrite(&mut out, &csc)
        .expect("writing to a Vec cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;
    use crate::spectral::laplacian::cotan_stiffness;

    #[test]
    fn round_trips_through_matrix_market() {
        let m = generate::icosphere(1);
        let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
        let text = matrix_market(&w);
        let dir = std::env::temp_dir().join(format!("heatcorr-mm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("w.mtx");
        std::fs::write(&p, &text).unwrap();
        let back: sprs::TriMat<f64> = sprs::io::read_matrix_market(&p).unwrap();
        let back = back.to_csc::<usize>();
        assert_eq!(back.nnz(), w.val().len());
        let dense = w.to_dense();
        for (v, (i, j)) in back.iter() {
            assert!((dense[(i, j)] - v).abs() < 1e-15 * v.abs().max(1.0));
        }
        let d = diagonal_matrix_market(&[1.0, 2.5]);
        assert!(String::from_utf8(d).unwrap().contains("2 2 2"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
