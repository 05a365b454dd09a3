//! `furrow eval`: the paper's evaluation protocol on a trained run, `eval.json` and `eval.md`.

use super::progress::Progress;
use super::ranks;
use furrow::train::data::{load, Need};
use furrow::train::eval::{evaluate_on, markdown_table, EvalOptions, EvalRow};
use furrow::train::RunState;
use std::path::{Path, PathBuf};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Arguments of `furrow eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// A run folder (its best.safetensors is evaluated) or a run checkpoint file.
    pub run: PathBuf,
    /// The dataset folder with the test days.
    #[arg(long)]
    pub data: PathBuf,
    /// How the dataset is read (see `furrow train --help`).
    #[command(flatten)]
    pub read: DataReadArgs,
    /// Seeds of the k-shot draw, 1 to 1000 [paper: 3].
    #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 1000))]
    pub seeds: usize,
    /// Adaptation images per test day, 1 to 1000 [default: the run's k; paper: 5].
    #[arg(long, value_parser = super::checks::int_in(1usize, 1000))]
    pub k: Option<usize>,
    /// Base seed of the draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Under mpirun: stop the job when one collective operation waits longer than this many
    /// seconds: a rank died or hangs (docs/distributed.md).
    #[cfg(feature = "mpi")]
    #[arg(long, default_value_t = super::mpi::DEFAULT_TIMEOUT_S)]
    pub mpi_timeout: u64,
    /// Where to write eval.json and eval.md [default: the run folder].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace an existing eval.json and eval.md, if furrow wrote them.
    #[arg(long)]
    pub force: bool,
}

/// The checkpoint a run argument names.
pub fn checkpoint_of(run: &Path) -> Res<PathBuf> {
    if run.is_dir() {
        let best = run.join("best.safetensors");
        if best.is_file() {
            return Ok(best);
        }
        let last = run.join("last.safetensors");
        if last.is_file() {
            return Err(format!(
                "{} has no best.safetensors yet (no validation ran); evaluate {} explicitly",
                run.display(),
                last.display()
            )
            .into());
        }
        return Err(format!("{} holds no furrow run", run.display()).into());
    }
    if run.is_file() {
        return Ok(run.to_path_buf());
    }
    Err(format!("{}: no such run folder or checkpoint", run.display()).into())
}

/// `--skip-bad-rows` and `--bottom-intercepts` for `furrow eval` (not part of a run's recipe).
#[derive(clap::Args, Debug, Clone, Copy, Default)]
pub struct DataReadArgs {
    /// Skip the dataset's bad rows and images instead of refusing it; each one skipped is
    /// reported (file and line) on stderr.
    #[arg(long)]
    pub skip_bad_rows: bool,
    /// Read v2 annotation files without X_line_*/Y_line_* columns from their bottom-intercept
    /// columns (without it, that is a missing-column error).
    #[arg(long)]
    pub bottom_intercepts: bool,
}

/// Evaluates a checkpoint and returns its rows.
pub fn eval_checkpoint(
    ck: &Path,
    data_dir: &Path,
    read: DataReadArgs,
    seeds: usize,
    k: Option<usize>,
    seed: u64,
) -> Res<(RunState, Vec<EvalRow>)> {
    let mut state = RunState::load(ck)?;
    state.config.skip_bad_rows = read.skip_bad_rows;
    state.config.bottom_intercepts = read.bottom_intercepts;
    if let Some(k) = k {
        state.config.k = k;
    }
    if !(1..=1000).contains(&seeds) {
        return Err(format!("--seeds {seeds}: must be 1 to 1000").into());
    }
    let data = load(data_dir, &state.config, Need::Test, &|_, _| {})?;
    let mut bar = Progress::new(&format!("eval {}", state.config.method));
    let opts = EvalOptions {
        seeds,
        k: state.config.k,
        seed,
    };
    // Under mpirun each rank evaluates its share of the days and seeds; rank 0 shows its own.
    let root = ranks::is_root();
    let rows = evaluate_on(
        &state,
        &data,
        &opts,
        &mut |d, t| {
            if root {
                bar.update(d as f64, t, f64::NAN, None)
            }
        },
        ranks::comm(),
    )?;
    bar.finish();
    Ok((state, rows))
}

/// The rows as JSON: per row and season mean, std, per-seed values; per day results.
pub fn rows_json(rows: &[EvalRow]) -> serde_json::Value {
    let rows: Vec<serde_json::Value> = rows
        .iter()
        .map(|r| {
            let seasons: serde_json::Map<String, serde_json::Value> = r
                .per_seed
                .iter()
                .map(|(s, v)| {
                    let (m, sd) = r.stats(*s).unwrap_or((f64::NAN, f64::NAN));
                    (
                        s.as_str().to_string(),
                        serde_json::json!({"mean": m, "std": sd, "per_seed": v}),
                    )
                })
                .collect();
            let days: Vec<serde_json::Value> = r
                .days
                .iter()
                .map(|d| {
                    serde_json::json!({
                        "day": d.day, "season": d.season.as_str(), "seed": d.seed,
                        "images": d.measured.images, "metric": d.measured.metric(),
                        "loss": d.measured.loss(),
                    })
                })
                .collect();
            serde_json::json!({"label": r.label, "seasons": seasons, "days": days})
        })
        .collect();
    serde_json::Value::Array(rows)
}

/// Runs `furrow eval`.
pub fn run(a: &EvalArgs) -> Res<()> {
    #[cfg(feature = "mpi")]
    ranks::set_timeout(a.mpi_timeout);
    if !ranks::is_root() {
        // Under mpirun the other ranks compute their share of the items; rank 0 writes.
        eval_checkpoint(
            &checkpoint_of(&a.run)?,
            &a.data,
            a.read,
            a.seeds,
            a.k,
            a.seed,
        )?;
        return Ok(());
    }
    let ck = checkpoint_of(&a.run)?;
    let out = match &a.out {
        Some(o) => o.clone(),
        None if a.run.is_dir() => a.run.clone(),
        None => ck.parent().unwrap_or(Path::new(".")).to_path_buf(),
    };
    // The checkpoint is read first: a bad one is reported as such, not as an output problem.
    RunState::load(&ck)?;
    let flag = if a.out.is_some() {
        "--out"
    } else {
        "the run folder"
    };
    let at = |e: std::io::Error| super::checks::at(flag, &out, e);
    let mut dir = match &a.out {
        Some(o) => furrow::io::output::OutDir::open(o, &["run", "eval"], "eval").map_err(at)?,
        // The checkpoint's own folder: furrow's run (the checkpoint says so).
        None => super::train::adopt_run(&out)?,
    };
    for f in ["eval.json", "eval.md"] {
        dir.prepare(f, a.force).map_err(at)?;
    }
    let (state, rows) = eval_checkpoint(&ck, &a.data, a.read, a.seeds, a.k, a.seed)?;
    let json = serde_json::json!({
        "checkpoint": ck.display().to_string(),
        "method": state.config.method.as_str(),
        "split": state.config.split,
        "k": state.config.k,
        "seeds": a.seeds,
        "metric": "argmax L1 summed over VP, LL, LR, heatmap pixels; days weighted by image count",
        "rows": rows_json(&rows),
    });
    let text = serde_json::to_string_pretty(&json)?;
    dir.write("eval.json", text.as_bytes(), true).map_err(at)?;
    let md = format!(
        "# {} on {} ({}), k = {}, {} seeds\n\n{}",
        state.config.method,
        state.config.split,
        ck.display(),
        state.config.k,
        a.seeds,
        markdown_table(&rows)
    );
    dir.write("eval.md", md.as_bytes(), true).map_err(at)?;
    print!("{md}");
    println!(
        "wrote {} and {}",
        out.join("eval.json").display(),
        out.join("eval.md").display()
    );
    Ok(())
}
