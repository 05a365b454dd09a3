//! `furrow train`: one method on one split, with validation, checkpoints, metrics and curves.

use super::progress::Progress;
use super::ranks;
use furrow::train::config::{Method, Preset, TaskReduction, TrainConfig};
use furrow::train::data::{load, Need};
use furrow::train::dist::Parallel;
use furrow::train::run::{train_on, MetricsRow, Observer, Quiet, RunFiles};
use furrow::train::RunState;
use std::path::{Path, PathBuf};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// The recipe flags shared by `train`, `eval` and `experiment`; each overrides the preset.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RecipeArgs {
    /// Training split: All-Season, All-Season-Subset, Early, Early-Subset1, Early-Subset2, Late,
    /// Late-Subset (any case), or a name from --split-file [paper: Early and All-Season].
    #[arg(long)]
    pub split: Option<String>,
    /// A split file defining more splits (format: docs/data.md).
    #[arg(long)]
    pub split_file: Option<PathBuf>,
    /// Skip the dataset's bad rows and images instead of refusing it; each one skipped is
    /// reported (file and line) on stderr.
    #[arg(long)]
    pub skip_bad_rows: bool,
    /// Read v2 annotation files without X_line_*/Y_line_* columns from their bottom-intercept
    /// columns (without it, that is a missing-column error).
    #[arg(long)]
    pub bottom_intercepts: bool,
    /// Read the recipe from this file (`key = value` lines, as written into a run's
    /// config.txt); flags given as well override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Master seed of every random choice [default 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Model input HxW, multiples of 32 [paper: 224x320; quick: 96x128; smoke: 64x64].
    #[arg(long)]
    pub input: Option<String>,
    /// Encoder base width [paper: 64 (ResNet-18); quick: 16; smoke: 4].
    #[arg(long)]
    pub width: Option<usize>,
    /// Target heatmap Gaussian sigma in heatmap pixels [paper: 10 at 320 wide; presets scale
    /// it with the input width].
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Support (and query) images per task; adaptation images at test time [paper: 5].
    #[arg(long)]
    pub k: Option<usize>,
    /// Inner steps N (non-MAML: fine-tuning steps at test time) [paper: 3].
    #[arg(long)]
    pub steps: Option<usize>,
    /// Initial inner learning rate alpha (MAML: fixed) [paper: 0.4].
    #[arg(long)]
    pub alpha: Option<f64>,
    /// Tasks per meta-batch [paper: 4; quick, smoke: 2].
    #[arg(long)]
    pub meta_batch: Option<usize>,
    /// Episodes (meta-iterations) [paper: 20000; quick: 500; smoke: 6].
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Outer learning rate beta (Adam) [paper: 1e-3].
    #[arg(long)]
    pub beta: Option<f64>,
    /// Final outer learning rate of cosine annealing (CA) [paper: 1e-5].
    #[arg(long)]
    pub beta_min: Option<f64>,
    /// Turn MSL (multi-step loss) off: last-step loss only [paper: on for MAML++/ANIL++].
    #[arg(long)]
    pub no_msl: bool,
    /// Fraction of the episodes that use MSL [paper: 0.99].
    #[arg(long)]
    pub msl_fraction: Option<f64>,
    /// DA: fraction of the episodes run first order; 0 = always second order, 1 = first-order
    /// MAML [paper: 0.3 for MAML++/ANIL++; MAML: 0].
    #[arg(long)]
    pub first_order_fraction: Option<f64>,
    /// Turn BNRS (per-step BN running statistics) off [paper: on].
    #[arg(long)]
    pub no_bnrs: bool,
    /// Turn LSLR (learned per-layer per-step inner rates) off: alpha fixed [paper: on].
    #[arg(long)]
    pub no_lslr: bool,
    /// Turn CA (cosine annealing of beta) off [paper: on].
    #[arg(long)]
    pub no_ca: bool,
    /// How task losses combine: sum (the MetaCropFollow authors' code) or mean (MAML++'s
    /// code) [default: sum].
    #[arg(long)]
    pub task_reduction: Option<String>,
    /// MAML family at test time: batch (adaptation passes normalise with the support batch, as
    /// in training; predictions with statistics re-estimated on the support images) or running
    /// (each step's BNRS statistics, predictions with the model's own) [default: batch].
    #[arg(long)]
    pub test_bn: Option<String>,
    /// Non-MAML: epochs [paper: 50; quick: 30; smoke: 2].
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Non-MAML: mini-batch size [default: 16; quick: 8; smoke: 4; the paper does not say].
    #[arg(long)]
    pub batch_size: Option<usize>,
    /// Non-MAML: Adam learning rate [paper: 1e-4; quick, smoke: 1e-3].
    #[arg(long)]
    pub lr: Option<f64>,
    /// Non-MAML: fine-tuning learning rates evaluated at test time, comma separated
    /// [paper: 0.1,0.4].
    #[arg(long)]
    pub finetune_lrs: Option<String>,
    /// Validate and checkpoint every this many episodes (non-MAML: epochs) [paper preset: 500;
    /// quick: 50; smoke: 3; non-MAML: 1].
    #[arg(long)]
    pub val_every: Option<usize>,
    /// Every N episodes, the cosine and norm ratio of the second- against the first-order
    /// meta-gradient of that meta-batch go into metrics.csv (0: never) [default: 0].
    #[arg(long)]
    pub probe_order_every: Option<usize>,
    /// A torchvision ResNet-18 state_dict in safetensors to start the encoder from (the
    /// paper: ImageNet weights) [default: random init].
    #[arg(long)]
    pub encoder: Option<PathBuf>,
}

