//! `furrow tune`: measures the convolution planner's candidates on the net's shapes ahead of
//! time and fills the plan file (docs/kernels.md, "The planner").

use furrow_kernels::conv::ConvDirection;
use furrow_kernels::plan::{self, direction_name, Mode, Source};
use std::time::Instant;

/// Arguments of `furrow tune`.
#[derive(clap::Args, Debug)]
pub struct TuneArgs {
    /// Input sizes HxW, comma separated (sides positive multiples of 32, at most 4096).
    #[arg(long, default_value = "224x320,128x160")]
    sizes: String,
    /// Images per call (the support set's k), 1 to 1000.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u16).range(1..=1000))]
    batch: u16,
    /// Encoder base width, 1 to 512.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u16).range(1..=512))]
    width: u16,
    /// The plan file to fill (default: `FURROW_PLAN`, else the per-CPU file in the cache
    /// folder).
    #[arg(long)]
    plan: Option<std::path::PathBuf>,
}

/// `HxW[,HxW...]`, each side a positive multiple of 32 up to 4096.
fn sizes(s: &str) -> Result<Vec<(usize, usize)>, String> {
    s.split(',')
        .map(|hw| {
            let (h, w) = hw
                .trim()
                .split_once('x')
                .ok_or_else(|| format!("size `{hw}` is not HxW"))?;
            let side = |v: &str| -> Result<usize, String> {
                let n: usize = v
                    .trim()
                    .parse()
                    .map_err(|_| format!("`{v}` in `{hw}` is not a whole number"))?;
                if n == 0 || !n.is_multiple_of(32) || n > 4096 {
                    return Err(format!(
                        "{n} in `{hw}`: the net needs sides that are positive multiples of 32, \
                         up to 4096"
                    ));
                }
                Ok(n)
            };
            Ok((side(h)?, side(w)?))
        })
        .collect()
}

/// Runs `furrow tune`: one line per geometry and direction with each candidate's fastest call
/// and the choice, then where the plans went.
pub fn run(a: &TuneArgs) -> Result<(), Box<dyn std::error::Error>> {
    if let Some(p) = &a.plan {
        // Read by the planner at its first use, which is below.
        std::env::set_var("FURROW_PLAN", p);
    }
    if plan::mode() == Mode::Builtin {
        return Err("FURROW_TUNE=0 turns the planner's measurements off: \
                    unset it (or set FURROW_TUNE=1) to tune"
            .into());
    }
    let sizes = sizes(&a.sizes).map_err(|e| format!("--sizes: {e}"))?;
    let mut work = Vec::new();
    for case in furrow::bench::kernel_cases(&sizes, a.batch as usize, a.width as usize) {
        if let Some(g) = case.conv_geom() {
            for dir in [
                ConvDirection::Forward,
                ConvDirection::BackwardInput,
                ConvDirection::BackwardWeight,
            ] {
                work.push((g, dir));
            }
        }
    }
    let start = Instant::now();
    let mut timed = 0.0;
    for &(g, dir) in &work {
        let t0 = Instant::now();
        let t = plan::tune(&[(g, dir)]).remove(0);
        timed += t0.elapsed().as_secs_f64();
        let list: Vec<String> = t
            .timings
            .iter()
            .map(|c| format!("{} {:.3} ms", c.algo, c.best_s * 1e3))
            .collect();
        let how = match t.source {
            Source::Measured => "fastest",
            _ => "only candidate",
        };
        println!(
            "{} {}x{}x{}x{}->{} {}x{} s{} p{}: {} -> {} ({how})",
            direction_name(dir),
            g.n,
            g.c_in,
            g.h,
            g.w,
            g.c_out,
            g.kh,
            g.kw,
            g.stride,
            g.pad,
            if list.is_empty() {
                "-".to_owned()
            } else {
                list.join(", ")
            },
            t.choice
        );
    }
    let path = plan::plan_path();
    println!(
        "tuned {} geometry-directions in {:.1} s ({:.1} s measuring); plan file: {}",
        work.len(),
        start.elapsed().as_secs_f64(),
        timed,
        path.as_ref().map_or_else(
            || "(none: no HOME or XDG_CACHE_HOME)".to_owned(),
            |p| p.display().to_string()
        )
    );
    Ok(())
}
