//! f32 gemm throughput, own AVX-512 path vs matrixmultiply: `cargo run --release -p furrow-kernels --example gemm_bench`.

use furrow_kernels::gemm::{gemm, gemm_portable};
use std::time::Instant;

fn best<F: FnMut()>(mut f: F, reps: usize) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let shapes = [
        (64, 576, 4480, false, false),
        (128, 1152, 1120, false, false),
        (512, 4608, 350, false, false),
        (576, 64, 4480, true, false),
        (64, 4480, 576, false, true),
        (256, 2304, 1400, false, false),
    ];
    for (m, k, n, ta, tb) in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let fl = 2.0 * (m * n * k) as f64 / 1e9;
        let t1 = best(|| gemm(m, k, n, 1.0, &a, ta, &b, tb, 0.0, &mut c), 20);
        let t2 = best(
            || gemm_portable(m, k, n, 1.0, &a, ta, &b, tb, 0.0, &mut c),
            20,
        );
        println!(
            "m{m} k{k} n{n} ta{ta} tb{tb}: own {:.1}  matrixmultiply {:.1} GFLOP/s",
            fl / t1,
            fl / t2
        );
    }
}
