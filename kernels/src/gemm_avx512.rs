//! An AVX-512 f32 gemm: packed panels and an 8x48 register-blocked micro-kernel.
//!
//! matrixmultiply's AVX-512 sgemm kernel is 16x16 (one vector load and sixteen broadcasts per
//! sixteen FMAs), which is load-bound; 8x48 issues eleven loads per twenty-four FMAs. Only
//! reached behind runtime `avx512f` detection; tested against matrixmultiply.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use rayon::prelude::*;

const MR: usize = 8;
const NR: usize = 48;
const KC: usize = 256;
const MC: usize = 192;
const NC: usize = NR * 12;

/// True when the AVX-512 path can run on this CPU.
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Packs rows `0..mc` and depth `0..kc` of `a` into `MR`-row panels, zero padded.
unsafe fn pack_a(mc: usize, kc: usize, a: *const f32, rsa: isize, csa: isize, out: &mut [f32]) {
    for (pi, panel) in out
        .chunks_exact_mut(kc * MR)
        .take(mc.div_ceil(MR))
        .enumerate()
    {
        let r0 = pi * MR;
        let rows = MR.min(mc - r0);
        if csa == 1 {
            for r in 0..MR {
                if r < rows {
                    let src = a.offset((r0 + r) as isize * rsa);
                    for p in 0..kc {
                        panel[p * MR + r] = *src.add(p);
                    }
                } else {
                    for p in 0..kc {
                        panel[p * MR + r] = 0.0;
                    }
                }
            }
        } else {
            for p in 0..kc {
                let src = a.offset(p as isize * csa + r0 as isize * rsa);
                for r in 0..MR {
                    panel[p * MR + r] = if r < rows {
                        *src.offset(r as isize * rsa)
                    } else {
                        0.0
                    };
                }
            }
        }
    }
}

/// Packs depth `0..kc` and columns `0..nc` of `b` into `NR`-column panels, zero padded.
unsafe fn pack_b(kc: usize, nc: usize, b: *const f32, rsb: isize, csb: isize, out: &mut [f32]) {
    for (pj, panel) in out
        .chunks_exact_mut(kc * NR)
        .take(nc.div_ceil(NR))
        .enumerate()
    {
        let j0 = pj * NR;
        let cols = NR.min(nc - j0);
        if csb == 1 {
            for p in 0..kc {
                let src = b.offset(p as isize * rsb + j0 as isize);
                let dst = &mut panel[p * NR..p * NR + NR];
                dst[..cols].copy_from_slice(std::slice::from_raw_parts(src, cols));
                dst[cols..].fill(0.0);
            }
        } else {
            for j in 0..NR {
                if j < cols {
                    let src = b.offset((j0 + j) as isize * csb);
                    for p in 0..kc {
                        panel[p * NR + j] = *src.offset(p as isize * rsb);
                    }
                } else {
                    for p in 0..kc {
                        panel[p * NR + j] = 0.0;
                    }
                }
            }
        }
    }
}

