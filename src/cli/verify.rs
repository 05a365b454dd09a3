//! `furrow verify REF.safetensors`: furrow against a PyTorch reference written by oracle.py.
//! `furrow verify --sweep DIR`: every reference in DIR, and a table of furrow's and PyTorch's
//! float32 errors per group (with `--oracle`, the sweep's references are written first).

use furrow::verify::{GroupReport, Reference, Status, F32_REL_TOL, F32_TORCH_FACTOR};
use furrow::DType;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Arguments of `furrow verify`.
#[derive(clap::Args, Debug)]
pub struct VerifyArgs {
    /// Reference file written by shared/anchors/pytorch/oracle.py.
    #[arg(required_unless_present = "sweep")]
    pub reference: Option<PathBuf>,
    /// Verify every *.safetensors reference in this folder and print a table of furrow's and
    /// PyTorch's float32 errors per group (markdown).
    #[arg(long, value_name = "DIR", conflicts_with = "reference")]
    pub sweep: Option<PathBuf>,
    /// With --sweep: first write the sweep's references into DIR (those not there yet) by
    /// running this oracle.py (widths 4-16, 1-5 steps, k 1-5, several input sizes and seeds;
    /// about 15 minutes and 300 MB on a 2-core machine). Use a temporary folder.
    #[arg(long, value_name = "ORACLE_PY", requires = "sweep")]
    pub oracle: Option<PathBuf>,
    /// The Python that runs --oracle (one with torch and safetensors).
    #[arg(long, default_value = "python3", requires = "oracle")]
    pub python: PathBuf,
}

/// The sweep's configurations: file name (numbered, so they sort in this order), then
/// oracle.py's arguments. 0 is the committed fixture's; 1-3 and the degenerate 9 are issue 29's.
pub const SWEEP: &[(&str, &str)] = &[
    (
        "0_w4_64x64_k2_s2_seed0",
        "--width 4 --h 64 --w 64 --k 2 --steps 2 --seed 0",
    ),
    (
        "1_w16_64x96_k5_s1_seed3",
        "--width 16 --h 64 --w 96 --k 5 --steps 1 --seed 3",
    ),
    (
        "2_w8_96x128_k3_s3_seed7",
        "--width 8 --h 96 --w 128 --k 3 --steps 3 --seed 7",
    ),
    (
        "3_w4_64x64_k2_s5_seed11",
        "--width 4 --h 64 --w 64 --k 2 --steps 5 --seed 11",
    ),
    (
        "4_w12_64x64_k4_s2_seed21",
        "--width 12 --h 64 --w 64 --k 4 --steps 2 --seed 21",
    ),
    (
        "5_w4_96x96_k5_s4_seed13",
        "--width 4 --h 96 --w 96 --k 5 --steps 4 --seed 13",
    ),
    (
        "6_w16_32x96_k2_s3_seed17",
        "--width 16 --h 32 --w 96 --k 2 --steps 3 --seed 17",
    ),
    (
        "7_w8_64x128_k5_s1_seed23",
        "--width 8 --h 64 --w 128 --k 5 --steps 1 --seed 23",
    ),
    (
        "8_w6_128x64_k3_s2_seed29",
        "--width 6 --h 128 --w 64 --k 3 --steps 2 --seed 29",
    ),
    (
        "9_w8_32x64_k1_s2_seed5",
        "--width 8 --h 32 --w 64 --k 1 --steps 2 --seed 5",
    ),
];

fn line(g: &GroupReport) -> String {
    match &g.status {
        Status::Skipped(why) => format!("{:<16} {}  SKIPPED ({why})", g.group, g.dtype),
        s => {
            let torch = match &g.torch32 {
                Some(t) => format!("  PyTorch f32 rel {:.3e}", t.max_rel),
                None => String::new(),
            };
            let bar = if g.limit > g.tol {
                format!("limit {:.2e} = {F32_TORCH_FACTOR}x PyTorch's", g.limit)
            } else {
                format!("tol {:.0e}", g.tol)
            };
            let verdict = if *s == Status::Pass { "ok" } else { "FAIL" };
            let nonfinite = if g.nonfinite.is_empty() {
                String::new()
            } else {
                format!("  NaN/inf in {}", g.nonfinite.join(", "))
            };
            let branch = match &g.branch {
                Some(b) => {
                    let k = &b.kinks[0];
                    format!(
                        "; against float64 on float32's ReLU branches max rel {:.3e} (worst {}): \
                         {} ReLU unit(s) within float32's error of zero land on the other side, \
                         e.g. `{}` unit {} in the {} (f64 {:.2e}, f32 {:.2e})",
                        b.max_rel,
                        b.worst,
                        b.kinks.len(),
                        k.relu,
                        k.unit,
                        k.pass,
                        k.f64_value,
                        k.f32_value
                    )
                }
                None => String::new(),
            };
            format!(
                "{:<16} {}  {:>3} tensors  max abs {:.3e}  max rel {:.3e}{torch}  ({bar}{})  {verdict} (worst {}){nonfinite}{branch}",
                g.group,
                g.dtype,
                g.tensors,
                g.max_abs,
                g.max_rel,
                if g.zero_refs > 0 {
                    format!(", {} below floor", g.zero_refs)
                } else {
                    String::new()
                },
                g.worst
            )
        }
    }
}

/// What [`verify_one`] found.
struct Verified {
    /// Groups outside their bar.
    failed: usize,
    /// Why the comparison may be meaningless (degenerate batch norm).
    warnings: Vec<String>,
    /// Every group, f64 then f32.
    groups: Vec<GroupReport>,
}

