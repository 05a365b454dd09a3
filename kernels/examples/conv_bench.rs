//! Conv2d throughput on the network's real shapes (f32): `cargo run --release -p furrow-kernels --example conv_bench [filter [fwd|bwd_in|bwd_w]]` (batch 5, or BATCH=n).

use furrow_kernels::conv::{
    conv2d_backward_input, conv2d_backward_weight, conv2d_forward, Conv2dGeom,
};
use std::time::Instant;

#[repr(C)]
struct Timespec {
    sec: i64,
    nsec: i64,
}

extern "C" {
    fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
}

/// CPU seconds used by the whole process (all threads).
fn cpu_time() -> f64 {
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: CLOCK_PROCESS_CPUTIME_ID = 2 on Linux; ts is a valid out-pointer.
    unsafe { clock_gettime(2, &mut ts) };
    ts.sec as f64 + ts.nsec as f64 * 1e-9
}

/// (wall GFLOP/s, CPU-time GFLOP/s scaled to the thread count): best of the repetitions.
fn time<F: FnMut()>(mut f: F, flops: f64) -> (f64, f64) {
    f();
    let (mut best, mut best_cpu, mut total, mut reps) = (f64::INFINITY, f64::INFINITY, 0.0, 0);
    let threads = rayon::current_num_threads() as f64;
    while total < 1.0 || reps < 5 {
        let (t, c) = (Instant::now(), cpu_time());
        f();
        let e = t.elapsed().as_secs_f64();
        best_cpu = best_cpu.min((cpu_time() - c) / threads);
        best = best.min(e);
        total += e;
        reps += 1;
    }
    (flops / best / 1e9, flops / best_cpu / 1e9)
}

fn main() {
    let filter = std::env::args().nth(1).unwrap_or_default();
    // Optional second argument: only this direction (fwd, bwd_in, bwd_w); the others print 0.
    let only = std::env::args().nth(2).unwrap_or_default();
    let on = |d: &str| only.is_empty() || only == d;
    let g = |name: &'static str, c_in, h, w, c_out, k, stride, pad| {
        (
            name,
            Conv2dGeom {
                n: std::env::var("BATCH")
                    .ok()
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(5),
                c_in,
                h,
                w,
                c_out,
                kh: k,
                kw: k,
                stride,
                pad,
            },
        )
    };
    let shapes = [
        g("stem7x7s2 3->64 224x320", 3, 224, 320, 64, 7, 2, 3),
        g("l1 3x3 64->64 56x80", 64, 56, 80, 64, 3, 1, 1),
        g("l2 3x3s2 64->128 56x80", 64, 56, 80, 128, 3, 2, 1),
        g("l2 3x3s2 64->128 32x40", 64, 32, 40, 128, 3, 2, 1),
        g("l3 3x3s2 128->256 28x40", 128, 28, 40, 256, 3, 2, 1),
        g("l3 3x3s2 128->256 16x20", 128, 16, 20, 256, 3, 2, 1),
        g("l4 3x3s2 256->512 14x20", 256, 14, 20, 512, 3, 2, 1),
        g("l4 3x3s2 256->512 8x10", 256, 8, 10, 512, 3, 2, 1),
        g("l2 3x3 128->128 28x40", 128, 28, 40, 128, 3, 1, 1),
        g("l2 3x3 128->128 16x20", 128, 16, 20, 128, 3, 1, 1),
        g("l3 3x3 256->256 14x20", 256, 14, 20, 256, 3, 1, 1),
        g("l4 3x3 512->512 7x10", 512, 7, 10, 512, 3, 1, 1),
        g("l4 3x3 512->512 4x5", 512, 4, 5, 512, 3, 1, 1),
        g("ds 1x1s2 256->512 14x20", 256, 14, 20, 512, 1, 2, 0),
        g("ds 1x1s2 64->128 56x80", 64, 56, 80, 128, 1, 2, 0),
        g("dec 3x3 768->256 14x20", 768, 14, 20, 256, 3, 1, 1),
        g("dec 3x3 384->128 28x40", 384, 28, 40, 128, 3, 1, 1),
        g("dec 3x3 192->64 56x80", 192, 56, 80, 64, 3, 1, 1),
        g("head 1x1 64->3 56x80", 64, 56, 80, 3, 1, 1, 0),
        g("l1 3x3 64->64 32x40", 64, 32, 40, 64, 3, 1, 1),
        g("l3 3x3 256->256 8x10", 256, 8, 10, 256, 3, 1, 1),
        g("dec 3x3 768->256 8x10", 768, 8, 10, 256, 3, 1, 1),
        g("dec 3x3 384->128 16x20", 384, 16, 20, 128, 3, 1, 1),
        g("dec 3x3 192->64 32x40", 192, 32, 40, 64, 3, 1, 1),
    ];
    println!("threads {}", rayon::current_num_threads());
    println!(
        "{:<28} {:>13} {:>13} {:>13}  (GFLOP/s f32, wall / per-thread CPU time, best of reps)",
        "shape", "fwd", "bwd_in", "bwd_w"
    );
    for (name, g) in shapes {
        if !name.contains(&filter) {
            continue;
        }
        let x: Vec<f32> = (0..g.x_len())
            .map(|i| ((i % 17) as f32) * 0.1 - 0.8)
            .collect();
        let w: Vec<f32> = (0..g.w_len())
            .map(|i| ((i % 13) as f32) * 0.01 - 0.06)
            .collect();
        let gy: Vec<f32> = (0..g.y_len())
            .map(|i| ((i % 11) as f32) * 0.1 - 0.5)
            .collect();
        let mut y = vec![0.0f32; g.y_len()];
        let mut gx = vec![0.0f32; g.x_len()];
        let mut gw = vec![0.0f32; g.w_len()];
        let f = g.flops();
        let skip = (0.0, 0.0);
        let a = if on("fwd") {
            time(|| conv2d_forward(&x, &w, None, &g, &mut y), f)
        } else {
            skip
        };
        let b = if on("bwd_in") {
            time(|| conv2d_backward_input(&gy, &w, &g, &mut gx), f)
        } else {
            skip
        };
        let c = if on("bwd_w") {
            time(|| conv2d_backward_weight(&x, &gy, &g, &mut gw), f)
        } else {
            skip
        };
        println!(
            "{name:<28} {:>6.1}/{:<6.1} {:>6.1}/{:<6.1} {:>6.1}/{:<6.1}",
            a.0, a.1, b.0, b.1, c.0, c.1
        );
    }
}
