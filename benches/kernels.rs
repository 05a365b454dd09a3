//! Criterion benchmarks of every kernel and direction of the keypoint net at its real shapes
//! (f32, batch 5, inputs 128x160 and 224x320): the same cases as `furrow bench kernels`.
//!
//! `cargo bench --bench kernels -- conv3x3` runs a subset by name.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use furrow::bench::kernel_cases;

fn kernels(c: &mut Criterion) {
    let mut g = c.benchmark_group("kernels");
    g.sample_size(10);
    for case in kernel_cases(&[(128, 160), (224, 320)], 5, 64) {
        for mut r in case.build() {
            if let Some(fl) = r.flops {
                g.throughput(Throughput::Elements(fl as u64));
            }
            g.bench_function(format!("{}/{}", r.op, r.shape), |b| b.iter(&mut r.run));
        }
    }
    g.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
