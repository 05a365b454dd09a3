//! The forward product of a shifted convolution with the output channels along the vectors.
//!
//! `y[b, o, q] = sum_r w[o, r] x[src(b, q) + offs[r]]`: the same product as
//! [`crate::shift_gemm`], transposed. There the vectors run along output pixels, loaded
//! straight from the zero-padded copy: the loads split cache lines (the im2col rows start
//! at every offset), the tiles compute the garbage columns past each output row, and with
//! more than 64 output channels the copy had to be packed first. Here a tile is six output
//! pixels, each read through its own pointer into the copy (a broadcast per pixel and depth
//! step, so no load splits a line, and pixels of different rows or images share a tile, so
//! no garbage is computed), times 64 output channels from packed weight panels (four
//! aligned vector loads per step, so every net layer's channel count is whole panels). This
//! is how oneDNN's direct convolutions block their registers (output width by
//! output-channel vectors).
//!
//! The tiles accumulate into a buffer of their own `6 x 64` blocks ([`Acc`]), which one
//! transposing pass (adding the bias) turns into the NCHW output.
//!
//! Inputs are not copied beforehand: [`JitInput`] pads (and splits into stride phases), for
//! each super-block of tiles and each depth block, just the rows and channels those read, in
//! the computing thread's own buffer. On small maps the border pixels get tiles of their own
//! ([`Borders`]), which skip the depth rows of the taps that would read the padding.
//!
//! The driver is written once ([`run_with`]) and compiled for AVX-512F and for AVX2 with FMA
//! ([`Isa`]); the AVX2 tile kernel computes the same tile as four strips of 16 channels, in
//! the same order, so both give the same bits.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::scratch;
use crate::simd::Level;
use rayon::prelude::*;

/// Output channels per weight panel (four 16-lane vectors).
const NR: usize = 64;

/// Output pixels per tile.
const MR: usize = 6;

/// Depth per block: a panel (`TKC x 64` floats) and the copy's lines for a block of tiles
/// stay in L1 together. (128 with the batch copy; with the just-in-time padding, A/B 96 is
/// +0.2-4.5 % on 14 forward layers of the narrower maps, -0.4 % on the 256->512 14x20
/// stride-2 one, and -1 to +7 % on 8 input gradients: a re-run on the 256->256 8x10 one
/// gave -0.4 to -0.8 %.)
const TKC: usize = 96;

/// Tiles per block on copies with rows of [`WIDE_PITCH`] floats or more: a block of 24
/// tiles there reads about 20 lines per input channel (3.8 padded rows), 16 about 16. (Their
/// depth blocks were 64 deep until the accumulator blocks, 128 deep had overflowed L1; since,
/// A/B 96 deep with 16 tiles per block is +1-4.7 % on the four 56x80 forwards and input
/// gradients, 96 with 24 +0.4-3 %, 48 with 24 -1 to -3 %.)
const TILES_PER_BLOCK_WIDE: usize = 16;

/// Copy pitch from which the blocks of tiles are [`TILES_PER_BLOCK_WIDE`] long.
const WIDE_PITCH: usize = 64;

/// Weight matrices of at least this many elements are packed one depth block at a time by
/// each thread for its own channels (the channel split): packed whole, their panels went
/// to memory and back, and the packing took 12 % of a 768->256 14x20 layer.
const BIG_WEIGHTS: usize = 1 << 20;

/// Elements of the accumulator ([`Acc`]) per super-block of tiles (1 MiB): on the large
/// maps the whole accumulator (up to 17 MB) went to memory and back once per depth block.
/// (512 KiB before: A/B 1 MiB is +2.5 % on the 768->256 14x20 and 256->256 14x20 input
/// gradients, whose channel split repacks the weights per super-block, and +1 % on three
/// forwards; 2 MiB was no better.)
const SUPER_FLOATS: usize = 1 << 18;

/// Tiles from which a product of at most two panels splits its pixels among the threads
/// whatever their shares: a tile more for one thread is then under 1 % of its work.
const PIXEL_SPLIT_MIN_TILES: usize = 128;

/// The least share of a super-block's depth steps that grouping its border pixels must save:
/// their tiles fill less well and read pixels of many rows. (A/B against no grouping: +6-13 %
/// on the 4x5, 7x10 and 8x10 maps' forwards and input gradients (they save 12-21 % of the
/// steps), +2-8 % on the 14x20 ones (7.5-8 %), but -3 to -4 % on the 128-channel 16x20 ones
/// (6.2-6.9 %), which this keeps ungrouped.)
const BORDER_GAIN: f64 = 0.07;

/// Tiles per block: each weight panel is loaded once per block of tiles.
const TILES_PER_BLOCK: usize = 24;

/// Output channels `o0..o1` of a weight matrix `w` ([`WeightSrc`]) packed into 64-channel
/// panels per depth block: block `pc` starts at `pc * pad(o1 - o0)`, and holds the panels
/// one after another, each `kc x 64` (`panel[p * 64 + j] = w[o0 + 64 jp + j, pc + p]`,
/// zero past `o1`).
#[cfg(target_arch = "x86_64")]
struct PackedW {
    buf: scratch::Buf,
    /// Channels covered, rounded up to whole panels.
    m_pad: usize,
}

/// Column `q` of the 16-channel columns of `m` channels in 64-channel panels: its panel, its
/// first channel within the panel, and how many of its 16 channels exist.
fn column(q: usize, m: usize) -> (usize, usize, usize) {
    let (jp, j0) = (q / (NR / 16), 16 * (q % (NR / 16)));
    (jp, j0, (m - (jp * NR + j0).min(m)).min(16))
}

#[cfg(target_arch = "x86_64")]
impl PackedW {
    /// Packs channels `o0..o1` of `src` (in parallel over 16-channel columns when `par`).
    ///
    /// # Safety
    /// The CPU supports `I`; `src` describes at least `o1` channels of the product's depth.
    unsafe fn new<I: Isa>(
        (o0, o1): (usize, usize),
        k: usize,
        tkc: usize,
        src: WeightSrc,
        par: bool,
    ) -> Self {
        let m_pad = (o1 - o0).next_multiple_of(NR);
        // Every element is written below (zero padding included).
        let mut buf = scratch::take(m_pad * k);
        let bp = buf.as_mut_ptr() as usize;
        let m = o1 - o0;
        // One task per 16 channels, each over the whole depth: the weight rows are read as
        // long sequential streams (tasks per depth block read 512-byte pieces of every row,
        // which the prefetchers did not follow: 3.4x slower).
        let pack = |q: usize| {
            let (jp, j0, rows) = column(q, m);
            for pc in (0..k).step_by(tkc) {
                let kc = tkc.min(k - pc);
                // SAFETY: channels o0+jp*NR+j0.. and depth pc..pc+kc of src exist (the
                // caller's contract); the panel's columns j0..j0+16 are this task's alone.
                unsafe {
                    I::pack_vector(
                        &src,
                        o0 + jp * NR + j0,
                        rows,
                        (pc, kc),
                        (bp as *mut f32).add(pc * m_pad + jp * kc * NR + j0),
                        false,
                    )
                }
            }
        };
        let tasks = m_pad / 16;
        if par {
            (0..tasks).into_par_iter().for_each(pack);
        } else {
            (0..tasks).for_each(pack);
        }
        PackedW { buf, m_pad }
    }

    /// Panel `jp` of the depth block at `pc` (depth `kc`).
    ///
    /// # Safety
    /// `pc` is a depth block and `jp` a panel of the packed weights.
    unsafe fn panel(&self, pc: usize, kc: usize, jp: usize) -> *const f32 {
        unsafe { self.buf.as_ptr().add(pc * self.m_pad + jp * kc * NR) }
    }
}

/// The weight matrix `w[o, p]` (output channel, depth) of a channel-vector product.
#[derive(Clone, Copy)]
pub(crate) enum WeightSrc {
    /// `w[o, p] = ptr[o * rs + p * cs]`.
    Mat {
        ptr: *const f32,
        rs: isize,
        cs: isize,
    },
    /// The kernel of a stride-1 input gradient, flipped and channel-transposed on the fly:
    /// `w[o, p] = ptr[((p / kk) * m + o) * kk + kk - 1 - p % kk]` for the convolution's own
    /// weights `[c_out, m, kk]` (`m`: its input channels, the product's output channels).
    Flipped {
        ptr: *const f32,
        m: usize,
        kk: usize,
    },
}

impl WeightSrc {
    /// Element `w[o, p]`.
    ///
    /// # Safety
    /// The matrix holds `(o, p)`.
    pub(crate) unsafe fn at(&self, o: usize, p: usize) -> f32 {
        unsafe {
            match *self {
                WeightSrc::Mat { ptr, rs, cs } => *ptr.offset(o as isize * rs + p as isize * cs),
                WeightSrc::Flipped { ptr, m, kk } => {
                    *ptr.add(((p / kk) * m + o) * kk + kk - 1 - p % kk)
                }
            }
        }
    }
}

