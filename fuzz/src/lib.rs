//! The heatcorr mesh module (readers, repair) compiled from the main crate's own source files, so
//! that the fuzz targets are instrumented without building the whole service (burn, faer, axum,
//! rusqlite). `src/mesh/cut.rs` needs `crate::geodesic::dijkstra_edge_distances_from`, which comes
//! from the main crate's `src/geodesic/dijkstra.rs` with the error type it names.

#![allow(dead_code)]

#[path = "../../src/mesh/mod.rs"]
pub mod mesh;

pub mod geodesic;

use mesh::io::{read_mesh, Format, ReadOptions};

/// Small limits, so that a claimed count cannot make one run allocate gigabytes.
pub fn opts() -> ReadOptions {
    ReadOptions {
        max_vertices: 100_000,
    }
}

/// Read `data` with `hint` (used when the content is not recognised). Errors are fine; a panic, a
/// hang or an out-of-memory is what the fuzzer looks for. An error message must be one line.
pub fn read(data: &[u8], hint: Format) {
    if let Err(e) = read_mesh(data, Some(hint), &opts()) {
        let msg = e.to_string();
        assert!(!msg.contains('\n'), "multi-line error: {msg:?}");
    }
}