impl RecipeArgs {
    /// The preset's (or the config file's) recipe for `method` with these flags over it.
    pub fn config(&self, preset: Preset, method: Method) -> Res<TrainConfig> {
        let mut c = match &self.config {
            Some(p) => {
                let text =
                    std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
                let c = TrainConfig::from_text(&text, &p.display().to_string())?;
                if c.method != method {
                    return Err(format!(
                        "{} is a {} recipe, but --method {method} was given",
                        p.display(),
                        c.method
                    )
                    .into());
                }
                c
            }
            None => TrainConfig::preset(preset, method),
        };
        self.apply(&mut c)?;
        c.validate()?;
        Ok(c)
    }

    /// Applies the flags that were given.
    pub fn apply(&self, c: &mut TrainConfig) -> Res<()> {
        if let Some(v) = &self.split {
            c.split = v.clone();
        }
        if let Some(v) = &self.split_file {
            c.split_file = v.display().to_string();
        }
        c.skip_bad_rows |= self.skip_bad_rows;
        c.bottom_intercepts |= self.bottom_intercepts;
        if let Some(v) = self.seed {
            c.seed = v;
        }
        if let Some(v) = &self.input {
            let (h, w) = parse_hw(v)?;
            c.input_h = h;
            c.input_w = w;
        }
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { c.$f = v; } )* };
        }
        set!(
            width,
            sigma,
            k,
            steps,
            alpha,
            meta_batch,
            episodes,
            beta,
            beta_min,
            msl_fraction,
            first_order_fraction,
            epochs,
            batch_size,
            lr,
            val_every,
            probe_order_every
        );
        if self.no_msl {
            c.msl = false;
        }
        if self.no_bnrs {
            c.bnrs = false;
        }
        if self.no_lslr {
            c.lslr = false;
        }
        if self.no_ca {
            c.ca = false;
        }
        if let Some(v) = &self.task_reduction {
            c.task_reduction = TaskReduction::parse(v)?;
        }
        if let Some(v) = &self.test_bn {
            c.set("test_bn", v)?;
        }
        if let Some(v) = &self.finetune_lrs {
            c.set("finetune_lrs", v)?;
        }
        if let Some(v) = &self.encoder {
            c.encoder = v.display().to_string();
        }
        Ok(())
    }
}

