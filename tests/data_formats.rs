//! Reading the reference formats: counts, keypoints after scaling, the edge rule, splits.

mod common;
use common::*;
use furrow::data::splits::{builtin, parse_split_file};
use furrow::data::{DatasetIndex, Format, ReadOptions, Role, Season};
use std::path::Path;

fn open(name: &str) -> DatasetIndex {
    DatasetIndex::open(&fixture(name), &read_opts()).unwrap()
}

#[test]
fn v2_counts_seasons_roles() {
    let idx = open("v2");
    assert_eq!(idx.format, Format::V2);
    let got: Vec<(&str, Season, Role, usize)> = idx
        .days
        .iter()
        .map(|d| (d.name.as_str(), d.season, d.role, d.images.len()))
        .collect();
    assert_eq!(
        got,
        vec![
            ("e1", Season::Early, Role::Train, 3),
            ("e2", Season::Early, Role::Train, 2),
            ("l1", Season::Late, Role::Train, 4),
            ("v1", Season::VeryLate, Role::Train, 2),
            ("ev", Season::Early, Role::Val, 2),
        ]
    );
    assert_eq!(idx.num_images(), 13);
    assert!(idx.problems.is_empty());
    // Sizes come from the image headers.
    assert_eq!(idx.days[0].images[0].source_size, (160, 90));
    assert_eq!(idx.days[3].images[1].source_size, (320, 224));
    assert!(idx.days[3].images[1].path.ends_with("train/v1/v1_001.png"));
}

#[test]
fn v2_keypoints_scaled_and_edge_rule() {
    let idx = open("v2");
    // e1_000: (80,30),(40,60),(120,60) in a 160x90 source -> bottom edge.
    let k = idx.days[0].images[0].keypoints;
    close(k.vp.x, 160.0);
    close(k.vp.y, 74.6667);
    close(k.ll.x, 1.07143);
    close(k.ll.y, 223.0);
    close(k.lr.x, 318.92857);
    close(k.lr.y, 223.0);
    // e1_001: shallow lines leave through the side edges.
    let k = idx.days[0].images[1].keypoints;
    close(k.ll.x, 0.0);
    close(k.ll.y, 107.85185);
    close(k.lr.x, 319.0);
    close(k.lr.y, 107.64444);
    // Very late, 320x224 source: no scaling.
    let k = idx.days[3].images[0].keypoints;
    close(k.vp.x, 160.0);
    close(k.vp.y, 60.0);
    close(k.ll.x, 51.3333);
    close(k.ll.y, 223.0);
    // The val file has only bottom-intercept columns and `collection/file` names.
    let k = idx.days[4].images[0].keypoints;
    close(k.ll.x, 38.7833);
    close(k.ll.y, 223.0);
}

#[test]
fn v2_without_headers_uses_spec_default_sizes() {
    let opts = ReadOptions {
        check: furrow::data::ImageCheck::Exists,
        ..read_opts()
    };
    let idx = DatasetIndex::open(&fixture("v2"), &opts).unwrap();
    assert_eq!(idx.days[0].images[0].source_size, (1280, 720));
    assert_eq!(idx.days[3].images[0].source_size, (320, 224));
    close(idx.days[0].images[0].keypoints.vp.x, 20.0);
}

#[test]
fn bag_counts_and_points() {
    let idx = open("bag");
    assert_eq!(idx.format, Format::Bag);
    let got: Vec<(&str, usize)> = idx
        .days
        .iter()
        .map(|d| (d.name.as_str(), d.images.len()))
        .collect();
    assert_eq!(got, vec![("dayA", 4), ("dayB", 3), ("dayC", 1)]);
    assert_eq!(idx.days[0].images[0].name, "left_cam/a_l0.jpg");
    assert_eq!(idx.days[0].images[2].name, "right_cam/a_r0.jpg");
    assert_eq!(idx.days[2].role, Role::Test);
    assert_eq!(idx.days[2].season, Season::VeryLate);
    let k = idx.days[0].images[0].keypoints;
    close(k.vp.y, 74.6667);
    close(k.ll.x, 1.07143);
    let k = idx.days[0].images[1].keypoints;
    close(k.vp.x, 161.0);
    close(k.vp.y, 75.91111);
    close(k.ll.x, 0.0);
    close(k.ll.y, 107.3719);
}

