//! Row copies (zero padding, stride-2 phase splits) and transposes, per instruction set:
//! the leaf operations the shifted, channel-vector and stem products build on.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::simd::Level;
use rayon::prelude::*;

/// Row `dr` of a stride phase plane (padded columns `s qx + px`) from the input row `row`
/// zero padded by `pad`; zeros for `None` (a padded row outside the input). `(qx0, qx1)`:
/// the phase columns inside the input, `valid_range(dr.len(), row.len(), s, px, pad)`
/// (computed once per plane by the callers: two divisions per row were noticeable on short
/// rows).
///
/// # Safety
/// AVX-512F must be available.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f"))]
pub(crate) unsafe fn phase_row(
    dr: &mut [f32],
    row: Option<&[f32]>,
    spp: (usize, usize, usize),
    cols: (usize, usize),
) {
    unsafe { phase_row_with(dr, row, spp, cols, |d, r, p| pad_row(d, r, p)) }
}

/// [`phase_row`] for CPUs with AVX2 and FMA (rows padded by [`pad_row_scalar`], which the
/// compiler vectorises for AVX2 here).
///
/// # Safety
/// AVX2 and FMA must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn phase_row_avx2(
    dr: &mut [f32],
    row: Option<&[f32]>,
    spp: (usize, usize, usize),
    cols: (usize, usize),
) {
    unsafe { phase_row_with(dr, row, spp, cols, pad_row_scalar) }
}

/// [`phase_row`] at instruction set `level`.
///
/// # Safety
/// `level` must be supported.
pub(crate) unsafe fn phase_row_at(
    level: Level,
    dr: &mut [f32],
    row: Option<&[f32]>,
    spp: (usize, usize, usize),
    cols: (usize, usize),
) {
    unsafe {
        match level {
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => phase_row(dr, row, spp, cols),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => phase_row_avx2(dr, row, spp, cols),
            _ => phase_row_with(dr, row, spp, cols, pad_row_scalar),
        }
    }
}

/// The body of [`phase_row`], with the stride-1 row padding `pad_row` of the caller's
/// instruction set.
///
/// # Safety
/// As for [`phase_row`]; `pad_row` is sound to call on the caller's instruction set.
#[inline(always)]
pub(crate) unsafe fn phase_row_with(
    dr: &mut [f32],
    row: Option<&[f32]>,
    (s, px, pad): (usize, usize, usize),
    (qx0, qx1): (usize, usize),
    pad_row: impl Fn(&mut [f32], &[f32], usize),
) {
    let Some(row) = row else {
        dr.fill(0.0);
        return;
    };
    if s == 1 {
        return pad_row(dr, row, pad);
    }
    // Phase column qx holds input column s qx + px - pad.
    if qx0 >= qx1 {
        dr.fill(0.0);
        return;
    }
    dr[..qx0].fill(0.0);
    dr[qx1..].fill(0.0);
    let ix0 = qx0 * s + px - pad;
    let out = &mut dr[qx0..qx1];
    match s {
        // The net's strided layers: a constant stride vectorises.
        2 => take_strided::<2>(out, &row[ix0..]),
        _ => out
            .iter_mut()
            .zip(row[ix0..].iter().step_by(s))
            .for_each(|(o, v)| *o = *v),
    }
}

/// Splits the input row `src` (`w` floats) into the two column phases of a stride-2 copy
/// with padding `pad`: input column `ix` goes to column `(ix + pad) / 2` of phase row
/// `(ix + pad) % 2` of `d` (the even columns to one, the odd ones to the other), through two
/// masked loads and two permutes per 32 columns. The phase rows' padding is not written.
///
/// # Safety
/// AVX-512F; `src` holds `w` floats and each phase row `(w + 2 pad).div_ceil(2)`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
    unsafe {
        use std::arch::x86_64::*;
        let mask = |k: usize| ((1u32 << k) - 1) as __mmask16;
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let (de, d_o) = if pad.is_multiple_of(2) { d } else { (d.1, d.0) };
        let (de, d_o) = (de.add(pad / 2), d_o.add(pad.div_ceil(2)));
        for x0 in (0..w).step_by(32) {
            let left = w - x0;
            // Lanes past the row are masked off: nothing outside it is read.
            let lo = _mm512_maskz_loadu_ps(mask(left.min(16)), src.add(x0));
            let hi = _mm512_maskz_loadu_ps(
                mask(left.saturating_sub(16).min(16)),
                src.wrapping_add(x0 + 16),
            );
            let q = x0 / 2;
            let (ne, no) = (left.div_ceil(2).min(16), (left / 2).min(16));
            _mm512_mask_storeu_ps(de.add(q), mask(ne), _mm512_permutex2var_ps(lo, even, hi));
            _mm512_mask_storeu_ps(d_o.add(q), mask(no), _mm512_permutex2var_ps(lo, odd, hi));
        }
    }
}

