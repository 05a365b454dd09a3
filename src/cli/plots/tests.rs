//! Tests of the plots: the pictures are written, and the scales are right.

use super::*;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

/// A fresh directory under the system temp dir.
fn temp_dir(tag: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "furrow-plots-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Asserts `path` is a `w`x`h` PNG with more than one colour in it.
fn check_png(path: &Path, (w, h): (u32, u32)) {
    assert!(path.exists(), "{} missing", path.display());
    let img = image::open(path).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (w, h));
    let first = *img.get_pixel(0, 0);
    assert!(
        img.pixels().any(|p| *p != first),
        "{} is one colour",
        path.display()
    );
}

fn curve(n: usize) -> Vec<CurvePoint> {
    (0..n)
        .map(|i| {
            let e = i as f64 * 10.0;
            let noise = 0.02 * ((i * 7919) % 13) as f64 / 13.0;
            CurvePoint {
                episode: e,
                train_loss: 5.0 * (-e / 300.0).exp() + 0.01 + noise,
                val_metric: (i % 10 == 0).then(|| 20.0 * (-e / 500.0).exp() + 2.0),
            }
        })
        .collect()
}

type Table = (Vec<String>, Vec<String>, Vec<Vec<Option<(f64, f64)>>>);

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn table() -> Table {
    let rows = strings(&[
        "Non-MAML w/o finetune",
        "Non-MAML w/ finetune",
        "MAML",
        "MAML++",
    ]);
    let seasons = strings(&["early", "late", "very late"]);
    let values = vec![
        vec![Some((12.3, 1.5)), Some((18.9, 2.2)), Some((25.1, 3.0))],
        vec![Some((8.1, 1.0)), Some((11.4, 1.9)), None],
        vec![Some((6.2, 0.8)), Some((7.5, 1.1)), Some((9.8, 1.4))],
        vec![Some((5.4, 0.6)), Some((6.3, 0.9)), Some((7.7, 1.2))],
    ];
    (rows, seasons, values)
}

#[test]
fn curves_png_has_the_size_and_is_not_blank() {
    let dir = temp_dir("curves");
    for n in [40, 800] {
        let path = dir.join(format!("curves{n}.png"));
        draw_curves(&path, "MAML++ on early season", "episode", &curve(n)).unwrap();
        check_png(&path, CURVES_SIZE);
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn results_png_has_the_size_and_is_not_blank() {
    let dir = temp_dir("results");
    let path = dir.join("results.png");
    let (rows, seasons, values) = table();
    draw_results(
        &path,
        "Keypoint L1",
        "keypoint L1 (px)",
        &rows,
        &seasons,
        &values,
    )
    .unwrap();
    check_png(&path, RESULTS_SIZE);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn curves_edge_cases_do_not_panic() {
    let dir = temp_dir("curves-edge");
    let p = |episode: f64, train_loss: f64, val_metric: Option<f64>| CurvePoint {
        episode,
        train_loss,
        val_metric,
    };
    let (nan, inf) = (f64::NAN, f64::INFINITY);
    let cases: Vec<Vec<CurvePoint>> = vec![
        vec![],
        vec![p(3.0, 0.5, Some(1.0))],
        vec![p(3.0, 0.5, None)],
        vec![p(nan, inf, Some(nan)), p(1.0, nan, Some(-inf))],
        // Zero and negative losses spanning > 10x: a linear axis.
        vec![
            p(0.0, 100.0, None),
            p(1.0, 0.0, None),
            p(2.0, -3.0, None),
            p(3.0, 0.01, None),
        ],
        vec![p(0.0, 100.0, None), p(1.0, 0.001, None), p(inf, 1.0, None)],
        vec![p(0.0, 1.0, None), p(1.0, 1.0, None)],
        vec![p(0.0, 1e-300, None), p(1.0, 1e300, None)],
        vec![p(0.0, 1e300, Some(-1e300)), p(1e300, -1e300, Some(1e300))],
        vec![
            p(-f64::MAX, f64::MAX, Some(f64::MIN)),
            p(f64::MAX, f64::MIN, Some(f64::MAX)),
        ],
    ];
    for (i, points) in cases.iter().enumerate() {
        let path = dir.join(format!("curves{i}.png"));
        draw_curves(&path, "", "", points).unwrap();
        check_png(&path, CURVES_SIZE);
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn results_edge_cases_do_not_panic() {
    let dir = temp_dir("results-edge");
    let (rows, seasons, values) = table();
    let many_rows: Vec<String> = (0..12).map(|i| format!("variant {i}, long name")).collect();
    let many_values = vec![vec![Some((1000.0, 10.0)); 3]; 12];
    let odd = vec![
        vec![Some((f64::NAN, 1.0))],
        vec![Some((-2.0, f64::INFINITY))],
    ];
    let cases: Vec<Table> = vec![
        (vec![], vec![], vec![]),
        (rows.clone(), seasons.clone(), vec![]),
        (rows.clone(), seasons.clone(), vec![vec![None; 3]; 4]),
        (
            strings(&["a"]),
            strings(&["x"]),
            vec![vec![Some((0.0, 0.0))]],
        ),
        (strings(&["a", "b"]), strings(&["x"]), odd),
        (
            strings(&["a", "b"]),
            strings(&["x", "y"]),
            vec![vec![Some((-2.0, 0.5)), Some((3.0, -1.0))]],
        ),
        (
            strings(&["a"]),
            strings(&["x"]),
            vec![vec![Some((f64::MAX, f64::MAX))]],
        ),
        (vec!["x".repeat(200)], seasons.clone(), values.clone()),
        (many_rows, seasons.clone(), many_values),
        (rows, seasons, values),
    ];
    for (i, (r, s, v)) in cases.iter().enumerate() {
        let path = dir.join(format!("results{i}.png"));
        draw_results(&path, "t", "y", r, s, v).unwrap();
        check_png(&path, RESULTS_SIZE);
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn drawing_twice_is_fine_and_io_errors_name_the_file() {
    let dir = temp_dir("twice");
    for _ in 0..2 {
        draw_curves(&dir.join("c.png"), "t", "x", &curve(5)).unwrap();
    }
    let bad = dir.join("no-such-dir").join("c.png");
    let err = draw_curves(&bad, "t", "x", &curve(5)).unwrap_err();
    assert!(err.contains("no-such-dir"), "{err}");
    let (rows, seasons, values) = table();
    let err = draw_results(&bad, "t", "y", &rows, &seasons, &values).unwrap_err();
    assert!(err.contains("no-such-dir"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn ticks_are_round_numbers() {
    let (_, l) = linear_ticks(&(0.0..1.0), 8);
    assert_eq!(l, strings(&["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]));
    let (_, l) = linear_ticks(&(0.0..1.0), 4);
    assert_eq!(l, strings(&["0.00", "0.25", "0.50", "0.75", "1.00"]));
    let (_, l) = linear_ticks(&(-60.0..3000.0), 7);
    assert_eq!(
        l,
        strings(&["0", "500", "1000", "1500", "2000", "2500", "3000"])
    );
    let (_, l) = linear_ticks(&(0.0..10.0), 4);
    assert_eq!(l, strings(&["0.0", "2.5", "5.0", "7.5", "10.0"]));
    let (major, minor) = log_ticks(0.015, 1.2);
    assert_eq!(minor.len(), 3 + 6 + 3, "{minor:?}");
    let labels: Vec<String> = major.iter().map(|&v| fmt_log_tick(v)).collect();
    assert_eq!(labels, strings(&["0.02", "0.05", "0.1", "0.2", "0.5", "1"]));
}
