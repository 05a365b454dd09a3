//! Bad input: each case gets an error naming the file and row through the library (strict),
//! a warning and a skip (skip_bad_rows), and a non-zero `furrow inspect` naming them too.

mod common;
use common::*;
use furrow::data::{DataError, DatasetIndex, ImageCheck, ReadOptions};
use std::path::Path;

const TRUNC: usize = 200;
const TRAIN_CSV: &str = "train/v2_annotations_train.csv";

/// Checks the three views of one bad dataset: strict error, skip warning, inspect failure.
fn check(dir: &Path, kind: &str, file: &str, line: usize, skipped_images: usize) -> DataError {
    check_at(dir, kind, file, file, line, skipped_images)
}

/// As `check`, where the error's file (`path`) differs from the file whose line is named.
fn check_at(
    dir: &Path,
    kind: &str,
    path: &str,
    file: &str,
    line: usize,
    skipped_images: usize,
) -> DataError {
    let strict = DatasetIndex::open(dir, &ReadOptions::default()).unwrap_err();
    assert_eq!(strict.kind(), kind, "{strict}");
    assert!(strict.path().unwrap().ends_with(path), "{strict}");
    assert_eq!(strict.line(), Some(line), "{strict}");
    let msg = strict.to_string();
    assert!(msg.contains(&format!("{file}:{line}")), "{msg}");

    let opts = ReadOptions {
        skip_bad_rows: true,
        ..ReadOptions::default()
    };
    let idx = DatasetIndex::open(dir, &opts).unwrap();
    assert_eq!(idx.problems.len(), 1, "{:?}", idx.problems);
    assert_eq!(idx.problems[0].kind(), kind);
    assert_eq!(idx.num_images(), 13 - skipped_images);

    let (ok, out) = inspect(dir);
    assert!(!ok, "inspect should fail:\n{out}");
    assert!(out.contains(&format!("{file}:{line}")), "{out}");
    assert!(out.contains(&format!("[{kind}]")), "{out}");
    strict
}

#[test]
fn missing_image() {
    let d = fixture_copy("v2", "missing_image");
    std::fs::remove_file(d.join("train/l1/l1_002.jpg")).unwrap();
    let e = check(&d, "missing-image", TRAIN_CSV, 9, 1);
    assert!(e.to_string().contains("l1_002.jpg"), "{e}");
}

#[test]
fn missing_image_named_by_collection() {
    let d = fixture_copy("v2", "missing_image_coll");
    std::fs::remove_file(d.join("val/ev/ev_001.jpg")).unwrap();
    let e = check(&d, "missing-image", "val/v2_annotations_val.csv", 3, 1);
    assert!(e.to_string().contains("val/ev/ev_001.jpg"), "{e}");
}

#[test]
fn corrupt_jpeg() {
    let d = fixture_copy("v2", "corrupt_jpeg");
    std::fs::write(
        d.join("train/e2/e2_001.jpg"),
        b"\xFF\xD8\xFFthis is not a jpeg at all",
    )
    .unwrap();
    let e = check_at(&d, "corrupt-image", "train/e2/e2_001.jpg", TRAIN_CSV, 6, 1);
    assert!(e.to_string().contains("e2_001.jpg: cannot decode"), "{e}");
}

#[test]
fn truncated_jpeg_caught_by_full_decode_and_cache() {
    let d = fixture_copy("v2", "truncated_jpeg");
    let p = d.join("train/l1/l1_001.jpg");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..TRUNC]).unwrap();
    let opts = ReadOptions {
        check: ImageCheck::Decode,
        ..ReadOptions::default()
    };
    let e = DatasetIndex::open(&d, &opts).unwrap_err();
    assert_eq!(e.kind(), "corrupt-image", "{e}");
    assert!(e.to_string().contains(&format!("{TRAIN_CSV}:8")), "{e}");
    // With only existence checks the index opens, and the loader reports the file instead of
    // panicking.
    let opts = ReadOptions {
        check: ImageCheck::Exists,
        ..ReadOptions::default()
    };
    let idx = DatasetIndex::open(&d, &opts).unwrap();
    let err = furrow::data::ImageCache::build(&idx, &idx.all_refs()).unwrap_err();
    assert!(err.to_string().contains("l1_001.jpg"), "{err}");
}

#[test]
fn row_with_missing_column() {
    let d = fixture_copy("v2", "missing_column");
    edit(
        &d.join(TRAIN_CSV),
        "2,e1_002.jpg,70,25,40,60,110,60,10,89,140,89",
        "2,e1_002.jpg,70,25,40",
    );
    let e = check(&d, "missing-column", TRAIN_CSV, 4, 1);
    assert!(e.to_string().contains("Y_line_Left"), "{e}");
}

#[test]
fn header_without_required_column_is_fatal() {
    let d = fixture_copy("v2", "missing_header_column");
    edit(&d.join(TRAIN_CSV), "X_VAN_Cords", "X_VAN");
    for skip in [false, true] {
        let opts = ReadOptions {
            skip_bad_rows: skip,
            ..ReadOptions::default()
        };
        let e = DatasetIndex::open(&d, &opts).unwrap_err();
        assert_eq!(e.kind(), "missing-column");
        assert!(
            e.to_string()
                .contains(&format!("{TRAIN_CSV}:1: missing column `X_VAN_Cords`")),
            "{e}"
        );
    }
    let (ok, out) = inspect(&d);
    assert!(!ok && out.contains("X_VAN_Cords"), "{out}");
}