/// `dst[q] = src[q - pad]` where that is in `src`, zero elsewhere: one masked load and store
/// per 16 elements. (The padded copy's rows are short, 7-82 elements on the net's maps, too
/// short to pay for two `memset` zero fills and a `memcpy` call each.)
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pad_row(dst: &mut [f32], src: &[f32], pad: usize) {
    unsafe {
        use std::arch::x86_64::*;
        let n = dst.len();
        let (lo, hi) = (pad.min(n), (pad + src.len()).min(n));
        // Lanes outside lo..hi are masked off, so base never reads outside src.
        let base = src.as_ptr().wrapping_sub(pad);
        for c in (0..n).step_by(16) {
            let lane_mask = |e: usize| -> u32 { (1u32 << e.saturating_sub(c).min(16)) - 1 };
            let valid = (lane_mask(hi) & !lane_mask(lo)) as __mmask16;
            let v = _mm512_maskz_loadu_ps(valid, base.wrapping_add(c));
            _mm512_mask_storeu_ps(dst.as_mut_ptr().add(c), lane_mask(n) as __mmask16, v);
        }
    }
}

/// [`pad_row`] where AVX-512 is not compiled in (never called: the shifted path needs it).
///
/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn pad_row(dst: &mut [f32], src: &[f32], pad: usize) {
    pad_row_scalar(dst, src, pad)
}

/// [`pad_row`] in plain Rust (the AVX2 path's, and the reference in tests).
#[inline(always)]
pub(crate) fn pad_row_scalar(dst: &mut [f32], src: &[f32], pad: usize) {
    let n = dst.len();
    let (lo, hi) = (pad.min(n), (pad + src.len()).min(n));
    dst[..lo].fill(0.0);
    dst[lo..hi].copy_from_slice(&src[..hi - lo]);
    dst[hi..].fill(0.0);
}

/// `out[q] = src[q S]` (`src` holds at least `(out.len() - 1) S + 1` elements): whole
/// `S`-chunks first, which the compiler turns into vector shuffles, then the last element.
pub(crate) fn take_strided<const S: usize>(out: &mut [f32], src: &[f32]) {
    let whole = out.len().min(src.len() / S);
    for (o, c) in out[..whole].iter_mut().zip(src.chunks_exact(S)) {
        *o = c[0];
    }
    for (q, o) in out.iter_mut().enumerate().skip(whole) {
        *o = src[q * S];
    }
}

/// [`split_row2`] on AVX2: sixteen input columns at a time, their even and odd columns
/// gathered by lane permutes (the same values as [`split_row2_scalar`]).
///
/// # Safety
/// AVX2 and FMA must be available; the rows as for [`split_row2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn split_row2_avx2(
    src: *const f32,
    w: usize,
    pad: usize,
    d: (*mut f32, *mut f32),
) {
    unsafe {
        use std::arch::x86_64::*;
        // Input column ix goes to phase (ix + pad) % 2 at (ix + pad) / 2: the even columns to
        // `de`, the odd ones to `d_o`, each at ix / 2.
        let (de, d_o) = if pad.is_multiple_of(2) { d } else { (d.1, d.0) };
        let (de, d_o) = (de.add(pad / 2), d_o.add(pad.div_ceil(2)));
        let split = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
        let mut x0 = 0;
        while x0 + 16 <= w {
            // a = e0..e3 o0..o3, b = e4..e7 o4..o7.
            let a = _mm256_permutevar8x32_ps(_mm256_loadu_ps(src.add(x0)), split);
            let b = _mm256_permutevar8x32_ps(_mm256_loadu_ps(src.add(x0 + 8)), split);
            _mm256_storeu_ps(de.add(x0 / 2), _mm256_permute2f128_ps::<0x20>(a, b));
            _mm256_storeu_ps(d_o.add(x0 / 2), _mm256_permute2f128_ps::<0x31>(a, b));
            x0 += 16;
        }
        for ix in x0..w {
            let dst = if ix.is_multiple_of(2) { de } else { d_o };
            *dst.add(ix / 2) = *src.add(ix);
        }
    }
}

/// [`split_row2`] at instruction set `level`.
///
/// # Safety
/// `level` must be supported; the rows as for [`split_row2`].
pub(crate) unsafe fn split_row2_at(
    level: Level,
    src: *const f32,
    w: usize,
    pad: usize,
    d: (*mut f32, *mut f32),
) {
    unsafe {
        match level {
            Level::Avx512 => split_row2(src, w, pad, d),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => split_row2_avx2(src, w, pad, d),
            _ => split_row2_scalar(src, w, pad, d),
        }
    }
}

