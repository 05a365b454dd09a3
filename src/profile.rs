//! Op-level wall-time profile of the calling thread, switched on by `FURROW_PROFILE=1`.
//!
//! A lap timer, not a tracer: each op's constructor ([`lap`], called by every op as it builds
//! its result) charges the time since the previous lap on this thread to that op's name, so
//! an op is charged for its own compute plus any glue just before it. Backward passes show up
//! under the names of the ops their formulas build (a conv's input gradient is `conv2d_input_grad`
//! and so on), which is what decides where second-order MAML spends its time. Off (the
//! default), a lap is one relaxed atomic load.
//!
//! ```
//! furrow::profile::reset();
//! let x = furrow::Tensor::<f32>::ones(&[4]);
//! let _y = x.exp().unwrap();
//! // Nothing is recorded unless FURROW_PROFILE is set in the environment.
//! let _table = furrow::profile::take();
//! ```

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::time::Instant;

/// 0: not yet read from the environment, 1: off, 2: on.
static STATE: AtomicU8 = AtomicU8::new(0);

/// Laps of one thread: per op, (calls, seconds); the time of the last lap.
struct Laps {
    ops: HashMap<&'static str, (u64, f64)>,
    last: Instant,
}

thread_local! {
    static LAPS: RefCell<Laps> = RefCell::new(Laps { ops: HashMap::new(), last: Instant::now() });
}

/// True when `FURROW_PROFILE` is set to anything but `0` or empty (read once) or [`set_enabled`] said so.
pub fn enabled() -> bool {
    match STATE.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let on = std::env::var("FURROW_PROFILE").is_ok_and(|v| !v.is_empty() && v != "0");
            STATE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
            on
        }
    }
}

/// Switches profiling on or off for the whole process, overriding the environment.
pub fn set_enabled(on: bool) {
    STATE.store(if on { 2 } else { 1 }, Ordering::Relaxed);
}

/// Charges the time since this thread's previous lap to `op`.
#[inline]
pub fn lap(op: &'static str) {
    if !enabled() {
        return;
    }
    let now = Instant::now();
    LAPS.with(|l| {
        let mut l = l.borrow_mut();
        let dt = (now - l.last).as_secs_f64();
        l.last = now;
        let e = l.ops.entry(op).or_insert((0, 0.0));
        e.0 += 1;
        e.1 += dt;
    });
}

/// Forgets this thread's laps and restarts its timer (call at the start of the region to profile).
pub fn reset() {
    LAPS.with(|l| {
        let mut l = l.borrow_mut();
        l.ops.clear();
        l.last = Instant::now();
    });
}

/// One op's share of a profile.
#[derive(Clone, Debug, PartialEq)]
pub struct OpTime {
    /// The op's name, as its constructor gives it.
    pub op: &'static str,
    /// How many results it built.
    pub calls: u64,
    /// Wall seconds charged to it.
    pub seconds: f64,
}

/// This thread's laps since the last [`reset`], slowest op first; the laps are cleared.
pub fn take() -> Vec<OpTime> {
    let mut v: Vec<OpTime> = LAPS.with(|l| {
        let mut l = l.borrow_mut();
        l.last = Instant::now();
        l.ops
            .drain()
            .map(|(op, (calls, seconds))| OpTime { op, calls, seconds })
            .collect()
    });
    v.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    v
}

/// A plain-text table of `rows` (op, calls, seconds, share of the total).
pub fn format_table(rows: &[OpTime]) -> String {
    let total: f64 = rows.iter().map(|r| r.seconds).sum();
    let mut s = format!(
        "{:<28} {:>8} {:>10} {:>6}\n",
        "op", "calls", "seconds", "share"
    );
    for r in rows {
        s += &format!(
            "{:<28} {:>8} {:>10.4} {:>5.1}%\n",
            r.op,
            r.calls,
            r.seconds,
            100.0 * r.seconds / total.max(f64::MIN_POSITIVE)
        );
    }
    s += &format!("{:<28} {:>8} {:>10.4}\n", "total", "", total);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laps_charge_the_named_op() {
        set_enabled(true);
        reset();
        std::thread::sleep(std::time::Duration::from_millis(20));
        lap("slow");
        lap("fast");
        lap("fast");
        let t = take();
        set_enabled(false);
        assert_eq!(t[0].op, "slow");
        assert!(t[0].seconds >= 0.015, "{t:?}");
        let fast = t.iter().find(|r| r.op == "fast").unwrap();
        assert_eq!(fast.calls, 2);
        assert!(fast.seconds < t[0].seconds);
        assert!(format_table(&t).contains("slow"));
        assert!(take().is_empty());
    }
}
