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
    let strict = DatasetIndex::open(dir, &read_opts()).unwrap_err();
    assert_eq!(strict.kind(), kind, "{strict}");
    assert!(strict.path().unwrap().ends_with(path), "{strict}");
    assert_eq!(strict.line(), Some(line), "{strict}");
    let msg = strict.to_string();
    assert!(msg.contains(&format!("{file}:{line}")), "{msg}");

    let opts = ReadOptions {
        skip_bad_rows: true,
        ..read_opts()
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
        ..read_opts()
    };
    let e = DatasetIndex::open(&d, &opts).unwrap_err();
    assert_eq!(e.kind(), "corrupt-image", "{e}");
    assert!(e.to_string().contains(&format!("{TRAIN_CSV}:8")), "{e}");
    // With only existence checks the index opens, and the loader reports the file instead of
    // panicking.
    let opts = ReadOptions {
        check: ImageCheck::Exists,
        ..read_opts()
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
    let e = check(&d, "syntax", TRAIN_CSV, 4, 1);
    assert!(
        e.to_string().contains("5 fields but the header has 12"),
        "{e}"
    );
}

#[test]
fn header_without_required_column_is_fatal() {
    let d = fixture_copy("v2", "missing_header_column");
    edit(&d.join(TRAIN_CSV), "X_VAN_Cords", "X_VAN");
    for skip in [false, true] {
        let opts = ReadOptions {
            skip_bad_rows: skip,
            ..read_opts()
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
    let e = DatasetIndex::open(&d, &read_opts()).unwrap_err();
    assert_eq!(e.kind(), "bad-number");
    assert!(e.to_string().contains(&format!("{f}:3")), "{e}");
    let opts = ReadOptions {
        skip_bad_rows: true,
        ..read_opts()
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
    let e = DatasetIndex::open(&d, &read_opts()).unwrap_err();
    assert_eq!(e.kind(), "unknown-format");
    let (ok, _) = inspect(&d);
    assert!(!ok);
    let b = fixture_copy("bag", "bag_no_manifest");
    std::fs::remove_file(b.join("dataset_info.csv")).unwrap();
    let e = DatasetIndex::open(&b, &read_opts()).unwrap_err();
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
    let e = DatasetIndex::open(&d, &read_opts()).unwrap_err();
    assert_eq!(e.kind(), "bad-value");
    assert!(e.to_string().contains("dataset_info.csv:4"), "{e}");
}

#[test]
fn bag_unquoted_point_gets_a_hint() {
    let d = fixture_copy("bag", "bag_unquoted");
    let f = "dayA/right_cam/labels.csv";
    edit(&d.join(f), "a_r1.jpg,\"(80, 30)\"", "a_r1.jpg,(80, 30)");
    let e = DatasetIndex::open(&d, &read_opts()).unwrap_err();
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

/// The v2 fixture with one image cut to half its length (a JPEG cut short by a full disk or an
/// interrupted copy: its lower half used to decode grey).
fn half_jpeg(test: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let d = fixture_copy("v2", test);
    let p = d.join("train/l1/l1_001.jpg");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    (d, p)
}

#[test]
fn half_jpeg_is_refused_by_the_header_check_the_decode_and_every_loader() {
    let (d, p) = half_jpeg("half_jpeg");
    for check in [ImageCheck::Header, ImageCheck::Decode] {
        let opts = ReadOptions {
            check,
            ..read_opts()
        };
        let e = DatasetIndex::open(&d, &opts).unwrap_err();
        assert_eq!(e.kind(), "corrupt-image", "{check:?}: {e}");
        let msg = e.to_string();
        assert!(
            msg.contains("l1_001.jpg") && msg.contains(&format!("{TRAIN_CSV}:8")),
            "{check:?}: {msg}"
        );
        assert!(msg.contains("FFD9"), "{check:?}: {msg}");
    }
    // The loaders: the image cache of training and evaluation, the decoder, deploy's reader.
    let opts = ReadOptions {
        check: ImageCheck::Exists,
        ..read_opts()
    };
    let idx = DatasetIndex::open(&d, &opts).unwrap();
    let err = furrow::data::ImageCache::build(&idx, &idx.all_refs()).unwrap_err();
    assert!(err.to_string().contains("l1_001.jpg"), "{err}");
    let e = furrow::data::image_io::decode(&p).unwrap_err();
    assert!(e.to_string().contains("truncated JPEG"), "{e}");
    let e = furrow::deploy::read_image(&p).unwrap_err();
    assert!(e.to_string().contains("l1_001.jpg"), "{e}");
}

#[test]
fn jpeg_damaged_in_its_scan_with_its_end_marker_kept_is_refused_by_the_strict_decoder() {
    // The end marker is there; 100 bytes of the scan are gone, or a marker sits inside it:
    // zune-jpeg's strict mode (image's default turns it off) reports a bad Huffman code.
    use furrow::data::image_io::{check_structure, decode_bytes};
    let p = fixture("v2").join("train/l1/l1_001.jpg");
    let bytes = std::fs::read(&p).unwrap();
    let sos = bytes.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    let mid = (sos + bytes.len()) / 2;
    let mut gap = bytes.clone();
    gap.drain(mid..mid + 100);
    let mut marker = bytes.clone();
    marker[mid..mid + 2].copy_from_slice(&[0xFF, 0xC4]);
    for (name, b) in [("gap.jpg", &gap), ("marker.jpg", &marker)] {
        assert!(check_structure(b).is_ok());
        let e = decode_bytes(b, Path::new(name)).unwrap_err();
        assert_eq!(e.kind(), "corrupt-image");
        assert!(
            e.to_string().starts_with(&format!("{name}: cannot decode")),
            "{e}"
        );
    }
    // The whole file still decodes, in strict mode too.
    let img = decode_bytes(&bytes, &p).unwrap();
    assert!(img.width() > 0);
}

/// A PNG encoding of a fixture image.
fn png_bytes() -> Vec<u8> {
    let img = furrow::data::image_io::decode(&fixture("v2").join("train/e1/e1_000.jpg")).unwrap();
    let mut b = std::io::Cursor::new(Vec::new());
    img.write_to(&mut b, image::ImageFormat::Png).unwrap();
    b.into_inner()
}

#[test]
fn truncated_png_and_png_with_a_corrupt_chunk_are_refused() {
    use furrow::data::image_io::decode_bytes;
    let png = png_bytes();
    assert!(decode_bytes(&png, Path::new("ok.png")).is_ok());
    // Cut before its IEND chunk.
    let e = decode_bytes(&png[..png.len() - 12], Path::new("cut.png")).unwrap_err();
    assert!(
        e.to_string().contains("cut.png") && e.to_string().contains("IEND"),
        "{e}"
    );
    // Cut in the middle of the image data, the IEND chunk put back.
    let mut mid = png[..png.len() / 2].to_vec();
    mid.extend_from_slice(&png[png.len() - 12..]);
    let e = decode_bytes(&mid, Path::new("mid.png")).unwrap_err();
    assert!(e.to_string().contains("mid.png"), "{e}");
    // One byte of the header changed: its chunk's CRC no longer matches.
    let mut bad = png.clone();
    bad[16 + 3] ^= 1;
    let e = decode_bytes(&bad, Path::new("crc.png")).unwrap_err();
    assert!(e.to_string().contains("CRC error"), "{e}");
    // One byte of the image data changed: the zlib stream (or the CRC) catches it.
    let idat = png.windows(4).position(|w| w == b"IDAT").unwrap();
    let mut bad = png.clone();
    bad[idat + 20] ^= 0x55;
    let e = decode_bytes(&bad, Path::new("idat.png")).unwrap_err();
    assert!(e.to_string().starts_with("idat.png: cannot decode"), "{e}");
    // On disk, the header check of a dataset sees the cut file too.
    let d = fixture_copy("v2", "truncated_png");
    let p = d.join("train/e1/e1_000.jpg");
    std::fs::write(&p, &png[..png.len() - 12]).unwrap();
    let e = DatasetIndex::open(&d, &read_opts()).unwrap_err();
    assert_eq!(e.kind(), "corrupt-image", "{e}");
    assert!(e.to_string().contains("IEND"), "{e}");
}

#[test]
fn row_missing_a_field_in_the_middle_is_an_error_not_a_shift() {
    // `25,` (Y_VAN_Cords) left out: the values after it used to be read one column early.
    let d = fixture_copy("v2", "short_row");
    edit(
        &d.join(TRAIN_CSV),
        "2,e1_002.jpg,70,25,40,60,110,60,10,89,140,89",
        "2,e1_002.jpg,70,40,60,110,60,10,89,140,89",
    );
    let e = check(&d, "syntax", TRAIN_CSV, 4, 1);
    assert!(
        e.to_string().contains("11 fields but the header has 12"),
        "{e}"
    );
}

#[test]
fn manifest_row_missing_a_field_is_an_error() {
    let d = fixture_copy("v2", "short_manifest_row");
    edit(&d.join("dataset_info.csv"), "e2,early,train", "e2,train");
    let e = DatasetIndex::open(&d, &read_opts()).unwrap_err();
    assert_eq!(e.kind(), "syntax", "{e}");
    assert!(
        e.to_string()
            .contains("dataset_info.csv:3: 2 fields but the header has 3"),
        "{e}"
    );
}

#[test]
fn header_without_x_line_left_is_an_error_unless_bottom_intercepts_is_asked_for() {
    let d = fixture_copy("v2", "no_x_line_left");
    edit(&d.join(TRAIN_CSV), "X_line_Left", "X_line_L");
    let strict = ReadOptions {
        bottom_intercepts: false,
        ..read_opts()
    };
    let e = DatasetIndex::open(&d, &strict).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains(&format!("{TRAIN_CSV}:1: missing column `X_line_Left`"))
            && msg.contains("--bottom-intercepts"),
        "{msg}"
    );
    // skip_bad_rows does not skip a missing column.
    let skip = ReadOptions {
        skip_bad_rows: true,
        ..strict.clone()
    };
    assert!(DatasetIndex::open(&d, &skip).is_err());
    // Asked for, the bottom intercepts give the left point (on the same row line).
    let idx = DatasetIndex::open(&d, &read_opts()).unwrap();
    assert_eq!(idx.num_images(), 13);
    // The untouched fixture's validation file has only bottom intercepts: refused by default.
    let e = DatasetIndex::open(&fixture("v2"), &strict).unwrap_err();
    assert!(
        e.to_string()
            .contains("v2_annotations_val.csv:1: missing column `X_line_Left`"),
        "{e}"
    );
    let (ok, out) = inspect(&d);
    assert!(ok, "{out}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_furrow"))
        .arg("inspect")
        .arg(&d)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("missing column `X_line_Left`"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn cli_inspect_refuses_a_half_jpeg_with_and_without_decode() {
    let (d, _) = half_jpeg("cli_half_jpeg");
    for extra in [&["--decode"][..], &[][..]] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_furrow"))
            .arg("inspect")
            .arg("--bottom-intercepts")
            .args(extra)
            .arg(&d)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(out.status.code(), Some(1), "{extra:?}: {text}");
        assert!(
            text.contains("[corrupt-image]")
                && text.contains("train/l1/l1_001.jpg: cannot decode image: truncated JPEG")
                && text.contains(&format!("{TRAIN_CSV}:8")),
            "{extra:?}: {text}"
        );
        assert!(!text.contains("problems: none"), "{text}");
    }
}

#[test]
fn skip_bad_rows_for_training_reports_what_it_skipped() {
    // The option the error message names exists: `--skip-bad-rows` (TrainConfig::skip_bad_rows).
    let d = fixture_copy("v2", "skip_for_training");
    edit(&d.join(TRAIN_CSV), "5,l1_000.jpg,80,", "5,l1_000.jpg,abc,");
    let mut c = furrow::train::TrainConfig::preset(
        furrow::train::Preset::Smoke,
        furrow::train::Method::Maml,
    );
    c.bottom_intercepts = true;
    let e = furrow::train::data::open_index(&d, &c)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--skip-bad-rows") && e.contains(&format!("{TRAIN_CSV}:7")),
        "{e}"
    );
    c.skip_bad_rows = true;
    let idx = furrow::train::data::open_index(&d, &c).unwrap();
    assert_eq!(idx.problems.len(), 1);
    assert_eq!(idx.problems[0].line(), Some(7));
    assert_eq!(idx.num_images(), 12);
}