/// [`split_row2`] where AVX-512 is not compiled in (never called: the shifted path needs it).
///
/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
    split_row2_scalar(src, w, pad, d)
}

/// [`split_row2`] in plain Rust (the scalar level's, and the reference in tests).
///
/// # Safety
/// As for [`split_row2`], without the instruction set.
#[inline(always)]
pub(crate) unsafe fn split_row2_scalar(
    src: *const f32,
    w: usize,
    pad: usize,
    d: (*mut f32, *mut f32),
) {
    unsafe {
        for ix in 0..w {
            let dst = if (ix + pad).is_multiple_of(2) {
                d.0
            } else {
                d.1
            };
            *dst.add((ix + pad) / 2) = *src.add(ix);
        }
    }
}

/// `dst[c, r] = src[r, c]` for a row-major `src` of `rows x cols`, through 16x16 register
/// transposes, in parallel over blocks of 16 rows of `dst`.
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn transpose_into(src: &[f32], (rows, cols): (usize, usize), dst: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(
        src.len() == rows * cols && dst.len() == rows * cols,
        "transpose_into: sizes"
    );
    if rows == 0 {
        return;
    }
    let mask = |n: usize| ((1u32 << n) - 1) as __mmask16;
    dst.par_chunks_mut(16 * rows)
        .enumerate()
        .for_each(|(cb, d)| {
            let (c0, cn) = (16 * cb, (cols - 16 * cb).min(16));
            for r0 in (0..rows).step_by(16) {
                let rn = (rows - r0).min(16);
                let mut v = [_mm512_setzero_ps(); 16];
                for (i, r) in v.iter_mut().enumerate().take(rn) {
                    // SAFETY: row r0 + i, columns c0..c0 + cn of src.
                    *r = unsafe {
                        _mm512_maskz_loadu_ps(mask(cn), src.as_ptr().add((r0 + i) * cols + c0))
                    };
                }
                let t = transpose16(v);
                for (c, tc) in t.iter().enumerate().take(cn) {
                    // SAFETY: row c of this block of dst, columns r0..r0 + rn.
                    unsafe {
                        _mm512_mask_storeu_ps(d.as_mut_ptr().add(c * rows + r0), mask(rn), *tc)
                    };
                }
            }
        });
}

/// [`transpose_into`] element by element (where AVX-512 is not compiled in, and as the
/// tests' reference).
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
pub(crate) fn transpose_scalar(src: &[f32], (rows, cols): (usize, usize), dst: &mut [f32]) {
    assert!(
        src.len() == rows * cols && dst.len() == rows * cols,
        "transpose_scalar: sizes"
    );
    for (c, row) in dst.chunks_mut(rows.max(1)).enumerate() {
        for (r, o) in row.iter_mut().enumerate() {
            *o = src[r * cols + c];
        }
    }
}

/// [`transpose_into`] where AVX-512 is not compiled in (the shifted path never runs there).
///
/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn transpose_into(src: &[f32], shape: (usize, usize), dst: &mut [f32]) {
    transpose_scalar(src, shape, dst)
}

/// `dst[c, r] = src[r, c]` for `src` of shape `(rows, cols)`, in parallel over blocks of
/// eight rows of `dst`, through 8x8 register transposes on AVX2 (element by element, each
/// read a cache line of its own, the 512->512 4x5 weight gradient's 9 MB transpose took
/// longer than its product), at `level` (the AVX2 blocks at AVX2 and above, element by
/// element at the scalar level).
pub(crate) fn transpose_par(
    level: Level,
    src: &[f32],
    (rows, cols): (usize, usize),
    dst: &mut [f32],
) {
    assert!(
        src.len() == rows * cols && dst.len() == rows * cols,
        "transpose_par: sizes"
    );
    if rows == 0 || cols == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    let avx2 = level != Level::Scalar && Level::Avx2Fma.supported();
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = {
        let _ = level;
        false
    };
    dst.par_chunks_mut(8 * rows)
        .enumerate()
        .for_each(|(cb, d)| {
            let c0 = cb * 8;
            let cn = (cols - c0).min(8);
            let mut r0 = 0;
            #[cfg(target_arch = "x86_64")]
            if avx2 && cn == 8 {
                // SAFETY: AVX2 detected; rows r0..r0 + 8 of src hold columns c0..c0 + 8, and
                // rows 0..8 of this block of dst columns r0..r0 + 8.
                unsafe { transpose_block8(src, cols, c0, rows, d) };
                r0 = rows / 8 * 8;
            }
            for r in r0..rows {
                for c in 0..cn {
                    d[c * rows + r] = src[r * cols + c0 + c];
                }
            }
        });
}

