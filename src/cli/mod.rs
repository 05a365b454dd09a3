//! Subcommands of the `furrow` tool.

pub mod demo;
pub mod verify;
