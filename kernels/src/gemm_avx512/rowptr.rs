//! The row-pointer product of the weight gradients: `a` read in place through row pointers
//! (AVX-512, and an AVX2 strip kernel), `gy` packed from NCHW in 16-column strips.

use crate::scratch;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::product::*;
use super::*;

/// Rows per call of [`kernel_rows`].
pub(crate) const RR: usize = 6;

/// Columns per call of [`kernel_rows`] (four vectors).
pub(crate) const RN: usize = 64;

/// Depth per packed block of [`shift_rows_gemm`] (its `b` panel, `RKC x RN`, stays in L1).
pub(crate) const RKC: usize = 128;

/// Columns of a strip of the AVX2 row-pointer kernel ([`kernel_rows_avx2`]), which the AVX2
/// packing lays out contiguously: `RKC_AVX2` rows of 16 floats (inside 64-float panel rows,
/// a strip's lines would be 256 bytes apart, in a quarter of L1's sets).
pub(crate) const STRIP: usize = 16;

/// [`RKC`] on AVX2: the kernels there run strip by strip over all rows, so only a strip of
/// the panel (`RKC_AVX2 x 16` floats, 16 KiB) and a tile's six rows need to stay in L1.
pub(crate) const RKC_AVX2: usize = 256;

/// `c[i, 0..nr] += sum_p rows[i][p] * b[p, 0..nr]` for `i < mr`: the `a` operand read
/// straight from `RR` row pointers (unit stride along the depth), no packing; `b` is a panel
/// of [`pack_rows_b_nchw_avx2`], four 16-column strips `strip` floats apart, each `16`
/// floats per depth step.
///
/// # Safety
/// AVX-512F is available; each of the `mr` row pointers is valid for `kc` reads, `b` for four
/// strips of `kc x 16`, `c` for `mr x nr` at its row stride.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn kernel_rows(
    kc: usize,
    rows: &[*const f32; RR],
    b: *const f32,
    strip: usize,
    c: *mut f32,
    ldc: usize,
    mr: usize,
    nr: usize,
) {
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); 4]; RR];
        let mut b = b;
        for p in 0..kc {
            let bv = [
                _mm512_loadu_ps(b),
                _mm512_loadu_ps(b.add(strip)),
                _mm512_loadu_ps(b.add(2 * strip)),
                _mm512_loadu_ps(b.add(3 * strip)),
            ];
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*rows[i].add(p));
                for v in 0..4 {
                    row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
                }
            }
            b = b.add(STRIP);
        }
        for (i, row) in acc.iter().enumerate().take(mr) {
            for (v, r) in row.iter().enumerate() {
                let w = nr.saturating_sub(16 * v).min(16);
                if w == 0 {
                    continue;
                }
                let m = ((1u32 << w) - 1) as __mmask16;
                let p = c.add(i * ldc + 16 * v);
                _mm512_mask_storeu_ps(p, m, _mm512_add_ps(_mm512_maskz_loadu_ps(m, p), *r));
            }
        }
    }
}

/// One 16-column strip of [`kernel_rows`] on AVX2 with FMA:
/// `c[i, 0..w] += sum_p rows[i][p] * b[p * STRIP + 0..w]` for `i < mr`, `w <= 16` (the
/// strip's 16 columns of `b` are read whatever `w`; `b` is the strip's own block of
/// [`pack_rows_b_nchw_avx2`]). Each element sums its products in the same order as
/// AVX-512's.
///
/// # Safety
/// AVX2 and FMA are available; each of the `mr` row pointers is valid for `kc` reads, `b` for
/// `kc x STRIP`, `c` for `mr x w` at its row stride.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn kernel_rows_avx2(
    kc: usize,
    rows: &[*const f32; RR],
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    mr: usize,
    w: usize,
) {
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; RR];
        let mut bs = b;
        for p in 0..kc {
            let bv = [_mm256_loadu_ps(bs), _mm256_loadu_ps(bs.add(8))];
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*rows[i].add(p));
                row[0] = _mm256_fmadd_ps(av, bv[0], row[0]);
                row[1] = _mm256_fmadd_ps(av, bv[1], row[1]);
            }
            bs = bs.add(STRIP);
        }
        for (i, row) in acc.iter().enumerate().take(mr) {
            let p = c.add(i * ldc);
            if w == 16 {
                _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), row[0]));
                _mm256_storeu_ps(p.add(8), _mm256_add_ps(_mm256_loadu_ps(p.add(8)), row[1]));
            } else {
                let mut v = [0.0f32; 16];
                _mm256_storeu_ps(v.as_mut_ptr(), row[0]);
                _mm256_storeu_ps(v.as_mut_ptr().add(8), row[1]);
                for (j, x) in v.iter().enumerate().take(w) {
                    *p.add(j) += *x;
                }
            }
        }
    }
}