/// The whole-vector part of [`transpose_par`] for dst rows `c0..c0 + 8` (`d`, `8 x rows`):
/// src rows in groups of eight.
///
/// # Safety
/// AVX2 must be available; `c0 + 8 <= cols`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn transpose_block8(
    src: &[f32],
    cols: usize,
    c0: usize,
    rows: usize,
    d: &mut [f32],
) {
    unsafe {
        use std::arch::x86_64::*;
        assert!(c0 + 8 <= cols && d.len() >= 8 * rows && src.len() >= rows * cols);
        for r0 in (0..rows / 8 * 8).step_by(8) {
            let v: [__m256; 8] =
                std::array::from_fn(|j| _mm256_loadu_ps(src.as_ptr().add((r0 + j) * cols + c0)));
            for (c, t) in crate::rows::transpose8(v).iter().enumerate() {
                _mm256_storeu_ps(d.as_mut_ptr().add(c * rows + r0), *t);
            }
        }
    }
}

/// The 8x8 transpose of eight rows of eight floats (AVX).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
    let a: [__m256; 8] = std::array::from_fn(|i| {
        let (x, y) = (r[i / 2 * 2], r[i / 2 * 2 + 1]);
        if i % 2 == 0 {
            _mm256_unpacklo_ps(x, y)
        } else {
            _mm256_unpackhi_ps(x, y)
        }
    });
    // a[0] = r0 r1 interleaved low (00 10 01 11 | 04 14 05 15), a[1] high, a[2], a[3] for
    // r2 r3, ...
    let b: [__m256; 8] = std::array::from_fn(|i| {
        let (g, lo) = (i / 4, i % 4);
        let (x, y) = (a[4 * g + lo % 2], a[4 * g + 2 + lo % 2]);
        if lo < 2 {
            _mm256_shuffle_ps::<0x44>(x, y)
        } else {
            _mm256_shuffle_ps::<0xEE>(x, y)
        }
    });
    // b[0] = column 0 and 4 of rows 0-3, b[2] columns 1 and 5, b[1] columns 2 and 6, b[3]
    // columns 3 and 7; b[4..8] the same for rows 4-7.
    let col = [0, 2, 1, 3];
    std::array::from_fn(|c| {
        let (x, y) = (b[col[c % 4]], b[4 + col[c % 4]]);
        if c < 4 {
            _mm256_permute2f128_ps::<0x20>(x, y)
        } else {
            _mm256_permute2f128_ps::<0x31>(x, y)
        }
    })
}

/// Each group of `rows` (8 vectors, one per channel, over 8 tiles) through [`transpose8`]:
/// group `i`'s vector of tile `k` (over the 8 channels) stored at `dst + i plane + k step`.
///
/// # Safety
/// AVX2 is available; `dst` has room for every store.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn put_transposed8(
    rows: &[[__m256; 8]],
    dst: *mut f32,
    plane: usize,
    step: usize,
) {
    unsafe {
        for (i, r) in rows.iter().enumerate() {
            for (k, v) in transpose8(*r).into_iter().enumerate() {
                _mm256_storeu_ps(dst.add(i * plane + k * step), v);
            }
        }
    }
}

/// Transposes a 16x16 f32 block held as 16 rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) fn transpose16(r: [__m512; 16]) -> [__m512; 16] {
    let mut t = [_mm512_setzero_ps(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    let mut u = [_mm512_setzero_ps(); 16];
    for i in 0..4 {
        let (a0, a1, a2, a3) = (
            _mm512_castps_pd(t[4 * i]),
            _mm512_castps_pd(t[4 * i + 1]),
            _mm512_castps_pd(t[4 * i + 2]),
            _mm512_castps_pd(t[4 * i + 3]),
        );
        u[4 * i] = _mm512_castpd_ps(_mm512_unpacklo_pd(a0, a2));
        u[4 * i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a0, a2));
        u[4 * i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(a1, a3));
        u[4 * i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(a1, a3));
    }
    // u[4i + q] holds, for rows 4i..4i+4, column q of each 128-bit lane.
    let mut v = [_mm512_setzero_ps(); 16];
    for h in 0..2 {
        for q in 0..4 {
            let (a, b) = (u[8 * h + q], u[8 * h + 4 + q]);
            v[8 * h + q] = _mm512_shuffle_f32x4::<0x88>(a, b);
            v[8 * h + 4 + q] = _mm512_shuffle_f32x4::<0xdd>(a, b);
        }
    }
    let mut o = [_mm512_setzero_ps(); 16];
    for q in 0..8 {
        o[q] = _mm512_shuffle_f32x4::<0x88>(v[q], v[8 + q]);
        o[8 + q] = _mm512_shuffle_f32x4::<0xdd>(v[q], v[8 + q]);
    }
    o
}
