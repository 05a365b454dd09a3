//! Subcommands of the `furrow` tool.

pub mod bench;
pub mod demo;
pub mod init;
pub mod inspect;
pub mod synth;
pub mod verify;
