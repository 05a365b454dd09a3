//! `furrow predict`: keypoints, steering and overlays for images, optionally after adapting the
//! checkpoint on a folder of labelled images (`--adapt`).

use furrow::deploy::labels::{read_table, LabelRow, LABELS_FILE};
use furrow::deploy::{labels, overlay, read_image, AdaptReport, Camera, Label, Model, Prediction};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

/// Arguments of `furrow predict`.
#[derive(clap::Args, Debug)]
pub struct PredictArgs {
    /// A run checkpoint of `furrow train` (best.safetensors, last.safetensors), or a run folder
    /// (its best.safetensors).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Adapt first on this folder's labelled images (a labels.csv with image_name, vp, ll, lr
    /// and optional image_width, image_height; see docs/deploy.md).
    #[arg(long, value_name = "LABELS_DIR")]
    pub adapt: Option<PathBuf>,
    /// Images (JPEG, PNG) or folders of them; a labels.csv beside them gives their labels
    /// (drawn on the overlays and scored).
    #[arg(required = true, value_name = "IMAGE_OR_DIR")]
    pub inputs: Vec<PathBuf>,
    /// Output folder: predictions.jsonl, summary.json, overlays/ (a new or empty folder; with
    /// --force, one an earlier `furrow predict` wrote).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace the outputs of an earlier `furrow predict` in --out (what its .furrow-predict
    /// marker lists; a folder furrow did not write is refused either way).
    #[arg(long)]
    pub force: bool,
    /// The camera's horizontal field of view, degrees, above 0 and below 180 (for the heading).
    #[arg(long, default_value_t = furrow::deploy::geometry::DEFAULT_HFOV_DEG, value_parser = super::checks::f32_in(0.0, 179.9, true))]
    pub hfov: f32,
    /// The principal point `X,Y` in image pixels [default: the image centre].
    #[arg(long, value_name = "X,Y")]
    pub principal: Option<String>,
    /// The distance between the rows, metres, above 0 and at most 100 (for the offset in
    /// metres).
    #[arg(long, default_value_t = furrow::deploy::geometry::DEFAULT_ROW_SPACING_M, value_parser = super::checks::f32_in(0.0, 100.0, true))]
    pub row_spacing: f32,
    /// Threads, 1 to 1024 [default: all cores, or RAYON_NUM_THREADS].
    #[arg(long, value_parser = super::checks::int_in(1usize, 1024))]
    pub threads: Option<usize>,
    /// No overlay PNGs.
    #[arg(long)]
    pub no_overlays: bool,
}

/// An image to predict, with its label row if a labels.csv beside it names it.
struct Input {
    path: PathBuf,
    label: Option<(LabelRow, PathBuf)>,
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .map(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        .unwrap_or(false)
}

/// The label rows of `dir/labels.csv` by image file, if there is one.
fn labels_in(dir: &Path, cache: &mut BTreeMap<PathBuf, BTreeMap<PathBuf, LabelRow>>) -> Res<()> {
    if cache.contains_key(dir) {
        return Ok(());
    }
    let file = dir.join(LABELS_FILE);
    let mut m = BTreeMap::new();
    if file.is_file() {
        for r in read_table(&file)? {
            m.insert(canon(&r.path), r);
        }
    }
    cache.insert(dir.to_path_buf(), m);
    Ok(())
}

fn canon(p: &Path) -> PathBuf {
    p.canonicalize().unwrap_or_else(|_| p.to_path_buf())
}

/// A file's identity by content (length and hash), so a copy of an adaptation image in another
/// folder is still known as one.
fn content_id(p: &Path) -> Option<(usize, u64)> {
    use std::hash::{Hash, Hasher};
    let bytes = std::fs::read(p).ok()?;
    let mut h = std::collections::hash_map::DefaultHasher::new();
    bytes.hash(&mut h);
    Some((bytes.len(), h.finish()))
}

fn collect(inputs: &[PathBuf]) -> Res<Vec<Input>> {
    let mut tables = BTreeMap::new();
    let mut out = Vec::new();
    for a in inputs {
        let files: Vec<PathBuf> = if a.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(a)
                .map_err(|e| format!("{}: {e}", a.display()))?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file() && is_image(p))
                .collect();
            v.sort();
            if v.is_empty() {
                return Err(
                    format!("{}: no JPEG or PNG images in this folder", a.display()).into(),
                );
            }
            v
        } else if a.is_file() {
            vec![a.clone()]
        } else {
            return Err(format!("{}: no such image or folder", a.display()).into());
        };
        for f in files {
            let dir = f.parent().unwrap_or(Path::new(".")).to_path_buf();
            let dir = if dir.as_os_str().is_empty() {
                PathBuf::from(".")
            } else {
                dir
            };
            labels_in(&dir, &mut tables)?;
            let label = tables[&dir]
                .get(&canon(&f))
                .map(|r| (r.clone(), dir.join(LABELS_FILE)));
            out.push(Input { path: f, label });
        }
    }
    Ok(out)
}

