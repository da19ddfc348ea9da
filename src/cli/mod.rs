//! Subcommands of the `heatcorr` binary.

pub mod bench;
pub mod preprocess;
