//! `furrow predict` and `furrow bench predict` end to end on the fixture checkpoint: a JSON line
//! and an overlay per image, the summary's metric over labelled and held-out images, and the
//! bad inputs (no recipe, unreadable image, bad labels) as clear errors.

mod deploy_common;

use deploy_common::*;
use serde_json::Value;
use std::path::Path;
use std::process::{Command, Output};

fn furrow(args: &[&str]) -> Output {
    let o = Command::new(env!("CARGO_BIN_EXE_furrow"))
        .args(args)
        .env("FURROW_PLAIN_PROGRESS", "1")
        .output()
        .unwrap();
    eprintln!(
        "$ furrow {}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn predict_writes_a_line_and_an_overlay_per_image_and_the_metric() {
    let ck = maml_checkpoint();
    let d = scratch("cli-predict");
    let rows = day_rows("verylate-test-00");
    let adapt = labels_dir(&rows[..2], &d.join("adapt"));
    // All three images of the day, labelled, in another folder; one extra unlabelled image.
    let all = labels_dir(&rows, &d.join("day"));
    let extra = d.join("extra.png");
    image::RgbImage::from_pixel(100, 80, image::Rgb([90, 120, 60]))
        .save(&extra)
        .unwrap();
    let out = d.join("out");
    let o = furrow(&[
        "predict",
        "--checkpoint",
        s(&ck),
        "--adapt",
        s(&adapt),
        s(&all),
        s(&extra),
        "--out",
        s(&out),
        "--threads",
        "1",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("adapted on 2 images in 2 steps"), "{err}");
    assert!(err.contains("on the 1 not adapted on"), "{err}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let lines: Vec<Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    let file = std::fs::read_to_string(out.join("predictions.jsonl")).unwrap();
    assert_eq!(file, stdout);
    for l in &lines {
        assert_eq!(l["adapted"], true);
        let (w, h) = (l["width"].as_f64().unwrap(), l["height"].as_f64().unwrap());
        for k in ["vp", "ll", "lr"] {
            let (x, y) = (l[k]["x"].as_f64().unwrap(), l[k]["y"].as_f64().unwrap());
            assert!(x >= 0.0 && x < w && y >= 0.0 && y < h, "{l}");
            assert!((0.0..=1.0).contains(&l[k]["confidence"].as_f64().unwrap()));
        }
        assert!(l["heading_deg"].is_number() && l["resized"] == true);
        let ov = out.join(l["overlay"].as_str().unwrap());
        let img = image::open(&ov).unwrap();
        assert_eq!((img.width() as f64, img.height() as f64), (w, h));
    }
    let labelled: Vec<&Value> = lines.iter().filter(|l| l.get("metric").is_some()).collect();
    assert_eq!(labelled.len(), 3);
    assert_eq!(
        lines
            .iter()
            .filter(|l| l["adaptation_image"] == true)
            .count(),
        2
    );
    assert!(
        lines[3].get("label").is_none()
            && lines[3]["image"].as_str().unwrap().ends_with("extra.png")
    );
    let sum: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(sum["images"], 4);
    assert_eq!(sum["labelled"], 3);
    assert_eq!(sum["held_out_labelled"], 1);
    let mean = labelled
        .iter()
        .map(|l| l["metric"].as_f64().unwrap())
        .sum::<f64>()
        / 3.0;
    assert!((sum["metric_mean"].as_f64().unwrap() - mean).abs() < 1e-9);
    assert!(
        sum["adaptation"]["loss_after"].as_f64().unwrap()
            < sum["adaptation"]["loss_before"].as_f64().unwrap()
    );
}

#[test]
fn predict_bad_inputs_are_clear_errors() {
    let ck = maml_checkpoint();
    let d = scratch("cli-bad");
    let out = d.join("out");
    let img = day_rows("early-test-00").remove(0).image;
    // A checkpoint without the recipe.
    let w = weights_file(&d);
    let o = furrow(&["predict", "--checkpoint", s(&w), s(&img), "--out", s(&out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no deploy recipe"),
        "{err}"
    );
    // An unreadable image among good ones: its line says why, the others are predicted, the
    // exit status says something failed.
    let bad = d.join("broken.jpg");
    std::fs::write(&bad, b"not a jpeg").unwrap();
    let o = furrow(&[
        "predict",
        "--checkpoint",
        s(&ck),
        s(&img),
        s(&bad),
        "--out",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("broken.jpg") && err.contains("1 of 2 images could not be read"),
        "{err}"
    );
    let lines: Vec<Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert!(lines.iter().any(|l| l.get("error").is_some()));
    assert!(lines.iter().any(|l| l.get("vp").is_some()));
    // The folder now holds that output: a second predict into it is refused before any work
    // and changes nothing; --force replaces it.
    let listing = |p: &Path| {
        let mut v: Vec<(String, Vec<u8>)> = walk(p)
            .into_iter()
            .map(|f| {
                (
                    f.display().to_string(),
                    std::fs::read(&f).unwrap_or_default(),
                )
            })
            .collect();
        v.sort();
        v
    };
    let before = listing(&out);
    let again = ["predict", "--checkpoint", s(&ck), s(&img), "--out", s(&out)];
    let o = furrow(&again);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.code() == Some(1)
            && err.contains("holds an earlier predict")
            && err.contains("--force"),
        "{err}"
    );
    assert_eq!(before, listing(&out));
    let o = furrow(&[&again[..], &["--force"]].concat());
    assert!(o.status.success());
    // The earlier run's two lines were replaced by this run's one.
    let text = std::fs::read_to_string(out.join("predictions.jsonl")).unwrap();
    assert_eq!(text.lines().count(), 1, "{text}");
    // A folder furrow did not write is refused, with or without --force.
    let foreign = d.join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("summary.json"), "mine").unwrap();
    for force in [false, true] {
        let mut a = vec![
            "predict",
            "--checkpoint",
            s(&ck),
            s(&img),
            "--out",
            s(&foreign),
        ];
        if force {
            a.push("--force");
        }
        let o = furrow(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("furrow did not write it"),
            "{err}"
        );
    }
    assert_eq!(
        std::fs::read(foreign.join("summary.json")).unwrap(),
        b"mine"
    );
    // Adaptation labels with a missing point.
    let lab = d.join("labels");
    std::fs::create_dir_all(&lab).unwrap();
    std::fs::copy(&img, lab.join("a.jpg")).unwrap();
    std::fs::write(
        lab.join("labels.csv"),
        "image_name,vp,ll,lr\na.jpg,\"(1, 2)\",,\"(3, 4)\"\n",
    )
    .unwrap();
    let o = furrow(&[
        "predict",
        "--checkpoint",
        s(&ck),
        "--adapt",
        s(&lab),
        s(&img),
        "--out",
        s(&d.join("out-adapt")),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("labels.csv:2: column `ll` is missing"),
        "{err}"
    );
}

#[test]
fn bench_predict_prints_predict_and_adapt_rows_per_thread_count() {
    let ck = maml_checkpoint();
    let o = furrow(&[
        "bench",
        "predict",
        "--checkpoint",
        s(&ck),
        "--threads",
        "1,2",
        "--min-time",
        "0.2",
        "--adapt-reps",
        "1",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let rows: Vec<Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 4);
    let ops: Vec<(&str, u64)> = rows
        .iter()
        .map(|r| (r["op"].as_str().unwrap(), r["threads"].as_u64().unwrap()))
        .collect();
    assert_eq!(
        ops,
        [("predict", 1), ("adapt", 1), ("predict", 2), ("adapt", 2)]
    );
    assert_eq!(rows[0]["shape"], "1x3x64x64");
    assert_eq!(rows[1]["shape"], "2x3x64x64");
    for r in &rows {
        assert!(r["median_s"].as_f64().unwrap() > 0.0);
    }
    assert!(err.contains("| adapt (2 steps) |"), "{err}");
}

/// Every file under `dir`.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            v.extend(walk(&p));
        } else {
            v.push(p);
        }
    }
    v
}
