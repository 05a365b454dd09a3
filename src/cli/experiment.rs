//! `furrow experiment`: the paper's Table 2 for one split in one command: train non-MAML,
//! MAML++ and ANIL++, pick each run's checkpoint in-domain, evaluate each with the protocol,
//! and write `results.md`, `results.json` and `results.png`.

use super::eval::{eval_checkpoint, rows_json};
use super::train::{claim_out_dir, train_one, RecipeArgs};
use furrow::data::synth::{generate_with, Layout, SynthConfig};
use furrow::data::Season;
use furrow::io::output::OutDir;
use furrow::train::config::{Method, Preset, TrainConfig};
use furrow::train::eval::{markdown_table, EvalRow};
use std::path::PathBuf;
use std::time::Instant;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Arguments of `furrow experiment`.
#[derive(clap::Args, Debug)]
pub struct ExperimentArgs {
    /// smoke (at most 2 minutes), quick (the Early split in at most 30 minutes on 2 cores) or
    /// paper (the paper's hyperparameters exactly; prints its estimated wall time first).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// The dataset folder; without it the synthetic dataset is rendered into the cache
    /// folder ($FURROW_CACHE, else ~/.cache/furrow) once and reused.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Output folder: one run folder per method, results.md, results.json, results.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Seeds of the k-shot draw at test time, 1 to 1000 [paper: 3].
    #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 1000))]
    pub seeds: usize,
    /// Replace the results and runs of an --out folder that holds an earlier experiment
    /// furrow wrote (what its markers list; a folder furrow did not write is refused).
    #[arg(long)]
    pub force: bool,
    /// The recipe for every method (flags override the preset).
    #[command(flatten)]
    pub recipe: RecipeArgs,
}

/// The methods of Table 2, in its row order.
const METHODS: [Method; 3] = [Method::NonMaml, Method::MamlPlusPlus, Method::AnilPlusPlus];

/// The synthetic dataset a preset uses when no --data is given.
pub fn synth_for(preset: Preset) -> SynthConfig {
    match preset {
        Preset::Smoke => SynthConfig {
            images_per_day: 6,
            size: (96, 64),
            layout: Layout::TINY,
            supersample: 1,
            ..SynthConfig::default()
        },
        _ => SynthConfig::default(),
    }
}

/// The cache folder of rendered datasets.
pub fn cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("FURROW_CACHE") {
        return PathBuf::from(d);
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache").join("furrow"),
        None => PathBuf::from(".furrow-cache"),
    }
}

/// Renders (once) and returns the synthetic dataset for a preset.
pub fn synthetic_data(preset: Preset) -> Res<PathBuf> {
    let cfg = synth_for(preset);
    let name = format!(
        "synth-seed{}-{}x{}-{}perday-{}days-ss{}",
        cfg.seed,
        cfg.size.0,
        cfg.size.1,
        cfg.images_per_day,
        furrow::data::synth::plan_days(&cfg).len(),
        cfg.supersample
    );
    let dir = cache_dir().join(name);
    let complete = dir.join(".complete");
    if complete.is_file() {
        eprintln!("synthetic dataset: {} (cached)", dir.display());
        return Ok(dir);
    }
    let t = Instant::now();
    eprintln!("rendering the synthetic dataset into {}", dir.display());
    let total = furrow::data::synth::plan_days(&cfg).len() * cfg.images_per_day;
    let bar = std::sync::Mutex::new(super::progress::Progress::new("rendering"));
    let done = std::sync::atomic::AtomicUsize::new(0);
    // An unfinished render furrow wrote is replaced (what its marker lists); anything else in
    // the way is refused.
    let s = generate_with(&cfg, &dir, true, &|_| {
        let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if let Ok(mut b) = bar.lock() {
            b.update(n as f64, total, f64::NAN, None);
        }
    })?;
    if let Ok(b) = bar.lock() {
        b.finish();
    }
    OutDir::open(&dir, &["dataset"], "dataset")
        .and_then(|mut d| d.write(".complete", b"", true))
        .map_err(|e| format!("{}: {e}", complete.display()))?;
    eprintln!(
        "rendered {} days, {} images in {:.1} s",
        s.days,
        s.images,
        t.elapsed().as_secs_f64()
    );
    Ok(dir)
}