/// [`kernel_rows`] in plain Rust (the tests' reference; the same sums in the same order).
///
/// # Safety
/// As for [`kernel_rows`], without the AVX-512 requirement.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn kernel_rows_scalar(
    kc: usize,
    rows: &[*const f32; RR],
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    mr: usize,
    nr: usize,
) {
    unsafe {
        for (i, row) in rows.iter().enumerate().take(mr) {
            for j in 0..nr {
                let mut acc = 0.0f32;
                for p in 0..kc {
                    acc = (*row.add(p)).mul_add(*b.add(p * RN + j), acc);
                }
                *c.add(i * ldc + j) += acc;
            }
        }
    }
}

/// The `a` operand of [`shift_rows_gemm`]: the output gradient itself, NCHW
/// `[nimg, m, oh, ow]` (`oh = img_cols / pitch`): wide column `oy * pitch + ox` of row `i` is
/// `(i, oy, ox)` for `ox < ow`, zero past it, so no wide copy is made.
#[derive(Clone, Copy)]
pub(crate) struct RowsA {
    /// Start of the first image.
    pub(crate) ptr: *const f32,
    /// Output row length.
    pub(crate) ow: usize,
}

/// [`pack_rows_b_nchw`] on AVX2, for the AVX2 and AVX-512 row kernels, with each panel's
/// four 16-column strips one after another (`rkc x STRIP` floats each, see [`STRIP`]): eight
/// rows by eight columns at a time through an 8x8 register transpose where all eight columns
/// are inside an output row, column by column elsewhere (the same values), where the scalar
/// packing's stores land 256 bytes apart.
///
/// # Safety
/// As for [`pack_rows_b_nchw`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn pack_rows_b_nchw_avx2(
    (ptr, l, ow, pitch): (*const f32, usize, usize, usize),
    m: usize,
    (pc, kc, rkc): (usize, usize, usize),
    bp: &mut [f32],
) {
    unsafe {
        let m_pad = m.next_multiple_of(RN);
        assert!(
            bp.len() >= m_pad * rkc && kc <= rkc && pitch >= ow,
            "pack_rows_b_nchw_avx2: panel too small"
        );
        for i0 in (0..m_pad).step_by(8) {
            let (q, c0) = (i0 / RN, i0 % RN);
            let panel = bp
                .as_mut_ptr()
                .add(q * rkc * RN + (c0 / STRIP) * rkc * STRIP + c0 % STRIP);
            let rows = m.saturating_sub(i0).min(8);
            let mut p = 0;
            while p < kc {
                let (oy, ox) = ((pc + p) / pitch, (pc + p) % pitch);
                let run = (pitch - ox).min(kc - p);
                let mut t = 0;
                while t < run {
                    let x = ox + t;
                    if rows == 8 && x + 8 <= ow && t + 8 <= run {
                        let r: [__m256; 8] = std::array::from_fn(|j| {
                            _mm256_loadu_ps(ptr.add((i0 + j) * l + oy * ow + x))
                        });
                        for (u, v) in crate::rows::transpose8(r).iter().enumerate() {
                            _mm256_storeu_ps(panel.add((p + t + u) * STRIP), *v);
                        }
                        t += 8;
                    } else {
                        let d = panel.add((p + t) * STRIP);
                        for j in 0..8 {
                            *d.add(j) = if j < rows && x < ow {
                                *ptr.add((i0 + j) * l + oy * ow + x)
                            } else {
                                0.0
                            };
                        }
                        t += 1;
                    }
                }
                p += run;
            }
        }
    }
}

