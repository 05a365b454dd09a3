//! Memory-bound kernels on real shapes (f32): `cargo run --release -p furrow-kernels --example elem_bench`.

use furrow_kernels::norm::{batch_norm_apply, batch_norm_stats};
use furrow_kernels::pool::{max_pool2d_forward, max_pool2d_gather, max_pool2d_scatter, Pool2dGeom};
use furrow_kernels::resize::{upsample_bilinear2d, upsample_bilinear2d_adjoint};
use std::time::Instant;

fn best<F: FnMut()>(name: &str, elems: usize, mut f: F) {
    f();
    let t = (0..10)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    println!(
        "{name:<44} {:>8.3} ms  {:>6.2} ns/elem",
        t * 1e3,
        t * 1e9 / elems as f64
    );
}

fn main() {
    let (n, c, h, w) = (5, 64, 112, 160);
    let x: Vec<f32> = (0..n * c * h * w)
        .map(|i| ((i * 7919) % 1000) as f32 * 0.001)
        .collect();
    let mut y = vec![0.0f32; x.len()];
    let ones = vec![1.0f32; c];
    let zeros = vec![0.0f32; c];
    best("bn_stats 5x64x112x160", x.len(), || {
        std::hint::black_box(batch_norm_stats(&x, n, c, h * w));
    });
    best("bn_apply_relu 5x64x112x160", x.len(), || {
        batch_norm_apply(&x, n, c, h * w, &zeros, &ones, &ones, &zeros, true, &mut y)
    });
    let g = Pool2dGeom {
        n,
        c,
        h,
        w,
        k: 3,
        stride: 2,
        pad: 1,
    };
    let (mut py, mut pi) = (vec![0.0f32; g.y_len()], vec![0u32; g.y_len()]);
    best("max_pool 3x3s2p1 5x64x112x160 (per out)", g.y_len(), || {
        max_pool2d_forward(&x, &g, &mut py, &mut pi)
    });
    best("max_pool scatter (per out)", g.y_len(), || {
        max_pool2d_scatter(&py, &pi, &g, &mut y)
    });
    best("max_pool gather (per out)", g.y_len(), || {
        max_pool2d_gather(&x, &pi, &g, &mut py)
    });
    let small = &x[..n * c * 56 * 80];
    best("upsample 5x64 56x80->112x160 (per out)", y.len(), || {
        upsample_bilinear2d(small, n * c, 56, 80, 112, 160, false, &mut y)
    });
    let mut gx = vec![0.0f32; small.len()];
    best("upsample adjoint (per out)", y.len(), || {
        upsample_bilinear2d_adjoint(&x, n * c, 56, 80, 112, 160, false, &mut gx)
    });
}
