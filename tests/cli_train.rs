//! `furrow train`, `eval` and `experiment` end to end: the smoke experiment's files, resume
//! equivalence after `kill -9`, and a clear error (with nothing overwritten) for each bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_furrow"));
    // The same thread count for every run: resumed runs are compared bit for bit.
    c.env("RAYON_NUM_THREADS", "2")
        .env("FURROW_PLAIN_PROGRESS", "1")
        .env("FURROW_CACHE", tmp("cache"))
        // The built-in convolution plans: runs that tune at the same time could choose
        // different algorithms, which agree only within rounding.
        .env("FURROW_TUNE", "0");
    c
}

fn furrow(args: &[&str]) -> Output {
    bin().args(args).output().expect("run furrow")
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("furrow-cli-train-{}-{name}", std::process::id()))
}

fn fresh(name: &str) -> PathBuf {
    let d = tmp(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn fixture() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data-fixtures/data/synth-tiny")
        .display()
        .to_string()
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    String::from_utf8_lossy(&o.stdout).into_owned() + &err
}

fn fails(o: &Output) -> String {
    assert!(
        !o.status.success(),
        "succeeded: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn train_args<'a>(out: &'a str, data: &'a str, episodes: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--method",
        "maml++",
        "--preset",
        "smoke",
        "--split",
        "early",
        "--data",
        data,
        "--out",
        out,
        "--episodes",
        episodes,
        "--val-every",
        "1",
    ]
}

/// The float tensors of a checkpoint, by name, as raw bytes.
fn tensors(p: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut v: Vec<(String, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.data().to_vec()))
        .collect();
    v.sort();
    v
}