/// The `b` panels of the scalar row kernel from an NCHW image `(ptr, l, ow, pitch)` (`[m, l]`,
/// rows of `ow`): `bp[q][p][c] = a[q RN + c]` at wide column `pc + p` (of `pitch` per output
/// row), zero at `ox >= ow` and for rows `>= m`, in panels `rkc` deep.
///
/// # Safety
/// The image holds `m` rows of `l` floats; `bp` holds the panels of `kc` wide columns.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn pack_rows_b_nchw(
    (ptr, l, ow, pitch): (*const f32, usize, usize, usize),
    m: usize,
    (pc, kc, rkc): (usize, usize, usize),
    bp: &mut [f32],
) {
    unsafe {
        let m_pad = m.next_multiple_of(RN);
        assert!(
            bp.len() >= m_pad * rkc && kc <= rkc && pitch >= ow,
            "pack_rows_b_nchw: panel too small"
        );
        for i in 0..m_pad {
            let (q, c) = (i / RN, i % RN);
            let panel = &mut bp[q * rkc * RN..];
            if i >= m {
                (0..kc).for_each(|p| panel[p * RN + c] = 0.0);
                continue;
            }
            let row = std::slice::from_raw_parts(ptr.add(i * l), l);
            // Output row by output row: its ow pixels, then its pitch - ow zeros.
            let mut p = 0;
            while p < kc {
                let (oy, ox) = ((pc + p) / pitch, (pc + p) % pitch);
                let n = (pitch - ox).min(kc - p);
                for (t, dst) in (p..p + n).zip(ox..) {
                    panel[t * RN + c] = if dst < ow { row[oy * ow + dst] } else { 0.0 };
                }
                p += n;
            }
        }
    }
}

