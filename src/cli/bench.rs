//! `furrow bench kernels|forward`: JSON lines, one per measured op.

use furrow::bench::{forward_bench, is_noisy, kernel_bench, BenchRecord, KernelBenchOpts};

/// Arguments of `furrow bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: What,
}

#[derive(clap::Subcommand, Debug)]
enum What {
    /// Every conv / BN / pool / upsample of the keypoint net at its real shapes, each direction
    /// (conv rows name their algorithm, `direct`, `winograd_f2x2_3x3` or `winograd_f4x4_3x3`, and
    /// their plan).
    Kernels {
        /// Input sizes HxW, comma separated.
        #[arg(long, default_value = "128x160,224x320")]
        sizes: String,
        /// Batch size, 1 to 10000.
        #[arg(long, default_value_t = 5, value_parser = super::checks::int_in(1usize, 10_000))]
        batch: usize,
        /// Encoder base width, 1 to 512.
        #[arg(long, default_value_t = 64, value_parser = super::checks::int_in(1usize, furrow::model::MAX_WIDTH))]
        width: usize,
        /// Keep repeating each op for at least this many seconds (0 to 3600).
        #[arg(long, default_value_t = KernelBenchOpts::default().min_time, value_parser = super::checks::float_in(0.0, 3600.0, false))]
        min_time: f64,
        /// Re-measure noisy rows (median over 1.5x the fastest call) up to this many times
        /// (0 to 100).
        #[arg(long, default_value_t = KernelBenchOpts::default().retries, value_parser = super::checks::int_in(0usize, 100))]
        retries: usize,
        /// Seconds after which no re-measurement starts (0 to 86400).
        #[arg(long, default_value_t = KernelBenchOpts::default().budget_s, value_parser = super::checks::float_in(0.0, 86400.0, false))]
        budget: f64,
        /// Only ops whose name contains this.
        #[arg(long)]
        filter: Option<String>,
        /// Only the shape given exactly as in the rows' `shape` field (e.g. `5x64x56x80->64`).
        #[arg(long)]
        shape: Option<String>,
    },
    /// The full net's eval-mode forward pass and its peak memory (each config in a fresh process).
    Forward {
        /// Input sizes HxW, comma separated.
        #[arg(long, default_value = "128x160,224x320")]
        sizes: String,
        /// Batch sizes, comma separated.
        #[arg(long, default_value = "1,5")]
        batches: String,
        /// Encoder base width, 1 to 512.
        #[arg(long, default_value_t = 64, value_parser = super::checks::int_in(1usize, furrow::model::MAX_WIDTH))]
        width: usize,
        /// Keep repeating for at least this many seconds (0 to 3600).
        #[arg(long, default_value_t = 2.0, value_parser = super::checks::float_in(0.0, 3600.0, false))]
        min_time: f64,
        /// Run one configuration HxWxB in this process (used by the parent to isolate peak RSS).
        #[arg(long, hide = true)]
        one: Option<String>,
    },
    /// One MAML++ meta-iteration of the full net (LSLR inner steps, multi-step loss, Adam), the
    /// work of ../shared/anchors/pytorch/maml_step.py; peak RSS is this process's.
    Maml {
        /// Input height, a multiple of 32 up to 4096.
        #[arg(long, default_value_t = 128, value_parser = side)]
        h: usize,
        /// Input width, a multiple of 32 up to 4096.
        #[arg(long, default_value_t = 160, value_parser = side)]
        w: usize,
        /// Images in the support (and the query) set, 1 to 1000.
        #[arg(long, default_value_t = 5, value_parser = super::checks::int_in(1usize, 1000))]
        k: usize,
        /// Inner steps, 1 to 100.
        #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 100))]
        steps: usize,
        /// Tasks per meta-batch, 1 to 10000.
        #[arg(long, default_value_t = 1, value_parser = super::checks::int_in(1usize, 10_000))]
        tasks: usize,
        /// Meta-gradient order: 2 (through the inner steps) or 1.
        #[arg(long, default_value_t = 2, value_parser = super::checks::int_in(1u8, 2))]
        order: u8,
        /// Adapt only the head in the inner loop (ANIL).
        #[arg(long)]
        anil: bool,
        /// Timed iterations (after one warm-up), 1 to 1000.
        #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 1000))]
        iters: usize,
        /// Encoder base width, 1 to 512.
        #[arg(long, default_value_t = 64, value_parser = super::checks::int_in(1usize, furrow::model::MAX_WIDTH))]
        width: usize,
    },
    /// Second- against first-order meta-gradients on the same tasks: time, peak RSS, and per
    /// parameter group cosine similarity and norm ratio (JSON lines, then a table on stderr).
    Meta {
        /// Compare the two orders (the only mode).
        #[arg(long)]
        compare: bool,
        /// Input height, a multiple of 32 up to 4096.
        #[arg(long, default_value_t = 128, value_parser = side)]
        h: usize,
        /// Input width, a multiple of 32 up to 4096.
        #[arg(long, default_value_t = 160, value_parser = side)]
        w: usize,
        /// Images in the support (and the query) set, 1 to 1000.
        #[arg(long, default_value_t = 5, value_parser = super::checks::int_in(1usize, 1000))]
        k: usize,
        /// Inner steps, 1 to 100 (a --checkpoint keeps its own).
        #[arg(long, default_value_t = 3, value_parser = super::checks::int_in(1usize, 100))]
        steps: usize,
        /// Encoder base width, 1 to 512 (a --checkpoint keeps its own).
        #[arg(long, default_value_t = 64, value_parser = super::checks::int_in(1usize, furrow::model::MAX_WIDTH))]
        width: usize,
        /// Tasks in the meta-batch, 1 to 10000.
        #[arg(long, default_value_t = 1, value_parser = super::checks::int_in(1usize, 10_000))]
        tasks: usize,
        /// Seed of the random model and data.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A trained run checkpoint instead of a random model.
        #[arg(long)]
        checkpoint: Option<std::path::PathBuf>,
        /// Draw the tasks from this dataset's training split (the checkpoint's) instead of
        /// random data.
        #[arg(long)]
        data: Option<std::path::PathBuf>,
        /// Timed repetitions per order (median), 1 to 1000.
        #[arg(long, default_value_t = 1, value_parser = super::checks::int_in(1usize, 1000))]
        iters: usize,
    },
    /// Deployment latency: single-image predict and one adaptation on k images (N steps), per
    /// thread count, each in a fresh process (median, peak RSS; JSON lines, then a table).
    Predict(super::predict::BenchPredictArgs),
}