// SAFETY: the pointers are only read, and callers keep the data alive for the call.
unsafe impl Send for WeightSrc {}
unsafe impl Sync for WeightSrc {}

/// What a channel-vector product needs of an instruction set: its micro-kernel, its weight
/// packing, its transposing store and its input row copies, and [`run_with`] compiled with
/// the set's features enabled ([`Isa::run`]). The panels, tiles and accumulator blocks are the
/// same on every set.
#[cfg(target_arch = "x86_64")]
trait Isa {
    /// Whether the channel split prefetches the next depth block's weights spread over the
    /// kernel calls ([`weight_lines`]) rather than in one burst per column before packing
    /// ([`prefetch_weights`]).
    const SPREAD_WEIGHT_PREFETCH: bool;
    /// The tile kernel ([`kernel_t`]).
    ///
    /// # Safety
    /// As for [`kernel_t`] (the CPU supports this set).
    #[allow(clippy::too_many_arguments)]
    unsafe fn kernel<const NV: usize, const LIST: bool>(
        kc: usize,
        x: *const f32,
        src: *const usize,
        offs: *const usize,
        rows: *const u32,
        panel: *const f32,
        ct: *mut f32,
        first: bool,
    );
    /// One 16-channel column of a weight panel ([`pack_vector`]).
    ///
    /// # Safety
    /// As for [`pack_vector`] (the CPU supports this set).
    unsafe fn pack_vector(
        src: &WeightSrc,
        o: usize,
        rows: usize,
        blk: (usize, usize),
        dst: *mut f32,
        gather: bool,
    );
    /// A super-block's pixels to NCHW ([`store_nchw`]).
    ///
    /// # Safety
    /// As for [`store_nchw`] (the CPU supports this set).
    unsafe fn store_nchw(
        acc: &Acc,
        slots: Option<&[usize]>,
        q: (usize, usize),
        o1: usize,
        out: &Out,
        stream: bool,
    );
    /// `dst[0..n] = src[0..n]`.
    ///
    /// # Safety
    /// The CPU supports this set; `src` is valid for `n` reads and `dst` for `n` writes.
    unsafe fn copy_row(src: *const f32, dst: *mut f32, n: usize);
    /// [`crate::conv::split_row2`].
    ///
    /// # Safety
    /// As for [`crate::conv::split_row2`] (the CPU supports this set).
    unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32));
    /// [`crate::conv::phase_row`].
    ///
    /// # Safety
    /// As for [`crate::conv::phase_row`] (the CPU supports this set).
    unsafe fn phase_row(
        dr: &mut [f32],
        row: Option<&[f32]>,
        spp: (usize, usize, usize),
        cols: (usize, usize),
    );
    /// [`run_with`] on this set.
    ///
    /// # Safety
    /// As for [`run_with`] (the CPU supports this set).
    unsafe fn run(wts: Weights, m: usize, k: usize, inp: &JitInput, t: (usize, usize), out: &Out);
}

/// AVX-512F: 16-lane vectors, four per panel row.
#[cfg(target_arch = "x86_64")]
struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Isa for Avx512 {
    const SPREAD_WEIGHT_PREFETCH: bool = false;
    /// # Safety
    /// As for [`kernel_t`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn kernel<const NV: usize, const LIST: bool>(
        kc: usize,
        x: *const f32,
        src: *const usize,
        offs: *const usize,
        rows: *const u32,
        panel: *const f32,
        ct: *mut f32,
        first: bool,
    ) {
        unsafe { kernel_t::<NV, LIST>(kc, x, src, offs, rows, panel, ct, first) }
    }
    /// # Safety
    /// As for [`pack_vector`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn pack_vector(
        src: &WeightSrc,
        o: usize,
        rows: usize,
        blk: (usize, usize),
        dst: *mut f32,
        gather: bool,
    ) {
        unsafe { pack_vector(src, o, rows, blk, dst, gather) }
    }
    /// # Safety
    /// As for [`store_nchw`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn store_nchw(
        acc: &Acc,
        slots: Option<&[usize]>,
        q: (usize, usize),
        o1: usize,
        out: &Out,
        stream: bool,
    ) {
        unsafe { store_nchw(acc, slots, q, o1, out, stream) }
    }
    /// # Safety
    /// The CPU supports this set; `src` is valid for `n` reads and `dst` for `n` writes.
    #[inline(always)]
    unsafe fn copy_row(src: *const f32, dst: *mut f32, n: usize) {
        unsafe { copy_row_avx512(src, dst, n) }
    }
    /// # Safety
    /// As for [`crate::conv::split_row2`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
        unsafe { crate::conv::split_row2(src, w, pad, d) }
    }
    /// # Safety
    /// As for [`crate::conv::phase_row`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn phase_row(
        dr: &mut [f32],
        row: Option<&[f32]>,
        spp: (usize, usize, usize),
        cols: (usize, usize),
    ) {
        unsafe { crate::conv::phase_row(dr, row, spp, cols) }
    }
    /// # Safety
    /// As for [`run_with`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn run(wts: Weights, m: usize, k: usize, inp: &JitInput, t: (usize, usize), out: &Out) {
        unsafe { run_avx512(wts, m, k, inp, t, out) }
    }
}

/// AVX2 with FMA: 8-lane vectors; a tile's 64 channels are computed as four 6 x 16 strips
/// (12 accumulators of the 16 registers).
#[cfg(target_arch = "x86_64")]
struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Isa for Avx2 {
    /// A/B against the burst on a 2-core EPYC: +1.8 % and +4.9 % on the 512->512 4x5
    /// forward and input gradient.
    const SPREAD_WEIGHT_PREFETCH: bool = true;
    /// # Safety
    /// As for [`kernel_t`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn kernel<const NV: usize, const LIST: bool>(
        kc: usize,
        x: *const f32,
        src: *const usize,
        offs: *const usize,
        rows: *const u32,
        panel: *const f32,
        ct: *mut f32,
        first: bool,
    ) {
        unsafe { kernel_t_avx2::<NV, LIST>(kc, x, src, offs, rows, panel, ct, first) }
    }
    /// # Safety
    /// As for [`pack_vector`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn pack_vector(
        src: &WeightSrc,
        o: usize,
        rows: usize,
        blk: (usize, usize),
        dst: *mut f32,
        _gather: bool,
    ) {
        unsafe { pack_vector_avx2(src, o, rows, blk, dst) }
    }
    /// # Safety
    /// As for [`store_nchw`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn store_nchw(
        acc: &Acc,
        slots: Option<&[usize]>,
        q: (usize, usize),
        o1: usize,
        out: &Out,
        stream: bool,
    ) {
        unsafe { store_nchw_avx2(acc, slots, q, o1, out, stream) }
    }
    /// # Safety
    /// The CPU supports this set; `src` is valid for `n` reads and `dst` for `n` writes.
    #[inline(always)]
    unsafe fn copy_row(src: *const f32, dst: *mut f32, n: usize) {
        unsafe { std::ptr::copy_nonoverlapping(src, dst, n) }
    }
    /// # Safety
    /// As for [`crate::conv::split_row2`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
        unsafe { crate::conv::split_row2_avx2(src, w, pad, d) }
    }
    /// # Safety
    /// As for [`crate::conv::phase_row`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn phase_row(
        dr: &mut [f32],
        row: Option<&[f32]>,
        spp: (usize, usize, usize),
        cols: (usize, usize),
    ) {
        unsafe { crate::conv::phase_row_avx2(dr, row, spp, cols) }
    }
    /// # Safety
    /// As for [`run_with`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn run(wts: Weights, m: usize, k: usize, inp: &JitInput, t: (usize, usize), out: &Out) {
        unsafe { run_avx2(wts, m, k, inp, t, out) }
    }
}

/// [`run_with`] compiled for AVX-512F.
///
/// # Safety
/// As for [`run_with`], and AVX-512F is available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run_avx512(
    wts: Weights,
    m: usize,
    k: usize,
    inp: &JitInput,
    t: (usize, usize),
    out: &Out,
) {
    unsafe { run_with::<Avx512>(wts, m, k, inp, t, out) }
}

/// [`run_with`] compiled for AVX2 and FMA.
///
/// # Safety
/// As for [`run_with`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2(wts: Weights, m: usize, k: usize, inp: &JitInput, t: (usize, usize), out: &Out) {
    unsafe { run_with::<Avx2>(wts, m, k, inp, t, out) }
}

