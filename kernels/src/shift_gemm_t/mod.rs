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
//! The driver is written once ([`product::run_with`]) and compiled for AVX-512F and for AVX2
//! with FMA ([`Isa`]); the AVX2 tile kernel computes the same tile as four strips of 16
//! channels, in the same order, so both give the same bits.

pub(crate) mod kernels;
pub(crate) mod product;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::scratch;

use crate::simd::Level;

use rayon::prelude::*;

/// Output channels per weight panel (four 16-lane vectors).
pub(crate) const NR: usize = 64;

/// Output pixels per tile.
pub(crate) const MR: usize = 6;

/// Depth (rows of the product) per block: a panel (`TKC x 64` floats) and the copy's lines
/// for a block of tiles stay in L1 together.
pub(crate) const TKC: usize = 96;

/// Tiles per block on copies with rows of [`WIDE_PITCH`] floats or more: a block of 24
/// tiles there reads about 20 lines per input channel (3.8 padded rows), 16 about 16.
pub(crate) const TILES_PER_BLOCK_WIDE: usize = 16;

/// Copy pitch from which the blocks of tiles are [`TILES_PER_BLOCK_WIDE`] long.
pub(crate) const WIDE_PITCH: usize = 64;

/// Weight matrices of at least this many elements are packed one depth block at a time by
/// each thread for its own channels (the channel split): packed whole, their panels go to
/// memory and back.
pub(crate) const BIG_WEIGHTS: usize = 1 << 20;

/// Floats of the accumulator ([`Acc`]) per super-block of tiles (1 MiB), which stay in L2
/// across the depth blocks: the whole one (up to 17 MB) would go to memory once per block.
pub(crate) const SUPER_FLOATS: usize = 1 << 18;

/// Tiles from which a product of at most two panels splits its pixels among the threads
/// whatever their shares: a tile more for one thread is then under 1 % of its work.
pub(crate) const PIXEL_SPLIT_MIN_TILES: usize = 128;

/// The least share (0-1) of a super-block's depth steps that grouping its border pixels
/// must save: their tiles fill less well and read pixels of many rows.
pub(crate) const BORDER_GAIN: f64 = 0.07;

/// Tiles per block: each weight panel is loaded once per block of tiles.
pub(crate) const TILES_PER_BLOCK: usize = 24;

/// Output channels `o0..o1` of a weight matrix `w` ([`WeightSrc`]) packed into 64-channel
/// panels per depth block: block `pc` starts at `pc * pad(o1 - o0)`, and holds the panels
/// one after another, each `kc x 64` (`panel[p * 64 + j] = w[o0 + 64 jp + j, pc + p]`,
/// zero past `o1`).
#[cfg(target_arch = "x86_64")]
pub(crate) struct PackedW {
    buf: scratch::Buf,
    /// Channels covered, rounded up to whole panels.
    m_pad: usize,
}

/// Column `q` of the 16-channel columns of `m` channels in 64-channel panels: its panel, its
/// first channel within the panel, and how many of its 16 channels exist.
pub(crate) fn column(q: usize, m: usize) -> (usize, usize, usize) {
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
        // long sequential streams (tasks per depth block would read 512-byte pieces of every
        // row, which the prefetchers do not follow).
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
/// packing, its transposing store and its input row copies, and [`product::run_with`] compiled with
/// the set's features enabled ([`Isa::run`]). The panels, tiles and accumulator blocks are the
/// same on every set.
#[cfg(target_arch = "x86_64")]
pub(crate) trait Isa {
    /// Whether the channel split prefetches the next depth block's weights spread over the
    /// kernel calls ([`weight_lines`]) rather than in one burst per column before packing
    /// ([`prefetch_weights`]).
    const SPREAD_WEIGHT_PREFETCH: bool;
    /// The tile kernel ([`kernels::kernel_t`]).
    ///
    /// # Safety
    /// As for [`kernels::kernel_t`] (the CPU supports this set).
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
    /// One 16-channel column of a weight panel ([`kernels::pack_vector`]).
    ///
    /// # Safety
    /// As for [`kernels::pack_vector`] (the CPU supports this set).
    unsafe fn pack_vector(
        src: &WeightSrc,
        o: usize,
        rows: usize,
        blk: (usize, usize),
        dst: *mut f32,
        gather: bool,
    );
    /// A super-block's pixels to NCHW ([`kernels::store_nchw`]).
    ///
    /// # Safety
    /// As for [`kernels::store_nchw`] (the CPU supports this set).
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
    /// [`crate::rows::split_row2`].
    ///
    /// # Safety
    /// As for [`crate::rows::split_row2`] (the CPU supports this set).
    unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32));
    /// [`crate::rows::phase_row`].
    ///
    /// # Safety
    /// As for [`crate::rows::phase_row`] (the CPU supports this set).
    unsafe fn phase_row(
        dr: &mut [f32],
        row: Option<&[f32]>,
        spp: (usize, usize, usize),
        cols: (usize, usize),
    );
    /// [`product::run_with`] on this set.
    ///
    /// # Safety
    /// As for [`product::run_with`] (the CPU supports this set).
    unsafe fn run(wts: Weights, m: usize, k: usize, inp: &JitInput, t: (usize, usize), out: &Out);
}