#[test]
fn smoke_experiment_writes_the_table_the_json_and_the_picture() {
    let out = fresh("experiment");
    let o = furrow(&[
        "experiment",
        "--preset",
        "smoke",
        "--split",
        "early",
        "--out",
        out.to_str().unwrap(),
        "--seeds",
        "2",
    ]);
    let text = ok(&o);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    for row in [
        "| Non-MAML w/o finetune |",
        "| Non-MAML @ lr=0.1 |",
        "| Non-MAML @ lr=0.4 |",
        "| MAML++ |",
        "| ANIL++ |",
    ] {
        assert!(md.contains(row), "{row} missing from\n{md}");
    }
    assert!(md.contains("| model | early | late | very late |"), "{md}");
    assert!(text.contains("results.md"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5);
    for r in rows {
        for s in ["early", "late", "very late"] {
            let cell = &r["seasons"][s];
            assert!(cell["mean"].as_f64().unwrap().is_finite(), "{r}");
            assert_eq!(cell["per_seed"].as_array().unwrap().len(), 2);
        }
    }
    let png = image::open(out.join("results.png")).unwrap();
    assert!(png.width() > 100 && png.height() > 100);
    for m in ["non-maml", "maml++", "anil++"] {
        for f in [
            "best.safetensors",
            "last.safetensors",
            "config.txt",
            "metrics.csv",
        ] {
            assert!(out.join(m).join(f).is_file(), "{m}/{f}");
        }
    }
    // A second experiment into the same folder is refused.
    let again = furrow(&[
        "experiment",
        "--preset",
        "smoke",
        "--split",
        "early",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(fails(&again).contains("--force"));
}

#[test]
fn resume_after_kill_9_gives_the_weights_of_an_uninterrupted_run() {
    let data = fixture();
    let whole = fresh("whole");
    ok(&furrow(&train_args(whole.to_str().unwrap(), &data, "12")));
    // The same run, killed once it has checkpointed a few episodes (a different episode each
    // time the test runs, by the clock), then resumed.
    let cut = fresh("cut");
    let stop_after = 2
        + (std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .subsec_nanos() as usize
            % 7);
    let mut child = bin()
        .args(train_args(cut.to_str().unwrap(), &data, "12"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        let rows = std::fs::read_to_string(cut.join("metrics.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0);
        if rows >= stop_after || t0.elapsed() > Duration::from_secs(60) {
            break;
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let o = furrow(&["train", "--resume", cut.to_str().unwrap(), "--data", &data]);
    let text = ok(&o);
    assert!(text.contains("resuming after"), "{text}");
    assert_eq!(
        tensors(&whole.join("last.safetensors")),
        tensors(&cut.join("last.safetensors"))
    );
    let rows = |d: &Path| {
        std::fs::read_to_string(d.join("metrics.csv"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(rows(&whole), rows(&cut), "metrics.csv rows");
    // Resuming a finished run does nothing and changes nothing.
    let before = tensors(&cut.join("last.safetensors"));
    ok(&furrow(&[
        "train",
        "--resume",
        cut.to_str().unwrap(),
        "--data",
        &data,
    ]));
    assert_eq!(before, tensors(&cut.join("last.safetensors")));
}

#[test]
fn bad_inputs_are_clear_errors_and_overwrite_nothing() {
    let data = fixture();
    let out = fresh("bad");
    let o = out.to_str().unwrap();
    // Unknown method, preset, split.
    let mut a = train_args(o, &data, "2");
    a[2] = "reptile";
    assert!(fails(&furrow(&a)).contains("unknown method `reptile`"));
    let mut a = train_args(o, &data, "2");
    a[4] = "huge";
    assert!(fails(&furrow(&a)).contains("unknown preset `huge`"));
    let mut a = train_args(o, &data, "2");
    a[6] = "winter";
    assert!(fails(&furrow(&a)).contains("unknown split `winter`"));
    // k larger than a day's images.
    let mut a = train_args(o, &data, "2");
    a.extend(["--k", "5"]);
    let e = fails(&furrow(&a));
    assert!(e.contains("has 3 images") && e.contains("k = 5"), "{e}");
    // A split without validation days.
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("data-fixtures/data/bag");
    let a = train_args(o, bag.to_str().unwrap(), "2");
    assert!(fails(&furrow(&a)).contains("no validation days"));
    // A data folder with problems: a label file with a malformed row.
    let broken = fresh("broken-data");
    copy_dir(Path::new(&data), &broken);
    let csv = broken.join("train/v2_annotations_train.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[2] = lines[2].replacen(',', ",not-a-number,", 1);
    std::fs::write(&csv, lines.join("\n")).unwrap();
    let e = fails(&furrow(&train_args(o, broken.to_str().unwrap(), "2")));
    assert!(
        e.contains("furrow inspect") && e.contains("v2_annotations_train.csv"),
        "{e}"
    );
    assert!(
        !out.join("last.safetensors").exists(),
        "a failed start wrote a run"
    );
    // A good run, then: an out folder holding it is refused without --resume or --force.
    ok(&furrow(&train_args(o, &data, "2")));
    let before = std::fs::read(out.join("last.safetensors")).unwrap();
    let e = fails(&furrow(&train_args(o, &data, "2")));
    assert!(
        e.contains("holds another run") && e.contains("--resume"),
        "{e}"
    );
    assert_eq!(before, std::fs::read(out.join("last.safetensors")).unwrap());
    // --resume with another recipe (width) is refused, naming the difference.
    let e = fails(&furrow(&[
        "train", "--resume", o, "--data", &data, "--width", "8",
    ]));
    assert!(e.contains("another recipe") && e.contains("width"), "{e}");
    // eval with a k its test days cannot serve.
    let e = fails(&furrow(&["eval", o, "--data", &data, "--k", "3"]));
    assert!(e.contains("k = 3"), "{e}");
    // A corrupt and a truncated checkpoint, for --resume and for eval.
    let bad = fresh("corrupt");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("last.safetensors"), b"not a checkpoint").unwrap();
    let e = fails(&furrow(&[
        "train",
        "--resume",
        bad.to_str().unwrap(),
        "--data",
        &data,
    ]));
    assert!(e.contains("last.safetensors"), "{e}");
    std::fs::write(bad.join("last.safetensors"), &before[..before.len() / 2]).unwrap();
    let e = fails(&furrow(&[
        "eval",
        bad.join("last.safetensors").to_str().unwrap(),
        "--data",
        &data,
    ]));
    assert!(e.contains("last.safetensors"), "{e}");
    // A plain weights file (furrow init) is not a run checkpoint.
    let plain = bad.join("plain.safetensors");
    ok(&furrow(&[
        "init",
        "--out",
        plain.to_str().unwrap(),
        "--width",
        "4",
    ]));
    let e = fails(&furrow(&["eval", plain.to_str().unwrap(), "--data", &data]));
    assert!(e.contains("not a furrow training checkpoint"), "{e}");
    // eval writes eval.json once; a second time needs --force.
    ok(&furrow(&["eval", o, "--data", &data, "--seeds", "1"]));
    assert!(out.join("eval.json").is_file());
    assert!(fails(&furrow(&["eval", o, "--data", &data, "--seeds", "1"])).contains("--force"));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &p);
        } else {
            std::fs::copy(e.path(), p).unwrap();
        }
    }
}

#[test]
fn an_unknown_furrow_isa_is_a_clear_error_at_start() {
    let o = bin()
        .env("FURROW_ISA", "sse9")
        .args([
            "train",
            "--method",
            "maml++",
            "--data",
            &fixture(),
            "--out",
            "/nonexistent",
        ])
        .output()
        .unwrap();
    let e = fails(&o);
    assert!(
        e.contains("FURROW_ISA=sse9") && e.contains("scalar, avx2 or avx512"),
        "{e}"
    );
}
