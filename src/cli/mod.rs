//! Subcommands of the `furrow` tool.

pub mod inspect;
pub mod synth;
