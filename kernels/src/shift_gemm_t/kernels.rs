//! The channel-vector product's kernels per instruction set: the 6-pixel x 64-channel
//! tile, weight-panel packing, and the transposing NCHW stores.

#[cfg(target_arch = "x86_64")]
use crate::rows::transpose8;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::*;

/// `dst[0..n] = src[0..n]`, one masked load and store per 16 floats (rows are short).
///
/// # Safety
/// AVX-512F is available; `src` is valid for `n` reads and `dst` for `n` writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn copy_row_avx512(src: *const f32, dst: *mut f32, n: usize) {
    unsafe {
        for x0 in (0..n).step_by(16) {
            let k = ((1u32 << (n - x0).min(16)) - 1) as __mmask16;
            let v = _mm512_maskz_loadu_ps(k, src.add(x0));
            _mm512_mask_storeu_ps(dst.add(x0), k, v);
        }
    }
}

/// [`pack_vector`] for AVX2: row-major weights and the flipped 3x3 kernel through 8x8
/// register transposes (eight channels' rows of eight depth steps, or taps, at a time),
/// other layouts element by element; zero past `rows`.
///
/// # Safety
/// As for [`pack_vector`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn pack_vector_avx2(
    src: &WeightSrc,
    o: usize,
    rows: usize,
    (pc, kc): (usize, usize),
    dst: *mut f32,
) {
    unsafe {
        // (Only short columns: on whole ones a zero-length fill per depth step still costs a
        // call.)
        if rows < 16 {
            for p in 0..kc {
                std::ptr::write_bytes(dst.add(p * NR + rows), 0, 16 - rows);
            }
        }
        // Lanes 0..n of a maskload.
        let lanes = |n: usize| {
            let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), idx)
        };
        match *src {
            WeightSrc::Mat { ptr, rs, cs: 1 } => {
                for h in 0..rows.div_ceil(8) {
                    let n = (rows - 8 * h).min(8);
                    let w = ptr.offset((o + 8 * h) as isize * rs + pc as isize);
                    for p0 in (0..kc).step_by(8) {
                        let depth = (kc - p0).min(8);
                        let m = lanes(depth);
                        let mut r = [_mm256_setzero_ps(); 8];
                        for (j, v) in r.iter_mut().enumerate().take(n) {
                            *v = _mm256_maskload_ps(w.offset(j as isize * rs).add(p0), m);
                        }
                        let t = transpose8(r);
                        for (q, v) in t.iter().enumerate().take(depth) {
                            _mm256_storeu_ps(dst.add((p0 + q) * NR + 8 * h), *v);
                        }
                    }
                }
            }
            WeightSrc::Flipped { ptr, m, kk: 9 } => {
                // Depth p = 9 co + t' holds tap 8 - t' of input channel co.
                for h in 0..rows.div_ceil(8) {
                    let n = (rows - 8 * h).min(8);
                    for co in pc / 9..(pc + kc).div_ceil(9) {
                        let base = ptr.add((co * m + o + 8 * h) * 9);
                        let mut r = [_mm256_setzero_ps(); 8];
                        for (j, v) in r.iter_mut().enumerate().take(n) {
                            *v = _mm256_loadu_ps(base.add(j * 9));
                        }
                        let mut last = [0.0f32; 8];
                        for (j, v) in last.iter_mut().enumerate().take(n) {
                            *v = *base.add(j * 9 + 8);
                        }
                        let t = transpose8(r);
                        let taps = t.iter().copied().chain([_mm256_loadu_ps(last.as_ptr())]);
                        for (tap, v) in taps.enumerate() {
                            let Some(p) = (co * 9 + 8 - tap).checked_sub(pc).filter(|&p| p < kc)
                            else {
                                continue;
                            };
                            _mm256_storeu_ps(dst.add(p * NR + 8 * h), v);
                        }
                    }
                }
            }
            WeightSrc::Mat { ptr, rs, cs } => {
                for j in 0..rows {
                    let row = ptr.offset((o + j) as isize * rs + pc as isize * cs);
                    for p in 0..kc {
                        *dst.add(p * NR + j) = *row.offset(p as isize * cs);
                    }
                }
            }
            WeightSrc::Flipped { ptr, m, kk } => {
                let (mut co, mut t) = (pc / kk, pc % kk);
                for p in 0..kc {
                    let base = ptr.add((co * m + o) * kk + kk - 1 - t);
                    for j in 0..rows {
                        *dst.add(p * NR + j) = *base.add(j * kk);
                    }
                    t += 1;
                    if t == kk {
                        (co, t) = (co + 1, 0);
                    }
                }
            }
        }
    }
}

