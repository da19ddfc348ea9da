//! Subcommands of the `heatcorr` binary.

pub mod bench;
pub mod data;
pub mod match_cmd;
pub mod preprocess;
pub mod train;
