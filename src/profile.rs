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

use furrow_kernels::conv::{Conv2dGeom, ConvDirection};

/// 0: not yet read from the environment, 1: off, 2: on.
static STATE: AtomicU8 = AtomicU8::new(0);

/// Laps of one thread: per op, (calls, seconds); the time of the last lap.
struct Laps {
    ops: HashMap<&'static str, (u64, f64)>,
    last: Instant,
}

thread_local! {
    static LAPS: RefCell<Laps> = RefCell::new(Laps { ops: HashMap::new(), last: Instant::now() });
    /// Per convolution geometry and direction: (calls, seconds in the kernel call).
    static CONVS: RefCell<HashMap<(Conv2dGeom, ConvDirection), (u64, f64)>> =
        RefCell::new(HashMap::new());
}

/// Runs the convolution kernel call `f` of `g` in direction `dir`, timing it by geometry when
/// profiling is on (see [`take_convs`]).
#[inline]
pub fn conv<R>(g: &Conv2dGeom, dir: ConvDirection, f: impl FnOnce() -> R) -> R {
    if !enabled() {
        return f();
    }
    let t = Instant::now();
    let r = f();
    let dt = t.elapsed().as_secs_f64();
    CONVS.with(|c| {
        let mut c = c.borrow_mut();
        let e = c.entry((*g, dir)).or_insert((0, 0.0));
        e.0 += 1;
        e.1 += dt;
    });
    r
}

/// One convolution geometry and direction's share of a profile ([`conv`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ConvTime {
    /// The geometry.
    pub geom: Conv2dGeom,
    /// The direction.
    pub dir: ConvDirection,
    /// Kernel calls.
    pub calls: u64,
    /// Wall seconds inside them.
    pub seconds: f64,
}

/// This thread's convolution timings since the last [`reset`], slowest first; cleared.
pub fn take_convs() -> Vec<ConvTime> {
    let mut v: Vec<ConvTime> = CONVS.with(|c| {
        c.borrow_mut()
            .drain()
            .map(|((geom, dir), (calls, seconds))| ConvTime {
                geom,
                dir,
                calls,
                seconds,
            })
            .collect()
    });
    v.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    v
}

/// A plain-text table of `rows`: geometry, direction, the plan it ran by, calls, seconds,
/// milliseconds per call and share of the convolutions' total.
pub fn format_conv_table(rows: &[ConvTime]) -> String {
    let total: f64 = rows.iter().map(|r| r.seconds).sum();
    let mut s = format!(
        "{:<26} {:<10} {:<34} {:>6} {:>8} {:>8} {:>6}\n",
        "geometry", "direction", "plan", "calls", "seconds", "ms/call", "share"
    );
    for r in rows {
        let g = &r.geom;
        let shape = format!(
            "{}x{}x{}x{}->{} {}x{} s{}",
            g.n, g.c_in, g.h, g.w, g.c_out, g.kh, g.kw, g.stride
        );
        let plan = furrow_kernels::plan::plan_of(g, r.dir)
            .map_or("builtin".to_string(), |p| p.algo.name().to_string());
        s += &format!(
            "{:<26} {:<10} {:<34} {:>6} {:>8.4} {:>8.3} {:>5.1}%\n",
            shape,
            furrow_kernels::plan::direction_name(r.dir),
            plan,
            r.calls,
            r.seconds,
            1e3 * r.seconds / r.calls.max(1) as f64,
            100.0 * r.seconds / total.max(f64::MIN_POSITIVE)
        );
    }
    s += &format!("{:<72} {:>6} {:>8.4}\n", "total", "", total);
    s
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

/// Forgets this thread's laps (and convolution timings) and restarts its timer (call at the
/// start of the region to profile).
pub fn reset() {
    LAPS.with(|l| {
        let mut l = l.borrow_mut();
        l.ops.clear();
        l.last = Instant::now();
    });
    CONVS.with(|c| c.borrow_mut().clear());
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

    /// The on/off switch is process-wide: the tests that flip it take turns.
    static SWITCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn laps_charge_the_named_op() {
        let _turn = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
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

    #[test]
    fn convolutions_are_timed_by_geometry_and_direction() {
        let g = Conv2dGeom {
            n: 2,
            c_in: 3,
            h: 8,
            w: 8,
            c_out: 4,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        };
        let _turn = SWITCH.lock().unwrap_or_else(|e| e.into_inner());
        set_enabled(true);
        reset();
        let sleep = || std::thread::sleep(std::time::Duration::from_millis(5));
        conv(&g, ConvDirection::Forward, sleep);
        conv(&g, ConvDirection::Forward, sleep);
        let v = conv(&g, ConvDirection::BackwardWeight, || 7);
        let t = take_convs();
        set_enabled(false);
        assert_eq!(v, 7);
        assert_eq!(t.len(), 2, "{t:?}");
        assert_eq!((t[0].dir, t[0].calls), (ConvDirection::Forward, 2));
        assert!(t[0].seconds >= 0.009, "{t:?}");
        let table = format_conv_table(&t);
        assert!(
            table.contains("2x3x8x8->4 3x3 s1") && table.contains("bwd_weight"),
            "{table}"
        );
        assert!(take_convs().is_empty());
    }
}