/// Parses `HxW`.
pub fn parse_hw(s: &str) -> Res<(usize, usize)> {
    let (h, w) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("--input {s:?}: expected HxW, e.g. 224x320"))?;
    let p = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("--input {s:?}: expected HxW, e.g. 224x320"))
    };
    Ok((p(h)?, p(w)?))
}

/// Arguments of `furrow train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// The learner: non-maml, maml, maml++ or anil++.
    #[arg(long)]
    pub method: Option<String>,
    /// Hyperparameter preset: smoke (2 minutes), quick (reduced, ~10 minutes a method on 2
    /// cores), paper (the paper's values exactly).
    #[arg(long, default_value = "paper")]
    pub preset: String,
    /// The dataset folder (any format `furrow inspect` reads).
    #[arg(long)]
    pub data: PathBuf,
    /// The run folder to write (checkpoints, config.txt, metrics.csv, curves.png).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint (same recipe).
    #[arg(long, conflicts_with = "out")]
    pub resume: Option<PathBuf>,
    /// Replace an --out folder that holds another run furrow wrote (the files its
    /// .furrow-run marker lists; a folder furrow did not write is refused either way).
    #[arg(long)]
    pub force: bool,
    /// Under mpirun: stop the job when one collective operation (a sum over the ranks) waits
    /// longer than this many seconds: a rank died or hangs (docs/distributed.md).
    #[cfg(feature = "mpi")]
    #[arg(long, default_value_t = super::mpi::DEFAULT_TIMEOUT_S)]
    pub mpi_timeout: u64,
    /// Non-MAML: split each mini-batch into this many shares, batch norm over each, as that
    /// many MPI ranks do [default: the ranks] (for comparisons with an MPI run).
    #[arg(long, hide = true)]
    pub batch_shares: Option<usize>,
    /// The recipe.
    #[command(flatten)]
    pub recipe: RecipeArgs,
}

/// The run files furrow writes into a run folder (listed in its `.furrow-run` marker).
const RUN_FILES: [&str; 6] = [
    "last.safetensors",
    "best.safetensors",
    "config.txt",
    "metrics.csv",
    "curves.png",
    "eval.json",
];

/// Makes sure `dir` may receive a new run: missing or empty, or with `force` a run folder
/// furrow wrote (the files its `.furrow-run` marker lists are removed; nothing else is).
pub fn claim_out_dir(dir: &Path, force: bool) -> Res<()> {
    use furrow::io::output::{is_furrow_checkpoint, marker_name, OutDir};
    // A marker alone is a run that failed before writing anything: not a run to protect.
    let others = std::fs::read_dir(dir)
        .map(|r| r.flatten().any(|e| e.file_name() != *marker_name("run")))
        .unwrap_or(false);
    let has_run = (dir.join(marker_name("run")).is_file() && others)
        || is_furrow_checkpoint(&dir.join("last.safetensors"));
    if has_run && !force {
        return Err(format!(
            "--out {} holds another run: `--resume {}` continues it, --force replaces it",
            dir.display(),
            dir.display()
        )
        .into());
    }
    if has_run {
        // A run folder from before markers existed is adopted first.
        adopt_run(dir)?;
    }
    let mut out =
        OutDir::claim(dir, "run", force).map_err(|e| super::checks::at("--out", dir, e))?;
    super::checks::report_kept(&out);
    out.add(&RUN_FILES[..5])
        .map_err(|e| super::checks::at("--out", dir, e))?;
    Ok(())
}

