//! The `furrow` command-line tool.

mod cli;

use clap::{Parser, Subcommand};

/// furrow: crop-row keypoint meta-learning on the CPU.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// MAML on sine-wave regression: second- against first-order meta-gradients.
    Demo(cli::demo::DemoArgs),
    /// Benchmarks: `kernels` (each op of the net at its real shapes) or `forward` (the full net).
    Bench(cli::bench::BenchArgs),
    /// Check the keypoint net, loss and (meta-)gradients against a PyTorch reference file.
    Verify(cli::verify::VerifyArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Demo(a) => cli::demo::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Verify(a) => cli::verify::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