/// `ct[r, i] += sum_j view[r, j] * a[i, j]` over the view's rows `r` and columns `j` in
/// `0..nimg * img_cols`: the weight gradient of a shifted convolution, transposed
/// (`ct` is `[rows, m]`, row-major; `a` is `m` rows over those columns, [`RowsA`]).
///
/// The view is the broadcast operand, read in place through row pointers; only `a` is
/// packed (transposed, `RKC` columns at a time), so the im2col matrix is never copied.
/// Threads split the depth (each packs only its share of `a`) and their partial sums are
/// added at the end (`ct` is small: weights).
///
/// # Safety
/// `level` must be supported; the view must be a wide one (`row_len == pitch`) covering its
/// rows over all `nimg` images; `a` holds `nimg * m * oh * ow` floats; `ct` holds `rows * m`.
pub(crate) unsafe fn shift_rows_gemm(
    v: &ShiftView,
    nimg: usize,
    a: RowsA,
    m: usize,
    ct: *mut f32,
    level: crate::simd::Level,
) {
    unsafe {
        assert_eq!(
            v.row_len, v.pitch,
            "shift_rows_gemm: the view must be wide (contiguous image columns)"
        );
        #[cfg(target_arch = "x86_64")]
        {
            use crate::simd::Level;
            let (rows, ic) = (v.rows, v.img_cols);
            if rows == 0 || m == 0 || ic == 0 {
                return;
            }
            let lda = nimg * ic;
            let rkc = if level == Level::Avx512 {
                RKC
            } else {
                RKC_AVX2
            };
            let threads = rayon::current_num_threads().clamp(1, lda.div_ceil(rkc));
            let shares = depth_shares(nimg, ic, threads, rkc);
            let m_pad = m.next_multiple_of(RN);
            // Accumulated into by the kernels.
            let mut partial = scratch::take_zeroed((threads - 1) * rows * m);
            let (cp, pp, vv) = (ct as usize, partial.as_mut_ptr() as usize, *v);
            let (ap, a_ow) = (a.ptr as usize, a.ow);
            let shares = &shares;
            (0..threads).into_par_iter().for_each(|t| {
                // Thread 0 accumulates into ct, the others into their partial buffers.
                let ct = if t == 0 {
                    cp as *mut f32
                } else {
                    (pp as *mut f32).add((t - 1) * rows * m)
                };
                // b panels of one depth block: [m_pad / RN][rkc][RN], a transposed, zero padded
                // (the packing writes every element the kernels read).
                let mut bp = scratch::take(m_pad * rkc);
                for &(img, pc, kc) in &shares[t] {
                    let (ptr, ow) = (ap as *const f32, a_ow);
                    let l = ic / vv.pitch * ow;
                    let src = (ptr.add(img * m * l), l, ow, vv.pitch);
                    if level == Level::Scalar {
                        pack_rows_b_nchw(src, m, (pc, kc, rkc), &mut bp)
                    } else {
                        // (AVX-512 implies AVX2 and FMA, see Level::on_cpu.)
                        pack_rows_b_nchw_avx2(src, m, (pc, kc, rkc), &mut bp)
                    }
                    let base = vv.x.add(img * vv.img_stride + pc);
                    // Rows past the end repeat the last one (computed, not stored).
                    let row_ptrs = |rg: usize| -> [*const f32; RR] {
                        std::array::from_fn(|i| base.add(vv.off((rg + i).min(rows - 1))))
                    };
                    for q in 0..m_pad / RN {
                        let b = bp.as_ptr().add(q * rkc * RN);
                        let nr = RN.min(m - q * RN);
                        match level {
                            Level::Avx512 => {
                                for rg in (0..rows).step_by(RR) {
                                    let c = ct.add(rg * m + q * RN);
                                    let (rp, mr) = (row_ptrs(rg), RR.min(rows - rg));
                                    kernel_rows(kc, &rp, b, rkc * STRIP, c, m, mr, nr);
                                }
                            }
                            _ => {
                                // Strip by strip over all the rows: a strip's 16 columns of the
                                // panel (rkc lines) stay in L1.
                                for j0 in (0..nr).step_by(16) {
                                    let w = (nr - j0).min(16);
                                    for rg in (0..rows).step_by(RR) {
                                        let c = ct.add(rg * m + q * RN + j0);
                                        let (rp, mr) = (row_ptrs(rg), RR.min(rows - rg));
                                        if level == Level::Avx2Fma {
                                            // The strip's own rkc x 16 block.
                                            let bs = b.add(j0 * rkc);
                                            kernel_rows_avx2(kc, &rp, bs, c, m, mr, w);
                                        } else {
                                            kernel_rows_scalar(kc, &rp, b.add(j0), c, m, mr, w);
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
                scratch::give(bp);
            });
            add_partials(std::slice::from_raw_parts_mut(ct, rows * m), partial);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (v, nimg, a, m, ct, level);
            unreachable!("shift_rows_gemm without AVX-512");
        }
    }
}

/// Per thread, its depth blocks `(image, first column, length)` of [`shift_rows_gemm`]: the
/// `nimg * ic` columns in equal shares, each cut at image ends into nearly equal blocks of at
/// most [`RKC`]. (Whole blocks dealt out per thread gave the 128->256 28x40 stride-2 weight
/// gradient's two threads 894 and 626 of its 1520 columns: three blocks per image, 128, 128
/// and 38 wide.)
pub(crate) fn depth_shares(
    nimg: usize,
    ic: usize,
    threads: usize,
    rkc: usize,
) -> Vec<Vec<(usize, usize, usize)>> {
    let total = nimg * ic;
    (0..threads)
        .map(|t| {
            let (a, b) = (t * total / threads, (t + 1) * total / threads);
            let mut out = Vec::new();
            let mut j = a;
            while j < b {
                let (img, c0) = (j / ic, j % ic);
                let len = (b - j).min(ic - c0);
                let pieces = len.div_ceil(rkc);
                for i in 0..pieces {
                    let (p0, p1) = (i * len / pieces, (i + 1) * len / pieces);
                    out.push((img, c0 + p0, p1 - p0));
                }
                j += len;
            }
            out
        })
        .collect()
}
