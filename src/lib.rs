//! heatcorr: dense shape correspondence with FM-Net trained by heat kernels
//! (Aygün, Lähner, Cremers, "Unsupervised Dense Shape Correspondence using Heat Kernels", 3DV 2020).
//!
//! The data path reads top to bottom:
//!
//! ```text
//! bytes -> mesh::io::read_mesh (format by content) -> mesh::repair (weld, clean; upload -> processing indices)
//!       -> mesh::repair::normalise (unit area) -> mesh::simplify (QEM; lift map)
//!       -> spectral::{laplacian, eigen} -> descriptors::shot
//!       -> shape::Shape (everything above in one value; versioned file format) = pipeline::preprocess
//!       -> fmnet::infer (network features -> spectral coefficients -> functional map C, fmnet::fmap_layer)
//!       -> matching::{point_map, zoomout, orientation, confidence}
//!       -> correspond (the steps after preprocessing, lifted to the uploaded vertex order)
//! ```
//!
//! Training reuses the same shapes: `fmnet::train` draws pairs and independent vertex subsets,
//! `fmnet::loss` compares heat kernels (`spectral::heat`) or geodesic distances (`geodesic`) under
//! the heat-decay schedule (`fmnet::schedule`). `eval` measures maps against ground truth; `service`
//! (HTTP, SQLite store, job queue) and the command line (`main.rs`, `cli/`) call the library.
//!
//! Numerical modules are pure functions over plain data; the command line and the service own I/O.

pub mod cancel;
pub mod correspond;
pub mod descriptors;
pub mod eval;
pub mod fmnet;
pub mod fsutil;
pub mod geodesic;
pub mod geometry;
pub mod hugepages;
pub mod matching;
pub mod mesh;
pub mod models;
pub mod npy;
pub mod pipeline;
pub mod service;
pub mod shape;
pub mod simd_state;
pub mod spectral;