#[test]
fn synthetic_fixture_reads_and_labels_are_consistent() {
    let idx = open("synth-tiny");
    assert_eq!(idx.days.len(), 11);
    assert_eq!(idx.num_images(), 33);
    for d in &idx.days {
        for r in &d.images {
            let k = r.keypoints;
            // LL/LR lie on the border, left/right of VP.
            for p in [k.ll, k.lr] {
                assert!(p.y == 223.0 || p.x == 0.0 || p.x == 319.0, "{:?}", p);
            }
            assert!(k.ll.x < k.vp.x && k.vp.x < k.lr.x, "{:?}", k);
        }
    }
}

#[test]
fn builtin_splits_membership() {
    let idx = open("synth-tiny");
    let names = |s: &str| -> Vec<String> {
        builtin(s)
            .unwrap()
            .resolve(&idx)
            .unwrap()
            .iter()
            .map(|&d| idx.days[d].name.clone())
            .collect()
    };
    assert_eq!(
        names("All-Season"),
        vec![
            "early-train-00",
            "early-train-01",
            "late-train-00",
            "late-train-01",
            "verylate-train-00"
        ]
    );
    assert_eq!(names("Early"), vec!["early-train-00", "early-train-01"]);
    assert_eq!(names("Late"), vec!["late-train-00", "late-train-01"]);
    // Ties (equal image counts) are broken by name.
    assert_eq!(names("Early-Subset1"), vec!["early-train-00"]);
    assert_eq!(
        names("All-Season-Subset"),
        vec!["early-train-00", "late-train-00", "verylate-train-00"]
    );
    // Smallest-n breaks ties from the other end, so it avoids the Largest-1 day.
    let small = parse_split_file("[S]\nearly = smallest 1\n", Path::new("s.txt")).unwrap();
    assert_eq!(
        small[0].resolve(&idx).unwrap(),
        vec![idx.day_by_name("early-train-01").unwrap()]
    );
    let e = builtin("Early-Subset2").unwrap().resolve(&idx).unwrap_err();
    assert!(e.to_string().contains("needs 6 early"), "{e}");
    // Validation days by season.
    let v: Vec<&str> = builtin("Early")
        .unwrap()
        .val_days(&idx)
        .iter()
        .map(|&d| idx.days[d].name.as_str())
        .collect();
    assert_eq!(v, vec!["early-val-00"]);
}

#[test]
fn largest_and_smallest_follow_image_counts() {
    let idx = open("v2");
    // e1 has 3 images, e2 has 2.
    let s = parse_split_file(
        "[Big]\nearly = largest 1\n[Small]\nearly = smallest 1\nlate = all\n[Named]\ndays = v1, ev\n",
        Path::new("s.txt"),
    )
    .unwrap();
    let r: Vec<Vec<usize>> = s.iter().map(|s| s.resolve(&idx).unwrap()).collect();
    assert_eq!(r[0], vec![0]);
    assert_eq!(r[1], vec![1, 2]);
    assert_eq!(r[2], vec![3, 4]);
    let bad = parse_split_file("[X]\ndays = nope\n", Path::new("s.txt")).unwrap()[0].resolve(&idx);
    assert!(bad.unwrap_err().to_string().contains("`nope`"));
}

#[test]
fn inspect_prints_index_and_succeeds_on_good_data() {
    for name in ["v2", "bag", "synth-tiny"] {
        let (ok, out) = inspect(&fixture(name));
        assert!(ok, "{out}");
        assert!(out.contains("problems: none"), "{out}");
    }
    let (_, out) = inspect(&fixture("v2"));
    assert!(out.contains("e1   early      train       3"), "{out}");
    assert!(out.contains("Early-Subset1"), "{out}");
}
