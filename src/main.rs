//! The `furrow` command-line tool.

mod cli;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// furrow: crop-row keypoint models and meta-learning.
#[derive(Parser)]
#[command(name = "furrow", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a synthetic under-canopy dataset (and optionally a preview contact sheet).
    Synth(cli::synth::SynthArgs),
    /// Read a dataset in any supported format, print its index and every problem found.
    Inspect(cli::inspect::InspectArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match &cli.command {
        Command::Synth(a) => cli::synth::run(a),
        Command::Inspect(a) => cli::inspect::run(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
