//! Packing of the AVX-512 gemm's operands: `a` into 8-row panels (also prepacked once for
//! many products), `b` into 48-column panels from any [`BSrc`] view.

#[cfg(target_arch = "x86_64")]
use crate::rows::transpose16;
use crate::scratch;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::*;

/// Packs rows `0..mc` and depth `0..kc` of `a` into `MR`-row panels, zero padded.
///
/// Row-major `a` (`csa == 1`) goes through 8x16 register transposes; column-major `a`
/// (`rsa == 1`) copies eight contiguous rows per depth step.
///
/// # Safety
/// AVX-512F is available; `a` at strides `rsa`, `csa` holds `mc x kc` floats; `out` holds the
/// panels (`mc` rounded up to `MR`, times `kc`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pack_a(
    mc: usize,
    kc: usize,
    a: *const f32,
    rsa: isize,
    csa: isize,
    out: &mut [f32],
) {
    unsafe {
        const { assert!(MR == 8) };
        for (pi, panel) in out
            .chunks_exact_mut(kc * MR)
            .take(mc.div_ceil(MR))
            .enumerate()
        {
            let r0 = pi * MR;
            let rows = MR.min(mc - r0);
            let dst = panel.as_mut_ptr();
            if csa == 1 {
                let src = |r: usize| a.offset((r0 + r) as isize * rsa);
                let full = kc / 16 * 16;
                for pb in (0..full).step_by(16) {
                    let mut rv = [_mm512_setzero_ps(); MR];
                    for (r, v) in rv.iter_mut().enumerate().take(rows) {
                        *v = _mm512_loadu_ps(src(r).add(pb));
                    }
                    let w = transpose8x16(rv);
                    for (i, v) in w.iter().enumerate() {
                        _mm512_storeu_ps(dst.add(pb * MR + 16 * i), *v);
                    }
                }
                for r in 0..MR {
                    for p in full..kc {
                        *dst.add(p * MR + r) = if r < rows { *src(r).add(p) } else { 0.0 };
                    }
                }
            } else if rsa == 1 {
                let m: __mmask16 = ((1u32 << rows) - 1) as __mmask16;
                for p in 0..kc {
                    let v = _mm512_maskz_loadu_ps(m, a.offset(p as isize * csa + r0 as isize));
                    _mm512_mask_storeu_ps(dst.add(p * MR), 0xff, v);
                }
            } else {
                for p in 0..kc {
                    let s = a.offset(p as isize * csa + r0 as isize * rsa);
                    for r in 0..MR {
                        *dst.add(p * MR + r) = if r < rows {
                            *s.offset(r as isize * rsa)
                        } else {
                            0.0
                        };
                    }
                }
            }
        }
    }
}

/// Transposes eight rows of sixteen: output vector `i` holds column `2i` of the eight rows,
/// then column `2i + 1`, i.e. the 128 outputs are `out[q * 8 + r] = rows[r][q]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) fn transpose8x16(r: [__m512; 8]) -> [__m512; 8] {
    let a = |i: usize, hi: bool| {
        if hi {
            _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1])
        } else {
            _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1])
        }
    };
    let (a0, a1, a2, a3) = (a(0, false), a(0, true), a(1, false), a(1, true));
    let (a4, a5, a6, a7) = (a(2, false), a(2, true), a(3, false), a(3, true));
    let pd = |x: __m512, y: __m512, hi: bool| {
        let (x, y) = (_mm512_castps_pd(x), _mm512_castps_pd(y));
        _mm512_castpd_ps(if hi {
            _mm512_unpackhi_pd(x, y)
        } else {
            _mm512_unpacklo_pd(x, y)
        })
    };
    // b_c: column 4L + c of rows 0..4 in 128-bit lane L; e_c: the same for rows 4..8.
    let (b0, b1, b2, b3) = (
        pd(a0, a2, false),
        pd(a0, a2, true),
        pd(a1, a3, false),
        pd(a1, a3, true),
    );
    let (e0, e1, e2, e3) = (
        pd(a4, a6, false),
        pd(a4, a6, true),
        pd(a5, a7, false),
        pd(a5, a7, true),
    );
    // W_L = [x0.L, x1.L, x2.L, x3.L] for L in 0..4 (a 4x4 transpose of 128-bit lanes).
    let lanes = |x0: __m512, x1: __m512, x2: __m512, x3: __m512| {
        let s0 = _mm512_shuffle_f32x4::<0x44>(x0, x1);
        let s1 = _mm512_shuffle_f32x4::<0xee>(x0, x1);
        let s2 = _mm512_shuffle_f32x4::<0x44>(x2, x3);
        let s3 = _mm512_shuffle_f32x4::<0xee>(x2, x3);
        [
            _mm512_shuffle_f32x4::<0x88>(s0, s2),
            _mm512_shuffle_f32x4::<0xdd>(s0, s2),
            _mm512_shuffle_f32x4::<0x88>(s1, s3),
            _mm512_shuffle_f32x4::<0xdd>(s1, s3),
        ]
    };
    let w01 = lanes(b0, e0, b1, e1);
    let w23 = lanes(b2, e2, b3, e3);
    // Columns 4L, 4L+1 come from w01[L]; 4L+2, 4L+3 from w23[L].
    [
        w01[0], w23[0], w01[1], w23[1], w01[2], w23[2], w01[3], w23[3],
    ]
}

