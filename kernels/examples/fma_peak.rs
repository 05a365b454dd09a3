//! The machine's fp32 FMA ceiling: independent FMA chains per thread (24 AVX-512 ones, or 12
//! AVX2 ones where AVX-512 is missing), on every thread at once (`cargo run --release -p
//! furrow-kernels --example fma_peak [threads]`, default 2; the level as the kernels pick
//! it, so `FURROW_ISA=avx2` measures the AVX2 chains). Registers only, no memory traffic: no
//! kernel can beat this number.

use std::time::Instant;

/// FMA steps per chain in one timed call.
const STEPS: usize = 100_000_000;

/// GFLOP/s of one call on this thread (24 chains x 16 lanes x 2 flops per step).
#[cfg(target_arch = "x86_64")]
fn one_thread_avx512() -> f64 {
    #[target_feature(enable = "avx512f")]
    unsafe fn run(n: usize) -> f32 {
        use std::arch::x86_64::*;
        let mut acc = [_mm512_set1_ps(0.0); 24];
        let (a, b) = (_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
        for _ in 0..n {
            for r in acc.iter_mut() {
                *r = _mm512_fmadd_ps(a, *r, b);
            }
        }
        let mut s = _mm512_setzero_ps();
        for r in acc {
            s = _mm512_add_ps(s, r);
        }
        _mm512_reduce_add_ps(s)
    }
    let t = Instant::now();
    // SAFETY: main checked AVX-512F before starting the threads.
    let s = unsafe { run(STEPS) };
    let e = t.elapsed().as_secs_f64();
    std::hint::black_box(s);
    (STEPS * 24 * 32) as f64 / e / 1e9
}

/// GFLOP/s of one call on this thread (12 chains x 8 lanes x 2 flops per step: 12 of the 16
/// registers, enough to cover the FMA latency of two pipes).
#[cfg(target_arch = "x86_64")]
fn one_thread_avx2() -> f64 {
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run(n: usize) -> f32 {
        use std::arch::x86_64::*;
        let mut acc = [_mm256_set1_ps(0.0); 12];
        let (a, b) = (_mm256_set1_ps(1.000_000_1), _mm256_set1_ps(0.999_999_9));
        for _ in 0..n {
            for r in acc.iter_mut() {
                *r = _mm256_fmadd_ps(a, *r, b);
            }
        }
        let mut s = _mm256_setzero_ps();
        for r in acc {
            s = _mm256_add_ps(s, r);
        }
        let mut v = [0.0f32; 8];
        _mm256_storeu_ps(v.as_mut_ptr(), s);
        v.iter().sum()
    }
    let t = Instant::now();
    // SAFETY: main checked AVX2 and FMA before starting the threads.
    let s = unsafe { run(STEPS) };
    let e = t.elapsed().as_secs_f64();
    std::hint::black_box(s);
    (STEPS * 12 * 16) as f64 / e / 1e9
}

#[cfg(target_arch = "x86_64")]
fn main() {
    use furrow_kernels::simd::Level;
    // The kernels' level: the CPU's best, capped by FURROW_ISA.
    let level = furrow_kernels::check_isa_env().unwrap_or_else(|e| {
        eprintln!("fma_peak: {e}");
        std::process::exit(2)
    });
    let (name, one_thread): (&str, fn() -> f64) = match level {
        Level::Avx512 => ("AVX-512", one_thread_avx512),
        Level::Avx2Fma => ("AVX2+FMA", one_thread_avx2),
        Level::Scalar => {
            println!("neither AVX-512F nor AVX2+FMA at this level ({level}): no ceiling measured");
            return;
        }
    };
    let threads: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    for round in 1..=3 {
        let per: Vec<f64> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads).map(|_| s.spawn(one_thread)).collect();
            hs.into_iter().map(|h| h.join().expect("thread")).collect()
        });
        let list: Vec<String> = per.iter().map(|g| format!("{g:.1}")).collect();
        println!(
            "round {round} ({name}): {threads} threads, {:.1} GFLOP/s in all (per thread {})",
            per.iter().sum::<f64>(),
            list.join(", ")
        );
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("fma_peak measures x86-64 FMA throughput; not an x86-64 machine");
}
