//! Matrix products on row-major slices, parallel over the rows of the output with rayon.

use crate::Float;
use rayon::prelude::*;

/// Below this many multiply-adds a product runs on one thread: splitting costs more than it saves.
const PARALLEL_MIN_FLOPS: usize = 1 << 18;

/// `c[m,n] = alpha * op(a)[m,k] * op(b)[k,n] + beta * c`, all row-major and contiguous.
///
/// `trans_a` means `a` is stored as `[k, m]`; `trans_b` means `b` is stored as `[n, k]`.
/// Work is split over row or column blocks of `c` on the rayon pool. f32 on CPUs with
/// AVX-512 uses this crate's own micro-kernel; everything else goes to [`gemm_portable`].
#[allow(clippy::too_many_arguments)]
pub fn gemm<T: Float>(
    m: usize,
    k: usize,
    n: usize,
    alpha: T,
    a: &[T],
    trans_a: bool,
    b: &[T],
    trans_b: bool,
    beta: T,
    c: &mut [T],
) {
    use std::any::TypeId;
    if TypeId::of::<T>() == TypeId::of::<f32>()
        && k > 0
        && m > 0
        && n > 0
        && crate::gemm_avx512::available()
    {
        let (rsa, csa, rsb, csb) =
            operand_strides(m, k, n, a.len(), trans_a, b.len(), trans_b, c.len());
        // SAFETY: T is f32 (checked by TypeId), so the casts are identities; sizes were checked;
        // AVX-512 availability was detected at run time.
        unsafe {
            crate::gemm_avx512::product::sgemm(
                m,
                k,
                n,
                alpha.to_f64() as f32,
                a.as_ptr() as *const f32,
                rsa,
                csa,
                b.as_ptr() as *const f32,
                rsb,
                csb,
                beta.to_f64() as f32,
                c.as_mut_ptr() as *mut f32,
            )
        };
        return;
    }
    gemm_portable(m, k, n, alpha, a, trans_a, b, trans_b, beta, c)
}

/// True when an `m x k` by `k x n` product is too small to split between threads
/// ([`PARALLEL_MIN_FLOPS`]).
pub(crate) fn runs_on_one_thread(m: usize, k: usize, n: usize) -> bool {
    m * n * k.max(1) < PARALLEL_MIN_FLOPS
}

/// True when [`gemm`] of `T` runs on [`gemm_portable`] (matrixmultiply), whose calls can
/// take any operand strides, rather than this crate's AVX-512 kernel.
pub(crate) fn is_portable<T: Float>() -> bool {
    std::any::TypeId::of::<T>() != std::any::TypeId::of::<f32>() || !crate::gemm_avx512::available()
}

