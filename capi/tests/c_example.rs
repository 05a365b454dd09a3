//! The C ABI from C: examples/c/embed.c compiled with the system C compiler (`$CC`, default
//! `cc`) against include/furrow.h and libfurrow_capi.a, run on a fixture checkpoint; its
//! output is checked and printed. Then bad input through the same program: a corrupt
//! checkpoint, a weights file without a recipe, a labels file with a bad point, an unknown
//! FURROW_ISA, each a status and a message, never a crash.

#[path = "../../tests/deploy_common/mod.rs"]
mod deploy_common;

use deploy_common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

/// The static library cargo built beside this test (target/<profile>/libfurrow_capi.a).
fn staticlib() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let deps = exe.parent().unwrap();
    let mut found: Vec<PathBuf> = [deps.parent().unwrap(), deps]
        .iter()
        .flat_map(|d| std::fs::read_dir(d).unwrap().flatten().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy().to_string();
            n.starts_with("libfurrow_capi") && n.ends_with(".a")
        })
        .collect();
    found.sort_by_key(|p| std::fs::metadata(p).and_then(|m| m.modified()).ok());
    found.pop().unwrap_or_else(|| {
        panic!(
            "no libfurrow_capi.a beside {}: build it with `cargo build -p furrow-capi` (same profile)",
            deps.display()
        )
    })
}

/// Compiles examples/c/embed.c once per test process.
fn program() -> PathBuf {
    static EXE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    EXE.get_or_init(|| {
        let out = scratch("c").join("embed");
        let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
        let r = Command::new(&cc)
            .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-I"])
            .arg(repo().join("include"))
            .arg(repo().join("examples/c/embed.c"))
            .arg(staticlib())
            .args(["-lpthread", "-ldl", "-lm", "-o"])
            .arg(&out)
            .output()
            .unwrap_or_else(|e| panic!("cannot run the C compiler `{cc}`: {e}"));
        assert!(
            r.status.success(),
            "{cc} failed:\n{}",
            String::from_utf8_lossy(&r.stderr)
        );
        out
    })
    .clone()
}

fn run(args: &[&Path], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(program());
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().unwrap();
    println!(
        "$ embed {}\n{}{}",
        args.iter()
            .map(|a| a.display().to_string())
            .collect::<Vec<_>>()
            .join(" "),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

#[test]
fn the_c_example_loads_adapts_and_predicts() {
    let ck = maml_checkpoint();
    let rows = day_rows("verylate-test-00");
    let labels = labels_dir(&rows[..2], &scratch("c-labels"));
    let o = run(&[&ck, &labels, &rows[2].image], &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "exit {:?}", o.status);
    assert!(out.contains("furrow 0.1.0 (ABI 1)"), "{out}");
    assert!(
        out.contains("load of a missing file: FURROW_E_IO: no-such-checkpoint.safetensors: no such checkpoint file"),
        "{out}"
    );
    assert!(
        out.contains("loaded maml++: input 64x64, width 4, adapts on k = 2 images in 2 steps"),
        "{out}"
    );
    assert!(
        out.contains("predict of a NULL buffer: FURROW_E_IMAGE: image 0: data is NULL"),
        "{out}"
    );
    assert!(out.contains("in-memory frame: 64x64 base"), "{out}");
    assert!(
        out.contains("adapted on 2 images in 2 steps: loss "),
        "{out}"
    );
    assert!(out.contains("2 of 2 adaptation images resized"), "{out}");
    let line = format!("{}: 320x224 (resized) adapted", rows[2].image.display());
    assert!(out.contains(&line), "{out}");
    // Each prediction's steering: an offset in rows and metres where its points define one.
    // Whether the fixture's points do depends on its weights, which float32 rounding changes
    // from one ISA level to another (the offset's arithmetic: tests/deploy.rs).
    let headings = out.matches("  heading ").count();
    let offsets = out.matches("  offset undefined\n").count() + out.matches(" m)\n").count();
    assert!(headings >= 2 && offsets == headings, "{out}");
    assert_eq!(out.matches("  steer ").count(), headings, "{out}");
    assert!(out.contains("after reset: adapted = 0\ndone"), "{out}");
}

#[test]
fn bad_input_through_the_c_abi_is_a_status_and_a_message() {
    let d = scratch("c-bad");
    let rows = day_rows("verylate-test-00");
    let labels = labels_dir(&rows[..2], &d.join("labels"));
    // A corrupt checkpoint.
    std::fs::write(
        d.join("corrupt.safetensors"),
        b"\x10\0\0\0\0\0\0\0{\"a\": garbage}",
    )
    .unwrap();
    let o = run(&[&d.join("corrupt.safetensors"), &labels], &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(1), "{out}");
    assert!(
        out.contains("furrow_load failed: FURROW_E_CHECKPOINT (3): corrupt"),
        "{out}"
    );
    // A weights file without the recipe.
    let w = weights_file(&d);
    let o = run(&[&w, &labels], &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("furrow_load failed: FURROW_E_NO_RECIPE (4): "),
        "{out}"
    );
    assert!(out.contains("no deploy recipe"), "{out}");
    // A labels file with an out-of-range point.
    let bad = d.join("bad-labels");
    labels_dir(&rows[..1], &bad);
    let text = std::fs::read_to_string(bad.join("labels.csv")).unwrap();
    let text = text.replacen("\",320,224", "\",32,22", 1);
    std::fs::write(bad.join("labels.csv"), text).unwrap();
    let ck = maml_checkpoint();
    let o = run(&[&ck, &bad], &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("furrow_adapt_dir failed: FURROW_E_LABELS (6): "),
        "{out}"
    );
    assert!(
        out.contains("labels.csv:2") && out.contains("out of range"),
        "{out}"
    );
    // An unknown FURROW_ISA (which would make the kernels panic at their first call) is
    // refused at load.
    let o = run(&[&ck, &labels], &[("FURROW_ISA", "no-such-level")]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(1), "{out}");
    assert!(
        out.contains("furrow_load failed: FURROW_E_ARGUMENT (1): "),
        "{out}"
    );
    assert!(out.contains("FURROW_ISA"), "{out}");
}
