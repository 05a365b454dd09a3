//! Subcommands of the `furrow` tool.

pub mod bench;
pub mod checks;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod init;
pub mod inspect;
#[cfg(feature = "mpi")]
pub mod mpi;
pub mod plots;
pub mod predict;
pub mod progress;
pub mod ranks;
pub mod synth;
pub mod train;
pub mod tune;
pub mod verify;
