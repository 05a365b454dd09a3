//! An AVX-512 f32 gemm: packed panels and an 8x48 register-blocked micro-kernel.
//!
//! matrixmultiply's AVX-512 sgemm kernel is 16x16 (one vector load and sixteen broadcasts per
//! sixteen FMAs), which is load-bound; 8x48 issues eleven loads per twenty-four FMAs. Only
//! reached behind runtime `avx512f` detection; tested against matrixmultiply.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::scratch;
use rayon::prelude::*;

pub(crate) const MR: usize = 8;
const NR: usize = 48;
pub(crate) const KC: usize = 192;
pub(crate) const MC: usize = 192;
const NC: usize = NR * 12;
/// A thread's share of a convolution's output from which the products write it past the
/// caches (non-temporal stores: [`sgemm_src_images`], and the channel-vector products of
/// [`crate::shift_gemm_t`]). At 8 MiB, 4x a core's 2 MiB L2, the share could not stay there
/// for the next op anyway, and the stores skip reading each line before writing it: A/B +5-10 %
/// on the 224x320 stem's forward (11.5 MiB shares) and +6-8 % on the 192->64 56x80 input
/// gradient (8.6 MiB), with the 224x320 first-order MAML++ iteration unchanged (3.77-4.13 s
/// against 3.89-4.11 s). Streaming every share instead made the 56x80 layers' products
/// +2-5 % faster but the 5x224x320 forward 7-35 % and the 128x160 MAML++ iteration 5-42 %
/// slower (three and two runs): the next op then read those outputs from memory, not from the
/// caches.
pub(crate) const STREAM_MIN_BYTES: usize = 8 << 20;