/// The instruction set the channel-vector product runs on here, if it runs at all (AVX-512F,
/// else AVX2 with FMA).
pub(crate) fn level() -> Option<Level> {
    [Level::Avx512, Level::Avx2Fma]
        .into_iter()
        .find(|l| l.supported())
}

/// The byte ranges `(lo, hi)` that [`kernels::pack_vector`] reads for channels `o..o + rows` at
/// depth `pc..pc + kc`, each given to `f`: pieces of rows far apart (up to 384 bytes of each
/// weight row, or each input channel's taps of the flipped kernel), which the hardware
/// prefetchers do not follow. (Other layouts: none.)
pub(crate) fn weight_ranges(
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
pub(crate) fn weight_lines(
    src: &WeightSrc,
    o: usize,
    rows: usize,
    blk: (usize, usize),
    out: &mut Vec<usize>,
) {
    weight_ranges(src, o, rows, blk, |lo, hi| {
        crate::gemm_avx512::push_lines(out, lo, hi)
    });
}

/// Prefetches (into L2) the cache lines of [`weight_ranges`] at once.
#[cfg(target_arch = "x86_64")]
pub(crate) fn prefetch_weights(src: &WeightSrc, o: usize, rows: usize, blk: (usize, usize)) {
    weight_ranges(src, o, rows, blk, |lo, hi| {
        for line in lo / 64..hi.div_ceil(64) {
            // SAFETY: prefetches never fault; the address is only a hint.
            unsafe { _mm_prefetch::<_MM_HINT_T1>((line * 64) as *const i8) };
        }
    });
}

/// A super-block's accumulator: per tile and weight panel, a block of the tile's six
/// pixel rows of 64 channels, so that each kernel call reads and writes 24 consecutive
/// lines. (Rows of all the channels, `m` floats per pixel, would put every tile's rows of a
/// panel in the same few L1 sets, 2 KiB apart for 512 channels.)
#[derive(Clone, Copy)]
pub(crate) struct Acc {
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

/// A super-block's output pixels grouped by the kernel taps that read the input rather than
/// its zero padding, each group in tiles of its own, so that the tiles of the border pixels
/// skip the depth rows of their other taps (oneDNN's direct convolutions skip them too: a
/// 4x5 map's 3x3 taps are 28 % padding, a 7x10 map's 16 %, a 14x20 map's 8 %).
pub(crate) struct Borders {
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
pub(crate) struct SuperBlock {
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
        (ow, oh * ow, crate::geom::phase_len(self.w, self.pad, s))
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
                // The net's convolutions: each input row split into its phases at once, not
                // one call per phase row (with its padding).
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
                            let cols = crate::geom::valid_range(wq, self.w, s, px, self.pad);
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

/// Where [`Isa::run`] finds its weight panels.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) enum Weights<'a> {
    /// Packed once for the whole product.
    Packed(&'a PackedW),
    /// Channels `o0..` of the caller's weights, packed one depth block at a time.
    Src { src: WeightSrc, o0: usize },
}

/// Where [`Isa::run`] writes its finished pixels: the NCHW output `[images, m, l]` of `total`
/// pixels and its bias, and the first channel of the caller's share.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(crate) struct Out<'a> {
    y: *mut f32,
    m: usize,
    l: usize,
    total: usize,
    o0: usize,
    bias: Option<&'a [f32]>,
    /// A thread's share of `y` from which it is written with non-temporal stores.
    stream_min_bytes: usize,
}

#[cfg(test)]
pub(crate) mod tests;
