//! An AVX-512 f32 gemm: packed panels and an 8x48 register-blocked micro-kernel.
//!
//! matrixmultiply's AVX-512 sgemm kernel is 16x16 (one vector load and sixteen broadcasts per
//! sixteen FMAs), which is load-bound; 8x48 issues eleven loads per twenty-four FMAs. Only
//! reached behind runtime `avx512f` detection; tested against matrixmultiply.

pub(crate) mod kernel;
pub(crate) mod pack;
pub(crate) mod product;
pub(crate) mod rowptr;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Rows of the micro-kernel's `c` tile (rows of `a` per packed panel).
pub(crate) const MR: usize = 8;

/// Columns of the micro-kernel's `c` tile (three 16-lane vectors; columns per `b` panel).
pub(crate) const NR: usize = 48;

/// Depth per packed block of `a` and `b`.
pub(crate) const KC: usize = 192;

/// Rows of `a` per packed block.
pub(crate) const MC: usize = 192;

/// Columns of `b` per packed block (twelve [`NR`] panels).
pub(crate) const NC: usize = NR * 12;

/// Bytes of a thread's share of a convolution's output from which the products write it past
/// the caches (non-temporal stores: [`product::sgemm_src_images`], and the channel-vector
/// products of [`crate::shift_gemm_t`]). At 8 MiB, 4x a core's 2 MiB L2, the share could not
/// stay there for the next op anyway, and the stores skip reading each line before writing
/// it; smaller shares stay cached for the next op.
pub(crate) const STREAM_MIN_BYTES: usize = 8 << 20;

/// True when the AVX-512 path can run: the CPU has AVX-512F and `FURROW_ISA` allows it.
pub(crate) fn available() -> bool {
    crate::simd::Level::Avx512.supported()
}

/// An im2col matrix seen without materialising it: row `r = (ci, ki, kj)`, column
/// `col = (b, oy, ox)` over `nb` images of `x` (`[nb, c_in, h, w]`).
#[derive(Clone, Copy)]
pub(crate) struct ConvView {
    /// Start of the images.
    pub x: *const f32,
    /// Convolution geometry (its `n` is ignored; columns may span several images).
    pub g: crate::geom::Conv2dGeom,
}

/// A stretch of im2col columns within one output row: image `b`, row `oy`, columns
/// `ox..ox+len`, landing at offset `t` of the destination.
#[derive(Clone, Copy)]
pub(crate) struct Run {
    b: usize,
    oy: usize,
    ox: usize,
    len: usize,
    t: usize,
}

/// Valid output ranges per kernel row (`ys[ki]`) and column (`xs[kj]`).
pub(crate) struct Ranges {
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
                .map(|ki| crate::geom::valid_range(oh, g.h, g.stride, ki, g.pad))
                .collect(),
            xs: (0..g.kw)
                .map(|kj| crate::geom::valid_range(ow, g.w, g.stride, kj, g.pad))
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
pub(crate) unsafe fn copy_f32(src: *const f32, dst: *mut f32, n: usize) {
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
pub(crate) fn next_row(
    (ci, ki, kj): (usize, usize, usize),
    g: &crate::geom::Conv2dGeom,
) -> (usize, usize, usize) {
    if kj + 1 < g.kw {
        (ci, ki, kj + 1)
    } else if ki + 1 < g.kh {
        (ci, ki + 1, 0)
    } else {
        (ci + 1, 0, 0)
    }
}

#[cfg(test)]
mod tests;