/// True when the AVX-512 path can run: the CPU has AVX-512F and `FURROW_ISA` allows it.
pub(crate) fn available() -> bool {
    crate::simd::Level::Avx512.supported()
}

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
unsafe fn pack_a(mc: usize, kc: usize, a: *const f32, rsa: isize, csa: isize, out: &mut [f32]) {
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
fn transpose8x16(r: [__m512; 8]) -> [__m512; 8] {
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
unsafe fn pack_a_scalar(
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

/// An im2col matrix seen without materialising it: row `r = (ci, ki, kj)`, column
/// `col = (b, oy, ox)` over `nb` images of `x` (`[nb, c_in, h, w]`).
#[derive(Clone, Copy)]
pub(crate) struct ConvView {
    /// Start of the images.
    pub x: *const f32,
    /// Convolution geometry (its `n` is ignored; columns may span several images).
    pub g: crate::conv::Conv2dGeom,
}

/// A stretch of im2col columns within one output row: image `b`, row `oy`, columns
/// `ox..ox+len`, landing at offset `t` of the destination.
#[derive(Clone, Copy)]
struct Run {
    b: usize,
    oy: usize,
    ox: usize,
    len: usize,
    t: usize,
}

/// Valid output ranges per kernel row (`ys[ki]`) and column (`xs[kj]`).
struct Ranges {
    ys: Vec<(usize, usize)>,
    xs: Vec<(usize, usize)>,
}

impl ConvView {
    /// Splits columns `col0..col0+len` into runs that stay within one output row.
    fn runs(&self, col0: usize, len: usize, out: &mut Vec<Run>) {
        out.clear();
        let (oh, ow) = (self.g.out_h(), self.g.out_w());
        let l = oh * ow;
        let (mut b, rem) = (col0 / l, col0 % l);
        let (mut oy, mut ox) = (rem / ow, rem % ow);
        let mut t = 0;
        while t < len {
            let run = (ow - ox).min(len - t);
            out.push(Run {
                b,
                oy,
                ox,
                len: run,
                t,
            });
            t += run;
            ox = 0;
            oy += 1;
            if oy == oh {
                oy = 0;
                b += 1;
            }
        }
    }

    fn ranges(&self) -> Ranges {
        let g = &self.g;
        let (oh, ow) = (g.out_h(), g.out_w());
        Ranges {
            ys: (0..g.kh)
                .map(|ki| crate::conv::valid_range(oh, g.h, g.stride, ki, g.pad))
                .collect(),
            xs: (0..g.kw)
                .map(|kj| crate::conv::valid_range(ow, g.w, g.stride, kj, g.pad))
                .collect(),
        }
    }

    /// Row `r` as `(ci, ki, kj)`.
    fn decode(&self, r: usize) -> (usize, usize, usize) {
        (
            r / (self.g.kw * self.g.kh),
            (r / self.g.kw) % self.g.kh,
            r % self.g.kw,
        )
    }

    /// `dst[t * ds] = cols[r, col0 + t]` for `t` in `0..len`.
    ///
    /// # Safety
    /// The view's source holds every column read: `col0 + len` at most the view's columns,
    /// `dst` valid for `len` writes `ds` apart.
    #[cfg(test)]
    unsafe fn fill(&self, r: usize, col0: usize, len: usize, dst: *mut f32, ds: usize) {
        unsafe {
            let mut runs = Vec::new();
            self.runs(col0, len, &mut runs);
            self.fill_runs(self.decode(r), &runs, &self.ranges(), dst, ds);
        }
    }

    /// `dst[(run.t + q) * ds] = cols[(ci, ki, kj), column of run at q]` over all runs.
    ///
    /// # Safety
    /// The view's source holds every run's columns, and `dst` is valid for each run's writes
    /// `ds` apart.
    #[inline]
    unsafe fn fill_runs(
        &self,
        (ci, ki, kj): (usize, usize, usize),
        runs: &[Run],
        rg: &Ranges,
        dst: *mut f32,
        ds: usize,
    ) {
        unsafe {
            let g = &self.g;
            let (x0, x1) = rg.xs[kj];
            let (y0, y1) = rg.ys[ki];
            for run in runs {
                let d = dst.add(run.t * ds);
                let (ox, n) = (run.ox, run.len);
                if run.oy < y0 || run.oy >= y1 {
                    for q in 0..n {
                        *d.add(q * ds) = 0.0;
                    }
                    continue;
                }
                let iy = run.oy * g.stride + ki - g.pad;
                let row = self.x.add(((run.b * g.c_in + ci) * g.h + iy) * g.w);
                let lo = x0.clamp(ox, ox + n);
                let hi = x1.clamp(lo, ox + n);
                for q in 0..lo - ox {
                    *d.add(q * ds) = 0.0;
                }
                if hi > lo {
                    // lo >= x0 here, so the input column is in range.
                    let src = row.add(lo * g.stride + kj - g.pad);
                    if ds == 1 && g.stride == 1 {
                        std::ptr::copy_nonoverlapping(src, d.add(lo - ox), hi - lo);
                    } else if ds == 1 && g.stride == 2 {
                        // Constant stride: the compiler turns this into vector shuffles.
                        let out = std::slice::from_raw_parts_mut(d.add(lo - ox), hi - lo);
                        let inp = std::slice::from_raw_parts(src, 2 * (hi - lo) - 1);
                        for (q, o) in out.iter_mut().enumerate() {
                            *o = inp[2 * q];
                        }
                    } else {
                        for q in 0..hi - lo {
                            *d.add((lo - ox + q) * ds) = *src.add(q * g.stride);
                        }
                    }
                }
                for q in hi - ox..n {
                    *d.add(q * ds) = 0.0;
                }
            }
        }
    }
}

impl ConvView {
    /// `dst[t] = cols[r, col0 + t]` for `t` in `0..len`, through [`Self::fill_runs_avx512`].
    ///
    /// # Safety
    /// As for [`Self::fill`] with `ds = 1`, and AVX-512F is available.
    #[cfg(test)]
    unsafe fn fill_avx512(&self, r: usize, col0: usize, len: usize, dst: *mut f32) {
        unsafe {
            let mut runs = Vec::new();
            self.runs(col0, len, &mut runs);
            self.fill_runs_avx512(self.decode(r), &runs, &self.ranges(), dst);
        }
    }

    /// [`Self::fill_runs`] with `ds = 1`, vectorised with masked loads for strides 1 and 2
    /// (other strides fall back to the scalar fill). Padding lanes are loaded as zero, so no
    /// input outside the valid range is read.
    ///
    /// # Safety
    /// As for [`Self::fill_runs`] with `ds = 1`, and AVX-512F is available.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn fill_runs_avx512(
        &self,
        (ci, ki, kj): (usize, usize, usize),
        runs: &[Run],
        rg: &Ranges,
        dst: *mut f32,
    ) {
        unsafe {
            let g = &self.g;
            if g.stride > 2 {
                return self.fill_runs((ci, ki, kj), runs, rg, dst, 1);
            }
            let (x0, x1) = rg.xs[kj];
            let (y0, y1) = rg.ys[ki];
            // Even source lanes 0, 2, .., 30 of two concatenated vectors.
            let even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
            let zero = _mm512_setzero_ps();
            // Bits lo..hi of a 16-lane mask (clipped to 0..16).
            let bits = |lo: usize, hi: usize| -> u32 {
                let (lo, hi) = (lo.min(16), hi.min(16));
                if hi <= lo {
                    0
                } else {
                    ((1u32 << hi) - 1) & !((1u32 << lo) - 1)
                }
            };
            for run in runs {
                let d = dst.add(run.t);
                let (ox, n) = (run.ox, run.len);
                if run.oy < y0 || run.oy >= y1 {
                    for c in (0..n).step_by(16) {
                        _mm512_mask_storeu_ps(d.add(c), bits(0, n - c) as __mmask16, zero);
                    }
                    continue;
                }
                let iy = run.oy * g.stride + ki - g.pad;
                let row = self.x.add(((run.b * g.c_in + ci) * g.h + iy) * g.w);
                // Valid lanes q: ox + q in x0..x1.
                let qlo = x0.saturating_sub(ox).min(n);
                let qhi = x1.saturating_sub(ox).min(n).max(qlo);
                // Input column of lane q is base + q * stride (may start left of the row).
                let base = (ox * g.stride + kj) as isize - g.pad as isize;
                for c in (0..n).step_by(16) {
                    let sm = bits(0, n - c) as __mmask16;
                    let lm = bits(qlo.saturating_sub(c), qhi.saturating_sub(c));
                    let v = if lm == 0 {
                        zero
                    } else if g.stride == 1 {
                        _mm512_maskz_loadu_ps(
                            lm as __mmask16,
                            row.wrapping_offset(base + c as isize),
                        )
                    } else {
                        // Spread lane bits to the even source positions of 32 inputs.
                        let mut m = lm;
                        m = (m | (m << 8)) & 0x00ff_00ff;
                        m = (m | (m << 4)) & 0x0f0f_0f0f;
                        m = (m | (m << 2)) & 0x3333_3333;
                        m = (m | (m << 1)) & 0x5555_5555;
                        let src = row.wrapping_offset(base + 2 * c as isize);
                        let lo = _mm512_maskz_loadu_ps(m as __mmask16, src);
                        let hi =
                            _mm512_maskz_loadu_ps((m >> 16) as __mmask16, src.wrapping_add(16));
                        _mm512_permutex2var_ps(lo, even, hi)
                    };
                    _mm512_mask_storeu_ps(d.add(c), sm, v);
                }
            }
        }
    }
}

impl ConvView {
    /// Pushes the cache lines of the input that im2col rows `r0..r1`, columns `c0..c1` read.
    fn input_lines(
        &self,
        (r0, r1): (usize, usize),
        (c0, c1): (usize, usize),
        out: &mut Vec<usize>,
    ) {
        let g = &self.g;
        let (oh, ow) = (g.out_h(), g.out_w());
        let l = oh * ow;
        if r1 <= r0 || c1 <= c0 || l == 0 {
            return;
        }
        let (ci0, ci1) = (self.decode(r0).0, self.decode(r1 - 1).0);
        let (b0, b1) = (c0 / l, (c1 - 1) / l);
        for b in b0..=b1 {
            let oy0 = if b == b0 { (c0 % l) / ow } else { 0 };
            let oy1 = if b == b1 { ((c1 - 1) % l) / ow } else { oh - 1 };
            let iy0 = (oy0 * g.stride).saturating_sub(g.pad);
            let iy1 = (oy1 * g.stride + g.kh).saturating_sub(g.pad).min(g.h);
            for ci in ci0..=ci1 {
                let plane = self.x.wrapping_add((b * g.c_in + ci) * g.h * g.w) as usize;
                push_lines(out, plane + iy0 * g.w * 4, plane + iy1 * g.w * 4);
            }
        }
    }
}

/// Appends the cache lines (their start addresses) of the bytes `lo..hi`.
pub(crate) fn push_lines(out: &mut Vec<usize>, lo: usize, hi: usize) {
    out.extend((lo / 64..hi.div_ceil(64)).map(|l| l * 64));
}

/// Software prefetches (into L2) for the next packing or copying step, spread over the kernel
/// calls of the current one (the packers gather from many short, strided streams the hardware
/// prefetcher does not follow; one burst per step queued behind itself).
pub(crate) struct Prefetch {
    /// The cache lines (addresses) to prefetch, in order.
    pub(crate) lines: Vec<usize>,
    pos: usize,
    per_call: usize,
}

impl Prefetch {
    /// An empty queue.
    pub(crate) fn new() -> Self {
        Prefetch {
            lines: Vec::new(),
            pos: 0,
            per_call: 0,
        }
    }

    /// Starts a new batch (the lines now in `lines`) to be issued over `calls` kernel calls.
    pub(crate) fn reset(&mut self, calls: usize) {
        self.pos = 0;
        self.per_call = self.lines.len().div_ceil(calls.max(1));
    }

    /// Issues the next few prefetches of the batch.
    #[inline]
    pub(crate) fn issue(&mut self) {
        let end = (self.pos + self.per_call).min(self.lines.len());
        for &a in &self.lines[self.pos..end] {
            // SAFETY: prefetches never fault; the address is only a hint.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                _mm_prefetch::<_MM_HINT_T1>(a as *const i8)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = a;
        }
        self.pos = end;
    }
}

/// A matrix whose row `r` is a stretch of `x` starting at `offs[r]`, read over columns grouped
/// in images: column `j` is `x[(j / img_cols) * img_stride + j % img_cols + offs[r]]`.
///
/// A stride-1 convolution over a zero-padded input is this view with row `(ci, ki, kj)` at
/// offset `ci * hp * wp + ki * wp + kj`, so packing it is a plain copy (no bounds, no masks
/// but the panel edge).
#[derive(Clone, Copy)]
pub(crate) struct ShiftView {
    /// Start of the (padded) images.
    pub x: *const f32,
    /// Offset of each row, `rows` of them.
    pub offs: *const usize,
    /// Number of rows.
    pub rows: usize,
    /// Columns per image.
    pub img_cols: usize,
    /// Distance between images in `x`.
    pub img_stride: usize,
    /// Columns per output row: the image's columns are rows of `row_len` at a source
    /// distance of `pitch` (equal for a wide view, whose image columns are contiguous).
    pub row_len: usize,
    /// Source distance between output rows.
    pub pitch: usize,
}

// SAFETY: the pointers are only read, and callers keep the data alive for the call.
unsafe impl Send for ShiftView {}
unsafe impl Sync for ShiftView {}

impl ShiftView {
    /// Splits columns `col0..col0+len` into source-contiguous stretches (at image boundaries,
    /// and at output-row boundaries when `row_len < pitch`): `(t, source offset, length)`.
    fn segments(&self, col0: usize, len: usize, out: &mut Vec<(usize, usize, usize)>) {
        out.clear();
        let (mut b, mut rem) = (col0 / self.img_cols, col0 % self.img_cols);
        let mut t = 0;
        while t < len {
            let (oy, ox) = (rem / self.row_len, rem % self.row_len);
            let avail = if self.row_len == self.pitch {
                self.img_cols - rem
            } else {
                self.row_len - ox
            };
            let n = avail.min(len - t);
            out.push((t, b * self.img_stride + oy * self.pitch + ox, n));
            t += n;
            rem += n;
            if rem == self.img_cols {
                rem = 0;
                b += 1;
            }
        }
    }

    /// Panics (naming `caller`) unless this is an exact view of depth `k`: whole output rows
    /// of `row_len` columns at source distance `pitch >= row_len`.
    pub(crate) fn check_exact(&self, k: usize, caller: &str) {
        assert!(
            self.rows == k
                && self.row_len > 0
                && self.row_len <= self.pitch
                && self.img_cols.is_multiple_of(self.row_len),
            "{caller}: view of {} rows, row_len {}, pitch {}, {} columns per image, for depth {k}",
            self.rows,
            self.row_len,
            self.pitch,
            self.img_cols
        );
    }

    /// Offset of row `r`.
    ///
    /// # Safety
    /// `r` is below the view's row count (`offs` holds that many offsets).
    #[inline]
    pub(crate) unsafe fn off(&self, r: usize) -> usize {
        unsafe {
            debug_assert!(r < self.rows);
            *self.offs.add(r)
        }
    }
}

/// `dst[0..n] = src[0..n]` in 16-lane vectors, the tail masked (nothing past `n` is touched).
///
/// # Safety
/// AVX-512F is available; `src` is valid for `n` reads and `dst` for `n` writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn copy_f32(src: *const f32, dst: *mut f32, n: usize) {
    unsafe {
        let mut c = 0;
        while c + 16 <= n {
            _mm512_storeu_ps(dst.add(c), _mm512_loadu_ps(src.add(c)));
            c += 16;
        }
        if c < n {
            let m = ((1u32 << (n - c)) - 1) as __mmask16;
            _mm512_mask_storeu_ps(dst.add(c), m, _mm512_maskz_loadu_ps(m, src.add(c)));
        }
    }
}

/// Where the `b` operand of a product comes from.
#[derive(Clone, Copy)]
pub(crate) enum BSrc {
    /// A strided matrix `b[p, j] = ptr[p * rs + j * cs]`.
    Mat {
        ptr: *const f32,
        rs: isize,
        cs: isize,
    },
    /// `b = cols^T` (`[nb oh ow, c_in kh kw]`), the weight gradient's right operand.
    ColsT(ConvView),
    /// `b` = the shifted view (`[rows, columns]`).
    Shift(ShiftView),
    /// `b` = the shifted view transposed (`[columns, rows]`).
    ShiftT(ShiftView),
}

// SAFETY: the pointers are only read, and callers keep the data alive for the call.
unsafe impl Send for BSrc {}
unsafe impl Sync for BSrc {}

/// The im2col row after `(ci, ki, kj)`.
#[inline]
fn next_row(
    (ci, ki, kj): (usize, usize, usize),
    g: &crate::conv::Conv2dGeom,
) -> (usize, usize, usize) {
    if kj + 1 < g.kw {
        (ci, ki, kj + 1)
    } else if ki + 1 < g.kh {
        (ci, ki + 1, 0)
    } else {
        (ci + 1, 0, 0)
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
unsafe fn pack_b(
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
                    // and pixel, stored in place. (Copying the rows out and transposing them
                    // was 19 % of a 16x20 weight gradient; A/B the gathers gained 2-8 % on the
                    // 7x10-16x20 layers.)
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
unsafe fn transpose_rows_into_panel(rows: &[f32], kc: usize, panel: &mut [f32]) {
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

/// [`kernel`] over the first `NV` 16-column vectors of the panel (`nr <= 16 NV`).
///
/// # Safety
/// As for [`kernel`], with `nr <= 16 NV`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_nv<const NV: usize>(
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

/// Rows per call of [`kernel_rows`].
const RR: usize = 6;
/// Columns per call of [`kernel_rows`] (four vectors).
const RN: usize = 64;
/// Depth per packed block of [`shift_rows_gemm`] (its `b` panel, `RKC x RN`, stays in L1).
const RKC: usize = 128;

/// Columns of a strip of the AVX2 row-pointer kernel ([`kernel_rows_avx2`]), which the AVX2
/// packing lays out contiguously: `RKC_AVX2` rows of 16 floats. (With the strips inside
/// 64-float panel rows, a strip's lines were 256 bytes apart and fell into a quarter of L1's
/// sets, 128 lines for its 147-256. A/B on a 2-core EPYC, in-process pair medians of 8 and
/// 10, both orders: 0.94x and 0.94x the time on the 128->256 28x40 stride-2 weight gradient,
/// 0.96-1.0x on the 64->128 32x40 and 56x80 ones and the 128x160 and 224x320 stems. Pairs of
/// 5-call medians alternated ten times inside the furrow binary, both orders: 0.88x and 0.93x
/// on the 28x40 one, 0.94-0.95x and 0.95-0.96x on the 32x40 and 56x80 ones, 0.96-0.98x on the
/// stems, 0.97x on the 1x1 stride-2 56x80 and 28x40 weight gradients.)
const STRIP: usize = 16;

/// [`RKC`] on AVX2: the kernels there run strip by strip over all rows, so only a strip of
/// the panel (`RKC_AVX2 x 16` floats, 16 KiB) and a tile's six rows need to stay in L1. (A/B
/// on a 2-core EPYC, Zen 3 with 32 KiB L1, in-process pair medians of 10: 256 against 128
/// +13-28 % on the 64->64 32x40 and 56x80, 192->64 56x80 and 128->128 28x40 weight
/// gradients, within +-4 % on six others; 384 and 512 against 256 -5 to -21 % on those
/// four, +8-11 % on the 224x320 stem.)
const RKC_AVX2: usize = 256;

/// `c[i, 0..nr] += sum_p rows[i][p] * b[p * RN + 0..nr]` for `i < mr`: the `a` operand read
/// straight from `RR` row pointers (unit stride along the depth), no packing.
///
/// # Safety
/// AVX-512F is available; each of the `mr` row pointers is valid for `kc` reads, `b` for `kc x
/// RN`, `c` for `mr x nr` at its row stride.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn kernel_rows(
    kc: usize,
    rows: &[*const f32; RR],
    b: *const f32,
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
                _mm512_loadu_ps(b.add(16)),
                _mm512_loadu_ps(b.add(32)),
                _mm512_loadu_ps(b.add(48)),
            ];
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*rows[i].add(p));
                for v in 0..4 {
                    row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
                }
            }
            b = b.add(RN);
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
unsafe fn kernel_rows_avx2(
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
unsafe fn kernel_rows_scalar(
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

/// The `a` operand of [`shift_rows_gemm`]: `m` rows over the view's wide columns.
#[derive(Clone, Copy)]
pub(crate) enum RowsA {
    /// Row-major `[m, nimg * img_cols]`, zero at the garbage columns (AVX-512).
    Wide(*const f32),
    /// The output gradient itself, NCHW `[nimg, m, oh, ow]` (`oh = img_cols / pitch`): wide
    /// column `oy * pitch + ox` of row `i` is `(i, oy, ox)` for `ox < ow`, zero past it, so
    /// no wide copy is made (on AVX2 and the scalar level).
    Nchw {
        /// Start of the first image.
        ptr: *const f32,
        /// Output row length.
        ow: usize,
    },
}

// SAFETY: the pointers are only read, and callers keep the data alive for the call.
unsafe impl Send for RowsA {}
unsafe impl Sync for RowsA {}

/// [`pack_rows_b_nchw`] on AVX2, with each panel's four 16-column strips one after another
/// (`rkc x STRIP` floats each, see [`STRIP`]): eight rows by eight columns at a time through
/// an 8x8 register transpose where all eight columns are inside an output row, column by
/// column elsewhere (the same values). (A/B against the scalar packing on a 2-core EPYC, pair
/// medians of 10-14: +3-12 % on six 3x3 weight gradients, +17 % and +32 % on the 224x320
/// and 128x160 stems: the scalar one, with its stores 256 bytes apart, was 10 % of the
/// 64->64 56x80 layer's samples.)
///
/// # Safety
/// As for [`pack_rows_b_nchw`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn pack_rows_b_nchw_avx2(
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
                        for (u, v) in crate::shift_gemm_t::transpose8(r).iter().enumerate() {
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

/// [`pack_rows_b`] in plain Rust from an NCHW image `(ptr, l, ow, pitch)` (`[m, l]`, rows of
/// `ow`): wide columns `pc..pc + kc` (of `pitch` per output row), zero at `ox >= ow`, in
/// panels `rkc` deep.
///
/// # Safety
/// The image holds `m` rows of `l` floats; `bp` holds the panels of `kc` wide columns.
#[cfg(target_arch = "x86_64")]
unsafe fn pack_rows_b_nchw(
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
/// rows over all `nimg` images; `a` is [`RowsA::Wide`] (`m * nimg * img_cols` elements) on
/// AVX-512 and [`RowsA::Nchw`] (`nimg * m * oh * ow`) elsewhere; `ct` holds `rows * m`.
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
            let shares = &shares;
            assert!(
                matches!(a, RowsA::Wide(_)) == (level == Level::Avx512),
                "shift_rows_gemm: wide rows are for AVX-512, NCHW ones for the other levels"
            );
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
                    match a {
                        RowsA::Wide(a) => pack_rows_b(a.add(img * ic + pc), lda, m, kc, &mut bp),
                        RowsA::Nchw { ptr, ow } => {
                            let l = ic / vv.pitch * ow;
                            let src = (ptr.add(img * m * l), l, ow, vv.pitch);
                            if level == Level::Avx2Fma {
                                pack_rows_b_nchw_avx2(src, m, (pc, kc, rkc), &mut bp)
                            } else {
                                pack_rows_b_nchw(src, m, (pc, kc, rkc), &mut bp)
                            }
                        }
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
                                    kernel_rows(kc, &row_ptrs(rg), b, c, m, RR.min(rows - rg), nr);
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
fn depth_shares(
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

/// `bp[q][p][c] = a[(q RN + c) * lda + p]` for `p < kc` (zero for rows `>= m`): `RN`-column
/// panels of `a^T`, through 16x16 register transposes.
///
/// # Safety
/// AVX-512F is available; `a` holds `m` rows `lda` apart of at least `kc` floats; `bp` holds
/// the panels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_rows_b(a: *const f32, lda: usize, m: usize, kc: usize, bp: &mut [f32]) {
    unsafe {
        let m_pad = m.next_multiple_of(RN);
        assert!(
            bp.len() >= m_pad * RKC && kc <= RKC,
            "pack_rows_b: panel too small"
        );
        let dst = bp.as_mut_ptr();
        for i0 in (0..m_pad).step_by(16) {
            let (q, c0) = (i0 / RN, i0 % RN);
            let panel = dst.add(q * RKC * RN + c0);
            for p0 in (0..kc).step_by(16) {
                let w = 16.min(kc - p0);
                let lm = ((1u32 << w) - 1) as __mmask16;
                let mut r = [_mm512_setzero_ps(); 16];
                for (i, ri) in r.iter_mut().enumerate() {
                    if i0 + i < m {
                        *ri = _mm512_maskz_loadu_ps(lm, a.add((i0 + i) * lda + p0));
                    }
                }
                let r = transpose16(r);
                for (p, rp) in r.iter().enumerate().take(w) {
                    _mm512_storeu_ps(panel.add((p0 + p) * RN), *rp);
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

/// Single-threaded `c = alpha a b + beta c` with `c` row-major (row stride `rsc`); `stream`:
/// written with non-temporal stores where `beta` is 0 and `k` is one depth block.
///
/// # Safety
/// AVX-512F is available; `a`, `b` and `c` describe valid `m x k`, `k x n` and `m x n` operands
/// at their strides, `c` aliasing neither.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn sgemm_st(
    m: usize,
    k: (usize, usize),
    n: (usize, usize),
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: &BSrc,
    beta: f32,
    c: *mut f32,
    rsc: usize,
    pre: Option<PackedA>,
    stream: bool,
) {
    unsafe {
        let (j_begin, j_end) = n;
        let (k_begin, k_end) = k;
        // Column blocks of (nearly) equal width, so no thin last block repeats the a packing.
        let ncols = j_end - j_begin;
        let nc_step = ncols
            .div_ceil(ncols.div_ceil(NC))
            .next_multiple_of(NR)
            .min(NC);
        // Packing buffers sized to the problem, so small products do not pay for full blocks.
        let kmax = KC.min(k_end - k_begin);
        // Pooled (dirty) buffers: the packing writes every element a kernel reads, padding
        // included, so no zero fill is needed.
        let mut pa = if pre.is_some() {
            scratch::Buf::default()
        } else {
            scratch::take(MC.min(m.next_multiple_of(MR)) * kmax)
        };
        let mut pb = scratch::take(kmax * nc_step.min(ncols.next_multiple_of(NR)));
        let mut tbuf = if matches!(b, BSrc::ColsT(_)) {
            scratch::take(NR * kmax)
        } else {
            scratch::Buf::default()
        };
        // Steps in loop order: (jc, pc, ic); the last row block's kernels prefetch the input lines
        // the next b block gathers.
        let mut pf = Prefetch::new();
        let mut b_lines = Vec::new();
        let stream = stream && beta == 0.0 && k_end - k_begin <= KC;
        let next_b = |jc: usize, pc: usize| -> Option<(usize, usize)> {
            if pc + KC < k_end {
                Some((jc, pc + KC))
            } else if jc + nc_step < j_end {
                Some((jc + nc_step, k_begin))
            } else {
                None
            }
        };
        for jc in (j_begin..j_end).step_by(nc_step) {
            let nc = nc_step.min(j_end - jc);
            for pc in (k_begin..k_end).step_by(KC) {
                let kc = KC.min(k_end - pc);
                let beta_eff = if pc == k_begin { beta } else { 1.0 };
                pack_b(b, pc, kc, jc, nc, &mut pb, &mut tbuf);
                // Input lines of the next b block (only the im2col views gather).
                b_lines.clear();
                if let Some((jn, pn)) = next_b(jc, pc) {
                    let (kn, nn) = (KC.min(k_end - pn), nc_step.min(j_end - jn));
                    match *b {
                        // Contiguous streams: the hardware prefetcher follows them.
                        BSrc::Mat { .. } | BSrc::Shift(_) | BSrc::ShiftT(_) => {}
                        BSrc::ColsT(v) => v.input_lines((jn, jn + nn), (pn, pn + kn), &mut b_lines),
                    }
                }
                for ic in (0..m).step_by(MC) {
                    let mc = MC.min(m - ic);
                    // Panels of this row block: prepacked for the whole product, or packed now.
                    let pa_blk: *const f32 = match pre {
                        Some(pk) => pk.block(pc, kc, pk.row0 + ic),
                        None => {
                            pack_a(
                                mc,
                                kc,
                                a.offset(ic as isize * rsa + pc as isize * csa),
                                rsa,
                                csa,
                                &mut pa,
                            );
                            pa.as_ptr()
                        }
                    };
                    // (No hints for the next a block: A/B, dropping them gained 1-4 % on 9 of 10
                    // small-map products that packed a per block, lost 3 % on the tenth, and changed
                    // nothing elsewhere.)
                    pf.lines.clear();
                    if ic + MC >= m {
                        pf.lines.append(&mut b_lines);
                    }
                    pf.reset(mc.div_ceil(MR) * nc.div_ceil(NR));
                    for jr in (0..nc).step_by(NR) {
                        let bp = pb.as_ptr().add((jr / NR) * kc * NR);
                        for ir in (0..mc).step_by(MR) {
                            let ap = pa_blk.add((ir / MR) * kc * MR);
                            let cp = c.add((ic + ir) * rsc + jc + jr);
                            pf.issue();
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
                                stream,
                            );
                        }
                    }
                }
            }
        }
        if stream {
            _mm_sfence();
        }
        scratch::give(pa);
        scratch::give(pb);
        scratch::give(tbuf);
    }
}

/// `c += p` for each `c.len()`-long part `p` of `partials` (threads' partial sums), in
/// parallel; the pooled buffer goes back afterwards.
fn add_partials(c: &mut [f32], partials: scratch::Buf) {
    for part in partials.chunks_exact(c.len().max(1)) {
        c.par_chunks_mut(1 << 14)
            .zip(part.par_chunks(1 << 14))
            .for_each(|(o, p)| o.iter_mut().zip(p).for_each(|(o, v)| *o += *v));
    }
    scratch::give(partials);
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
    unsafe {
        sgemm_src(
            m,
            k,
            n,
            alpha,
            a,
            rsa,
            csa,
            &BSrc::Mat {
                ptr: b,
                rs: rsb,
                cs: csb,
            },
            beta,
            c,
        )
    }
}

/// [`sgemm`] with the `b` operand given by a [`BSrc`] (a matrix or an implicit im2col view).
///
/// # Safety
/// As [`sgemm`]; a [`ConvView`] must point at `nb` whole images whose columns cover `0..n`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_src(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: &BSrc,
    beta: f32,
    c: *mut f32,
) {
    unsafe {
        #[cfg(target_arch = "x86_64")]
        {
            let threads = rayon::current_num_threads();
            let work = m * n * k;
            let (ap, cp) = (a as usize, c as usize);
            // Pack a once for all threads when each of them walks several column blocks (so the
            // per-block packing would repeat it).
            let pre = |cols: usize, packed: &mut scratch::Buf| -> Option<PackedA> {
                // SAFETY: a describes an m x k matrix (the caller's contract).
                if cols > NC {
                    *packed = prepack_a(m, k, a, rsa, csa);
                    Some(PackedA {
                        ptr: packed.as_ptr(),
                        m_pad: m.next_multiple_of(MR),
                        row0: 0,
                    })
                } else {
                    None
                }
            };
            let mut buf = scratch::Buf::default();
            if threads <= 1 || work < (1 << 18) {
                let pk = pre(n, &mut buf);
                sgemm_st(
                    m,
                    (0, k),
                    (0, n),
                    alpha,
                    a,
                    rsa,
                    csa,
                    b,
                    beta,
                    c,
                    n,
                    pk,
                    false,
                );
            } else if k >= 4 * m.max(n) {
                // Reduction-heavy (weight gradients): split the depth, each thread packs only its
                // share of b; partial products are summed afterwards.
                let kp = k.div_ceil(threads).next_multiple_of(KC).min(k);
                let parts = k.div_ceil(kp);
                // Overwritten by the beta-0 products below.
                let mut partial = scratch::take((parts - 1) * m * n);
                let pp = partial.as_mut_ptr() as usize;
                (0..parts).into_par_iter().for_each(|t| {
                    let k0 = t * kp;
                    let k1 = (k0 + kp).min(k);
                    let (cc, bb) = if t == 0 {
                        (cp as *mut f32, beta)
                    } else {
                        ((pp as *mut f32).add((t - 1) * m * n), 0.0)
                    };
                    // SAFETY: each part writes its own output (c or its partial buffer).
                    sgemm_st(
                        m,
                        (k0, k1),
                        (0, n),
                        alpha,
                        ap as *const f32,
                        rsa,
                        csa,
                        b,
                        bb,
                        cc,
                        n,
                        None,
                        false,
                    )
                });
                add_partials(std::slice::from_raw_parts_mut(c, m * n), partial);
            } else if n >= 2 * m || m < 2 * MR {
                let cols = n.div_ceil(threads).next_multiple_of(NR).min(n);
                let pk = pre(cols, &mut buf);
                (0..n.div_ceil(cols)).into_par_iter().for_each(|bi| {
                    let j0 = bi * cols;
                    let j1 = (j0 + cols).min(n);
                    // SAFETY: disjoint column ranges of c.
                    sgemm_st(
                        m,
                        (0, k),
                        (j0, j1),
                        alpha,
                        ap as *const f32,
                        rsa,
                        csa,
                        b,
                        beta,
                        cp as *mut f32,
                        n,
                        pk,
                        false,
                    )
                });
            } else {
                let rows = m.div_ceil(threads).next_multiple_of(MR).min(m);
                let pk = pre(n, &mut buf);
                (0..m.div_ceil(rows)).into_par_iter().for_each(|bi| {
                    let i0 = bi * rows;
                    let mr = rows.min(m - i0);
                    // SAFETY: disjoint row ranges of c; a offset by its row stride.
                    sgemm_st(
                        mr,
                        (0, k),
                        (0, n),
                        alpha,
                        (ap as *const f32).offset(i0 as isize * rsa),
                        rsa,
                        csa,
                        b,
                        beta,
                        (cp as *mut f32).add(i0 * n),
                        n,
                        pk.map(|p| PackedA { row0: i0, ..p }),
                        false,
                    )
                });
            }
            scratch::give(buf);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (m, k, n, alpha, a, rsa, csa, b, beta, c);
            unreachable!("sgemm_avx512 called without AVX-512");
        }
    }
}

/// As [`sgemm_src`] with `alpha` 1 for `n = nb l` columns that are `nb` images of `l`
/// pixels, written straight into the NCHW output `y` (`[nb, m, l]`: column `b l + q` of row
/// `i` at `y[(b m + i) l + q]`), so no group buffer is copied out afterwards. The columns
/// split evenly between the threads, each share cut at image ends.
///
/// With `beta` 0 and `k` within one depth block, a thread whose share of `y` is at least
/// `stream_min_bytes` writes it with non-temporal stores ([`STREAM_MIN_BYTES`] is the
/// convolutions' choice); the results are the same either way.
///
/// # Safety
/// As [`sgemm_src`]; `y` holds `nb m l` elements.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_src_images(
    m: usize,
    k: usize,
    (nb, l): (usize, usize),
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: &BSrc,
    beta: f32,
    y: *mut f32,
    stream_min_bytes: usize,
) {
    unsafe {
        #[cfg(target_arch = "x86_64")]
        {
            let n = nb * l;
            if n == 0 || m == 0 {
                return;
            }
            let threads = rayon::current_num_threads().max(1);
            let cols = n.div_ceil(threads).next_multiple_of(NR).min(n);
            let mut buf = scratch::Buf::default();
            let pk = (cols > NC).then(|| {
                buf = prepack_a(m, k, a, rsa, csa);
                PackedA {
                    ptr: buf.as_ptr(),
                    m_pad: m.next_multiple_of(MR),
                    row0: 0,
                }
            });
            let (ap, yp) = (a as usize, y as usize);
            let stream = m * cols * size_of::<f32>() >= stream_min_bytes;
            (0..n.div_ceil(cols)).into_par_iter().for_each(|bi| {
                let (mut j, j1) = (bi * cols, ((bi + 1) * cols).min(n));
                while j < j1 {
                    let img = j / l;
                    let e = j1.min((img + 1) * l);
                    // Column j of image img lands at y[img m l + (j - img l)] of row 0: c is
                    // placed so that c + j is there, with rows l apart.
                    let c = (yp as *mut f32).add(img * (m - 1) * l);
                    // SAFETY: disjoint column ranges of disjoint images' planes.
                    sgemm_st(
                        m,
                        (0, k),
                        (j, e),
                        1.0,
                        ap as *const f32,
                        rsa,
                        csa,
                        b,
                        beta,
                        c,
                        l,
                        pk,
                        stream,
                    );
                    j = e;
                }
            });
            scratch::give(buf);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (m, k, nb, l, a, rsa, csa, b, beta, y);
            unreachable!("sgemm_src_images called without AVX-512");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::Conv2dGeom;
    use crate::simd::{testing, Level};

    #[test]
    fn shift_view_segments_split_at_rows_and_images() {
        let offs = [0usize];
        let v = |row_len, pitch, img_cols| ShiftView {
            x: std::ptr::null(),
            offs: offs.as_ptr(),
            rows: 1,
            img_cols,
            img_stride: 100,
            row_len,
            pitch,
        };
        let mut out = Vec::new();
        // Exact view: 2 rows of 3 columns at pitch 5 per image.
        v(3, 5, 6).segments(2, 7, &mut out);
        assert_eq!(out, [(0, 2, 1), (1, 5, 3), (4, 100, 3)]);
        // Wide view: an image's columns are one stretch.
        v(5, 5, 10).segments(3, 12, &mut out);
        assert_eq!(out, [(0, 3, 7), (7, 100, 5)]);
    }

    /// A square-kernel geometry with one output channel (the im2col views ignore `c_out`).
    fn square(
        n: usize,
        c_in: usize,
        h: usize,
        w: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Conv2dGeom {
        Conv2dGeom {
            n,
            c_in,
            h,
            w,
            c_out: 1,
            kh: k,
            kw: k,
            stride,
            pad,
        }
    }

    #[test]
    fn image_blocked_products_match_a_naive_product() {
        if !testing::runs_at(Level::Avx512) {
            return;
        }
        // Images whose pixels are not whole 48-column tiles, shares cut inside an image,
        // one image, enough columns per share for the prepacked a (over NC), and images of
        // whole vectors (streamed stores where aligned; not at depth 300, two depth blocks).
        for (m, k, nb, l, beta) in [
            (20, 30, 3, 101, 0.0),
            (64, 147, 5, 700, 1.0),
            (9, 5, 1, 50, 1.0),
            (16, 40, 2, 2 * NC + 7, 0.0),
            (64, 147, 3, 1280, 0.0),
            (24, 300, 2, 2 * NC, 0.0),
        ] {
            let n = nb * l;
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
            let bm: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 * 0.25).collect();
            let y0: Vec<f32> = (0..nb * m * l).map(|i| (i % 3) as f32).collect();
            let b = BSrc::Mat {
                ptr: bm.as_ptr(),
                rs: n as isize,
                cs: 1,
            };
            let run = |stream_min_bytes: usize, off: usize| {
                let mut yb = crate::Aligned::filled(nb * m * l + 16, 0.0f32, 1 << 14);
                yb[off..off + nb * m * l].copy_from_slice(&y0);
                // SAFETY: AVX-512 checked above; a is m x k, b k x n, yb[off..] nb x m x l.
                unsafe {
                    sgemm_src_images(
                        m,
                        k,
                        (nb, l),
                        a.as_ptr(),
                        k as isize,
                        1,
                        &b,
                        beta,
                        yb.as_mut_ptr().add(off),
                        stream_min_bytes,
                    )
                };
                yb[off..off + nb * m * l].to_vec()
            };
            let y = run(usize::MAX, 0);
            // Streamed stores (aligned, and misaligned where they fall back to plain ones)
            // write the same values.
            for off in [0, 1] {
                assert!(
                    run(0, off) == y,
                    "{m}x{k}x{nb}x{l}: streamed at offset {off} differs"
                );
            }
            for img in 0..nb {
                for i in 0..m {
                    for q in 0..l {
                        let j = img * l + q;
                        let at = (img * m + i) * l + q;
                        let want = (0..k).map(|p| a[i * k + p] * bm[p * n + j]).sum::<f32>()
                            + beta * y0[at];
                        assert!(
                            (y[at] - want).abs() <= 1e-3 * (1.0 + want.abs()),
                            "{m}x{k}x{nb}x{l}: y[{img}, {i}, {q}] = {}, want {want}",
                            y[at]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn depth_shares_are_even_and_cover_every_column_once() {
        for (nimg, ic, threads) in [
            (5, 294, 2),
            (5, 4592, 2),
            (1, 100, 2),
            (3, 129, 3),
            (2, 7, 1),
        ] {
            for rkc in [RKC, RKC_AVX2] {
                let shares = depth_shares(nimg, ic, threads, rkc);
                let mut seen = vec![0u32; nimg * ic];
                for share in &shares {
                    let cols: usize = share.iter().map(|b| b.2).sum();
                    assert!(
                        cols.abs_diff(nimg * ic / threads) <= 1,
                        "{nimg}x{ic}/{threads}: {cols}"
                    );
                    for &(img, pc, kc) in share {
                        assert!(
                            kc > 0 && kc <= rkc && pc + kc <= ic,
                            "{nimg}x{ic}: block {pc}+{kc}"
                        );
                        for c in pc..pc + kc {
                            seen[img * ic + c] += 1;
                        }
                    }
                }
                assert!(
                    seen.iter().all(|&n| n == 1),
                    "{nimg}x{ic}/{threads}: columns not covered once"
                );
            }
        }
    }

    #[test]
    fn transpose_matches_scalar() {
        if !testing::runs_at(Level::Avx512) {
            return;
        }
        for kc in [1, 5, 16, 17, 40, 256] {
            let rows: Vec<f32> = (0..NR * kc).map(|i| i as f32).collect();
            let mut panel = vec![-1.0f32; NR * kc];
            // SAFETY: AVX-512 checked above.
            unsafe { transpose_rows_into_panel(&rows, kc, &mut panel) };
            for p in 0..kc {
                for j in 0..NR {
                    assert_eq!(panel[p * NR + j], rows[j * kc + p], "kc{kc} p{p} j{j}");
                }
            }
        }
    }

    #[test]
    fn pack_a_matches_scalar() {
        if !testing::runs_at(Level::Avx512) {
            return;
        }
        let (m, k) = (37, 70);
        let a: Vec<f32> = (0..4 * m * k).map(|i| i as f32 + 0.5).collect();
        for (mc, kc) in [
            (37usize, 70usize),
            (8, 16),
            (5, 3),
            (16, 33),
            (13, 48),
            (1, 1),
            (24, 128),
        ] {
            for (rsa, csa) in [(k as isize, 1), (1, m as isize), (2, 2 * m as isize)] {
                let panels = mc.div_ceil(MR) * MR * kc;
                let (mut p1, mut p2) = (vec![-1.0f32; panels], vec![-2.0f32; panels]);
                // SAFETY: AVX-512 checked; rows < mc and depth < kc lie inside a.
                unsafe {
                    pack_a(mc, kc, a.as_ptr(), rsa, csa, &mut p1);
                    pack_a_scalar(mc, kc, a.as_ptr(), rsa, csa, &mut p2);
                }
                assert_eq!(p1, p2, "mc{mc} kc{kc} rsa{rsa} csa{csa}");
            }
        }
    }

    /// The vectorised im2col fill equals explicit im2col, at offsets that cut rows and
    /// images, for strides 1..3 (3 is the scalar fallback), paddings 0..3 and widths on both
    /// sides of the 16-lane vector.
    #[test]
    fn conv_view_fill_avx512_matches_im2col() {
        if !testing::runs_at(Level::Avx512) {
            return;
        }
        let g = square;
        for g in [
            g(2, 3, 7, 9, 3, 1, 1),
            g(3, 2, 9, 6, 3, 2, 1),
            g(1, 2, 11, 8, 7, 2, 3),
            g(2, 1, 5, 5, 3, 3, 0),
            g(2, 2, 5, 37, 3, 1, 1),
            g(1, 2, 6, 70, 3, 2, 1),
            g(2, 1, 9, 41, 7, 2, 3),
            g(1, 2, 4, 33, 1, 2, 0),
            g(1, 1, 3, 17, 3, 1, 0),
            g(2, 1, 6, 50, 3, 1, 2),
            g(1, 1, 7, 35, 3, 2, 0),
        ] {
            let x: Vec<f32> = (0..g.x_len()).map(|i| i as f32 + 1.0).collect();
            let (k, cols_n) = (g.c_in * g.kh * g.kw, g.n * g.out_h() * g.out_w());
            let mut cols = vec![0.0f32; k * cols_n];
            crate::conv::im2col(&x, g.n, &g, &mut cols);
            let v = ConvView { x: x.as_ptr(), g };
            for r in 0..k {
                for col0 in [0, 1, 5, cols_n / 3, cols_n - 17.min(cols_n), cols_n - 1] {
                    if col0 >= cols_n {
                        continue;
                    }
                    for len in [cols_n - col0, 48.min(cols_n - col0), 1] {
                        let mut d = vec![-1.0f32; len + 1];
                        // SAFETY: d holds len elements; x holds g.n whole images.
                        unsafe { v.fill_avx512(r, col0, len, d.as_mut_ptr()) };
                        for t in 0..len {
                            assert_eq!(
                                d[t],
                                cols[r * cols_n + col0 + t],
                                "{g:?} r{r} col0{col0} len{len} t{t}"
                            );
                        }
                        assert_eq!(d[len], -1.0, "{g:?}: wrote past the end");
                    }
                }
            }
        }
    }

    /// The implicit im2col view, read at arbitrary offsets and strides, equals explicit im2col.
    #[test]
    fn conv_view_fill_matches_im2col() {
        let g = square;
        for g in [
            g(2, 3, 7, 9, 3, 1, 1),
            g(3, 2, 9, 6, 3, 2, 1),
            g(1, 2, 11, 8, 7, 2, 3),
            g(2, 1, 5, 5, 3, 3, 0),
        ] {
            let x: Vec<f32> = (0..g.x_len()).map(|i| i as f32 + 1.0).collect();
            let (k, cols_n) = (g.c_in * g.kh * g.kw, g.n * g.out_h() * g.out_w());
            let mut cols = vec![0.0f32; k * cols_n];
            crate::conv::im2col(&x, g.n, &g, &mut cols);
            let v = ConvView { x: x.as_ptr(), g };
            for r in 0..k {
                for col0 in [0, 1, cols_n / 3, cols_n - 1] {
                    for ds in [1, 3] {
                        let len = cols_n - col0;
                        let mut d = vec![-1.0f32; len * ds];
                        // SAFETY: d holds len*ds elements; x holds g.n whole images.
                        unsafe { v.fill(r, col0, len, d.as_mut_ptr(), ds) };
                        for t in 0..len {
                            assert_eq!(
                                d[t * ds],
                                cols[r * cols_n + col0 + t],
                                "{g:?} r{r} col0{col0} t{t}"
                            );
                        }
                    }
                }
            }
        }
    }
}