/// Prints the estimated wall time of a preset from one timed task of each order (and one
/// non-MAML batch) at its configuration on random data.
fn estimate(configs: &[TrainConfig]) -> Res<f64> {
    use furrow::bench::{maml_bench, MamlBench};
    let mut total = 0.0;
    for c in configs {
        let secs = if c.method.is_meta() {
            let one = |second_order: bool| -> Res<f64> {
                Ok(maml_bench(&MamlBench {
                    h: c.input_h,
                    w: c.input_w,
                    k: c.k,
                    steps: c.steps,
                    tasks: 1,
                    second_order,
                    anil: c.method == Method::AnilPlusPlus,
                    iters: 1,
                    width: c.width,
                })?
                .median_s)
            };
            let (t1, t2) = (one(false)?, one(true)?);
            let f = c.first_order_fraction;
            c.episodes as f64 * c.meta_batch as f64 * (f * t1 + (1.0 - f) * t2)
        } else {
            // A first-order task's work is about 2k+1 forward-backward passes of k images.
            let t1 = maml_bench(&MamlBench {
                h: c.input_h,
                w: c.input_w,
                k: c.batch_size,
                steps: 1,
                tasks: 1,
                second_order: false,
                anil: false,
                iters: 1,
                width: c.width,
            })?
            .median_s
                / 2.0;
            // Early: 6089 images in the paper; the synthetic dataset's count is unknown here,
            // so the estimate uses the paper's.
            c.epochs as f64 * (6089.0 / c.batch_size as f64) * t1
        };
        eprintln!(
            "estimate: {} {:.0} s ({:.1} h)",
            c.method,
            secs,
            secs / 3600.0
        );
        total += secs;
    }
    Ok(total)
}

/// Runs `furrow experiment`.
pub fn run(a: &ExperimentArgs) -> Res<()> {
    if super::ranks::comm().size() > 1 {
        return Err(
            "furrow experiment runs in one process; under mpirun run `furrow train` \
                    and `furrow eval` for each method (docs/distributed.md)"
                .into(),
        );
    }
    let t0 = Instant::now();
    let preset = Preset::parse(&a.preset)?;
    let configs: Vec<TrainConfig> = METHODS
        .iter()
        .map(|m| {
            let mut c = a.recipe.config(preset, *m)?;
            if a.recipe.split.is_none() {
                return Err::<TrainConfig, Box<dyn std::error::Error>>(
                    "--split is required (e.g. --split early)".into(),
                );
            }
            c.split = a.recipe.split.clone().unwrap_or_default();
            Ok(c)
        })
        .collect::<Res<_>>()?;
    if preset == Preset::Paper {
        let s = estimate(&configs)?;
        eprintln!(
            "the paper preset will take about {:.1} hours on this machine (training; the \
             evaluation adds little)",
            s / 3600.0
        );
    }
    let data = match &a.data {
        Some(d) => d.clone(),
        None => synthetic_data(preset)?,
    };
    for c in &configs {
        furrow::train::data::open_index(&data, c)?;
        furrow::train::data::split_def(c)?;
    }
    let out_err = |e: std::io::Error| super::checks::at("--out", &a.out, e);
    // The folder and each run folder in it are checked before the first is touched.
    OutDir::check(&a.out, "experiment", a.force).map_err(out_err)?;
    for c in &configs {
        let dir = a.out.join(run_folder(c.method));
        if dir.exists() {
            OutDir::check(&dir, "run", a.force).map_err(|e| super::checks::at("--out", &dir, e))?;
        }
    }
    let mut out = OutDir::claim(&a.out, "experiment", a.force).map_err(out_err)?;
    super::checks::report_kept(&out);
    let mut listed: Vec<String> = configs
        .iter()
        .map(|c| format!("{}/", run_folder(c.method)))
        .collect();
    listed.extend(["results.md", "results.json", "results.png"].map(String::from));
    out.add(&listed).map_err(out_err)?;
    let mut all_rows: Vec<EvalRow> = Vec::new();
    let mut runs = Vec::new();
    for c in &configs {
        let dir = a.out.join(run_folder(c.method));
        claim_out_dir(&dir, a.force)?;
        train_one(c.clone(), &data, &dir, false)?;
        let ck = dir.join("best.safetensors");
        let read = super::eval::DataReadArgs {
            skip_bad_rows: a.recipe.skip_bad_rows,
            bottom_intercepts: a.recipe.bottom_intercepts,
        };
        let (_, rows) = eval_checkpoint(&ck, &data, read, a.seeds, None, 0)?;
        let md = markdown_table(&rows);
        super::train::adopt_run(&dir)?
            .write("eval.md", md.as_bytes(), true)
            .map_err(|e| super::checks::at("--out", &dir, e))?;
        runs.push((c.clone(), dir));
        all_rows.extend(rows);
    }
    write_results(a, &configs[0], &all_rows, &runs, t0.elapsed().as_secs_f64())?;
    Ok(())
}

