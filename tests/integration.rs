//! The integration tests: one binary, one module per area. `cargo test --test integration service::`
//! runs one module's tests.

mod bad_meshes;
mod bench_load;
mod cli_docs;
mod cli_match;
mod cli_models;
mod cli_paths;
mod common;
mod compute_device;
mod container;
mod corpus;
mod deploy;
mod eval;
mod faults;
mod fmnet;
mod geodesic;
mod golden;
mod matching;
mod mesh_io;
mod openapi_yaml;
mod preprocess;
mod python_client;
mod readme;
mod replicas;
mod service;
mod service_process;
mod shot;
mod spectral;
mod store;
mod terminal;
mod viewer;