fn parse_list(s: &str) -> Result<Vec<usize>, String> {
    super::checks::list_in(s, 1, 10_000, "--batches")
}

/// The largest input side the benchmarks accept.
const MAX_SIDE: usize = 4096;

/// One input side: a positive multiple of 32 up to [`MAX_SIDE`].
fn side(s: &str) -> Result<usize, String> {
    let v = super::checks::int_in(32usize, MAX_SIDE)(s)?;
    if v % 32 != 0 {
        return Err(format!("{v} is not a multiple of 32 (32 to {MAX_SIDE})"));
    }
    Ok(v)
}

/// Input sizes `HxW,...`, each side a positive multiple of 32 (the net's requirement) up to
/// 4096.
fn parse_sizes(s: &str) -> Result<Vec<(usize, usize)>, String> {
    let v = parse_sizes_any(s)?;
    if let Some((h, w)) = v.iter().find(|(h, w)| {
        *h == 0 || *w == 0 || h % 32 != 0 || w % 32 != 0 || *h > MAX_SIDE || *w > MAX_SIDE
    }) {
        return Err(format!(
            "--sizes {h}x{w}: the keypoint net needs sides that are positive multiples of 32, \
             up to {MAX_SIDE}"
        ));
    }
    Ok(v)
}

fn parse_sizes_any(s: &str) -> Result<Vec<(usize, usize)>, String> {
    s.split(',')
        .map(|hw| {
            let (h, w) = hw
                .trim()
                .split_once('x')
                .ok_or_else(|| format!("size `{hw}` is not HxW"))?;
            Ok((
                h.parse().map_err(|_| format!("bad height in `{hw}`"))?,
                w.parse().map_err(|_| format!("bad width in `{hw}`"))?,
            ))
        })
        .collect()
}

