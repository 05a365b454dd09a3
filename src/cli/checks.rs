//! Checked numeric flags (clap value parsers whose error gives the range; clap names the flag)
//! and the output checks every writing command shares.

use furrow::io::output::{self, OutDir};
use std::path::Path;

/// A parser for an integer flag in `lo..=hi`.
pub fn int_in<T>(lo: T, hi: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync
where
    T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy + Send + Sync + 'static,
{
    move |s: &str| {
        let v: T = s
            .trim()
            .parse()
            .map_err(|_| format!("`{s}` is not a whole number (must be {lo} to {hi})"))?;
        if v < lo || v > hi {
            return Err(format!("{v} is out of range: must be {lo} to {hi}"));
        }
        Ok(v)
    }
}

/// A parser for a finite number in `(lo, hi]` (`open_low`) or `[lo, hi]`.
pub fn float_in(
    lo: f64,
    hi: f64,
    open_low: bool,
) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync {
    move |s: &str| {
        let range = if open_low {
            format!("must be > {lo} and at most {hi}")
        } else {
            format!("must be {lo} to {hi}")
        };
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("`{s}` is not a number ({range})"))?;
        let ok = v.is_finite() && (if open_low { v > lo } else { v >= lo }) && v <= hi;
        if !ok {
            return Err(format!("{v} is out of range: {range}"));
        }
        Ok(v)
    }
}

/// [`float_in`] for an `f32` flag.
pub fn f32_in(
    lo: f64,
    hi: f64,
    open_low: bool,
) -> impl Fn(&str) -> Result<f32, String> + Clone + Send + Sync {
    let p = float_in(lo, hi, open_low);
    move |s: &str| p(s).map(|v| v as f32)
}

/// Integers in a comma-separated list, each in `lo..=hi` (`what` names the flag).
pub fn list_in(s: &str, lo: usize, hi: usize, what: &str) -> Result<Vec<usize>, String> {
    let p = int_in(lo, hi);
    s.split(',')
        .map(|v| p(v).map_err(|e| format!("{what}: {e}")))
        .collect()
}

/// An error naming the flag and the path: `--out DIR: <why>`.
pub fn at(flag: &str, path: &Path, e: impl std::fmt::Display) -> String {
    format!("{flag} {}: {e}", path.display())
}

/// Checks a `--preview FILE` before anything is computed: a known extension, and a new file
/// or (with `force`) a PNG furrow wrote.
pub fn check_preview(path: &Path, force: bool) -> Result<(), String> {
    output::check_preview_name(path).map_err(|e| format!("--preview {e}"))?;
    output::check_replace(path, force, output::is_furrow_png).map_err(|e| at("--preview", path, e))
}

/// Writes the preview PNG (with furrow's marker chunk) atomically.
pub fn write_preview(path: &Path, img: &image::RgbImage) -> Result<(), String> {
    let bytes = output::png_bytes(img).map_err(|e| at("--preview", path, e))?;
    output::write_atomic(path, &bytes).map_err(|e| at("--preview", path, e))
}

/// Says which entries a `--force` claim left in place because furrow did not write them.
pub fn report_kept(dir: &OutDir) {
    if !dir.kept().is_empty() {
        eprintln!(
            "note: {} keeps {} entries furrow did not write: {}",
            dir.root().display(),
            dir.kept().len(),
            dir.kept().join(", ")
        );
    }
}