/// A method's run folder name.
fn run_folder(m: Method) -> &'static str {
    match m {
        Method::NonMaml => "non-maml",
        Method::Maml => "maml",
        Method::MamlPlusPlus => "maml++",
        Method::AnilPlusPlus => "anil++",
    }
}

/// Writes results.md, results.json and results.png.
fn write_results(
    a: &ExperimentArgs,
    c: &TrainConfig,
    rows: &[EvalRow],
    runs: &[(TrainConfig, PathBuf)],
    seconds: f64,
) -> Res<()> {
    let out = &a.out;
    let recipe = format!(
        "input {}x{}, width {}, k {}, N {}, {} episodes x {} tasks (non-MAML {} epochs), {} seeds",
        c.input_h,
        c.input_w,
        c.width,
        c.k,
        c.steps,
        c.episodes,
        c.meta_batch,
        runs.iter()
            .find(|(c, _)| c.method == Method::NonMaml)
            .map(|(c, _)| c.epochs)
            .unwrap_or(0),
        a.seeds
    );
    let md = format!(
        "# Test loss after training on {} (preset {})\n\n\
         The paper's metric: the argmax L1 distance summed over VP, LL and LR, in heatmap pixels \
         (1/4 of the {}x{} input); test days weighted by image count; mean +- std over {} k-shot \
         draws. Lower is better.\n\n{}\n{recipe}; wall time {:.0} s.\n",
        c.split,
        a.preset,
        c.input_h,
        c.input_w,
        a.seeds,
        markdown_table(rows),
        seconds
    );
    furrow::io::output::write_atomic(&out.join("results.md"), md.as_bytes())
        .map_err(|e| super::checks::at("--out", out, e))?;
    let json = serde_json::json!({
        "split": c.split,
        "preset": a.preset,
        "recipe": recipe,
        "seconds": seconds,
        "runs": runs.iter().map(|(c, d)| serde_json::json!({
            "method": c.method.as_str(), "folder": d.display().to_string(),
            "config": c.pairs().into_iter().map(|(k, v)| (k.to_string(), serde_json::Value::String(v))).collect::<serde_json::Map<_, _>>(),
        })).collect::<Vec<_>>(),
        "rows": rows_json(rows),
    });
    furrow::io::output::write_atomic(
        &out.join("results.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )
    .map_err(|e| super::checks::at("--out", out, e))?;
    let labels: Vec<String> = rows.iter().map(|r| r.label.clone()).collect();
    let seasons: Vec<String> = Season::ALL.iter().map(|s| s.as_str().to_string()).collect();
    let values: Vec<Vec<Option<(f64, f64)>>> = rows
        .iter()
        .map(|r| Season::ALL.iter().map(|s| r.stats(*s)).collect())
        .collect();
    super::plots::draw_results(
        &out.join("results.png"),
        &format!("Trained on {} (preset {})", c.split, a.preset),
        "test loss (keypoint L1, heatmap px)",
        &labels,
        &seasons,
        &values,
    )?;
    print!("{md}");
    println!(
        "wrote {}, {} and {}",
        out.join("results.md").display(),
        out.join("results.json").display(),
        out.join("results.png").display()
    );
    Ok(())
}