fn json(r: &BenchRecord, extra: &[(&str, serde_json::Value)]) -> String {
    let mut m = serde_json::Map::new();
    m.insert("op".into(), r.op.clone().into());
    m.insert("shape".into(), r.shape.clone().into());
    m.insert("median_s".into(), serde_json::json!(r.median_s));
    m.insert(
        "gflops".into(),
        r.gflops
            .map(|g| serde_json::json!((g * 100.0).round() / 100.0))
            .unwrap_or(serde_json::Value::Null),
    );
    if let Some(p) = r.peak_rss_mib {
        m.insert("peak_rss_mib".into(), serde_json::json!(p.round()));
    }
    if let Some(a) = r.algo {
        m.insert("algo".into(), a.into());
    }
    if let Some(p) = r.plan {
        m.insert("plan".into(), p.into());
    }
    m.insert("min_s".into(), serde_json::json!(r.min_s));
    m.insert("reps".into(), r.reps.into());
    m.insert("impl".into(), "furrow".into());
    m.insert("threads".into(), rayon::current_num_threads().into());
    for (k, v) in extra {
        m.insert((*k).into(), v.clone());
    }
    serde_json::Value::Object(m).to_string()
}

/// Runs the chosen benchmark, printing JSON lines on stdout.
pub fn run(args: &BenchArgs) -> Result<(), Box<dyn std::error::Error>> {
    match &args.what {
        What::Predict(a) => super::predict::bench(a)?,
        What::Meta {
            compare,
            h,
            w,
            k,
            steps,
            width,
            tasks,
            seed,
            checkpoint,
            data,
            iters,
        } => {
            if !compare {
                return Err("`furrow bench meta` needs --compare".into());
            }
            if checkpoint.is_none() {
                let net = furrow::model::KeypointNet::try_new(*width)?;
                furrow::bench::maml_memory_check(&net, *k, *tasks, *steps, *h, *w)?;
            }
            let o = furrow::train::compare::CompareOptions {
                h: *h,
                w: *w,
                k: *k,
                steps: *steps,
                width: *width,
                tasks: *tasks,
                seed: *seed,
                checkpoint: checkpoint.clone(),
                data: data.clone(),
                iters: *iters,
            };
            let (costs, groups) = furrow::train::compare::compare_orders(&o)?;
            let threads = rayon::current_num_threads();
            for c in &costs {
                println!(
                    "{}",
                    serde_json::json!({"op": "meta_gradient", "order": c.order,
                        "shape": format!("{k}x3x{h}x{w}"), "tasks": tasks, "threads": threads,
                        "median_s": c.seconds, "peak_rss_mib": c.peak_rss_mib})
                );
            }
            for g in &groups {
                println!(
                    "{}",
                    serde_json::json!({"op": "order_compare", "group": g.group,
                        "cosine": g.cosine, "norm_ratio_first_over_second": g.norm_ratio})
                );
            }
            eprintln!("| order | seconds | peak RSS MiB |\n|---|---:|---:|");
            for c in &costs {
                eprintln!(
                    "| {} | {:.3} | {} |",
                    c.order,
                    c.seconds,
                    c.peak_rss_mib
                        .map(|v| format!("{v:.0}"))
                        .unwrap_or("-".into())
                );
            }
            eprintln!("\n| group | cosine(1st, 2nd) | norm 1st / 2nd |\n|---|---:|---:|");
            for g in &groups {
                eprintln!("| {} | {:.4} | {:.4} |", g.group, g.cosine, g.norm_ratio);
            }
        }
        What::Maml {
            h,
            w,
            k,
            steps,
            tasks,
            order,
            anil,
            iters,
            width,
        } => {
            if *order != 1 && *order != 2 {
                return Err(format!("--order must be 1 or 2, got {order}").into());
            }
            let c = furrow::bench::MamlBench {
                h: *h,
                w: *w,
                k: *k,
                steps: *steps,
                tasks: *tasks,
                second_order: *order == 2,
                anil: *anil,
                iters: *iters,
                width: *width,
            };
            let r = furrow::bench::maml_bench(&c)?;
            println!(
                "{}",
                json(
                    &r,
                    &[
                        ("steps", (*steps).into()),
                        ("tasks", (*tasks).into()),
                        ("order", (*order).into())
                    ]
                )
            );
        }
        What::Kernels {
            sizes,
            batch,
            width,
            min_time,
            retries,
            budget,
            filter,
            shape,
        } => {
            let sizes = parse_sizes(sizes)?;
            let net = furrow::model::KeypointNet::try_new(*width)?;
            for &(h, w) in &sizes {
                let n = net.num_params()? as u128;
                furrow::limits::check_memory(
                    &format!("the kernels of a width-{width} net on {batch}x3x{h}x{w}"),
                    (n * 4).saturating_add(net.activation_bytes(*batch, h, w, 4, true)),
                )?;
            }
            let opts = KernelBenchOpts {
                min_time: *min_time,
                retries: *retries,
                budget_s: *budget,
            };
            // Ticked between ops only (no drawing thread beside the timed kernels).
            let pb = indicatif::ProgressBar::new_spinner();
            let only = (filter.as_deref(), shape.as_deref());
            let rows = kernel_bench(&sizes, *batch, *width, opts, only.0, only.1, |op| {
                pb.set_message(format!("timing {op}"));
                pb.tick();
            });
            pb.finish_and_clear();
            if rows.is_empty() && shape.is_some() {
                return Err(format!(
                    "no kernel row has shape {:?} (see the shape field of `furrow bench kernels`)",
                    shape.as_deref().unwrap_or_default()
                )
                .into());
            }
            for (r, attempts) in rows {
                let extra = [
                    ("attempts", attempts.into()),
                    ("noisy", is_noisy(&r).into()),
                ];
                println!("{}", json(&r, &extra));
            }
        }
        What::Forward {
            sizes,
            batches,
            width,
            min_time,
            one,
        } => {
            if let Some(cfg) = one {
                let v: Vec<usize> = cfg
                    .split('x')
                    .map(|s| s.parse())
                    .collect::<Result<_, _>>()?;
                let [h, w, b] = v[..] else {
                    return Err(format!("--one wants HxWxB, got {cfg}").into());
                };
                let r = forward_bench(h, w, b, *width, *min_time)?;
                println!("{}", json(&r, &[("batch", b.into())]));
                return Ok(());
            }
            let exe = std::env::current_exe()?;
            let (sizes, batches) = (parse_sizes(sizes)?, parse_list(batches)?);
            // Refused here, before any child starts.
            let net = furrow::model::KeypointNet::try_new(*width)?;
            for &(h, w) in &sizes {
                for &b in &batches {
                    let n = net.num_params()? as u128;
                    furrow::limits::check_memory(
                        &format!("the forward of {b}x3x{h}x{w} through a width-{width} net"),
                        (n * 4).saturating_add(net.activation_bytes(b, h, w, 4, false)),
                    )?;
                }
            }
            for &(h, w) in &sizes {
                for &b in &batches {
                    let out = std::process::Command::new(&exe)
                        .args([
                            "bench",
                            "forward",
                            "--width",
                            &width.to_string(),
                            "--min-time",
                            &min_time.to_string(),
                            "--one",
                            &format!("{h}x{w}x{b}"),
                        ])
                        .output()?;
                    if !out.status.success() {
                        return Err(format!(
                            "forward bench {h}x{w} batch {b} failed: {}",
                            String::from_utf8_lossy(&out.stderr)
                        )
                        .into());
                    }
                    print!("{}", String::from_utf8_lossy(&out.stdout));
                }
            }
        }
    }
    Ok(())
}