/// `c[0..mr, 0..nr] = alpha * a_panel b_panel + (if accumulate { c } else { beta * c })`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    mr: usize,
    nr: usize,
    alpha: f32,
    beta: f32,
) {
    let mut acc = [[_mm512_setzero_ps(); 3]; MR];
    let (mut a, mut b) = (a, b);
    for _ in 0..kc {
        let b0 = _mm512_loadu_ps(b);
        let b1 = _mm512_loadu_ps(b.add(16));
        let b2 = _mm512_loadu_ps(b.add(32));
        for (i, row) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_ps(*a.add(i));
            row[0] = _mm512_fmadd_ps(av, b0, row[0]);
            row[1] = _mm512_fmadd_ps(av, b1, row[1]);
            row[2] = _mm512_fmadd_ps(av, b2, row[2]);
        }
        a = a.add(MR);
        b = b.add(NR);
    }
    let alphav = _mm512_set1_ps(alpha);
    let betav = _mm512_set1_ps(beta);
    let mask = |v: usize| -> __mmask16 {
        let w = nr.saturating_sub(16 * v).min(16);
        if w == 16 {
            0xffff
        } else {
            ((1u32 << w) - 1) as __mmask16
        }
    };
    let masks = [mask(0), mask(1), mask(2)];
    for (i, row) in acc.iter().enumerate().take(mr) {
        let cr = c.add(i * rsc);
        for v in 0..3 {
            let m = masks[v];
            if m == 0 {
                continue;
            }
            let p = cr.add(16 * v);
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

/// Single-threaded `c = alpha a b + beta c` with `c` row-major (row stride `rsc`).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn sgemm_st(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: usize,
) {
    let mut pa = vec![0.0f32; MC * KC];
    let mut pb = vec![0.0f32; KC * NC];
    for jc in (0..n).step_by(NC) {
        let nc = NC.min(n - jc);
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            let beta_eff = if pc == 0 { beta } else { 1.0 };
            pack_b(
                kc,
                nc,
                b.offset(pc as isize * rsb + jc as isize * csb),
                rsb,
                csb,
                &mut pb,
            );
            for ic in (0..m).step_by(MC) {
                let mc = MC.min(m - ic);
                pack_a(
                    mc,
                    kc,
                    a.offset(ic as isize * rsa + pc as isize * csa),
                    rsa,
                    csa,
                    &mut pa,
                );
                for ir in (0..mc).step_by(MR) {
                    let ap = pa.as_ptr().add((ir / MR) * kc * MR);
                    for jr in (0..nc).step_by(NR) {
                        let bp = pb.as_ptr().add((jr / NR) * kc * NR);
                        let cp = c.add((ic + ir) * rsc + jc + jr);
                        kernel(
                            kc,
                            ap,
                            bp,
                            cp,
                            rsc,
                            MR.min(mc - ir),
                            NR.min(nc - jr),
                            alpha,
                            beta_eff,
                        );
                    }
                }
            }
        }
    }
}

/// Parallel `c[m,n] = alpha op(a) op(b) + beta c` (strided `a`, `b`; row-major contiguous `c`).
///
/// # Safety
/// Requires `available()`. The pointers and strides must describe valid matrices; `c` must be
/// `m * n` elements not aliasing `a` or `b`. `k` must be positive.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
) {
    #[cfg(target_arch = "x86_64")]
    {
        let threads = rayon::current_num_threads();
        let work = m * n * k;
        let (ap, bp, cp) = (a as usize, b as usize, c as usize);
        if threads <= 1 || work < (1 << 18) {
            sgemm_st(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, n);
        } else if n >= 2 * m || m < 2 * MR {
            let cols = n.div_ceil(threads).next_multiple_of(16).min(n);
            (0..n.div_ceil(cols)).into_par_iter().for_each(|bi| {
                let j0 = bi * cols;
                let nc = cols.min(n - j0);
                // SAFETY: disjoint column ranges of c; b offset by its column stride.
                sgemm_st(
                    m,
                    k,
                    nc,
                    alpha,
                    ap as *const f32,
                    rsa,
                    csa,
                    (bp as *const f32).offset(j0 as isize * csb),
                    rsb,
                    csb,
                    beta,
                    (cp as *mut f32).add(j0),
                    n,
                )
            });
        } else {
            let rows = m.div_ceil(threads).next_multiple_of(MR).min(m);
            (0..m.div_ceil(rows)).into_par_iter().for_each(|bi| {
                let i0 = bi * rows;
                let mr = rows.min(m - i0);
                // SAFETY: disjoint row ranges of c; a offset by its row stride.
                sgemm_st(
                    mr,
                    k,
                    n,
                    alpha,
                    (ap as *const f32).offset(i0 as isize * rsa),
                    rsa,
                    csa,
                    bp as *const f32,
                    rsb,
                    csb,
                    beta,
                    (cp as *mut f32).add(i0 * n),
                    n,
                )
            });
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c);
        unreachable!("sgemm_avx512 called without AVX-512");
    }
}
