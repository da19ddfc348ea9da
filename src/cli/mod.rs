//! Subcommands of the `heatcorr` binary.

pub mod bench;
pub mod bench_eigen;
pub mod bench_heat;
pub mod bench_load;
pub mod bench_train;
pub mod data;
pub mod eval;
pub mod http1;
pub mod match_cmd;
pub mod preprocess;
pub mod progress;
pub mod train;
