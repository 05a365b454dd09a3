//! Single-call sgemm throughput at a few sizes: `RAYON_NUM_THREADS=1 cargo run --release -p furrow-kernels --example sgemm_peak [m k n]`.

use furrow_kernels::gemm::gemm;
use std::time::Instant;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|s| s.parse().ok())
        .collect();
    let shapes: Vec<(usize, usize, usize)> = if args.len() == 3 {
        vec![(args[0], args[1], args[2])]
    } else {
        vec![
            (2048, 2048, 2048),
            (64, 576, 4480),
            (512, 4608, 350),
            (256, 2304, 1400),
            (64, 1728, 4480),
        ]
    };
    println!("threads {}", rayon::current_num_threads());
    for (m, k, n) in shapes {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        let fl = 2.0 * (m * n * k) as f64 / 1e9;
        gemm(m, k, n, 1.0, &a, false, &b, false, 0.0, &mut c);
        let mut best = f64::INFINITY;
        let (mut total, mut reps) = (0.0, 0);
        while total < 1.0 || reps < 5 {
            let t = Instant::now();
            gemm(m, k, n, 1.0, &a, false, &b, false, 0.0, &mut c);
            let e = t.elapsed().as_secs_f64();
            best = best.min(e);
            total += e;
            reps += 1;
        }
        println!(
            "m{m} k{k} n{n}: {:.1} GFLOP/s ({:.3} ms)",
            fl / best,
            best * 1e3
        );
    }
}
