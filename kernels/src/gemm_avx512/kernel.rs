//! The AVX-512 8x48 gemm micro-kernel.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::*;

/// `c[0..mr, 0..nr] = alpha * a_panel b_panel + beta * c` (`beta == 0`: `c` is not read).
/// With `stream` (only with `beta == 0`) full 64-byte-aligned vectors of `c` are written with
/// non-temporal stores; the caller fences them ([`_mm_sfence`]).
///
/// Narrow tail panels (`nr <= 32`, `nr <= 16`) run a kernel with fewer column vectors, so
/// they do not pay for the full 48-column tile.
///
/// # Safety
/// AVX-512F is available; the panels hold `kc` steps of `MR` and `NR` floats; `c` is valid for
/// `mr x nr` elements at its strides (64-byte aligned rows where `stream`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn kernel(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    mr: usize,
    nr: usize,
    alpha: f32,
    beta: f32,
    stream: bool,
) {
    unsafe {
        if nr > 32 {
            kernel_nv::<3>(kc, a, b, c, rsc, mr, nr, alpha, beta, stream)
        } else if nr > 16 {
            kernel_nv::<2>(kc, a, b, c, rsc, mr, nr, alpha, beta, stream)
        } else {
            kernel_nv::<1>(kc, a, b, c, rsc, mr, nr, alpha, beta, stream)
        }
    }
}

/// [`kernel()`] over the first `NV` 16-column vectors of the panel (`nr <= 16 NV`).
///
/// # Safety
/// As for [`kernel()`], with `nr <= 16 NV`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn kernel_nv<const NV: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    mr: usize,
    nr: usize,
    alpha: f32,
    beta: f32,
    stream: bool,
) {
    unsafe {
        debug_assert!(nr <= 16 * NV && NV <= NR / 16);
        // The c tile is read (beta != 0) and written after the loop: fetch its lines now, so
        // their latency hides behind the products. Streamed tiles are neither read nor cached.
        if !stream {
            for i in 0..mr {
                for v in 0..NV {
                    _mm_prefetch::<_MM_HINT_T0>(c.add(i * rsc + 16 * v) as *const i8);
                }
            }
        }
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        let (mut a, mut b) = (a, b);
        for _ in 0..kc {
            let mut bv = [_mm512_setzero_ps(); NV];
            for (v, x) in bv.iter_mut().enumerate() {
                *x = _mm512_loadu_ps(b.add(16 * v));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a.add(i));
                for v in 0..NV {
                    row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
                }
            }
            a = a.add(MR);
            b = b.add(NR);
        }
        let alphav = _mm512_set1_ps(alpha);
        let betav = _mm512_set1_ps(beta);
        let mut masks = [0 as __mmask16; NV];
        for (v, m) in masks.iter_mut().enumerate() {
            let w = nr.saturating_sub(16 * v).min(16);
            *m = if w == 16 {
                0xffff
            } else {
                ((1u32 << w) - 1) as __mmask16
            };
        }
        for (i, row) in acc.iter().enumerate().take(mr) {
            let cr = c.add(i * rsc);
            for v in 0..NV {
                let m = masks[v];
                if m == 0 {
                    continue;
                }
                let p = cr.add(16 * v);
                if stream && m == 0xffff && (p as usize).is_multiple_of(64) {
                    _mm512_stream_ps(p, _mm512_mul_ps(alphav, row[v]));
                    continue;
                }
                let r = if beta == 0.0 {
                    _mm512_mul_ps(alphav, row[v])
                } else {
                    let old = _mm512_maskz_loadu_ps(m, p);
                    _mm512_fmadd_ps(alphav, row[v], _mm512_mul_ps(betav, old))
                };
                _mm512_mask_storeu_ps(p, m, r);
            }
        }
    }
}
