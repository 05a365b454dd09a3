//! Criterion benchmarks of furrow-kernels on the network's real shapes (f32, batch 5).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use furrow_kernels::conv::{
    conv2d_backward_input, conv2d_backward_weight, conv2d_forward, Conv2dGeom,
};
use furrow_kernels::norm::{batch_norm_apply, batch_norm_stats};
use furrow_kernels::pool::{max_pool2d_forward, Pool2dGeom};
use furrow_kernels::resize::upsample_bilinear2d;
use std::hint::black_box;

fn conv(c: &mut Criterion) {
    let shapes = [
        (
            "stem7x7s2_3to64_224x320",
            Conv2dGeom {
                n: 5,
                c_in: 3,
                h: 224,
                w: 320,
                c_out: 64,
                kh: 7,
                kw: 7,
                stride: 2,
                pad: 3,
            },
        ),
        (
            "l1_3x3_64_56x80",
            Conv2dGeom {
                n: 5,
                c_in: 64,
                h: 56,
                w: 80,
                c_out: 64,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
            },
        ),
        (
            "l2_3x3_128_28x40",
            Conv2dGeom {
                n: 5,
                c_in: 128,
                h: 28,
                w: 40,
                c_out: 128,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
            },
        ),
        (
            "l3_3x3_256_14x20",
            Conv2dGeom {
                n: 5,
                c_in: 256,
                h: 14,
                w: 20,
                c_out: 256,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
            },
        ),
        (
            "l4_3x3_512_7x10",
            Conv2dGeom {
                n: 5,
                c_in: 512,
                h: 7,
                w: 10,
                c_out: 512,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
            },
        ),
    ];
    let mut grp = c.benchmark_group("conv2d_f32");
    grp.sample_size(10);
    for (name, g) in shapes {
        let x = vec![0.5f32; g.x_len()];
        let w = vec![0.01f32; g.w_len()];
        let gy = vec![0.1f32; g.y_len()];
        let (mut y, mut gx, mut gw) = (
            vec![0.0f32; g.y_len()],
            vec![0.0f32; g.x_len()],
            vec![0.0f32; g.w_len()],
        );
        grp.throughput(Throughput::Elements(g.flops() as u64));
        grp.bench_function(format!("{name}/fwd"), |b| {
            b.iter(|| conv2d_forward(black_box(&x), &w, None, &g, &mut y))
        });
        grp.bench_function(format!("{name}/bwd_input"), |b| {
            b.iter(|| conv2d_backward_input(black_box(&gy), &w, &g, &mut gx))
        });
        grp.bench_function(format!("{name}/bwd_weight"), |b| {
            b.iter(|| conv2d_backward_weight(black_box(&x), &gy, &g, &mut gw))
        });
    }
    grp.finish();
}

fn elementwise(c: &mut Criterion) {
    let (n, ch, h, w) = (5, 64, 112, 160);
    let x: Vec<f32> = (0..n * ch * h * w).map(|i| (i % 17) as f32 * 0.1).collect();
    let mut y = vec![0.0f32; x.len()];
    let ones = vec![1.0f32; ch];
    let zeros = vec![0.0f32; ch];
    c.bench_function("batch_norm_stats_5x64x112x160", |b| {
        b.iter(|| batch_norm_stats(black_box(&x), n, ch, h * w))
    });
    c.bench_function("batch_norm_apply_relu_5x64x112x160", |b| {
        b.iter(|| {
            batch_norm_apply(
                black_box(&x),
                n,
                ch,
                h * w,
                &zeros,
                &ones,
                &ones,
                &zeros,
                true,
                &mut y,
            )
        })
    });
    let g = Pool2dGeom {
        n,
        c: ch,
        h,
        w,
        k: 3,
        stride: 2,
        pad: 1,
    };
    let (mut py, mut pi) = (vec![0.0f32; g.y_len()], vec![0u32; g.y_len()]);
    c.bench_function("max_pool_3x3s2_5x64x112x160", |b| {
        b.iter(|| max_pool2d_forward(black_box(&x), &g, &mut py, &mut pi))
    });
    let small = &x[..n * ch * 56 * 80];
    c.bench_function("upsample_bilinear_5x64_56x80_to_112x160", |b| {
        b.iter(|| upsample_bilinear2d(black_box(small), n * ch, 56, 80, 112, 160, false, &mut y))
    });
}

criterion_group!(benches, conv, elementwise);
criterion_main!(benches);