/// Opens a run folder furrow made (one being resumed or evaluated); one from before markers
/// existed gets a marker listing the run files it holds.
pub fn adopt_run(dir: &Path) -> Res<furrow::io::output::OutDir> {
    let had = dir.join(furrow::io::output::marker_name("run")).is_file();
    let mut out = furrow::io::output::OutDir::adopt(dir, "run")
        .map_err(|e| format!("{}: {e}", dir.display()))?;
    if !had {
        let present: Vec<&str> = RUN_FILES
            .iter()
            .chain(&["eval.md"])
            .copied()
            .filter(|f| {
                std::fs::symlink_metadata(dir.join(f)).is_ok_and(|m| m.file_type().is_file())
            })
            .collect();
        out.add(present)
            .map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    Ok(out)
}

/// A run's observer: the progress bar (or log lines) and the curves after each validation.
pub struct RunObserver {
    /// Progress display.
    pub bar: Progress,
    /// The run folder.
    pub dir: PathBuf,
    /// Rows so far (for curves.png).
    pub rows: Vec<(f64, f64, Option<f64>)>,
    /// "episode" or "epoch".
    pub unit: &'static str,
}

impl Observer for RunObserver {
    fn progress(&mut self, done: f64, total: usize, loss: f64, last_val: Option<f64>) {
        self.bar.update(done, total, loss, last_val);
    }
    fn row(&mut self, row: &MetricsRow) {
        self.rows.push((row.unit as f64, row.loss, row.val_metric));
        if row.val_metric.is_some() {
            self.draw();
        }
    }
    fn note(&mut self, msg: &str) {
        self.bar.note(msg);
    }
}

impl RunObserver {
    /// Draws curves.png from the rows so far (a failure is reported, not fatal).
    pub fn draw(&self) {
        let pts: Vec<super::plots::CurvePoint> = self
            .rows
            .iter()
            .map(|&(e, l, v)| super::plots::CurvePoint {
                episode: e,
                train_loss: l,
                val_metric: v,
            })
            .collect();
        let title = format!("{}", self.dir.display());
        if let Err(e) =
            super::plots::draw_curves(&self.dir.join("curves.png"), &title, self.unit, &pts)
        {
            self.bar
                .note(&format!("warning: curves.png not drawn: {e}"));
        }
    }
}

/// Reads the rows of an existing metrics.csv (for curves after a resume).
pub fn read_metric_rows(path: &Path) -> Vec<(f64, f64, Option<f64>)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return vec![];
    };
    let mut lines = text.lines();
    let Some(header) = lines.next() else {
        return vec![];
    };
    let cols: Vec<&str> = header.split(',').collect();
    let col = |n: &str| cols.iter().position(|c| *c == n);
    let (Some(ie), Some(il), Some(iv)) = (col("episode"), col("loss"), col("val_metric")) else {
        return vec![];
    };
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((
                f.get(ie)?.parse().ok()?,
                f.get(il)?.parse().ok()?,
                f.get(iv).and_then(|v| v.parse().ok()),
            ))
        })
        .collect()
}

/// Trains one run and returns its folder.
pub fn train_one(config: TrainConfig, data_dir: &Path, dir: &Path, resume: bool) -> Res<PathBuf> {
    train_one_with(config, data_dir, dir, resume, 0)
}