/// Checks the operand lengths of a row-major `m x k` by `k x n` product and returns the
/// (row, column) strides of `op(a)` and `op(b)`.
#[allow(clippy::too_many_arguments)]
fn operand_strides(
    m: usize,
    k: usize,
    n: usize,
    a_len: usize,
    trans_a: bool,
    b_len: usize,
    trans_b: bool,
    c_len: usize,
) -> (isize, isize, isize, isize) {
    assert_eq!(
        a_len,
        m * k,
        "gemm: a has {a_len} elements, expected {m}x{k}"
    );
    assert_eq!(
        b_len,
        k * n,
        "gemm: b has {b_len} elements, expected {k}x{n}"
    );
    assert_eq!(
        c_len,
        m * n,
        "gemm: c has {c_len} elements, expected {m}x{n}"
    );
    let (rsa, csa) = if trans_a {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (rsb, csb) = if trans_b {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    (rsa, csa, rsb, csb)
}

/// [`gemm`] through `matrixmultiply` only (the portable path, and the reference for the SIMD one).
#[allow(clippy::too_many_arguments)]
pub fn gemm_portable<T: Float>(
    m: usize,
    k: usize,
    n: usize,
    alpha: T,
    a: &[T],
    trans_a: bool,
    b: &[T],
    trans_b: bool,
    beta: T,
    c: &mut [T],
) {
    let (rsa, csa, rsb, csb) =
        operand_strides(m, k, n, a.len(), trans_a, b.len(), trans_b, c.len());
    if m == 0 || n == 0 {
        return;
    }
    let threads = rayon::current_num_threads();
    if threads <= 1 || runs_on_one_thread(m, k, n) || m < 2 {
        // SAFETY: sizes were checked against the slice lengths above.
        unsafe {
            T::gemm_raw(
                m,
                k,
                n,
                alpha,
                a.as_ptr(),
                rsa,
                csa,
                b.as_ptr(),
                rsb,
                csb,
                beta,
                c.as_mut_ptr(),
                n as isize,
                1,
            )
        };
        return;
    }
    if n >= 2 * m {
        // Wide products (convolutions over large feature maps): split the columns, so each
        // thread packs only its own part of `b` and shares the small `a`.
        let cols = n.div_ceil(threads).next_multiple_of(16).min(n);
        let (ap, bp, cp) = (
            a.as_ptr() as usize,
            b.as_ptr() as usize,
            c.as_mut_ptr() as usize,
        );
        (0..n.div_ceil(cols)).into_par_iter().for_each(|bi| {
            let j0 = bi * cols;
            let nc = cols.min(n - j0);
            // SAFETY: columns j0..j0+nc of op(b) and c exist; threads write disjoint columns of c.
            unsafe {
                T::gemm_raw(
                    m,
                    k,
                    nc,
                    alpha,
                    ap as *const T,
                    rsa,
                    csa,
                    (bp as *const T).offset(j0 as isize * csb),
                    rsb,
                    csb,
                    beta,
                    (cp as *mut T).add(j0),
                    n as isize,
                    1,
                )
            };
        });
        return;
    }
    // Row blocks that are multiples of 8 keep the microkernel's tiles whole.
    let rows = m.div_ceil(threads).next_multiple_of(8).min(m);
    c.par_chunks_mut(rows * n).enumerate().for_each(|(bi, cb)| {
        let r0 = bi * rows;
        let mr = cb.len() / n;
        // SAFETY: rows r0..r0+mr of op(a) exist; the pointer offset follows a's row stride.
        unsafe {
            T::gemm_raw(
                mr,
                k,
                n,
                alpha,
                a.as_ptr().offset(r0 as isize * rsa),
                rsa,
                csa,
                b.as_ptr(),
                rsb,
                csb,
                beta,
                cb.as_mut_ptr(),
                n as isize,
                1,
            )
        };
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, k: usize, n: usize, a: &[f64], ta: bool, b: &[f64], tb: bool) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    let av = if ta { a[p * m + i] } else { a[i * k + p] };
                    let bv = if tb { b[j * k + p] } else { b[p * n + j] };
                    c[i * n + j] += av * bv;
                }
            }
        }
        c
    }

    #[test]
    fn f32_simd_path_matches_portable() {
        // Without AVX-512, gemm is gemm_portable: nothing to compare.
        if !crate::simd::testing::runs_at(crate::simd::Level::Avx512) {
            return;
        }
        let shapes = [
            (1, 1, 1),
            (3, 5, 2),
            (8, 48, 48),
            (9, 300, 49),
            (67, 33, 129),
            (200, 64, 300),
            (64, 576, 700),
            (700, 70, 64),
            (13, 257, 1200),
            (130, 513, 17),
            (8, 5000, 40),
            (3, 4480, 64),
            (50, 3001, 70),
        ];
        for &(m, k, n) in &shapes {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7 % 13) as f32) * 0.25 - 1.5)
                .collect();
            let b: Vec<f32> = (0..k * n)
                .map(|i| ((i * 5 % 11) as f32) * 0.125 - 0.5)
                .collect();
            for ta in [false, true] {
                for tb in [false, true] {
                    for (alpha, beta) in [(1.0, 0.0), (0.5, 1.0), (-2.0, 0.25)] {
                        let c0: Vec<f32> = (0..m * n).map(|i| (i % 3) as f32).collect();
                        let (mut c1, mut c2) = (c0.clone(), c0.clone());
                        gemm(m, k, n, alpha, &a, ta, &b, tb, beta, &mut c1);
                        gemm_portable(m, k, n, alpha, &a, ta, &b, tb, beta, &mut c2);
                        for (x, y) in c1.iter().zip(&c2) {
                            assert!(
                                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                                "m{m} k{k} n{n} ta{ta} tb{tb}: {x} vs {y}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// Every work split of the AVX-512 path (single thread, column, row and depth splits, with
    /// and without the shared prepacked `a`, balanced column blocks) on 1, 2 and 3 threads.
    #[test]
    fn f32_simd_thread_splits_match_portable() {
        // Without AVX-512, gemm is gemm_portable: nothing to compare.
        if !crate::simd::testing::runs_at(crate::simd::Level::Avx512) {
            return;
        }
        let shapes = [
            (70, 300, 1250),  // column split, prepacked a on 1 thread / 2 threads
            (200, 130, 1300), // column split, several column blocks per thread
            (600, 70, 590),   // row split, one column block
            (330, 140, 1000), // row split with prepacked a (n > NC), rows not a multiple of 8 per thread
            (24, 3000, 50),   // depth split
            (9, 40, 2000),    // few rows: column split
        ];
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                for &(m, k, n) in &shapes {
                    let a: Vec<f32> = (0..m * k)
                        .map(|i| ((i * 7 % 13) as f32) * 0.25 - 1.5)
                        .collect();
                    let b: Vec<f32> = (0..k * n)
                        .map(|i| ((i * 5 % 11) as f32) * 0.125 - 0.5)
                        .collect();
                    for ta in [false, true] {
                        let c0: Vec<f32> = (0..m * n).map(|i| (i % 3) as f32).collect();
                        let (mut c1, mut c2) = (c0.clone(), c0.clone());
                        gemm(m, k, n, 0.5, &a, ta, &b, false, 1.0, &mut c1);
                        gemm_portable(m, k, n, 0.5, &a, ta, &b, false, 1.0, &mut c2);
                        for (x, y) in c1.iter().zip(&c2) {
                            assert!(
                                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                                "threads{threads} m{m} k{k} n{n} ta{ta}: {x} vs {y}"
                            );
                        }
                    }
                }
            });
        }
    }

    #[test]
    fn f32_beta_zero_ignores_nan_in_c() {
        let (m, k, n) = (20, 30, 50);
        let a = vec![1.0f32; m * k];
        let b = vec![1.0f32; k * n];
        let mut c = vec![f32::NAN; m * n];
        gemm(m, k, n, 1.0, &a, false, &b, false, 0.0, &mut c);
        assert!(c.iter().all(|&v| v == 30.0));
    }

    #[test]
    fn gemm_matches_naive_all_transposes() {
        for &(m, k, n) in &[(1, 1, 1), (3, 5, 2), (67, 33, 129), (200, 64, 300)] {
            let a: Vec<f64> = (0..m * k).map(|i| ((i * 7 % 13) as f64) - 6.0).collect();
            let b: Vec<f64> = (0..k * n)
                .map(|i| ((i * 5 % 11) as f64) * 0.5 - 2.0)
                .collect();
            for ta in [false, true] {
                for tb in [false, true] {
                    let mut c = vec![1.0; m * n];
                    gemm(m, k, n, 1.0, &a, ta, &b, tb, 0.0, &mut c);
                    assert_eq!(
                        c,
                        naive(m, k, n, &a, ta, &b, tb),
                        "m{m} k{k} n{n} ta{ta} tb{tb}"
                    );
                }
            }
        }
    }
}