fn kp_json(k: &furrow::deploy::KeypointPrediction) -> Value {
    json!({"x": round(k.x as f64, 2), "y": round(k.y as f64, 2),
           "confidence": round(k.confidence as f64, 4)})
}

fn round(v: f64, d: i32) -> f64 {
    let s = 10f64.powi(d);
    (v * s).round() / s
}

fn opt(v: Option<f32>, d: i32) -> Value {
    v.map(|v| json!(round(v as f64, d))).unwrap_or(Value::Null)
}

fn report_json(r: &AdaptReport) -> Value {
    json!({"images": r.images, "steps": r.steps,
           "loss_before": r.loss_before, "loss_start": r.loss_start, "loss_after": r.loss_after,
           "metric_before": r.metric_before, "metric_start": r.metric_start,
           "metric_after": r.metric_after,
           "seconds": round(r.seconds, 3), "warnings": r.warnings})
}

/// A unique overlay file name for `path` in `used`.
fn overlay_name(path: &Path, used: &mut HashSet<String>) -> String {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "image".into());
    let stem: String = stem
        .chars()
        .map(|c| {
            if c.is_alphanumeric() || "-_.".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let mut name = format!("{stem}.png");
    let mut i = 2;
    while !used.insert(name.clone()) {
        name = format!("{stem}-{i}.png");
        i += 1;
    }
    name
}

/// Runs `furrow predict`.
pub fn run(a: &PredictArgs) -> Res<()> {
    let ck = if a.checkpoint.is_dir() {
        a.checkpoint.join("best.safetensors")
    } else {
        a.checkpoint.clone()
    };
    let mut model = Model::load(&ck)?;
    let principal = match &a.principal {
        None => None,
        Some(s) => {
            let (x, y) = s
                .split_once(',')
                .ok_or_else(|| format!("--principal {s:?}: expected X,Y"))?;
            Some((
                x.trim()
                    .parse::<f32>()
                    .map_err(|_| format!("--principal: bad X {x:?}"))?,
                y.trim()
                    .parse::<f32>()
                    .map_err(|_| format!("--principal: bad Y {y:?}"))?,
            ))
        }
    };
    model.set_camera(Camera {
        hfov: a.hfov.to_radians(),
        principal,
        row_spacing_m: Some(a.row_spacing),
    })?;
    if let Some(t) = a.threads {
        model.set_threads(t)?;
    }
    eprintln!("furrow predict: {}: {}", ck.display(), model.recipe());
    let out_err = |e: std::io::Error| super::checks::at("--out", &a.out, e);
    // Refused before any work; claimed (and an earlier output removed) only once the
    // adaptation has succeeded.
    furrow::io::output::OutDir::check(&a.out, "predict", a.force).map_err(out_err)?;
    let inputs = collect(&a.inputs)?;
    let mut adapt_set: HashSet<(usize, u64)> = HashSet::new();
    let mut report = None;
    if let Some(dir) = &a.adapt {
        let set = labels::read_dir(dir)?;
        let file = if dir.is_file() {
            dir.clone()
        } else {
            dir.join(LABELS_FILE)
        };
        for r in read_table(&file)? {
            adapt_set.extend(content_id(&r.path));
        }
        let r = model.adapt(&set)?;
        for w in &r.warnings {
            eprintln!("warning: {w}");
        }
        eprintln!(
            "adapted on {} images in {} steps ({:.2} s): loss {:.5} -> {:.5}, metric {:.2} -> {:.2} (on those images)",
            r.images, r.steps, r.seconds, r.loss_before, r.loss_after, r.metric_before, r.metric_after
        );
        if r.loss_start != r.loss_before {
            // test_bn = batch: the steps start from the images' own batch statistics.
            eprintln!(
                "  with the images' own batch statistics before the first step: loss {:.5}, metric {:.2}",
                r.loss_start, r.metric_start
            );
        }
        report = Some(r);
    }
    let mut dir = furrow::io::output::OutDir::claim(&a.out, "predict", a.force).map_err(out_err)?;
    super::checks::report_kept(&dir);
    let ov_dir = a.out.join("overlays");
    if !a.no_overlays {
        dir.add(["overlays/"]).map_err(out_err)?;
        std::fs::create_dir_all(&ov_dir).map_err(|e| format!("{}: {e}", ov_dir.display()))?;
    }
    let jsonl_path = a.out.join("predictions.jsonl");
    // Written whole at the end (atomically); the lines go to stdout as they come.
    let mut jsonl: Vec<u8> = Vec::new();
    let stdout = std::io::stdout();
    let mut emit = |v: Value| -> Res<()> {
        let line = v.to_string();
        writeln!(jsonl, "{line}")?;
        writeln!(stdout.lock(), "{line}")?;
        Ok(())
    };
    let mut used = HashSet::new();
    let (mut failed, mut resized) = (0usize, 0usize);
    let (mut all, mut held): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    for chunk in inputs.chunks(8) {
        let mut ok: Vec<(&Input, image::RgbImage, Option<Label>)> = Vec::new();
        for inp in chunk {
            match read_image(&inp.path) {
                Ok(img) => {
                    let label = match &inp.label {
                        Some((row, file)) => match row.label(img.dimensions(), file) {
                            Ok(l) => Some(l),
                            Err(e) => {
                                eprintln!("warning: {e}: predicted without its label");
                                None
                            }
                        },
                        None => None,
                    };
                    ok.push((inp, img, label));
                }
                Err(e) => {
                    failed += 1;
                    eprintln!("error: {e}");
                    emit(json!({"image": inp.path.display().to_string(), "error": e.message}))?;
                }
            }
        }
        let images: Vec<image::RgbImage> = ok.iter().map(|o| o.1.clone()).collect();
        let labels: Vec<Option<Label>> = ok.iter().map(|o| o.2).collect();
        let preds = model.predict_scored(&images, &labels)?;
        for ((inp, img, label), (p, metric)) in ok.iter().zip(preds) {
            resized += p.resized as usize;
            let in_set = !adapt_set.is_empty()
                && content_id(&inp.path).is_some_and(|id| adapt_set.contains(&id));
            if let Some(m) = metric {
                all.push(m);
                if !in_set {
                    held.push(m);
                }
            }
            let label_kp = label.map(|l| l.keypoints(img.dimensions()));
            let mut v = prediction_json(&inp.path, &p);
            let o = v.as_object_mut().expect("object");
            if let Some(k) = label_kp {
                let pt =
                    |p: furrow::data::Point| json!([round(p.x as f64, 2), round(p.y as f64, 2)]);
                o.insert(
                    "label".into(),
                    json!({"vp": pt(k.vp), "ll": pt(k.ll), "lr": pt(k.lr)}),
                );
            }
            if let Some(m) = metric {
                o.insert("metric".into(), json!(m));
            }
            if a.adapt.is_some() {
                o.insert("adaptation_image".into(), json!(in_set));
            }
            if !a.no_overlays {
                let name = overlay_name(&inp.path, &mut used);
                let img = overlay::draw(img, &p.keypoints(), label_kp.as_ref());
                let f = dir
                    .prepare(&format!("overlays/{name}"), false)
                    .map_err(out_err)?;
                furrow::io::output::png_bytes(&img)
                    .and_then(|b| furrow::io::output::write_new(&f, &b))
                    .map_err(|e| format!("{}: {e}", f.display()))?;
                o.insert("overlay".into(), json!(format!("overlays/{name}")));
            }
            emit(v)?;
        }
    }
    dir.write("predictions.jsonl", &jsonl, false)
        .map_err(out_err)?;
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let summary = json!({
        "checkpoint": ck.display().to_string(),
        "recipe": model.recipe().to_string(),
        "adapted": model.is_adapted(),
        "adaptation": report.as_ref().map(report_json),
        "images": inputs.len(),
        "failed": failed,
        "resized": resized,
        "labelled": all.len(),
        "metric_mean": mean(&all),
        "held_out_labelled": held.len(),
        "metric_mean_held_out": mean(&held),
        "metric": "argmax L1 summed over VP, LL, LR, heatmap pixels (the paper's)",
    });
    let text = serde_json::to_string_pretty(&summary)? + "\n";
    let sp = dir
        .write("summary.json", text.as_bytes(), false)
        .map_err(out_err)?;
    if resized > 0 {
        let (w, h) = model.input_size();
        eprintln!(
            "note: {resized} of {} images resized to the model's input {w}x{h}",
            inputs.len()
        );
    }
    match mean(&all) {
        Some(m) => {
            eprint!(
                "metric (heatmap pixels, {} model) on {} labelled images: {m:.2}",
                if model.is_adapted() {
                    "adapted"
                } else {
                    "base"
                },
                all.len()
            );
            match (a.adapt.is_some(), mean(&held)) {
                (true, Some(h)) => eprintln!("; on the {} not adapted on: {h:.2}", held.len()),
                _ => eprintln!(),
            }
        }
        None => eprintln!("no labels for these images: no metric"),
    }
    eprintln!(
        "wrote {} ({} lines){}, {}",
        jsonl_path.display(),
        inputs.len(),
        if a.no_overlays {
            String::new()
        } else {
            format!(", {}/", ov_dir.display())
        },
        sp.display()
    );
    if failed > 0 {
        return Err(format!(
            "{failed} of {} images could not be read (see above)",
            inputs.len()
        )
        .into());
    }
    Ok(())
}

fn prediction_json(path: &Path, p: &Prediction) -> Value {
    let s = &p.steering;
    json!({
        "image": path.display().to_string(),
        "width": p.image_size.0, "height": p.image_size.1,
        "resized": p.resized, "adapted": p.adapted,
        "vp": kp_json(&p.vp), "ll": kp_json(&p.ll), "lr": kp_json(&p.lr),
        "heading_rad": round(s.heading_rad as f64, 5),
        "heading_deg": round(s.heading_rad.to_degrees() as f64, 3),
        "pitch_deg": round(s.pitch_rad.to_degrees() as f64, 3),
        "offset": opt(s.offset, 5),
        "offset_m": opt(s.offset_m, 5),
    })
}

/// Arguments of `furrow bench predict`.
#[derive(clap::Args, Debug)]
pub struct BenchPredictArgs {
    /// A trained checkpoint (its size and recipe) [default: the paper's MAML++ model with
    /// random weights at --h x --w, --width, --k, --steps].
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Input height, 1 to 4096 (a multiple of 32 without --checkpoint).
    #[arg(long, default_value_t = 224, value_parser = super::checks::int_in(1usize, 4096))]
    pub h: usize,
    /// Input width, 1 to 4096 (a multiple of 32 without --checkpoint).
    #[arg(long, default_value_t = 320, value_parser = super::checks::int_in(1usize, 4096))]
    pub w: usize,
    /// Encoder base width, 1 to 512.
    #[arg(long, default_value_t = 64, value_parser = super::checks::int_in(1usize, furrow::model::MAX_WIDTH))]
    pub width: usize,
    /// Adaptation images, 1 to 1000.
    #[arg(long, default_value_t = 5, value_parser = super::checks::int_in(1usize, 1000))]
    pub k: usize,
    /// Adaptation steps N, 1 to 100.
    #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 100))]
    pub steps: usize,
    /// Thread counts, comma separated (each in a fresh process).
    #[arg(long, default_value = "1,2")]
    pub threads: String,
    /// Keep timing predict for at least this many seconds (0 to 3600).
    #[arg(long, default_value_t = 3.0, value_parser = super::checks::float_in(0.0, 3600.0, false))]
    pub min_time: f64,
    /// Timed adaptations (median), 1 to 1000.
    #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 1000))]
    pub adapt_reps: usize,
    /// Run one configuration in this process (the parent sets the thread count).
    #[arg(long, hide = true)]
    pub one: bool,
}

/// Runs `furrow bench predict`.
pub fn bench(a: &BenchPredictArgs) -> Res<()> {
    use furrow::deploy::bench::{bench_predict, BenchOptions};
    if a.checkpoint.is_none() {
        let cfg_ok = a.h > 0 && a.w > 0 && a.h.is_multiple_of(32) && a.w.is_multiple_of(32);
        if !cfg_ok {
            return Err(format!(
                "size {}x{}: sides must be positive multiples of 32",
                a.h, a.w
            )
            .into());
        }
        let net = furrow::model::KeypointNet::try_new(a.width)?;
        furrow::bench::maml_memory_check(&net, a.k, 1, a.steps, a.h, a.w)?;
    }
    if a.one {
        let r = bench_predict(&BenchOptions {
            checkpoint: a.checkpoint.clone(),
            h: a.h,
            w: a.w,
            width: a.width,
            k: a.k,
            steps: a.steps,
            min_time: a.min_time,
            adapt_reps: a.adapt_reps,
        })?;
        let (w, h) = r.input_size;
        println!(
            "{}",
            json!({"op": "predict", "impl": "furrow", "shape": format!("1x3x{h}x{w}"),
                   "width": r.width, "threads": r.threads,
                   "median_s": r.predict_median_s, "min_s": r.predict_min_s,
                   "reps": r.predict_reps, "peak_rss_mib": r.predict_peak_rss_mib.map(|v| v.round())})
        );
        println!(
            "{}",
            json!({"op": "adapt", "impl": "furrow", "shape": format!("{}x3x{h}x{w}", r.k),
                   "width": r.width, "steps": r.steps, "threads": r.threads,
                   "median_s": r.adapt_median_s, "min_s": r.adapt_min_s,
                   "call_median_s": r.adapt_call_median_s,
                   "reps": r.adapt_reps, "peak_rss_mib": r.adapt_peak_rss_mib.map(|v| v.round())})
        );
        return Ok(());
    }
    let threads = super::checks::list_in(&a.threads, 1, 1024, "--threads")?;
    let exe = std::env::current_exe()?;
    let mut rows = Vec::new();
    for t in threads {
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(["bench", "predict", "--one"])
            .args(["--h", &a.h.to_string(), "--w", &a.w.to_string()])
            .args(["--width", &a.width.to_string(), "--k", &a.k.to_string()])
            .args(["--steps", &a.steps.to_string()])
            .args(["--min-time", &a.min_time.to_string()])
            .args(["--adapt-reps", &a.adapt_reps.to_string()])
            .env("RAYON_NUM_THREADS", t.to_string());
        if let Some(c) = &a.checkpoint {
            cmd.arg("--checkpoint").arg(c);
        }
        let out = cmd.output()?;
        if !out.status.success() {
            return Err(format!(
                "bench predict on {t} threads failed: {}",
                String::from_utf8_lossy(&out.stderr)
            )
            .into());
        }
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        print!("{text}");
        for l in text.lines() {
            rows.push(serde_json::from_str::<Value>(l)?);
        }
    }
    eprintln!("| op | shape | width | threads | median s | min s | peak RSS MiB |");
    eprintln!("|---|---|---:|---:|---:|---:|---:|");
    for r in &rows {
        let f = |k: &str| {
            r[k].as_f64()
                .map(|v| format!("{v:.4}"))
                .unwrap_or("-".into())
        };
        let op = match r["op"].as_str() {
            Some("adapt") => format!("adapt ({} steps)", r["steps"]),
            Some(o) => o.to_string(),
            None => "?".into(),
        };
        eprintln!(
            "| {op} | {} | {} | {} | {} | {} | {} |",
            r["shape"].as_str().unwrap_or("?"),
            r["width"],
            r["threads"],
            f("median_s"),
            f("min_s"),
            r["peak_rss_mib"]
        );
    }
    Ok(())
}
