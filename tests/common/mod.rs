//! Shared helpers for the data tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// A fixture directory under `data-fixtures/data/`.
pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data-fixtures/data")
        .join(name)
}

/// A fresh scratch directory for a test.
pub fn scratch(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-test-{}-{}", std::process::id(), test));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Copies a directory tree.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

/// A copy of a fixture in a scratch directory.
pub fn fixture_copy(name: &str, test: &str) -> PathBuf {
    let d = scratch(test).join(name);
    copy_dir(&fixture(name), &d);
    d
}

/// Replaces text in a file (panics if `from` is absent).
pub fn edit(path: &Path, from: &str, to: &str) {
    let s = std::fs::read_to_string(path).unwrap();
    assert!(s.contains(from), "{} lacks {:?}", path.display(), from);
    std::fs::write(path, s.replacen(from, to, 1)).unwrap();
}

/// The read options of these tests: the defaults, and the v2 fixture's validation file (the
/// authors' format, bottom intercepts only) read from its bottom-intercept columns.
pub fn read_opts() -> furrow::data::ReadOptions {
    furrow::data::ReadOptions {
        bottom_intercepts: true,
        ..furrow::data::ReadOptions::default()
    }
}

/// Runs `furrow inspect --bottom-intercepts DIR` and returns (exit success, stdout + stderr).
pub fn inspect(dir: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_furrow"))
        .arg("inspect")
        .arg("--bottom-intercepts")
        .arg(dir)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

/// Asserts two floats agree to 1e-3.
pub fn close(a: f32, b: f32) {
    assert!((a - b).abs() < 1e-3, "{a} != {b}");
}
