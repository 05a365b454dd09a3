//! The `furrow` command-line tool.

mod cli;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// furrow: crop-row keypoint models and meta-learning on the CPU.
#[derive(Parser)]
#[command(name = "furrow", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train one method (non-maml, maml, maml++, anil++) on a split, with validation,
    /// checkpoints (best, last), metrics.csv and curves.png; --resume continues a run.
    Train(Box<cli::train::TrainArgs>),
    /// The paper's evaluation protocol on a trained run: k-shot adaptation on each test day,
    /// the keypoint metric per season over seeds; eval.json and eval.md.
    Eval(cli::eval::EvalArgs),
    /// The paper's Table 2 for a split in one command: train non-MAML, MAML++ and ANIL++,
    /// evaluate each; results.md, results.json, results.png.
    Experiment(Box<cli::experiment::ExperimentArgs>),
    /// Keypoints, steering (heading, offset) and overlays for images from a trained checkpoint,
    /// optionally adapted first on a folder of labelled images (--adapt).
    Predict(Box<cli::predict::PredictArgs>),
    /// MAML on sine-wave regression: second- against first-order meta-gradients.
    Demo(cli::demo::DemoArgs),
    /// Write a fresh keypoint-net checkpoint, optionally with a torchvision ResNet-18 encoder.
    Init(cli::init::InitArgs),
    /// Render a synthetic under-canopy dataset (and optionally a preview contact sheet).
    Synth(cli::synth::SynthArgs),
    /// Read a dataset in any supported format, print its index and every problem found.
    Inspect(cli::inspect::InspectArgs),
    /// Check the keypoint net, loss and (meta-)gradients against a PyTorch reference file.
    Verify(cli::verify::VerifyArgs),
    /// Benchmarks: `kernels` (each op of the net at its real shapes) or `forward` (the full net).
    Bench(cli::bench::BenchArgs),
    /// Time the convolution planner's candidates on the net's shapes and fill the plan file.
    Tune(cli::tune::TuneArgs),
}

fn main() -> ExitCode {
    // Rust ignores SIGPIPE, which turns `furrow ... | head` into a panic on the next print;
    // a command-line tool should just stop, as other Unix tools do.
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to the default before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    if std::env::var_os("FURROW_NO_MALLOPT").is_none() {
        keep_freed_memory();
    }
    let cli = Cli::parse();
    // Under an MPI launcher (the `mpi` feature), the job's ranks; dropping it finalises MPI.
    #[cfg(feature = "mpi")]
    let _mpi = match cli::mpi::init() {
        Ok(g) => g,
        Err(e) => {
            eprintln!("error: MPI: {e}");
            return ExitCode::FAILURE;
        }
    };
    // A bad FURROW_ISA is a clear error here rather than a panic at the first kernel call.
    if let Err(e) = furrow_kernels::check_isa_env() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    let run = || match &cli.command {
        Command::Train(a) => cli::train::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Experiment(a) => cli::experiment::run(a),
        Command::Predict(a) => cli::predict::run(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::Init(a) => cli::init::run(a),
        Command::Synth(a) => cli::synth::run(a),
        Command::Inspect(a) => cli::inspect::run(a),
        Command::Verify(a) => cli::verify::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Tune(a) => cli::tune::run(a),
    };
    // The command runs on one of rayon's workers, not beside them: each parallel op then
    // starts on a thread that works on it too, instead of waking the pool from outside and
    // sleeping until it is done (two futex round trips per op: 57 against 77 us for a
    // 40k-element exp, measured here). FURROW_OUTSIDE_POOL=1 runs it on the main thread.
    let run = || run().map_err(|e| e.to_string());
    let r = if std::env::var_os("FURROW_OUTSIDE_POOL").is_some() {
        run()
    } else {
        rayon::scope(|_| run())
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // With other ranks waiting for this one, the whole job stops here.
            cli::ranks::fail(&e);
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Tells glibc's allocator to keep freed tensor buffers for reuse.
///
/// Every op allocates its result, and with glibc's defaults a buffer of a few MiB is mmap'd and
/// unmapped again when freed, so the next op of that size faults in fresh zeroed pages: in a
/// MAML++ meta-iteration that is about 100 MiB of page faults and 0.6 s of system time per
/// iteration (`perf stat -e page-faults furrow bench maml --iters 1` against `--iters 3`).
/// Serving everything under 32 MiB (glibc's largest mmap threshold) from the heap and never
/// trimming it leaves ~60 faults per iteration and 0.37 s of system time (same measurement). Library users can get the same with
/// `GLIBC_TUNABLES=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824`;
/// `FURROW_NO_MALLOPT=1` leaves glibc's defaults in place (for comparisons).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before any thread is started.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
