//! `furrow verify REF.safetensors`: furrow against a PyTorch reference written by oracle.py.

use furrow::verify::{GroupReport, Reference, Status};
use std::path::PathBuf;

/// Arguments of `furrow verify`.
#[derive(clap::Args, Debug)]
pub struct VerifyArgs {
    /// Reference file written by shared/anchors/pytorch/oracle.py.
    pub reference: PathBuf,
}

fn line(g: &GroupReport) -> String {
    match &g.status {
        Status::Skipped(why) => format!("{:<16} {}  SKIPPED ({why})", g.group, g.dtype),
        s => format!(
            "{:<16} {}  {:>3} tensors  max abs {:.3e}  max rel {:.3e}  (tol {:.0e}{})  {} (worst {})",
            g.group,
            g.dtype,
            g.tensors,
            g.max_abs,
            g.max_rel,
            g.tol,
            if g.zero_refs > 0 {
                format!(", {} below floor", g.zero_refs)
            } else {
                String::new()
            },
            if *s == Status::Pass { "ok" } else { "FAIL" },
            g.worst
        ),
    }
}

/// Runs every check in f64 and f32; fails unless all computed groups pass.
pub fn run(args: &VerifyArgs) -> Result<(), Box<dyn std::error::Error>> {
    let r = Reference::read(&args.reference)?;
    println!(
        "reference {}: width {}, {} inner steps, metadata {:?}",
        args.reference.display(),
        r.net.width,
        r.steps,
        r.file.metadata
    );
    let mut failed = 0;
    for groups in [r.check::<f64>()?, r.check::<f32>()?] {
        for g in &groups {
            println!("{}", line(g));
            failed += usize::from(g.status == Status::Fail);
        }
    }
    if failed > 0 {
        return Err(format!("{failed} group(s) outside tolerance").into());
    }
    println!("all computed groups within tolerance");
    Ok(())
}