/// [`kernel_t`] for AVX2 and FMA: the tile's `16 NV` channels as `NV` strips of six pixels
/// by two 8-lane vectors, each strip a pass over the depth steps (the pixels' broadcasts are
/// repeated per strip; 12 accumulators, two weight vectors and a broadcast fill 15 of the 16
/// registers).
///
/// # Safety
/// As for [`kernel_t`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn kernel_t_avx2<const NV: usize, const LIST: bool>(
    kc: usize,
    x: *const f32,
    src: *const usize,
    offs: *const usize,
    rows: *const u32,
    panel: *const f32,
    ct: *mut f32,
    first: bool,
) {
    unsafe {
        let bases: [*const f32; MR] = std::array::from_fn(|i| x.add(*src.add(i)));
        for v in 0..NV {
            let col = 16 * v;
            let mut acc = [[_mm256_setzero_ps(); 2]; MR];
            let mut w = panel.add(col);
            for p in 0..kc {
                let (o, wp) = if LIST {
                    let r = *rows.add(p) as usize;
                    (*offs.add(r), panel.add(r * NR + col))
                } else {
                    (*offs.add(p), w)
                };
                let w0 = _mm256_load_ps(wp);
                let w1 = _mm256_load_ps(wp.add(8));
                for (i, row) in acc.iter_mut().enumerate() {
                    let s = _mm256_broadcast_ss(&*bases[i].add(o));
                    row[0] = _mm256_fmadd_ps(s, w0, row[0]);
                    row[1] = _mm256_fmadd_ps(s, w1, row[1]);
                }
                w = w.add(NR);
            }
            for (i, row) in acc.iter().enumerate() {
                let r = ct.add(i * NR + col);
                for (h, a) in row.iter().enumerate() {
                    let p = r.add(8 * h);
                    let out = if first {
                        *a
                    } else {
                        _mm256_add_ps(_mm256_load_ps(p), *a)
                    };
                    _mm256_store_ps(p, out);
                }
            }
        }
    }
}

/// [`store_nchw`] for AVX2: per 8 channels and up to 8 pixels of an image's plane, the
/// pixels' channel vectors from the accumulator blocks through an 8x8 register transpose
/// (each channel's pixels one store), with non-temporal stores where `stream` and a whole,
/// aligned vector.
///
/// # Safety
/// As for [`store_nchw`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn store_nchw_avx2(
    acc: &Acc,
    slots: Option<&[usize]>,
    (q0, q1): (usize, usize),
    o1: usize,
    out: &Out,
    stream: bool,
) {
    unsafe {
        let slot = |q: usize| slots.map_or(q - q0, |s| s[q - q0]);
        let (l, m) = (out.l, out.m);
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let lane = |n: usize| _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lanes);
        let mut q = q0;
        while q < q1 {
            let b = q / l;
            let end = ((b + 1) * l).min(q1);
            for c0 in (out.o0..o1).step_by(8) {
                let oc = (o1 - c0).min(8);
                let bv: [__m256; 8] = std::array::from_fn(|c| match out.bias {
                    Some(bs) if c < oc => _mm256_set1_ps(bs[c0 + c]),
                    _ => _mm256_setzero_ps(),
                });
                let mut p = q;
                while p < end {
                    let n = (end - p).min(8);
                    // Rows past n stay zero; channels past oc are read (inside the panel's
                    // block) but never stored.
                    let mut r = [_mm256_setzero_ps(); 8];
                    for (j, v) in r.iter_mut().enumerate().take(n) {
                        *v = _mm256_loadu_ps(acc.at(slot(p + j), c0 - out.o0));
                    }
                    let t = transpose8(r);
                    let mask = lane(n);
                    for c in 0..oc {
                        let dst = out.y.add((b * m + c0 + c) * l + p - b * l);
                        let v = _mm256_add_ps(t[c], bv[c]);
                        if n == 8 {
                            if stream && (dst as usize).is_multiple_of(32) {
                                _mm256_stream_ps(dst, v);
                            } else {
                                _mm256_storeu_ps(dst, v);
                            }
                        } else {
                            _mm256_maskstore_ps(dst, mask, v);
                        }
                    }
                    p += n;
                }
            }
            q = end;
        }
    }
}

