//! The channel-vector product itself: the instruction sets' [`Isa`] implementations, the
//! split among the threads and the depth-block loop ([`run_with`]).

use crate::scratch;
use crate::simd::Level;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::kernels::*;
use super::*;

/// AVX-512F: 16-lane vectors, four per panel row.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Isa for Avx512 {
    /// One burst per column before packing.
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
    /// As for [`crate::rows::split_row2`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
        unsafe { crate::rows::split_row2(src, w, pad, d) }
    }
    /// # Safety
    /// As for [`crate::rows::phase_row`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn phase_row(
        dr: &mut [f32],
        row: Option<&[f32]>,
        spp: (usize, usize, usize),
        cols: (usize, usize),
    ) {
        unsafe { crate::rows::phase_row(dr, row, spp, cols) }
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
pub(crate) struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Isa for Avx2 {
    /// Spread over the kernel calls: the faster of the two on AVX2.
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
    /// As for [`crate::rows::split_row2`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
        unsafe { crate::rows::split_row2_avx2(src, w, pad, d) }
    }
    /// # Safety
    /// As for [`crate::rows::phase_row`] (the CPU supports this set).
    #[inline(always)]
    unsafe fn phase_row(
        dr: &mut [f32],
        row: Option<&[f32]>,
        spp: (usize, usize, usize),
        cols: (usize, usize),
    ) {
        unsafe { crate::rows::phase_row_avx2(dr, row, spp, cols) }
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
pub(crate) unsafe fn run_avx512(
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
pub(crate) unsafe fn run_avx2(
    wts: Weights,
    m: usize,
    k: usize,
    inp: &JitInput,
    t: (usize, usize),
    out: &Out,
) {
    unsafe { run_with::<Avx2>(wts, m, k, inp, t, out) }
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
pub(crate) unsafe fn run_with<I: Isa>(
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
        // (sized by the run's own channels: sized by all of them, the channel split's
        // super-blocks came out twice as many, each repacking the weights).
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
                // the copy, which would read them from memory; spread over the kernel calls, not
                // one burst per block.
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
                                // computes.
                                prefetch_weights(&src, o, rows, (pc + kc, tkc.min(k - pc - kc)));
                            }
                            // Gathers rather than transposes here: the faster for this
                            // per-block packing (the whole-matrix one, where both ran alike,
                            // transposes).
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
            // The super-block's pixels are done: to NCHW while their blocks are in L2, not in
            // a separate parallel pass over the whole accumulator afterwards.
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
pub(crate) type ProductArgs<'a> = (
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
        // alone, the 16x20 maps' 267 tiles (one more for one thread) would split their 128
        // channels, the slower split there.
        let pix_share = tiles.div_ceil(threads) * threads * 1000 / tiles;
        let per_ch = m.div_ceil(threads).next_multiple_of(16);
        let ch_share = per_ch * threads * 1000 / m;
        let pixels_even = (tiles >= PIXEL_SPLIT_MIN_TILES && m <= 2 * NR) || pix_share <= ch_share;
        // At stride 1, equal shares of whole panels split the channels whatever the pixels:
        // each thread's blocks of tiles then pass over one weight panel after another without
        // switching back. At stride 2 only with two panels or more per thread: with one, each
        // thread's padding and phase split of the whole input cost more than the split saves.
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