/// [`train_one`] with non-MAML mini-batches in `batch_shares` shares (0: one per rank); under
/// mpirun every rank trains its share and rank 0 alone writes and prints.
pub fn train_one_with(
    config: TrainConfig,
    data_dir: &Path,
    dir: &Path,
    resume: bool,
    batch_shares: usize,
) -> Res<PathBuf> {
    let comm = ranks::comm();
    let root = comm.rank() == 0;
    let files = RunFiles {
        dir: dir.to_path_buf(),
    };
    let mut state = if resume {
        let s = RunState::load(&files.last())?;
        let diff = s.config.differences(&config);
        if !diff.is_empty() {
            return Err(format!(
                "{} was trained with another recipe: {}",
                files.last().display(),
                diff.join(", ")
            )
            .into());
        }
        s
    } else {
        RunState::new(&config)?
    };
    let c = state.config.clone();
    let bar = Progress::new(&format!("{} {}", c.method, c.split));
    let note = |msg: &str| {
        if root {
            bar.note(msg)
        }
    };
    note(&format!(
        "{} on split {} ({}x{}, width {}, k {}, {} {}s{}), run folder {}",
        c.method,
        c.split,
        c.input_h,
        c.input_w,
        c.width,
        c.k,
        c.units(),
        furrow::train::run::unit_name(c.method),
        if resume {
            format!(", resuming after {}", state.done)
        } else {
            String::new()
        },
        dir.display()
    ));
    if comm.size() > 1 {
        note(&format!(
            "{} MPI ranks: {}",
            comm.size(),
            if c.method.is_meta() {
                format!(
                    "task i of each meta-batch of {} on rank i mod {}{}",
                    c.meta_batch,
                    comm.size(),
                    if comm.size() > c.meta_batch {
                        " (the ranks beyond the meta-batch idle)"
                    } else {
                        ""
                    }
                )
            } else {
                "each mini-batch in shares, batch norm normalising over each share".into()
            }
        ));
    }
    let data = load(data_dir, &c, Need::Train, &|n, t| {
        if n == t && root {
            eprintln!("decoded {t} images");
        }
    })?;
    note(&format!(
        "{} training days ({} images), {} validation days",
        data.train_days.len(),
        data.index.refs_of(&data.train_days).len(),
        data.val_days.len()
    ));
    let mut obs = RunObserver {
        bar,
        dir: dir.to_path_buf(),
        rows: if resume {
            read_metric_rows(&files.metrics())
                .into_iter()
                .filter(|r| r.0 <= state.done as f64)
                .collect()
        } else {
            vec![]
        },
        unit: furrow::train::run::unit_name(c.method),
    };
    let t0 = std::time::Instant::now();
    let par = Parallel { comm, batch_shares };
    if !root {
        train_on(&mut state, &data, &files, &mut Quiet, par)?;
        return Ok(dir.to_path_buf());
    }
    let r = train_on(&mut state, &data, &files, &mut obs, par);
    obs.draw();
    obs.bar.finish();
    r?;
    let best = state
        .best
        .map(|(v, e)| format!("best validation loss {v:.5} at {} {e}", obs.unit))
        .unwrap_or_default();
    println!(
        "trained {} in {:.1} s; {best}; {} and {}",
        c.method,
        t0.elapsed().as_secs_f64(),
        files.best().display(),
        files.last().display()
    );
    Ok(dir.to_path_buf())
}

/// Runs `furrow train`.
pub fn run(a: &TrainArgs) -> Res<()> {
    #[cfg(feature = "mpi")]
    ranks::set_timeout(a.mpi_timeout);
    let shares = match a.batch_shares {
        Some(0) => return Err("--batch-shares must be at least 1".into()),
        Some(s) => s,
        None => 0,
    };
    let preset = Preset::parse(&a.preset)?;
    if let Some(dir) = &a.resume {
        let last = dir.join("last.safetensors");
        let saved = RunState::load(&last)?.config;
        let mut c = saved.clone();
        if let Some(m) = &a.method {
            if Method::parse(m)? != c.method {
                return Err(format!(
                    "{} is a {} run; --method {m} does not match",
                    dir.display(),
                    c.method
                )
                .into());
            }
        }
        a.recipe.apply(&mut c)?;
        if ranks::is_root() {
            adopt_run(dir)?.add(&RUN_FILES[..5])?;
        }
        train_one_with(c, &a.data, dir, true, shares)?;
        return Ok(());
    }
    let method = Method::parse(
        a.method
            .as_deref()
            .ok_or("--method is required (non-maml, maml, maml++ or anil++)")?,
    )?;
    let out = a
        .out
        .as_ref()
        .ok_or("--out RUN (a new run folder) or --resume RUN is required")?;
    let config = a.recipe.config(preset, method)?;
    // Data problems are reported before the folder is claimed.
    furrow::train::data::open_index(&a.data, &config)?;
    furrow::train::data::split_def(&config)?;
    if ranks::is_root() {
        claim_out_dir(out, a.force)?;
    }
    train_one_with(config, &a.data, out, false, shares)?;
    Ok(())
}