/// `dst[p * NR + j] = w[o + j, pc + p]` for `j < rows`, `p < kc`; zero for `rows <= j < 16`
/// (one 16-channel column of a panel).
///
/// Row-major `w` (`cs == 1`) goes through 16x16 register transposes, or with `gather` one
/// 16-row gather per depth step; column-major `w` (`rs == 1`) copies 16 channels per vector,
/// and the flipped kernel gathers the 16 channels' tap per depth step (no flipped copy of the
/// weights is made).
///
/// # Safety
/// AVX-512F is available (the AVX2 variant: [`pack_vector_avx2`]); `src` describes channels
/// `o..o + rows` over the depth block `blk`; `dst` holds `16 x kc` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pack_vector(
    src: &WeightSrc,
    o: usize,
    rows: usize,
    (pc, kc): (usize, usize),
    dst: *mut f32,
    gather: bool,
) {
    unsafe {
        let cm = ((1u32 << rows) - 1) as __mmask16;
        match *src {
            _ if rows == 0 => {
                for p in 0..kc {
                    _mm512_storeu_ps(dst.add(p * NR), _mm512_setzero_ps());
                }
            }
            // (Row strides past i32 range, which a gather's indices cannot hold, transpose.)
            WeightSrc::Mat { ptr, rs, cs: 1 } if gather && rs <= (i32::MAX / 16) as isize => {
                let idx = _mm512_mullo_epi32(
                    _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                    _mm512_set1_epi32(rs as i32),
                );
                let w = ptr.offset(o as isize * rs + pc as isize);
                for p in 0..kc {
                    let v = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), cm, idx, w.add(p));
                    _mm512_storeu_ps(dst.add(p * NR), v);
                }
            }
            WeightSrc::Mat { ptr, rs, cs: 1 } => {
                let w = ptr.offset(o as isize * rs + pc as isize);
                for p0 in (0..kc).step_by(16) {
                    let depth = (kc - p0).min(16);
                    let dm = ((1u32 << depth) - 1) as __mmask16;
                    let mut r = [_mm512_setzero_ps(); 16];
                    for (j, v) in r.iter_mut().enumerate().take(rows) {
                        *v = _mm512_maskz_loadu_ps(dm, w.offset(j as isize * rs).add(p0));
                    }
                    let t = crate::rows::transpose16(r);
                    for (q, v) in t.iter().enumerate().take(depth) {
                        _mm512_storeu_ps(dst.add((p0 + q) * NR), *v);
                    }
                }
            }
            WeightSrc::Mat { ptr, rs: 1, cs } => {
                let w = ptr.offset(o as isize + pc as isize * cs);
                for p in 0..kc {
                    let v = _mm512_maskz_loadu_ps(cm, w.offset(p as isize * cs));
                    _mm512_storeu_ps(dst.add(p * NR), v);
                }
            }
            WeightSrc::Mat { ptr, rs, cs } => {
                for p in 0..kc {
                    for j in 0..16 {
                        *dst.add(p * NR + j) = if j < rows {
                            *ptr.offset((o + j) as isize * rs + (pc + p) as isize * cs)
                        } else {
                            0.0
                        };
                    }
                }
            }
            WeightSrc::Flipped { ptr, m, kk } => {
                let idx = _mm512_mullo_epi32(
                    _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0),
                    _mm512_set1_epi32(kk as i32),
                );
                let (mut co, mut t) = (pc / kk, pc % kk);
                for p in 0..kc {
                    let base = ptr.add((co * m + o) * kk + kk - 1 - t);
                    let v = _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), cm, idx, base);
                    _mm512_storeu_ps(dst.add(p * NR), v);
                    t += 1;
                    if t == kk {
                        (co, t) = (co + 1, 0);
                    }
                }
            }
        }
    }
}

