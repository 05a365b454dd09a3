//! Matrix products on row-major slices, parallel over the rows of the output with rayon.

use crate::Float;
use rayon::prelude::*;

/// Below this many multiply-adds a product runs on one thread: splitting costs more than it saves.
const PARALLEL_MIN_FLOPS: usize = 1 << 18;

/// `c[m,n] = alpha * op(a)[m,k] * op(b)[k,n] + beta * c`, all row-major and contiguous.
///
/// `trans_a` means `a` is stored as `[k, m]`; `trans_b` means `b` is stored as `[n, k]`.
/// Work is split over row blocks of `c` on the rayon pool.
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
    assert_eq!(
        a.len(),
        m * k,
        "gemm: a has {} elements, expected {m}x{k}",
        a.len()
    );
    assert_eq!(
        b.len(),
        k * n,
        "gemm: b has {} elements, expected {k}x{n}",
        b.len()
    );
    assert_eq!(
        c.len(),
        m * n,
        "gemm: c has {} elements, expected {m}x{n}",
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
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
    let threads = rayon::current_num_threads();
    let flops = m * n * k.max(1);
    if threads <= 1 || flops < PARALLEL_MIN_FLOPS || m < 2 {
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
