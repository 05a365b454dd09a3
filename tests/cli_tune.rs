//! `furrow tune` fills the plan file, and `furrow bench kernels` names the plan each row ran
//! (read from that file); `FURROW_TUNE=0` refuses to tune.

use std::process::{Command, Output};

fn tmp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("furrow-cli-tune-{}-{name}", std::process::id()))
}

fn furrow(args: &[&str], tune: &str, plan: &std::path::Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_furrow"))
        .args(args)
        .env("FURROW_TUNE", tune)
        .env("FURROW_PLAN", plan)
        .output()
        .expect("run furrow")
}

fn ok(o: &Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn tune_fills_the_plan_file_and_bench_names_its_plans() {
    let plan = tmp("plan.txt");
    let _ = std::fs::remove_file(&plan);
    let small = ["--sizes", "64x64", "--batch", "1", "--width", "4"];
    let out = ok(&furrow(&[&["tune"][..], &small].concat(), "1", &plan));
    // The net's distinct convolutions at that size, three directions each.
    let convs = furrow::bench::kernel_cases(&[(64, 64)], 1, 4)
        .iter()
        .filter(|c| c.conv_geom().is_some())
        .count();
    let rows: Vec<&str> = out.lines().filter(|l| l.contains(" -> ")).collect();
    assert!(
        convs >= 8 && rows.len() == 3 * convs,
        "{convs} convs: {out}"
    );
    assert!(
        out.contains(&format!("plan file: {}", plan.display())),
        "{out}"
    );
    for r in &rows {
        let dir = r.split(' ').next().unwrap();
        assert!(["fwd", "bwd_input", "bwd_weight"].contains(&dir), "{r}");
        let choice = r.rsplit(" -> ").next().unwrap().split(' ').next().unwrap();
        assert!(
            furrow_kernels::plan::Algo::from_name(choice).is_some(),
            "{r}"
        );
    }
    let text = std::fs::read_to_string(&plan).unwrap();
    let file = furrow_kernels::plan::PlanFile::parse(&text, &plan).unwrap();
    assert!(
        !file.entries.is_empty() && file.entries.len() <= 3 * convs,
        "{text}"
    );

    // The bench reads the plans: each conv row's plan is the file's (where it has one).
    let out = ok(&furrow(
        &[
            &["bench", "kernels"][..],
            &small,
            &["--min-time", "0.01", "--filter", "conv"],
        ]
        .concat(),
        "1",
        &plan,
    ));
    let mut named = 0;
    for line in out.lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        let p = r["plan"].as_str().expect("a conv row names its plan");
        let algo = furrow_kernels::plan::Algo::from_name(p).expect("a known plan");
        assert_eq!(r["algo"] == "winograd_f2x2_3x3", algo.is_winograd(), "{r}");
        let in_file = file.entries.iter().any(|(_, a)| *a == algo);
        named += in_file as usize;
    }
    assert!(named > 0, "{out}");
    // Tuning again re-measures and rewrites the file (still parseable).
    ok(&furrow(&[&["tune"][..], &small].concat(), "1", &plan));
    let text = std::fs::read_to_string(&plan).unwrap();
    furrow_kernels::plan::PlanFile::parse(&text, &plan).unwrap();
    let _ = std::fs::remove_file(&plan);
}

#[test]
fn tune_refuses_under_furrow_tune_0_and_a_corrupt_plan_file_is_a_warning() {
    let plan = tmp("refuse.txt");
    let o = furrow(&["tune", "--sizes", "64x64"], "0", &plan);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("FURROW_TUNE=0"));
    let o = furrow(&["tune", "--sizes", "65x64"], "1", &plan);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--sizes"));
    // A corrupt file: one warning naming it, then measured and rewritten.
    std::fs::write(&plan, "not a plan\n").unwrap();
    let o = furrow(
        &["tune", "--sizes", "64x64", "--batch", "1", "--width", "4"],
        "1",
        &plan,
    );
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    let warn = format!("warning: ignoring the plan file {}", plan.display());
    assert_eq!(err.matches(&warn).count(), 1, "{err}");
    let text = std::fs::read_to_string(&plan).unwrap();
    furrow_kernels::plan::PlanFile::parse(&text, &plan).unwrap();
    let _ = std::fs::remove_file(&plan);
}