/// `ct[i, 0..16 NV] (+)= sum_p x[src[i] + offs[p]] panel[p, 0..16 NV]` for the tile's six
/// pixels `i` (`first`: overwrite, else accumulate); `ct` is the tile's block of
/// [`Acc`], rows `NR` apart. With `LIST`, the `kc` steps run the depth rows `rows[0..kc]`
/// (`p` above): those a border tile's pixels do not read from the padding ([`Borders`]).
///
/// # Safety
/// AVX-512F is available; every `x + src[i] + offs[p]` (and `rows` where `LIST`) is inside the
/// padded input; `panel` holds `kc x 16 NV` floats; `ct` the tile's accumulator block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn kernel_t<const NV: usize, const LIST: bool>(
    kc: usize,
    x: *const f32,
    src: *const usize,
    offs: *const usize,
    rows: *const u32,
    panel: *const f32,
    ct: *mut f32,
    first: bool,
) {
    unsafe {
        let bases: [*const f32; MR] = std::array::from_fn(|i| x.add(*src.add(i)));
        if !first {
            for i in 0..MR {
                for v in 0..NV {
                    _mm_prefetch::<_MM_HINT_T0>(ct.add(i * NR + 16 * v) as *const i8);
                }
            }
        }
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        let mut w = panel;
        for p in 0..kc {
            let (o, wp) = if LIST {
                let r = *rows.add(p) as usize;
                (*offs.add(r), panel.add(r * NR))
            } else {
                (*offs.add(p), w)
            };
            let mut wv = [_mm512_setzero_ps(); NV];
            for (v, r) in wv.iter_mut().enumerate() {
                *r = _mm512_load_ps(wp.add(16 * v));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let s = _mm512_set1_ps(*bases[i].add(o));
                for v in 0..NV {
                    row[v] = _mm512_fmadd_ps(s, wv[v], row[v]);
                }
            }
            w = w.add(NR);
        }
        for (i, row) in acc.iter().enumerate() {
            let r = ct.add(i * NR);
            for (v, a) in row.iter().enumerate() {
                let p = r.add(16 * v);
                let out = if first {
                    *a
                } else {
                    _mm512_add_ps(_mm512_load_ps(p), *a)
                };
                _mm512_store_ps(p, out);
            }
        }
    }
}

/// `y[b, o, q] = acc[slot(q), o - o0] + bias[o]` for the pixels `q0..q1` (counted over all
/// images; `slots[q - q0]`, or `q - q0` without) and channels `o0..o1` (`acc`'s channel 0
/// is channel `out.o0`), through 16x16 transposes of 16 pixels that start a cache line
/// where the planes allow (whole lines; `stream`: written with non-temporal stores, which
/// the caller fences).
///
/// # Safety
/// AVX-512F is available; `acc` holds the super-block's pixels `q0..q1`, `out` describes the
/// NCHW output those pixels and channels `..o1` are written to.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn store_nchw(
    acc: &Acc,
    slots: Option<&[usize]>,
    (q0, q1): (usize, usize),
    o1: usize,
    out: &Out,
    stream: bool,
) {
    unsafe {
        let slot = |q: usize| slots.map_or(q - q0, |s| s[q - q0]);
        let (l, m) = (out.l, out.m);
        let mut q = q0;
        while q < q1 {
            let b = q / l;
            let end = ((b + 1) * l).min(q1);
            for c0 in (out.o0..o1).step_by(16) {
                let oc = (o1 - c0).min(16);
                let cm = ((1u32 << oc) - 1) as __mmask16;
                let bv: [__m512; 16] = std::array::from_fn(|c| match out.bias {
                    Some(bs) if c < oc => _mm512_set1_ps(bs[c0 + c]),
                    _ => _mm512_setzero_ps(),
                });
                let mut p = q;
                while p < end {
                    let n = (end - p).min(16 - (p - b * l) % 16);
                    let mut r = [_mm512_setzero_ps(); 16];
                    for (j, v) in r.iter_mut().enumerate().take(n) {
                        *v = _mm512_maskz_loadu_ps(cm, acc.at(slot(p + j), c0 - out.o0));
                    }
                    let t = crate::rows::transpose16(r);
                    let qm = ((1u32 << n) - 1) as __mmask16;
                    for c in 0..oc {
                        let dst = out.y.add((b * m + c0 + c) * l + p - b * l);
                        if stream && n == 16 && (dst as usize).is_multiple_of(64) {
                            _mm512_stream_ps(dst, _mm512_add_ps(t[c], bv[c]));
                        } else {
                            _mm512_mask_storeu_ps(dst, qm, _mm512_add_ps(t[c], bv[c]));
                        }
                    }
                    p += n;
                }
            }
            q = end;
        }
    }
}