/// The instruction set the channel-vector product runs on here, if it runs at all (AVX-512F,
/// else AVX2 with FMA).
pub(crate) fn level() -> Option<Level> {
    [Level::Avx512, Level::Avx2Fma]
        .into_iter()
        .find(|l| l.supported())
}

/// `dst[0..n] = src[0..n]`, one masked load and store per 16 floats (rows are short).
///
/// # Safety
/// AVX-512F is available; `src` is valid for `n` reads and `dst` for `n` writes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn copy_row_avx512(src: *const f32, dst: *mut f32, n: usize) {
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
unsafe fn pack_vector_avx2(
    src: &WeightSrc,
    o: usize,
    rows: usize,
    (pc, kc): (usize, usize),
    dst: *mut f32,
) {
    unsafe {
        // (A zero-length memset call per depth step on whole columns was 2.5 % of the 4x5
        // layers' samples: A/B skipping it +3.1 % and +5.1 % on their forward and input
        // gradient.)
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
/// aligned vector. (Gathered element by element before: A/B on a 2-core EPYC, pair medians
/// of 10, the transposes are +14-17 % on both stems' forwards and +3-6 % on the 64-channel
/// 32x40 and 56x80 forwards and input gradient; streaming adds +1-2 % on the two products
/// that stream, the 224x320 stem and the 192->64 56x80 input gradient.)
///
/// # Safety
/// As for [`store_nchw`], and AVX2 and FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn store_nchw_avx2(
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
unsafe fn pack_vector(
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
                    let t = crate::gemm_avx512::transpose16(r);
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

/// The byte ranges `(lo, hi)` that [`pack_vector`] reads for channels `o..o + rows` at depth
/// `pc..pc + kc`, each given to `f`: pieces of rows far apart (up to 384 bytes of each weight
/// row, or each input channel's taps of the flipped kernel), which the hardware prefetchers
/// do not follow. (Other layouts: none.)
fn weight_ranges(
    src: &WeightSrc,
    o: usize,
    rows: usize,
    (pc, kc): (usize, usize),
    mut f: impl FnMut(usize, usize),
) {
    match *src {
        WeightSrc::Mat { ptr, rs, cs: 1 } => {
            for j in 0..rows {
                let r = ptr.wrapping_offset((o + j) as isize * rs + pc as isize) as usize;
                f(r, r + 4 * kc);
            }
        }
        WeightSrc::Flipped { ptr, m, kk } => {
            for co in pc / kk..(pc + kc).div_ceil(kk) {
                let r = ptr.wrapping_add((co * m + o) * kk) as usize;
                f(r, r + 4 * rows * kk);
            }
        }
        WeightSrc::Mat { .. } => {}
    }
}

/// The cache lines of [`weight_ranges`], pushed onto `out` (for [`crate::gemm_avx512::Prefetch`]).
fn weight_lines(src: &WeightSrc, o: usize, rows: usize, blk: (usize, usize), out: &mut Vec<usize>) {
    weight_ranges(src, o, rows, blk, |lo, hi| {
        crate::gemm_avx512::push_lines(out, lo, hi)
    });
}

/// Prefetches (into L2) the cache lines of [`weight_ranges`] at once.
#[cfg(target_arch = "x86_64")]
fn prefetch_weights(src: &WeightSrc, o: usize, rows: usize, blk: (usize, usize)) {
    weight_ranges(src, o, rows, blk, |lo, hi| {
        for line in lo / 64..hi.div_ceil(64) {
            // SAFETY: prefetches never fault; the address is only a hint.
            unsafe { _mm_prefetch::<_MM_HINT_T1>((line * 64) as *const i8) };
        }
    });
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
unsafe fn kernel_t<const NV: usize, const LIST: bool>(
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

/// A super-block's accumulator: per tile and weight panel, a block of the tile's six
/// pixel rows of 64 channels, so that each kernel call reads and writes 24 consecutive
/// lines. (Rows of all the channels, `m` floats per pixel, put every tile's rows of a panel
/// in the same few L1 sets, 2 KiB apart for 512 channels: skipping the read-back there was
/// +5-11 %. A/B the blocks are +4-11 % on the forwards and input gradients of the 8x10,
/// 7x10 and 4x5 maps and the 768->256 14x20 forward, and within +-2 % with one panel.)
#[derive(Clone, Copy)]
struct Acc {
    ptr: *mut f32,
    /// The run's weight panels.
    panels: usize,
}

impl Acc {
    /// Floats of the blocks of `tiles` tiles and `panels` panels.
    fn len(tiles: usize, panels: usize) -> usize {
        tiles * panels * MR * NR
    }

    /// The block of the super-block's tile `t` and panel `jp`.
    ///
    /// # Safety
    /// `jp < panels`, and the buffer holds tile `t`.
    unsafe fn block(&self, t: usize, jp: usize) -> *mut f32 {
        unsafe { self.ptr.add((t * self.panels + jp) * MR * NR) }
    }

    /// The accumulator of the tile pixel `slot` (`tile * MR + row`) from the run's channel
    /// `c` on (to the end of its panel).
    ///
    /// # Safety
    /// As for [`Self::block`], for the slot's tile and channel `c`'s panel.
    unsafe fn at(&self, slot: usize, c: usize) -> *const f32 {
        unsafe { self.block(slot / MR, c / NR).add(slot % MR * NR + c % NR) }
    }
}

/// Tiles `t0..t1` of the product for the packed channels of `pw` (`m` of them), on the
/// instruction set `I` (inlined into its [`Isa::run`], which enables its features).
///
/// # Safety
/// The CPU supports `I` (inlined into a function that enables it); `wts` holds the packed
/// channels of `m`, `inp` and `out` describe the product's input and output, tiles `t0..t1`
/// within them.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn run_with<I: Isa>(
    wts: Weights,
    m: usize,
    k: usize,
    inp: &JitInput,
    (t0, t1): (usize, usize),
    out: &Out,
) {
    unsafe {
        let (panels, tkc) = (m.div_ceil(NR), TKC);
        // The super-block's accumulator (every element read back is written by the first depth
        // block).
        let mut abuf = scratch::Buf::default();
        // Just-in-time packing: this depth block's panels only (they stay in L2).
        let mut local = match wts {
            Weights::Src { .. } => scratch::take(panels * NR * tkc.min(k)),
            Weights::Packed(_) => scratch::Buf::default(),
        };
        // Tiles whose accumulator blocks stay in L2 while every depth block passes over them
        // (sized by all the channels, not the run's own, the channel split's super-blocks came
        // out twice as many, each repacking the weights; A/B +6-7 % on the 768->256 8x10 input
        // gradient, +1 % at 14x20, forwards within +-0.5 %).
        let per_super =
            (SUPER_FLOATS / (MR * m.next_multiple_of(16))).next_multiple_of(TILES_PER_BLOCK);
        let per_block = if inp.dims().2 >= WIDE_PITCH {
            TILES_PER_BLOCK_WIDE
        } else {
            TILES_PER_BLOCK
        };
        // The just-in-time input's per-super-block copy, pixel sources and depth-block offsets.
        let (mut jbuf, mut jat, mut joffs) = (scratch::Buf::default(), Vec::new(), Vec::new());
        let mut source = crate::gemm_avx512::Prefetch::new();
        // A share that cannot stay in the caches for the next op goes past them (see
        // STREAM_MIN_BYTES).
        let stream = (t1 - t0) * MR * m * size_of::<f32>() >= out.stream_min_bytes;
        for s0 in (t0..t1).step_by(per_super) {
            let s1 = (s0 + per_super).min(t1);
            let (q0, q1) = (s0 * MR, (s1 * MR).min(out.total));
            let sb = inp.super_block((q0, q1), (s1 - s0) * MR, tkc, &mut jbuf, &mut jat);
            // The border pixels in tiles of their own, where that skips enough of the padding.
            let borders = inp.borders((q0, q1), tkc);
            if let Some(b) = &borders {
                jat = b.pixel.iter().map(|&q| jat[q]).collect();
            }
            let tiles = borders.as_ref().map_or(s1 - s0, |b| b.group.len());
            if abuf.len() < Acc::len(tiles, panels) {
                scratch::give(std::mem::take(&mut abuf));
                abuf = scratch::take(Acc::len(tiles, panels));
            }
            let acc = Acc {
                ptr: abuf.as_mut_ptr(),
                panels,
            };
            for pc in (0..k).step_by(tkc) {
                let kc = tkc.min(k - pc);
                inp.depth_block::<I>(&sb, (pc, kc), &mut jbuf, &mut joffs);
                let (x, srcs, offs) = (jbuf.as_ptr(), jat.as_ptr(), joffs.as_ptr());
                // The input rows of the next depth block, into L2 while this one computes, for
                // the copy, which read them from memory (A/B +1-3 % on four forwards of the wide
                // maps, and -2 to +2 % as one burst per block).
                let npc = pc + kc;
                source.lines.clear();
                if npc < k {
                    inp.source_lines(&sb, (npc, tkc.min(k - npc)), &mut source.lines);
                }
                // On AVX2, the weights of the next depth block too (the channel split's packing
                // reads them from memory), spread over this block's kernel calls with the input
                // rows ([`Isa::SPREAD_WEIGHT_PREFETCH`]).
                if I::SPREAD_WEIGHT_PREFETCH && npc < k {
                    if let Weights::Src { src, o0 } = wts {
                        for q in 0..panels * NR / 16 {
                            let (jp, j0, rows) = column(q, m);
                            let blk = (npc, tkc.min(k - npc));
                            weight_lines(&src, o0 + jp * NR + j0, rows, blk, &mut source.lines);
                        }
                    }
                }
                source.reset(tiles * panels);
                let block = match wts {
                    Weights::Packed(pw) => pw.panel(pc, kc, 0),
                    Weights::Src { src, o0 } => {
                        let dst = local.as_mut_ptr();
                        for q in 0..panels * NR / 16 {
                            let (jp, j0, rows) = column(q, m);
                            let o = o0 + jp * NR + j0;
                            if !I::SPREAD_WEIGHT_PREFETCH && pc + kc < k {
                                // This column's next depth block, into L2 while this one
                                // computes (A/B +3-7 % on six of seven deep-layer rows).
                                prefetch_weights(&src, o, rows, (pc + kc, tkc.min(k - pc - kc)));
                            }
                            // Gathers rather than transposes here: A/B +1-8 % on the 512->512
                            // 4x5 and 7x10 and the 768->256 8x10 forwards, -1 to +1 % on the
                            // 14x20 one (+-1.5 %, mixed, for the whole-matrix packing).
                            let d = dst.add(jp * kc * NR + j0);
                            I::pack_vector(&src, o, rows, (pc, kc), d, true);
                        }
                        local.as_ptr()
                    }
                };
                for b0 in (0..tiles).step_by(per_block) {
                    let b1 = (b0 + per_block).min(tiles);
                    for jp in 0..panels {
                        let wp = block.add(jp * kc * NR);
                        let nv = (m - jp * NR).min(NR).div_ceil(16);
                        for t in b0..b1 {
                            let (src, c) = (srcs.add(t * MR), acc.block(t, jp));
                            // A border tile runs the depth rows its pixels read, if any (with
                            // none in the first block it still zeroes its accumulator).
                            let list = borders.as_ref().and_then(|b| b.rows(t, pc, kc));
                            let (n, rows) = match list {
                                Some([]) if pc > 0 => continue,
                                Some(l) => (l.len(), l.as_ptr()),
                                None => (kc, std::ptr::null()),
                            };
                            source.issue();
                            let first = pc == 0;
                            match (nv, list.is_some()) {
                                (4, false) => {
                                    I::kernel::<4, false>(n, x, src, offs, rows, wp, c, first)
                                }
                                (3, false) => {
                                    I::kernel::<3, false>(n, x, src, offs, rows, wp, c, first)
                                }
                                (2, false) => {
                                    I::kernel::<2, false>(n, x, src, offs, rows, wp, c, first)
                                }
                                (_, false) => {
                                    I::kernel::<1, false>(n, x, src, offs, rows, wp, c, first)
                                }
                                (4, true) => {
                                    I::kernel::<4, true>(n, x, src, offs, rows, wp, c, first)
                                }
                                (3, true) => {
                                    I::kernel::<3, true>(n, x, src, offs, rows, wp, c, first)
                                }
                                (2, true) => {
                                    I::kernel::<2, true>(n, x, src, offs, rows, wp, c, first)
                                }
                                (_, true) => {
                                    I::kernel::<1, true>(n, x, src, offs, rows, wp, c, first)
                                }
                            }
                        }
                    }
                }
            }
            // The super-block's pixels are done: to NCHW while their blocks are in L2 (a
            // separate parallel pass over the whole accumulator afterwards was 2.5 % of the
            // 192->64 32x40 layer's samples; A/B this is +1.5-10 % on eight forward layers).
            let slots = borders.as_ref().map(|b| b.slot.as_slice());
            I::store_nchw(&acc, slots, (q0, q1), out.o0 + m, out, stream);
        }
        if stream {
            _mm_sfence();
        }
        scratch::give(local);
        scratch::give(abuf);
        scratch::give(jbuf);
    }
}

/// A super-block's output pixels grouped by the kernel taps that read the input rather than
/// its zero padding, each group in tiles of its own, so that the tiles of the border pixels
/// skip the depth rows of their other taps (oneDNN's direct convolutions skip them too: a
/// 4x5 map's 3x3 taps are 28 % padding, a 7x10 map's 16 %, a 14x20 map's 8 %).
struct Borders {
    /// Per tile, its group.
    group: Vec<usize>,
    /// Per group, its taps (bit `ky kw + kx`; `u64::MAX` for all of them, which run every
    /// depth row without a list).
    taps: Vec<u64>,
    /// Taps per pixel (`kh kw`).
    kk: usize,
    /// Per group and depth block phase `ph` (`pc % kk`, the first row's tap), the rows `p`
    /// of a block (up to `tkc`) whose tap `(ph + p) % kk` the group reads; empty for the
    /// full group.
    rows: Vec<Vec<u32>>,
    /// Per tile pixel (`tile * MR + row`), its output pixel (from the super-block's first);
    /// a group's last tile repeats its first pixel.
    pixel: Vec<usize>,
    /// Per output pixel (from the super-block's first), its tile pixel.
    slot: Vec<usize>,
}

impl Borders {
    /// The rows below `kc` that tile `t` runs of the depth block from row `pc`, or `None` for
    /// all.
    fn rows(&self, t: usize, pc: usize, kc: usize) -> Option<&[u32]> {
        let g = self.group[t];
        if self.taps[g] == u64::MAX {
            return None;
        }
        let r = &self.rows[g * self.kk + pc % self.kk];
        Some(&r[..r.partition_point(|&p| (p as usize) < kc)])
    }
}

/// A convolution's input `[n, c, h, w]` (zero padding `pad`, a `kh x kw` kernel, a stride,
/// depth rows `(ci, ki, kj)`), zero padded (and split into stride phases) just in time: for
/// each super-block of tiles and each depth block, the thread computing them copies the rows
/// and channels they read into its own buffer (in L2 while it computes), instead of a padded
/// copy of the whole batch made beforehand (written to memory and read back).
#[derive(Clone, Copy)]
pub(crate) struct JitInput {
    /// The input.
    pub x: *const f32,
    /// Input channels, rows and columns.
    pub c: usize,
    pub h: usize,
    pub w: usize,
    /// Kernel rows and columns, the padding and the stride.
    pub kh: usize,
    pub kw: usize,
    pub pad: usize,
    pub stride: usize,
}

// SAFETY: the pointer is only read, and callers keep the data alive for the call.
unsafe impl Send for JitInput {}
unsafe impl Sync for JitInput {}

/// One super-block's layout in a [`JitInput`]'s buffer: per image it touches (`b`, output
/// rows `ya..=yb`), a segment (`seg` floats) of `cb` channels' phase planes (`plane` floats:
/// rows of the phase width).
struct SuperBlock {
    segs: Vec<(usize, usize, usize)>,
    plane: usize,
    seg: usize,
}

impl JitInput {
    /// Output columns, pixels per image, and the phase planes' row length (the padded row's
    /// at stride 1; a plane per stride phase holds padded pixels `(s qy + py, s qx + px)`).
    fn dims(&self) -> (usize, usize, usize) {
        let s = self.stride;
        let ow = (self.w + 2 * self.pad - self.kw) / s + 1;
        let oh = (self.h + 2 * self.pad - self.kh) / s + 1;
        (ow, oh * ow, crate::conv::phase_len(self.w, self.pad, s))
    }

    /// Stride phases read in each direction.
    fn phases(&self) -> (usize, usize) {
        (self.stride.min(self.kh), self.stride.min(self.kw))
    }

    /// The images and output rows `(b, ya, yb)` that output pixels `q0..q1` (over all
    /// images) touch.
    fn segments(&self, (q0, q1): (usize, usize)) -> Vec<(usize, usize, usize)> {
        let (ow, l, _) = self.dims();
        (q0 / l..=(q1 - 1) / l)
            .map(|b| {
                let (a, z) = (q0.max(b * l) - b * l, q1.min((b + 1) * l) - 1 - b * l);
                (b, a / ow, z / ow)
            })
            .collect()
    }

    /// Lays out the super-block of output pixels `q0..q1` (over all images; `n` tile pixels,
    /// those past `q1` repeating `q0`) and writes each tile pixel's first element to `at`.
    fn super_block(
        &self,
        (q0, q1): (usize, usize),
        n: usize,
        tkc: usize,
        buf: &mut scratch::Buf,
        at: &mut Vec<usize>,
    ) -> SuperBlock {
        let (ow, l, wq) = self.dims();
        let (sy, sx) = self.phases();
        let segs = self.segments((q0, q1));
        let reach = (self.kh - 1) / self.stride + 1;
        let rows = segs
            .iter()
            .map(|&(_, ya, yb)| yb - ya + reach)
            .max()
            .unwrap_or(0);
        // A depth block spans at most this many input channels.
        let cb = tkc.div_ceil(self.kh * self.kw) + 1;
        let plane = rows * wq;
        let seg = cb * sy * sx * plane;
        if buf.len() < segs.len() * seg {
            scratch::give(std::mem::take(buf));
            *buf = scratch::take(segs.len() * seg);
        }
        // The padding, zeroed here once: every depth block writes the same valid positions
        // (only their channels differ) and nothing else.
        buf[..segs.len() * seg].fill(0.0);
        // Pixel by pixel with counters (no divisions per pixel).
        at.clear();
        let (mut j, mut oy, mut ox) = (0, segs[0].1, q0 % l % ow);
        for _ in q0..q1 {
            at.push(j * seg + (oy - segs[j].1) * wq + ox);
            ox += 1;
            if ox == ow {
                (ox, oy) = (0, oy + 1);
                if oy * ow == l {
                    (j, oy) = (j + 1, 0);
                }
            }
        }
        at.resize(n, at[0]);
        SuperBlock { segs, plane, seg }
    }

    /// The output pixels `q0..q1` grouped by the taps that read the input (not the padding),
    /// if that saves at least [`BORDER_GAIN`] of the tiles' depth steps (rows of up to `tkc`
    /// per depth block).
    fn borders(&self, (q0, q1): (usize, usize), tkc: usize) -> Option<Borders> {
        let kk = self.kh * self.kw;
        if kk > 64 || q0 == q1 {
            return None;
        }
        let (ow, l, _) = self.dims();
        // Each output row's (column's) class: which kernel rows (columns) read the input, bit
        // t for 0 <= s o + t - pad < n; a pixel's class is its row's and its column's.
        let classes = |n_out: usize, k: usize, n: usize| {
            let mut masks: Vec<u64> = Vec::new();
            let ids: Vec<usize> = (0..n_out)
                .map(|o| {
                    let m = (0..k)
                        .filter(|&t| {
                            (self.stride * o + t)
                                .checked_sub(self.pad)
                                .is_some_and(|i| i < n)
                        })
                        .fold(0, |m, t| m | 1 << t);
                    masks.iter().position(|&x| x == m).unwrap_or_else(|| {
                        masks.push(m);
                        masks.len() - 1
                    })
                })
                .collect();
            (masks, ids)
        };
        let (rm, rid) = classes(l / ow, self.kh, self.h);
        let (cm, cid) = classes(ow, self.kw, self.w);
        let taps: Vec<u64> = (0..rm.len() * cm.len())
            .map(|c| {
                let (r, k) = (rm[c / cm.len()], cm[c % cm.len()]);
                (0..kk)
                    .filter(|&t| r >> (t / self.kw) & 1 != 0 && k >> (t % self.kw) & 1 != 0)
                    .fold(0u64, |m, t| m | 1 << t)
            })
            .collect();
        // Pixel by pixel with counters (no divisions per pixel).
        let mut class = Vec::with_capacity(q1 - q0);
        let (mut oy, mut ox) = (q0 % l / ow, q0 % l % ow);
        for _ in q0..q1 {
            class.push(rid[oy] * cm.len() + cid[ox]);
            ox += 1;
            if ox == ow {
                (ox, oy) = (0, oy + 1);
                if oy * ow == l {
                    oy = 0;
                }
            }
        }
        let mut count = vec![0usize; taps.len()];
        class.iter().for_each(|&c| count[c] += 1);
        let steps: usize = (count.iter().zip(&taps))
            .map(|(&n, &t)| n.div_ceil(MR) * t.count_ones() as usize)
            .sum();
        if steps as f64 > (1.0 - BORDER_GAIN) * ((q1 - q0).div_ceil(MR) * kk) as f64 {
            return None;
        }
        // The groups: the classes present, the full one first; raster order within each.
        let mut order: Vec<usize> = (0..taps.len()).filter(|&c| count[c] > 0).collect();
        order.sort_by_key(|&c| std::cmp::Reverse(taps[c].count_ones()));
        let mut b = Borders {
            group: Vec::new(),
            taps: Vec::new(),
            kk,
            rows: Vec::new(),
            pixel: Vec::new(),
            slot: vec![0; q1 - q0],
        };
        let mut next = vec![0; taps.len()];
        for (g, &c) in order.iter().enumerate() {
            next[c] = b.group.len() * MR;
            b.group.resize(b.group.len() + count[c].div_ceil(MR), g);
            b.taps.push(if taps[c].count_ones() as usize == kk {
                u64::MAX
            } else {
                taps[c]
            });
        }
        b.pixel = vec![usize::MAX; b.group.len() * MR];
        for (q, &c) in class.iter().enumerate() {
            (b.slot[q], b.pixel[next[c]]) = (next[c], q);
            next[c] += 1;
        }
        // A group's last tile repeats its first pixel.
        for t in 0..b.group.len() {
            let first = b.pixel[t * MR];
            b.pixel[t * MR..(t + 1) * MR]
                .iter_mut()
                .filter(|p| **p == usize::MAX)
                .for_each(|p| *p = first);
        }
        for &taps in &b.taps {
            for ph in 0..kk {
                b.rows.push(if taps == u64::MAX {
                    Vec::new()
                } else {
                    (0..tkc as u32)
                        .filter(|&p| taps >> ((ph + p as usize) % kk) & 1 != 0)
                        .collect()
                });
            }
        }
        Some(b)
    }

    /// The input rows `iy0..iy1` that output rows `ya..=yb` read: those whose padded row
    /// `s (ya + rr) + py` has `rr` below the phase rows read.
    fn input_rows(&self, ya: usize, yb: usize) -> (usize, usize) {
        let (s, pad, h) = (self.stride, self.pad, self.h);
        let reach = (self.kh - 1) / s + 1;
        let iy0 = (s * ya).saturating_sub(pad).min(h);
        let iy1 = (s * (yb + reach - 1) + s).saturating_sub(pad).min(h);
        (iy0, iy1)
    }

    /// Appends the cache lines of the input that [`Self::depth_block`] copies for depth rows
    /// `pc..pc + kc` of the super-block `sb`.
    fn source_lines(&self, sb: &SuperBlock, (pc, kc): (usize, usize), out: &mut Vec<usize>) {
        let (c0, c1) = self.depth_channels(pc, kc);
        for &(b, ya, yb) in &sb.segs {
            let (iy0, iy1) = self.input_rows(ya, yb);
            if iy0 == iy1 {
                continue;
            }
            for ci in c0..c1 {
                let plane = self.x.wrapping_add((b * self.c + ci) * self.h * self.w) as usize;
                let row = |iy: usize| plane + 4 * iy * self.w;
                crate::gemm_avx512::push_lines(out, row(iy0), row(iy1));
            }
        }
    }

    /// The input channels `c0..c1` that depth rows `pc..pc + kc` read.
    fn depth_channels(&self, pc: usize, kc: usize) -> (usize, usize) {
        let kk = self.kh * self.kw;
        (pc / kk, (pc + kc - 1) / kk + 1)
    }

    /// The valid pixels of input channels `c0..c1` for the super-block `sb` into `buf`, whose
    /// padding [`Self::super_block`] zeroed: input row by input row, each split into its
    /// stride phases at once (stride 1 or 2, every phase read).
    ///
    /// # Safety
    /// `I`'s features; `x` holds every image the super-block touches.
    #[inline(always)]
    unsafe fn copy_rows<I: Isa>(&self, sb: &SuperBlock, (c0, c1): (usize, usize), buf: &mut [f32]) {
        unsafe {
            let (_, _, wq) = self.dims();
            let (s, pad, w) = (self.stride, self.pad, self.w);
            let dst = buf.as_mut_ptr();
            for (j, &(b, ya, yb)) in sb.segs.iter().enumerate() {
                let (iy0, iy1) = self.input_rows(ya, yb);
                for ci in c0..c1 {
                    let plane = self.x.add((b * self.c + ci) * self.h * w);
                    let slot = j * sb.seg + (ci - c0) * s * s * sb.plane;
                    for iy in iy0..iy1 {
                        let (py, rr) = ((iy + pad) % s, (iy + pad) / s - ya);
                        let src = plane.add(iy * w);
                        if s == 1 {
                            I::copy_row(src, dst.add(slot + rr * wq + pad), w);
                            continue;
                        }
                        let row = |px: usize| dst.add(slot + (py * 2 + px) * sb.plane + rr * wq);
                        I::split_row2(src, w, pad, (row(0), row(1)));
                    }
                }
            }
        }
    }

    /// Copies the input channels that depth rows `pc..pc + kc` read for the super-block `sb`
    /// into `buf` (zero padded, split into phases) and writes those rows' offsets to `offs`.
    ///
    /// # Safety
    /// `I`'s features; `x` holds every image the super-block touches.
    #[inline(always)]
    unsafe fn depth_block<I: Isa>(
        &self,
        sb: &SuperBlock,
        (pc, kc): (usize, usize),
        buf: &mut scratch::Buf,
        offs: &mut Vec<usize>,
    ) {
        unsafe {
            let (_, _, wq) = self.dims();
            let (s, (sy, sx)) = (self.stride, self.phases());
            let kk = self.kh * self.kw;
            let (c0, c1) = self.depth_channels(pc, kc);
            if s <= 2 && sy == s && sx == s {
                // The net's convolutions: A/B +8-23 % on four stride-2 forwards, +1.5-3 % on
                // nine stride-1 ones and +1-7 % on twelve input gradients, against phase rows
                // one call each (with their padding), which were 5-11 % of the samples.
                self.copy_rows::<I>(sb, (c0, c1), buf);
            } else {
                let reach = (self.kh - 1) / s + 1;
                for (j, &(b, ya, yb)) in sb.segs.iter().enumerate() {
                    for ci in c0..c1 {
                        let src = std::slice::from_raw_parts(
                            self.x.add((b * self.c + ci) * self.h * self.w),
                            self.h * self.w,
                        );
                        for ph in 0..sy * sx {
                            let (py, px) = (ph / sx, ph % sx);
                            let at = j * sb.seg + ((ci - c0) * sy * sx + ph) * sb.plane;
                            let cols = crate::conv::valid_range(wq, self.w, s, px, self.pad);
                            for (rr, dr) in buf[at..at + sb.plane].chunks_exact_mut(wq).enumerate()
                            {
                                // Phase row rr is padded row s (ya + rr) + py, input row that - pad.
                                let iy = (s * (ya + rr) + py)
                                    .checked_sub(self.pad)
                                    .filter(|&iy| iy < self.h && rr < yb - ya + reach);
                                let row = iy.map(|iy| &src[iy * self.w..][..self.w]);
                                I::phase_row(dr, row, (s, px, self.pad), cols);
                            }
                        }
                    }
                }
            }
            offs.clear();
            offs.extend((pc..pc + kc).map(|r| {
                let (ci, t) = (r / kk, r % kk);
                let (ky, kx) = (t / self.kw, t % self.kw);
                let ph = (ky % s) * sx + kx % s;
                ((ci - c0) * sy * sx + ph) * sb.plane + (ky / s) * wq + kx / s
            }));
        }
    }
}

/// Where [`run`] finds its weight panels.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum Weights<'a> {
    /// Packed once for the whole product.
    Packed(&'a PackedW),
    /// Channels `o0..` of the caller's weights, packed one depth block at a time.
    Src { src: WeightSrc, o0: usize },
}

/// Where [`run`] writes its finished pixels: the NCHW output `[images, m, l]` of `total`
/// pixels and its bias, and the first channel of the caller's share.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Out<'a> {
    y: *mut f32,
    m: usize,
    l: usize,
    total: usize,
    o0: usize,
    bias: Option<&'a [f32]>,
    /// A thread's share of `y` from which it is written with non-temporal stores.
    stream_min_bytes: usize,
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
unsafe fn store_nchw(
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
                    let t = crate::gemm_avx512::transpose16(r);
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

/// The convolution of a [`JitInput`] as a channel-vector product: `y = w[m, k] * im2col(x)
/// + bias`, NCHW `[nimg, m, oh ow]`, with no padded copy made first.
///
/// # Safety
/// The CPU supports `level`, which is AVX-512F or AVX2 with FMA. `inp.x` holds `nimg` images of `inp.c x inp.h x inp.w`; `k` is
/// `c kh kw`; `w` describes an `m x k` matrix; `y` holds `nimg * m * oh * ow` elements and
/// aliases nothing. A thread whose share of `y` is at least `stream_min_bytes` writes it
/// with non-temporal stores (the same values).
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn shift_gemm_t(
    level: Level,
    m: usize,
    k: usize,
    w: WeightSrc,
    inp: &JitInput,
    nimg: usize,
    bias: Option<&[f32]>,
    y: *mut f32,
    stream_min_bytes: usize,
) {
    unsafe {
        assert_eq!(k, inp.c * inp.kh * inp.kw, "shift_gemm_t: depth");
        let args = (m, k, w, nimg, bias, y, stream_min_bytes);
        match level {
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => product::<Avx512>(inp, args),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => product::<Avx2>(inp, args),
            _ => unreachable!("shift_gemm_t at {level:?}: callers check `level()`"),
        }
    }
}

/// The arguments of [`shift_gemm_t`] after its input: `m`, `k`, `w`, `nimg`, `bias`, `y` and
/// `stream_min_bytes`.
type ProductArgs<'a> = (
    usize,
    usize,
    WeightSrc,
    usize,
    Option<&'a [f32]>,
    *mut f32,
    usize,
);

/// [`shift_gemm_t`] on the instruction set `I`.
///
/// # Safety
/// As for [`shift_gemm_t`], on a CPU that supports `I`.
#[cfg(target_arch = "x86_64")]
unsafe fn product<I: Isa>(inp: &JitInput, (m, k, w, nimg, bias, y, stream_min_bytes): ProductArgs) {
    unsafe {
        let (_, l, _) = inp.dims();
        let total = nimg * l;
        if m == 0 || total == 0 {
            return;
        }
        assert!(k > 0, "shift_gemm_t: depth 0");
        let tiles = total.div_ceil(MR);
        let threads = rayon::current_num_threads().max(1);
        let yp = y as usize;
        // Split the pixels unless they leave the threads less equal shares than the
        // channels in whole panels do (the small maps' many channels), or the weights are
        // big. With many tiles and at most two panels the pixels split anyway: by shares
        // alone, the 16x20 maps' 267 tiles (one more for one thread) split 128 channels, and
        // A/B the pixel split is +2-4 % on those forwards and +4-6 % on the 128-channel
        // input gradient there (but -2-3 % on the 384-channel one, which keeps the rule).
        let pix_share = tiles.div_ceil(threads) * threads * 1000 / tiles;
        let per_ch = m.div_ceil(threads).next_multiple_of(16);
        let ch_share = per_ch * threads * 1000 / m;
        let pixels_even = (tiles >= PIXEL_SPLIT_MIN_TILES && m <= 2 * NR) || pix_share <= ch_share;
        // At stride 1, equal shares of whole panels split the channels whatever the pixels:
        // each thread's blocks of tiles then pass over one weight panel after another without
        // switching back (A/B +9-10 % on the 256->256 14x20 forward and input gradient,
        // +10-11 % on the 384->128 16x20 forward, +3-10 % on the 128->128 16x20 one, +4-5 %
        // on the 384->128 28x40 one, +2-3 % on the 128->128 28x40 forward and input gradient;
        // with 96 channels per thread, -4 to -5 % on the 192-channel input gradients). At
        // stride 2 only with two panels or more per thread (+4.6-7.8 % on the 128->256 28x40
        // forward, three runs): with one, each thread's padding and phase split of the whole
        // input cost more (-8 to -9 % on the 64->128 56x80 forward, -6 to +1 % at 32x40).
        let whole_panels = (inp.stride == 1 || per_ch >= 2 * NR)
            && per_ch.is_multiple_of(NR)
            && per_ch * threads == m;
        if threads == 1 || per_ch < NR || (pixels_even && m * k < BIG_WEIGHTS && !whole_panels) {
            // Pixel split: weights packed once for all.
            let pw = PackedW::new::<I>((0, m), k, TKC, w, threads > 1);
            let per = tiles.div_ceil(threads);
            (0..threads).into_par_iter().for_each(|t| {
                let (t0, t1) = (t * per, ((t + 1) * per).min(tiles));
                if t0 < t1 {
                    let out = Out {
                        y: yp as *mut f32,
                        m,
                        l,
                        total,
                        o0: 0,
                        bias,
                        stream_min_bytes,
                    };
                    // SAFETY: tiles t0..t1 own their pixels of y.
                    I::run(Weights::Packed(&pw), m, k, inp, (t0, t1), &out)
                }
            });
            scratch::give(pw.buf);
        } else {
            // Channel split (few pixels): each thread packs and computes its own channels.
            let per = per_ch;
            (0..m.div_ceil(per)).into_par_iter().for_each(|t| {
                let (o0, o1) = (t * per, ((t + 1) * per).min(m));
                let out = Out {
                    y: yp as *mut f32,
                    m,
                    l,
                    total,
                    o0,
                    bias,
                    stream_min_bytes,
                };
                // SAFETY: w has rows o0..o1; this thread owns channels o0..o1 of y.
                {
                    I::run(
                        Weights::Src { src: w, o0 },
                        o1 - o0,
                        k,
                        inp,
                        (0, tiles),
                        &out,
                    );
                }
            });
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::simd::testing;

    /// Uniform values in [-0.5, 0.5) from `seed` (a linear congruential generator).
    pub(crate) fn uniform(mut seed: u64) -> impl FnMut() -> f32 {
        move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        }
    }

    /// The levels the channel-vector product has that this run can use, reporting the others
    /// as skipped.
    fn product_levels() -> Vec<Level> {
        testing::levels(&[Level::Avx512, Level::Avx2Fma])
    }

    /// `shift_gemm_t` of `nimg` images `x` of `c x h x w` (a `kh x kw` kernel, padding,
    /// stride) with `m` output channels, into an output that starts as garbage (NaN: every
    /// element must be overwritten), at each of `levels` (supported), which must all give
    /// the same values; returns them.
    fn jit_product(
        levels: &[Level],
        x: &[f32],
        (c, h, w): (usize, usize, usize),
        (kh, kw, pad, stride): (usize, usize, usize, usize),
        (m, nimg): (usize, usize),
        src: WeightSrc,
        bias: Option<&[f32]>,
    ) -> Vec<f32> {
        let inp = JitInput {
            x: x.as_ptr(),
            c,
            h,
            w,
            kh,
            kw,
            pad,
            stride,
        };
        let (_, l, _) = inp.dims();
        let run = |level, stream_min_bytes| {
            let mut y = crate::Aligned::filled(nimg * m * l, f32::NAN, 1 << 14);
            // SAFETY: the level is supported (the callers' product_levels); the sizes are the
            // function's contract.
            unsafe {
                shift_gemm_t(
                    level,
                    m,
                    c * kh * kw,
                    src,
                    &inp,
                    nimg,
                    bias,
                    y.as_mut_ptr(),
                    stream_min_bytes,
                )
            };
            y.to_vec()
        };
        let first = *levels.first().expect("callers pass a level");
        let y = run(first, usize::MAX);
        for &level in levels {
            // Every instruction set sums each element in the same order: the same values.
            if level != first {
                assert!(
                    run(level, usize::MAX) == y,
                    "{m} x {c}x{h}x{w} k {kh}x{kw}: {level:?} differs from {first:?}"
                );
            }
            // Written with non-temporal stores (wherever 16 pixels fill an aligned line):
            // the same values.
            assert!(
                run(level, 0) == y,
                "{m} x {c}x{h}x{w} k {kh}x{kw}: the streamed output differs at {level:?}"
            );
        }
        y
    }

    /// Checks `shift_gemm_t` against a naive product for `(m, k, ow, oh, nimg)` (a 1x1
    /// convolution of `k` channels), with the weights row-major, transposed and as a flipped
    /// kernel, with and without a bias, at each of `levels`.
    fn check(levels: &[Level], m: usize, k: usize, ow: usize, oh: usize, nimg: usize) {
        let mut rnd = uniform(11 + (m * 31 + k) as u64);
        let l = oh * ow;
        let x: Vec<f32> = (0..nimg * k * l).map(|_| rnd()).collect();
        let w: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
        let wt: Vec<f32> = (0..k * m).map(|i| w[(i % m) * k + i / m]).collect();
        // The same matrix as the flipped kernel of an input gradient [k / kk, m, kk].
        let kk = [9, 3, 1]
            .into_iter()
            .find(|d| k.is_multiple_of(*d))
            .unwrap();
        let mut wf = vec![0.0f32; m * k];
        for o in 0..m {
            for p in 0..k {
                wf[((p / kk) * m + o) * kk + kk - 1 - p % kk] = w[o * k + p];
            }
        }
        let bias: Vec<f32> = (0..m).map(|_| rnd()).collect();
        for (layout, with_bias) in [(0, false), (1, true), (0, true), (2, true)] {
            let trans = layout == 1;
            let src = if layout == 2 {
                WeightSrc::Flipped {
                    ptr: wf.as_ptr(),
                    m,
                    kk,
                }
            } else if trans {
                WeightSrc::Mat {
                    ptr: wt.as_ptr(),
                    rs: 1,
                    cs: m as isize,
                }
            } else {
                WeightSrc::Mat {
                    ptr: w.as_ptr(),
                    rs: k as isize,
                    cs: 1,
                }
            };
            let b = with_bias.then_some(&bias[..]);
            let y = jit_product(levels, &x, (k, oh, ow), (1, 1, 0, 1), (m, nimg), src, b);
            for bi in 0..nimg {
                for o in 0..m {
                    for q in 0..l {
                        let want: f32 = (0..k)
                            .map(|r| w[o * k + r] * x[(bi * k + r) * l + q])
                            .sum::<f32>()
                            + if with_bias { bias[o] } else { 0.0 };
                        let got = y[(bi * m + o) * l + q];
                        assert!(
                            (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                            "m {m} k {k} {oh}x{ow} layout {layout}: y[{bi}, {o}, {q}] = {got}, want {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn matches_a_naive_product() {
        let levels = product_levels();
        if levels.is_empty() {
            return;
        }
        // Channel tails (m % 16, m % 64), depth blocks and depth tails (k % 16), a last
        // tile short of six pixels, tiles across rows and images, single-column maps, and a
        // copy wide enough for the shorter blocks of tiles (TILES_PER_BLOCK_WIDE).
        for &(m, k, ow, oh, nimg) in &[
            (80, 150, WIDE_PITCH + 2, 2, 2),
            (64, 27, 5, 4, 2),
            (13, 9, 3, 3, 1),
            (100, 200, 10, 3, 3),
            (128, 300, 1, 5, 1),
            (70, 400, 7, 2, 2),
        ] {
            check(&levels, m, k, ow, oh, nimg);
        }
    }

    /// Checks `shift_gemm_t` against a naive convolution of `nimg` images at each of
    /// `levels`.
    fn check_jit(
        levels: &[Level],
        m: usize,
        c: usize,
        (h, w): (usize, usize),
        (kh, kw, pad, stride): (usize, usize, usize, usize),
        nimg: usize,
    ) {
        let mut rnd = uniform(5 + (m * 131 + c * 7 + h) as u64);
        let x: Vec<f32> = (0..nimg * c * h * w).map(|_| rnd()).collect();
        let k = c * kh * kw;
        let wt: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
        let bias: Vec<f32> = (0..m).map(|_| rnd()).collect();
        let (oh, ow) = (
            (h + 2 * pad - kh) / stride + 1,
            (w + 2 * pad - kw) / stride + 1,
        );
        let src = WeightSrc::Mat {
            ptr: wt.as_ptr(),
            rs: k as isize,
            cs: 1,
        };
        let geo = (kh, kw, pad, stride);
        let y = jit_product(levels, &x, (c, h, w), geo, (m, nimg), src, Some(&bias));
        for b in 0..nimg {
            for o in 0..m {
                for (oy, ox) in (0..oh).flat_map(|a| (0..ow).map(move |z| (a, z))) {
                    let mut want = bias[o];
                    for r in 0..k {
                        let (ci, t) = (r / (kh * kw), r % (kh * kw));
                        let (iy, ix) = (stride * oy + t / kw, stride * ox + t % kw);
                        if (pad..h + pad).contains(&iy) && (pad..w + pad).contains(&ix) {
                            want += wt[o * k + r] * x[((b * c + ci) * h + iy - pad) * w + ix - pad];
                        }
                    }
                    let got = y[((b * m + o) * oh + oy) * ow + ox];
                    assert!(
                        (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "m {m} c {c} {h}x{w} k {kh}x{kw} pad {pad}: y[{b}, {o}, {oy}, {ox}] = {got}, want {want}"
                    );
                }
            }
        }
    }

    /// A [`JitInput`] over `x` (images of `c x h x w`) for a square `kk x kk` kernel.
    fn square_input(
        x: &[f32],
        (c, h, w): (usize, usize, usize),
        (kk, pad, stride): (usize, usize, usize),
    ) -> JitInput {
        JitInput {
            x: x.as_ptr(),
            c,
            h,
            w,
            kh: kk,
            kw: kk,
            pad,
            stride,
        }
    }

    #[test]
    fn border_groups_skip_exactly_the_taps_that_read_the_padding() {
        // (c, h, w, kernel, pad, stride, images, pixels per super-block)
        let mut grouped = 0;
        for &(c, h, w, kk, pad, stride, nimg, per) in &[
            (3, 4, 5, 3, 1, 1, 5, 1000),
            (2, 7, 10, 3, 1, 1, 5, 1000),
            (2, 7, 10, 3, 1, 1, 5, 33),
            (2, 8, 9, 3, 1, 2, 3, 1000),
            (1, 6, 7, 5, 2, 1, 2, 1000),
            (2, 5, 5, 3, 0, 1, 2, 1000),
            (2, 3, 40, 3, 1, 1, 2, 1000),
        ] {
            let x = vec![0.0f32; nimg * c * h * w];
            let inp = square_input(&x, (c, h, w), (kk, pad, stride));
            let (ow, l, _) = inp.dims();
            let reads = |q: usize, t: usize| {
                let (oy, ox) = (q % l / ow, q % ow);
                let (iy, ix) = (stride * oy + t / kk, stride * ox + t % kk);
                (pad..h + pad).contains(&iy) && (pad..w + pad).contains(&ix)
            };
            for q0 in (0..nimg * l).step_by(per) {
                let q1 = (q0 + per).min(nimg * l);
                let Some(b) = inp.borders((q0, q1), TKC) else {
                    continue;
                };
                grouped += 1;
                assert_eq!(b.pixel.len(), b.group.len() * MR);
                for q in q0..q1 {
                    let slot = b.slot[q - q0];
                    assert_eq!(b.pixel[slot], q - q0, "{h}x{w} s{stride}: pixel {q}");
                    // The tile's group runs exactly the taps this pixel reads from the input.
                    let taps = b.taps[b.group[slot / MR]];
                    for t in 0..kk * kk {
                        let runs = taps == u64::MAX || taps >> t & 1 != 0;
                        assert_eq!(runs, reads(q, t), "{h}x{w} s{stride}: pixel {q} tap {t}");
                    }
                }
                // Every tile pixel (the repeats too) belongs to its tile's group.
                for (slot, &q) in b.pixel.iter().enumerate() {
                    assert_eq!(b.group[b.slot[q] / MR], b.group[slot / MR]);
                }
                for (t, &g) in b.group.iter().enumerate() {
                    for ph in 0..kk * kk {
                        let want: Vec<u32> = (0..TKC as u32)
                            .filter(|&p| {
                                let tap = (ph + p as usize) % (kk * kk);
                                b.taps[g] != u64::MAX && b.taps[g] >> tap & 1 != 0
                            })
                            .collect();
                        let got = b.rows(t, ph, TKC).map_or(Vec::new(), |r| r.to_vec());
                        assert_eq!(got, want);
                    }
                }
            }
        }
        // Grouped: the whole 4x5 and 7x10 batches and the 3x40 strip (all its rows are
        // borders). Not: the unpadded map, 33-pixel super-blocks and the 5x5 kernel's 25
        // classes (too many part-filled tiles), the stride-2 map (only its first row and
        // column are borders).
        assert_eq!(grouped, 3);
    }

    #[test]
    fn just_in_time_padding_matches_a_naive_convolution() {
        let levels = product_levels();
        if levels.is_empty() {
            return;
        }
        let check_jit = |m, c, hw, geo, nimg| check_jit(&levels, m, c, hw, geo, nimg);
        // 3x3 with padding 1 (depth blocks ending inside a channel, a last tile short of six
        // pixels), wide rows (64-deep blocks), no padding, 5x5 with padding 2 on a map
        // narrower than the kernel's reach, one-row maps, and many images per super-block.
        check_jit(70, 30, (7, 9), (3, 3, 1, 1), 3);
        check_jit(64, 20, (5, 70), (3, 3, 1, 1), 2);
        check_jit(16, 9, (6, 7), (3, 3, 0, 1), 2);
        check_jit(20, 6, (3, 4), (5, 5, 2, 1), 2);
        check_jit(33, 17, (1, 11), (3, 3, 1, 1), 4);
        check_jit(16, 3, (2, 3), (3, 3, 1, 1), 300);
        // Stride 2 (phase planes), even and odd sizes, and stride 3.
        check_jit(40, 20, (8, 10), (3, 3, 1, 2), 3);
        check_jit(24, 7, (9, 13), (3, 3, 1, 2), 2);
        check_jit(16, 5, (5, 140), (3, 3, 1, 2), 2);
        // Stride 2 without padding, with an even padding (where the even input columns go
        // to the first phase), and a 1x1 kernel reading one phase only.
        check_jit(16, 6, (9, 33), (3, 3, 0, 2), 2);
        check_jit(16, 6, (11, 35), (5, 5, 2, 2), 2);
        check_jit(16, 6, (9, 12), (1, 1, 0, 2), 2);
        check_jit(16, 4, (10, 11), (5, 5, 2, 3), 2);
    }

    #[test]
    fn prefetched_source_lines_cover_the_rows_each_depth_block_reads() {
        use std::collections::HashSet;
        // (c, h, w, kernel, pad, stride, images, pixels per super-block)
        for &(c, h, w, kk, pad, stride, nimg, per) in &[
            (5, 9, 20, 3, 1, 1, 3, 60),
            (4, 7, 33, 3, 1, 2, 2, 25),
            (3, 11, 35, 5, 2, 2, 2, 1000),
            (6, 6, 7, 3, 0, 1, 2, 13),
            (2, 10, 11, 5, 2, 3, 1, 7),
        ] {
            let x = vec![0.0f32; nimg * c * h * w];
            let inp = square_input(&x, (c, h, w), (kk, pad, stride));
            let (ow, l, _) = inp.dims();
            let line = |i: usize| (x.as_ptr() as usize + 4 * i) / 64 * 64;
            let (first, last) = (line(0), line(x.len() - 1));
            let (mut buf, mut at) = (scratch::Buf::default(), Vec::new());
            let k = c * kk * kk;
            for q0 in (0..nimg * l).step_by(per) {
                let q1 = (q0 + per).min(nimg * l);
                let sb = inp.super_block((q0, q1), q1 - q0, TKC, &mut buf, &mut at);
                for pc in (0..k).step_by(TKC / 4) {
                    let kc = (TKC / 4).min(k - pc);
                    let mut got = Vec::new();
                    inp.source_lines(&sb, (pc, kc), &mut got);
                    let got: HashSet<usize> = got.into_iter().collect();
                    // Every input element a pixel of this super-block reads at these depths.
                    for q in q0..q1 {
                        let (b, oy, ox) = (q / l, q % l / ow, q % l % ow);
                        for r in pc..pc + kc {
                            let (ci, t) = (r / (kk * kk), r % (kk * kk));
                            let (iy, ix) = (stride * oy + t / kk, stride * ox + t % kk);
                            if (pad..h + pad).contains(&iy) && (pad..w + pad).contains(&ix) {
                                let i = ((b * c + ci) * h + iy - pad) * w + ix - pad;
                                assert!(
                                    got.contains(&line(i)),
                                    "{c}x{h}x{w} k{kk} s{stride}: q {q} r {r}"
                                );
                            }
                        }
                    }
                    assert!(got.iter().all(|&a| (first..=last).contains(&a)));
                }
            }
            scratch::give(buf);
        }
    }

    #[test]
    fn channel_split_and_super_blocks_match_a_naive_product() {
        let levels = product_levels();
        if levels.is_empty() {
            return;
        }
        let check = |m, k, ow, oh, nimg| check(&levels, m, k, ow, oh, nimg);
        // Weights of BIG_WEIGHTS elements or more: the per-thread, per-depth-block packing
        // (when the pool has several threads).
        check(160, BIG_WEIGHTS / 160 + 7, 3, 2, 2);
        // More tiles than one super-block of the accumulator (sized by the run's 32
        // channels) in each thread's share.
        let tiles = 2 * (SUPER_FLOATS / (MR * 32)).next_multiple_of(TILES_PER_BLOCK) + 5;
        check(32, 20, 16, (tiles * MR).div_ceil(16), 1);
        // The same for the channel split (160 channels in 80-channel halves, each its own
        // blocks of the accumulator: an odd number of tiles shares them out less evenly).
        let tiles = 2 * (SUPER_FLOATS / (MR * 160)).next_multiple_of(TILES_PER_BLOCK) + 5;
        let oh = (tiles * MR).div_ceil(7) | 1;
        assert!((7 * oh).div_ceil(MR) % 2 == 1);
        check(160, 20, 7, oh, 1);
    }
}