#[test]
fn non_number() {
    let d = fixture_copy("v2", "non_number");
    edit(&d.join(TRAIN_CSV), "5,l1_000.jpg,80,", "5,l1_000.jpg,abc,");
    let e = check(&d, "bad-number", TRAIN_CSV, 7, 1);
    assert!(
        e.to_string().contains("`abc`") && e.to_string().contains("X_VAN_Cords"),
        "{e}"
    );
}

#[test]
fn bag_point_that_is_not_a_point() {
    let d = fixture_copy("bag", "bag_bad_point");
    let f = "dayB/left_cam/labels.csv";
    edit(
        &d.join(f),
        "b_l1.jpg,\"(80, 20)\"",
        "b_l1.jpg,\"(80, twenty)\"",
    );
    let e = DatasetIndex::open(&d, &ReadOptions::default()).unwrap_err();
    assert_eq!(e.kind(), "bad-number");
    assert!(e.to_string().contains(&format!("{f}:3")), "{e}");
    let opts = ReadOptions {
        skip_bad_rows: true,
        ..ReadOptions::default()
    };
    let idx = DatasetIndex::open(&d, &opts).unwrap();
    assert_eq!(idx.num_images(), 7);
    let (ok, out) = inspect(&d);
    assert!(!ok && out.contains(&format!("{f}:3")), "{out}");
}

#[test]
fn keypoint_far_outside() {
    let d = fixture_copy("v2", "far_keypoint");
    edit(
        &d.join(TRAIN_CSV),
        "1,e1_001.jpg,80,",
        "1,e1_001.jpg,99999,",
    );
    let e = check(&d, "keypoint-out-of-range", TRAIN_CSV, 3, 1);
    assert!(e.to_string().contains("vp"), "{e}");
}

#[test]
fn empty_day() {
    let d = fixture_copy("v2", "empty_day");
    let m = d.join("dataset_info.csv");
    let mut s = std::fs::read_to_string(&m).unwrap();
    s.push_str("e3,early,train\n");
    std::fs::write(&m, s).unwrap();
    let e = check(&d, "empty-day", "dataset_info.csv", 7, 0);
    assert!(e.to_string().contains("`e3`"), "{e}");
}

#[test]
fn duplicate_image_name() {
    let d = fixture_copy("v2", "duplicate");
    let f = d.join(TRAIN_CSV);
    let mut s = std::fs::read_to_string(&f).unwrap();
    s.push_str("11,e1_000.jpg,80,30,40,60,120,60,20,89,140,89\n");
    std::fs::write(&f, s).unwrap();
    let e = check(&d, "duplicate-image", TRAIN_CSV, 13, 0);
    assert!(e.to_string().contains("first at line 2"), "{e}");
}

#[test]
fn unknown_directory_and_missing_manifest() {
    let d = scratch("not_a_dataset");
    let e = DatasetIndex::open(&d, &ReadOptions::default()).unwrap_err();
    assert_eq!(e.kind(), "unknown-format");
    let (ok, _) = inspect(&d);
    assert!(!ok);
    let b = fixture_copy("bag", "bag_no_manifest");
    std::fs::remove_file(b.join("dataset_info.csv")).unwrap();
    let e = DatasetIndex::open(&b, &ReadOptions::default()).unwrap_err();
    assert_eq!(e.kind(), "manifest");
    assert!(e.to_string().contains("dataset_info.csv"), "{e}");
}

#[test]
fn bad_season_in_manifest() {
    let d = fixture_copy("v2", "bad_season");
    edit(
        &d.join("dataset_info.csv"),
        "l1,late,train",
        "l1,autumn,train",
    );
    let e = DatasetIndex::open(&d, &ReadOptions::default()).unwrap_err();
    assert_eq!(e.kind(), "bad-value");
    assert!(e.to_string().contains("dataset_info.csv:4"), "{e}");
}

#[test]
fn bag_unquoted_point_gets_a_hint() {
    let d = fixture_copy("bag", "bag_unquoted");
    let f = "dayA/right_cam/labels.csv";
    edit(&d.join(f), "a_r1.jpg,\"(80, 30)\"", "a_r1.jpg,(80, 30)");
    let e = DatasetIndex::open(&d, &ReadOptions::default()).unwrap_err();
    assert_eq!(e.kind(), "syntax");
    assert!(
        e.to_string().contains(&format!("{f}:3")) && e.to_string().contains("unquoted"),
        "{e}"
    );
    let (ok, out) = inspect(&d);
    assert!(!ok && out.contains(&format!("{f}:3")), "{out}");
}

#[test]
fn inspect_reads_user_splits() {
    let dir = scratch("user_splits");
    let f = dir.join("splits.txt");
    std::fs::write(&f, "[Two-Late]\nlate = largest 2\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_furrow"))
        .args(["inspect", "--splits"])
        .arg(&f)
        .arg(fixture("synth-tiny"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("Two-Late           2 days, 6 images"),
        "{text}"
    );
    assert!(
        text.contains(
            "late-train-01      late       train       3    320x224  All-Season, Late, Two-Late"
        ),
        "{text}"
    );
    std::fs::write(&f, "[Bad]\nlate = many\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_furrow"))
        .args(["inspect", "--splits"])
        .arg(&f)
        .arg(fixture("synth-tiny"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("splits.txt:2"));
}
