//! The command-line tool's contracts: `furrow bench` JSON lines with the fields the issues name,
//! `furrow verify` exit codes, `furrow init` checkpoints.

use std::process::Command;

fn furrow(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_furrow"))
        .args(args)
        .output()
        .expect("run furrow")
}

fn json_lines(out: &std::process::Output) -> Vec<serde_json::Value> {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON object per line"))
        .collect()
}

#[test]
fn bench_kernels_prints_one_json_object_per_op() {
    let out = furrow(&[
        "bench",
        "kernels",
        "--sizes",
        "64x64",
        "--batch",
        "1",
        "--width",
        "4",
        "--min-time",
        "0",
        "--filter",
        "conv3x3_s1",
    ]);
    let rows = json_lines(&out);
    assert!(!rows.is_empty());
    for r in &rows {
        let op = r["op"].as_str().unwrap();
        assert!(op.starts_with("conv3x3_s1_"), "{op}");
        assert!(r["shape"].as_str().unwrap().contains("->"), "{r}");
        assert!(r["median_s"].as_f64().unwrap() > 0.0);
        assert!(r["gflops"].as_f64().unwrap() > 0.0);
        // Which algorithm ran (Winograd's GFLOP/s are effective rates), and the plan.
        let algo = r["algo"].as_str().unwrap();
        assert!(["direct", "winograd_f2x2_3x3"].contains(&algo), "{r}");
        let plan = r["plan"].as_str().unwrap();
        let plan = furrow_kernels::plan::Algo::from_name(plan).expect("a known plan");
        assert_eq!(algo == "winograd_f2x2_3x3", plan.is_winograd(), "{r}");
    }
    let dirs: Vec<&str> = rows.iter().map(|r| r["op"].as_str().unwrap()).collect();
    for d in [
        "conv3x3_s1_fwd",
        "conv3x3_s1_bwd_input",
        "conv3x3_s1_bwd_weight",
    ] {
        assert!(dirs.contains(&d), "{d} missing from {dirs:?}");
    }
}

#[test]
fn bench_forward_reports_time_and_peak_memory() {
    let out = furrow(&[
        "bench",
        "forward",
        "--sizes",
        "64x64",
        "--batches",
        "1,2",
        "--width",
        "4",
        "--min-time",
        "0",
    ]);
    let rows = json_lines(&out);
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[1]["shape"], "2x3x64x64");
    assert_eq!(rows[1]["batch"], 2);
    assert!(rows[0]["peak_rss_mib"].as_f64().unwrap() > 0.0);
    assert_eq!(rows[0]["op"], "forward_eval");
    // Bad sizes are refused with a clear message, not a panic.
    let bad = furrow(&["bench", "forward", "--sizes", "60x64"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("multiples of 32"));
}

#[test]
fn verify_exits_zero_on_the_fixture_and_non_zero_on_a_bad_file() {
    let ok = furrow(&[
        "verify",
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/data-fixtures/oracle_w4_64x64_k2_s2.safetensors"
        ),
    ]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let text = String::from_utf8_lossy(&ok.stdout);
    assert_eq!(
        text.lines().filter(|l| l.contains(" ok (worst")).count(),
        26,
        "{text}"
    );
    let bad = furrow(&[
        "verify",
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/data-fixtures/data/v2/dataset_info.csv"
        ),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("dataset_info.csv"));
}

#[test]
fn init_writes_a_loadable_checkpoint() {
    let path = std::env::temp_dir().join(format!(
        "furrow-cli-init-{}.safetensors",
        std::process::id()
    ));
    // A file of an earlier run whose process had this id (init refuses to overwrite).
    let _ = std::fs::remove_file(&path);
    let out = furrow(&[
        "init",
        "--width",
        "4",
        "--seed",
        "3",
        "--out",
        path.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let c = furrow::io::load_checkpoint::<f32>(&path, &furrow::model::KeypointNet::new(4), false)
        .unwrap();
    assert_eq!(c.metadata["seed"], "3");
    assert_eq!(
        c.params.tensors.len(),
        furrow::model::KeypointNet::new(4).param_specs().len()
    );
    let _ = std::fs::remove_file(&path);
}
