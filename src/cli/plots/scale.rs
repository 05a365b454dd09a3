//! Axis scales for the plots: data ranges, moving averages, tick positions and tick labels.

use std::ops::Range;

/// The smallest and largest of `vals`, None if there are none.
pub(super) fn min_max(vals: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    vals.fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })
}

/// The span of `vals` widened by `frac` of it on each side; a unit range when there are none.
pub(super) fn padded_range(vals: impl Iterator<Item = f64>, frac: f64) -> Range<f64> {
    let Some((lo, hi)) = min_max(vals) else {
        return 0.0..1.0;
    };
    // In halves, so that a span near f64::MAX does not overflow.
    let half_span = hi / 2.0 - lo / 2.0;
    let pad = if half_span > 0.0 {
        2.0 * half_span * frac
    } else if lo == 0.0 {
        1.0
    } else {
        lo.abs() * 0.1
    };
    (lo - pad).max(f64::MIN / 4.0)..(hi + pad).min(f64::MAX / 4.0)
}

/// A centred moving average of `points`' y over `window` (odd) points.
pub(super) fn moving_average(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let half = window / 2;
    let mut prefix = Vec::with_capacity(points.len() + 1);
    prefix.push(0.0);
    for p in points {
        prefix.push(prefix.last().copied().unwrap_or(0.0) + p.1);
    }
    (0..points.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(points.len()));
            (points[i].0, (prefix[b] - prefix[a]) / (b - a) as f64)
        })
        .collect()
}

/// At most about `max_n` ticks at round numbers (1, 2, 2.5 or 5 times a power of ten apart)
/// inside `range`, and their labels, all with the same number of decimals.
pub(super) fn linear_ticks(range: &Range<f64>, max_n: usize) -> (Vec<f64>, Vec<String>) {
    let (lo, hi) = (range.start, range.end);
    let span = hi / 2.0 - lo / 2.0;
    if !(span > 0.0 && span.is_finite()) {
        return (vec![lo], vec![fmt_sig(lo)]);
    }
    let raw = 2.0 * span / max_n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let nice = [1.0, 2.0, 2.5, 5.0, 10.0]
        .into_iter()
        .find(|&m| raw <= m * mag * (1.0 + 1e-9))
        .unwrap_or(10.0);
    let step = nice * mag;
    let (first, last) = ((lo / step).ceil(), (hi / step).floor());
    let ticks: Vec<f64> = (0..=((last - first).max(0.0) as usize).min(4 * max_n.max(1)))
        .map(|k| (first + k as f64) * step)
        .collect();
    let biggest = ticks.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    let labels = if biggest >= 1e7 || step < 1e-4 {
        ticks.iter().map(|t| format!("{t:.1e}")).collect()
    } else {
        let extra = if nice == 2.5 { 1.0 } else { 0.0 };
        let decimals = (extra - step.log10().floor()).max(0.0) as usize;
        ticks
            .iter()
            .map(|t| trim_minus_zero(format!("{t:.decimals$}")))
            .collect()
    };
    (ticks, labels)
}

/// Ticks for a log axis over `lo..hi` (both > 0): 1, 2 and 5 times powers of ten over a few
/// decades, powers of ten (every few) over more; grid lines at the other multiples.
pub(super) fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    if !(lo > 0.0 && hi > lo && hi.is_finite()) {
        return (vec![], vec![]);
    }
    let decades = hi.log10() - lo.log10();
    let (e0, e1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    // Label every `every`th power of ten, a round number of them apart.
    let every = [1, 2, 5, 10, 20, 25, 50, 100, 200]
        .into_iter()
        .find(|&n| f64::from(n) >= decades / 7.0)
        .unwrap_or(500);
    let (mut major, mut minor) = (Vec::new(), Vec::new());
    for e in e0..=e1 {
        let p = 10f64.powi(e);
        for m in 1..=9 {
            let v = f64::from(m) * p;
            if !(lo..=hi).contains(&v) {
                continue;
            }
            let is_major = if decades <= 2.5 {
                [1, 2, 5].contains(&m)
            } else {
                m == 1 && e.rem_euclid(every) == 0
            };
            if is_major {
                major.push(v);
            } else if decades <= 7.0 {
                minor.push(v);
            }
        }
    }
    (major, minor)
}

/// A log axis tick label: plain decimals from 1e-4 to 1e5, "2e-5" style outside.
pub(super) fn fmt_log_tick(v: f64) -> String {
    if (1e-4..1e5).contains(&v) {
        let decimals = (-v.log10().floor()).max(0.0) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.0e}")
    }
}

/// "-0", "-0.00" and the like as "0", "0.00".
pub(super) fn trim_minus_zero(s: String) -> String {
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// An episode or epoch count: a whole number as such, anything else as [`fmt_sig`] does.
pub(super) fn fmt_count(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else {
        fmt_sig(v)
    }
}

/// `v` with three significant digits (scientific outside 1e-3..1e6).
pub(super) fn fmt_sig(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 || !a.is_finite() {
        return format!("{v}");
    }
    if !(1e-3..1e6).contains(&a) {
        return format!("{v:.2e}");
    }
    let decimals = (2.0 - a.log10().floor()).max(0.0) as usize;
    format!("{v:.decimals$}")
}