/// Scalar [`pack_a`], the reference its vector paths are tested against.
///
/// # Safety
/// As for [`pack_a`], without the AVX-512 requirement.
#[cfg(test)]
pub(crate) unsafe fn pack_a_scalar(
    mc: usize,
    kc: usize,
    a: *const f32,
    rsa: isize,
    csa: isize,
    out: &mut [f32],
) {
    unsafe {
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
}

/// Packs depth `pc..pc+kc` and columns `jc..jc+nc` of `b` into `NR`-column panels, zero padded.
///
/// `scratch` (at least `NR * kc`) stages the rows of a transposed implicit im2col view before the
/// register transpose.
///
/// # Safety
/// AVX-512F is available; the view covers depth `pc..pc + kc` and columns `jc..jc + nc`; `out`
/// and `scratch` hold the panels and the staged rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn pack_b(
    src: &BSrc,
    pc: usize,
    kc: usize,
    jc: usize,
    nc: usize,
    out: &mut [f32],
    scratch: &mut [f32],
) {
    unsafe {
        for (pj, panel) in out
            .chunks_exact_mut(kc * NR)
            .take(nc.div_ceil(NR))
            .enumerate()
        {
            let j0 = jc + pj * NR;
            let cols = NR.min(jc + nc - j0);
            match *src {
                BSrc::Mat { ptr, rs, cs } => {
                    let b = ptr.offset(pc as isize * rs + j0 as isize * cs);
                    if cs == 1 {
                        for p in 0..kc {
                            let s = b.offset(p as isize * rs);
                            let dst = &mut panel[p * NR..p * NR + NR];
                            dst[..cols].copy_from_slice(std::slice::from_raw_parts(s, cols));
                            dst[cols..].fill(0.0);
                        }
                    } else {
                        for j in 0..NR {
                            if j < cols {
                                let s = b.offset(j as isize * cs);
                                for p in 0..kc {
                                    panel[p * NR + j] = *s.offset(p as isize * rs);
                                }
                            } else {
                                for p in 0..kc {
                                    panel[p * NR + j] = 0.0;
                                }
                            }
                        }
                    }
                }
                BSrc::ColsT(v) => {
                    let rg = v.ranges();
                    let mut runs = Vec::new();
                    v.runs(pc, kc, &mut runs);
                    let mut rd = v.decode(j0);
                    let tmp = &mut scratch[..NR * kc];
                    for (j, row) in tmp.chunks_exact_mut(kc).enumerate() {
                        if j < cols {
                            v.fill_runs_avx512(rd, &runs, &rg, row.as_mut_ptr());
                            rd = next_row(rd, &v.g);
                        } else {
                            row.fill(0.0);
                        }
                    }
                    transpose_rows_into_panel(tmp, kc, panel);
                }
                BSrc::Shift(v) => {
                    let mut segs = Vec::with_capacity(16);
                    v.segments(j0, cols, &mut segs);
                    for p in 0..kc {
                        let (src, dst) = (v.x.add(v.off(pc + p)), panel.as_mut_ptr().add(p * NR));
                        for &(t, s, n) in &segs {
                            copy_f32(src.add(s), dst.add(t), n);
                        }
                        panel[p * NR + cols..(p + 1) * NR].fill(0.0);
                    }
                }
                BSrc::ShiftT(v) => {
                    // panel[p][j] = x[off(j0 + j) + src(pc + p)]: one 16-row gather per vector
                    // and pixel, stored in place, rather than copying the rows out and
                    // transposing them.
                    let mut segs = Vec::with_capacity(16);
                    v.segments(pc, kc, &mut segs);
                    let mut idx = [_mm512_setzero_si512(); NR / 16];
                    let mut msk = [0 as __mmask16; NR / 16];
                    for q in 0..NR / 16 {
                        let lanes: [i32; 16] = std::array::from_fn(|l| {
                            let j = 16 * q + l;
                            if j < cols {
                                i32::try_from(v.off(j0 + j))
                                    .expect("pack_b: view row offset over i32")
                            } else {
                                0
                            }
                        });
                        idx[q] = _mm512_loadu_si512(lanes.as_ptr() as *const _);
                        let w = cols.saturating_sub(16 * q).min(16);
                        msk[q] = if w == 16 {
                            0xffff
                        } else {
                            ((1u32 << w) - 1) as __mmask16
                        };
                    }
                    let dst = panel.as_mut_ptr();
                    for &(t, s0, n) in &segs {
                        for c in 0..n {
                            let base = v.x.add(s0 + c);
                            let d = dst.add((t + c) * NR);
                            for q in 0..NR / 16 {
                                let g = _mm512_mask_i32gather_ps::<4>(
                                    _mm512_setzero_ps(),
                                    msk[q],
                                    idx[q],
                                    base,
                                );
                                _mm512_storeu_ps(d.add(16 * q), g);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `panel[p * NR + j] = rows[j * kc + p]` for `j < NR`, `p < kc` (16x16 register transposes).
///
/// # Safety
/// AVX-512F is available; `rows` holds `NR x kc` floats and `panel` `kc x NR`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn transpose_rows_into_panel(rows: &[f32], kc: usize, panel: &mut [f32]) {
    unsafe {
        assert!(
            rows.len() >= NR * kc && panel.len() >= NR * kc,
            "transpose_rows_into_panel: buffers too small for kc {kc}"
        );
        let (src, dst) = (rows.as_ptr(), panel.as_mut_ptr());
        for jb in 0..NR / 16 {
            for pb in (0..kc).step_by(16) {
                let w = 16.min(kc - pb);
                let m: __mmask16 = if w == 16 {
                    0xffff
                } else {
                    ((1u32 << w) - 1) as __mmask16
                };
                let mut r = [_mm512_setzero_ps(); 16];
                for (i, ri) in r.iter_mut().enumerate() {
                    *ri = _mm512_maskz_loadu_ps(m, src.add((jb * 16 + i) * kc + pb));
                }
                let r = transpose16(r);
                for (q, rq) in r.iter().enumerate().take(w) {
                    _mm512_storeu_ps(dst.add((pb + q) * NR + jb * 16), *rq);
                }
            }
        }
    }
}

/// The whole `a` operand packed once, shared by all threads and column blocks: depth blocks
/// of `KC` (the one at depth `pc` starts at `pc * m_pad`), each holding all `MR`-row panels.
#[derive(Clone, Copy)]
pub(crate) struct PackedA {
    pub ptr: *const f32,
    pub m_pad: usize,
    /// First row (a multiple of `MR`) of the caller's rows within the packed matrix.
    pub row0: usize,
}

// SAFETY: the packed buffer is only read while the product runs.
unsafe impl Send for PackedA {}

unsafe impl Sync for PackedA {}

impl PackedA {
    /// Panels of rows `row..` (a multiple of `MR`) in the depth block at `pc` (depth `kc`).
    ///
    /// # Safety
    /// `pc` is a depth block and `row` a row of the packed matrix (so the pointer stays inside
    /// it).
    pub(crate) unsafe fn block(&self, pc: usize, kc: usize, row: usize) -> *const f32 {
        unsafe {
            debug_assert!(pc.is_multiple_of(KC) && row.is_multiple_of(MR));
            self.ptr.add(pc * self.m_pad + (row / MR) * kc * MR)
        }
    }
}

/// Packs all of `a` (`m x k`) in the [`PackedA`] layout, in parallel over depth blocks.
///
/// # Safety
/// AVX-512F is available; `a` at strides `rsa`, `csa` holds `m x k` floats.
pub(crate) unsafe fn prepack_a(
    m: usize,
    k: usize,
    a: *const f32,
    rsa: isize,
    csa: isize,
) -> scratch::Buf {
    let m_pad = m.next_multiple_of(MR);
    // Every element is written by pack_a (padding rows included); the caller gives it back.
    let mut out = scratch::take(m_pad * k);
    let ap = a as usize;
    out.par_chunks_mut(m_pad * KC)
        .enumerate()
        .for_each(|(bi, blk)| {
            let pc = bi * KC;
            let kc = KC.min(k - pc);
            // SAFETY: rows 0..m, depth pc..pc+kc of a exist; blk holds m_pad * kc elements.
            unsafe {
                pack_a(
                    m,
                    kc,
                    (ap as *const f32).offset(pc as isize * csa),
                    rsa,
                    csa,
                    blk,
                )
            }
        });
    out
}