/// One reference: every group's line (unless `quiet`).
fn verify_one(path: &Path, quiet: bool) -> Result<Verified, Box<dyn std::error::Error>> {
    let r = Reference::read(path)?;
    let say = |s: String| {
        if !quiet {
            println!("{s}")
        }
    };
    say(format!(
        "reference {}: width {}, {} inner steps, metadata {:?}",
        path.display(),
        r.net.width,
        r.steps,
        r.file.metadata
    ));
    if r.has_torch32() {
        say(format!(
            "PyTorch's own float32 results (torch32.*) are in the file: each f32 group may be \
             off by max({F32_REL_TOL:.0e}, {F32_TORCH_FACTOR}x PyTorch's float32 error), measured alike"
        ));
    } else {
        say(format!(
            "no torch32.* in this file (an oracle.py older than issue 29): f32 groups are held \
             to the fixed tolerance {F32_REL_TOL:.0e}, which is too strict on ill-conditioned \
             configurations and says nothing of float32's own error; regenerate the file"
        ));
    }
    let warnings = r.warnings()?;
    for w in &warnings {
        say(format!("WARNING: {w}"));
    }
    let mut failed = 0;
    let mut all = Vec::new();
    for groups in [r.check::<f64>()?, r.check::<f32>()?] {
        for g in groups {
            say(line(&g));
            failed += usize::from(g.status == Status::Fail);
            all.push(g);
        }
    }
    Ok(Verified {
        failed,
        warnings,
        groups: all,
    })
}

const DEGENERATE: &str = "the configuration is degenerate (see the warnings): batch norm over \
    near-constant or a handful of values makes the loss a near-discontinuous function of the \
    weights, so even two float64 engines disagree and the comparison is meaningless; use a \
    larger batch or input";

/// Runs every check in f64 and f32; fails unless all computed groups pass.
pub fn run(args: &VerifyArgs) -> Result<(), Box<dyn std::error::Error>> {
    if let Some(dir) = &args.sweep {
        return sweep(args, dir);
    }
    let path = args.reference.as_ref().expect("clap requires a reference");
    let Verified {
        failed, warnings, ..
    } = verify_one(path, false)?;
    if failed > 0 {
        if !warnings.is_empty() {
            return Err(format!("{failed} group(s) outside tolerance; {DEGENERATE}").into());
        }
        return Err(format!("{failed} group(s) outside tolerance").into());
    }
    if !warnings.is_empty() {
        println!("all computed groups within tolerance, but {DEGENERATE}");
    } else {
        println!("all computed groups within tolerance");
    }
    Ok(())
}

fn sweep(args: &VerifyArgs, dir: &Path) -> Result<(), Box<dyn std::error::Error>> {
    if let Some(oracle) = &args.oracle {
        std::fs::create_dir_all(dir)?;
        for (name, cfg) in SWEEP {
            let out = dir.join(format!("{name}.safetensors"));
            if out.exists() {
                continue;
            }
            eprintln!("writing {} ({cfg})", out.display());
            let status = std::process::Command::new(&args.python)
                .arg(oracle)
                .arg(&out)
                .args(cfg.split_whitespace())
                .status()
                .map_err(|e| format!("cannot run {}: {e}", args.python.display()))?;
            if !status.success() {
                return Err(format!(
                    "{} {} failed: {status}",
                    args.python.display(),
                    oracle.display()
                )
                .into());
            }
        }
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(format!("no *.safetensors references in {}", dir.display()).into());
    }
    // group -> config -> (furrow f32 rel, on float32's branches, PyTorch f32 rel, pass)
    type Cell = (f64, Option<f64>, Option<f64>, bool);
    let mut table: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    let mut names = Vec::new();
    let mut bad = Vec::new();
    for f in &files {
        let name = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Verified {
            failed,
            warnings,
            groups,
        } = verify_one(f, true)?;
        let f64_fail = groups
            .iter()
            .filter(|g| g.dtype == DType::F64 && g.status == Status::Fail)
            .count();
        println!(
            "{name}: {} ({failed} group(s) outside the bar, {f64_fail} of them f64){}",
            if failed == 0 { "pass" } else { "FAIL" },
            if warnings.is_empty() {
                String::new()
            } else {
                format!("; degenerate: {}", warnings[0])
            }
        );
        if failed > 0 && warnings.is_empty() {
            bad.push(name.clone());
        }
        for g in groups.iter().filter(|g| g.dtype == DType::F32) {
            if !order.contains(&g.group) {
                order.push(g.group.clone());
            }
            table.entry(g.group.clone()).or_default().insert(
                name.clone(),
                (
                    g.max_rel,
                    g.branch.as_ref().map(|b| b.max_rel),
                    g.torch32.as_ref().map(|t| t.max_rel),
                    g.status == Status::Pass,
                ),
            );
        }
        names.push(name);
    }
    println!();
    println!(
        "float32 max relative error per group, furrow / PyTorch (b: furrow against float64 on \
         float32's ReLU branches; x: outside the bar)"
    );
    println!();
    println!("| group | {} |", names.join(" | "));
    println!("|---|{}", "---|".repeat(names.len()));
    for grp in &order {
        let row: Vec<String> = names
            .iter()
            .map(|n| match table[grp].get(n) {
                Some((f, b, t, ok)) => format!(
                    "{:.1e}{} / {}{}",
                    f,
                    b.map_or(String::new(), |b| format!(" ({b:.1e} b)")),
                    t.map_or("-".into(), |t| format!("{t:.1e}")),
                    if *ok { "" } else { " x" }
                ),
                None => "-".into(),
            })
            .collect();
        println!("| {grp} | {} |", row.join(" | "));
    }
    if !bad.is_empty() {
        return Err(format!(
            "{} reference(s) outside the bar: {}",
            bad.len(),
            bad.join(", ")
        )
        .into());
    }
    Ok(())
}
