//! The preprocessing pipeline: bytes -> Shape.
//!
//! CONTRACT (implemented by the pipeline work):
//! `pub fn preprocess(bytes: &[u8], hint: Option<Format>, params: &PreprocessParams) -> Result<(Shape, Report), PreprocessError>`
//! with `PreprocessError::Mesh(MeshError)` for invalid input (HTTP 422) and `PreprocessError::Numerical(String)`,
//! `Report { eigen_residual_max, orthonormality_max, shot_invalid, timings_ms: {load, repair, simplify, laplacian, eigen, shot, total} }`,
//! and `Shape::to_bytes(&self) -> Vec<u8>`, `Shape::from_bytes(&[u8]) -> Result<Shape, ShapeFileError>`.
