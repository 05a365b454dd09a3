//! Winograd stride-1 weight gradients: `Mg = A dy A^T`, `dU += Mg V^T`, `gw = G^T dU G`,
//! its products computed as [`Products`] says.

use crate::geom::Conv2dGeom;
use crate::scratch;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::weight_f4::{output_gradient_transform_f4, transform_kernel_adjoint_f4};
use super::*;

/// `Mg[xi][o][t - t0] = (A dy A^T)[xi]` for the tiles of `segs` (from `t0`, at most [`NT`])
/// of the output gradient `out` (its tiling's `c` output channels, `dy` each tile's 2x2
/// pixels, zero past the image), with `A^T` as in [`super::forward::output_transform`]: the
/// adjoint of the output transform. Position `xi` starts at `xi * plane` of `mg`, its lanes
/// past the last tile zero.
///
/// # Safety
/// AVX2 and FMA are available; `out` describes the output gradient, `segs` its tiles from `t0`;
/// `mg` holds 16 planes of `plane` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn output_gradient_transform(
    out: &Tiling,
    segs: &[Segment],
    t0: usize,
    mg: *mut f32,
    plane: usize,
) {
    unsafe {
        // Per group of 8 lanes, each segment's two tile rows of two loads of 8 columns.
        let groups = seg_plans::<2, 2>(out, segs, t0, (0, 2), [0, 8], 16);
        for o in 0..out.c {
            for (gi, plans) in groups.iter().enumerate() {
                let dst = mg.add(o * NT + 8 * gi);
                for (xi, val) in output_gradient_tile(out, plans, o).into_iter().enumerate() {
                    _mm256_storeu_ps(dst.add(xi * plane), val);
                }
            }
        }
    }
}

/// `(A dy A^T)[xi]` of output-gradient channel `o` for the 8 lanes of a group's `plans`
/// ([`output_gradient_transform`]).
///
/// # Safety
/// AVX2 and FMA are available; `plans` come from [`seg_plans`] of `out`, `o` below its
/// channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn output_gradient_tile(
    out: &Tiling,
    plans: &[SegPlan<2, 2>],
    o: usize,
) -> [__m256; XI] {
    unsafe {
        let (m, h, w) = (out.c, out.h, out.w);
        // Tile row a's pixels: its even columns (d0) and odd ones (d1) per lane.
        let chan = |img: usize| out.x.add((img * m + o) * h * w);
        let row = |a: usize| {
            patch_row(chan, plans, a, &[0, 8], |l| {
                let (e, od) = split_even_odd(l[0], l[1]);
                [e, od]
            })
        };
        let ([p, q], [r, t]) = (row(0), row(1));
        // A dy: the rows dy0, dy0 + dy1, dy0 - dy1, -dy1; then each row (u, v) times A^T:
        // u, u + v, u - v, -v.
        let neg = |v: __m256| _mm256_sub_ps(_mm256_setzero_ps(), v);
        let rows4 = [
            (p, q),
            (_mm256_add_ps(p, r), _mm256_add_ps(q, t)),
            (_mm256_sub_ps(p, r), _mm256_sub_ps(q, t)),
            (neg(r), neg(t)),
        ];
        let mut vals = [_mm256_setzero_ps(); XI];
        for (i, (u, v)) in rows4.into_iter().enumerate() {
            vals[4 * i..4 * i + 4].copy_from_slice(&[
                u,
                _mm256_add_ps(u, v),
                _mm256_sub_ps(u, v),
                neg(v),
            ]);
        }
        vals
    }
}

/// [`output_gradient_transform`] tile-major: `Mg[xi][o / 64][t - t0][o % 64]`, each
/// position `plane` floats from the next and each of its 64-channel panels `panel` floats from
/// the next (`64 x 64` for a block: the tile kernel's panel layout, the tiles its depth). Per 8
/// channels and 8 tiles, the channels' vectors over the tiles through an 8x8 transpose.
///
/// # Safety
/// As for [`output_gradient_transform`], `mg` in the tile-major layout.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn output_gradient_transform_t(
    out: &Tiling,
    segs: &[Segment],
    t0: usize,
    mg: *mut f32,
    (plane, panel): (usize, usize),
) {
    unsafe {
        let m = out.c;
        let groups = seg_plans::<2, 2>(out, segs, t0, (0, 2), [0, 8], 16);
        // Per position, the 8 channels' vectors over the group's tiles.
        let mut buf = [[_mm256_setzero_ps(); 8]; XI];
        for o8 in (0..m).step_by(8) {
            for (gi, plans) in groups.iter().enumerate() {
                if plans.is_empty() {
                    continue;
                }
                for j in 0..8 {
                    let vals = if o8 + j < m {
                        output_gradient_tile(out, plans, o8 + j)
                    } else {
                        [_mm256_setzero_ps(); XI]
                    };
                    for (b, v) in buf.iter_mut().zip(vals) {
                        b[j] = v;
                    }
                }
                let dst = mg.add((o8 / NT) * panel + 8 * gi * NT + o8 % NT);
                crate::rows::put_transposed8(&buf, dst, plane, NT);
            }
        }
    }
}

/// [`weight_gradient_tiles`] with the products on the tile kernel, into its accumulator
/// blocks ([`du_index`]): per block, `V` and the tile-major `Mg`
/// ([`output_gradient_transform_t`]), then per position, per 64-channel panel of `Mg` (in
/// L1 while the kernel passes over all the input channels) and per 6 input channels (the
/// kernel's six "pixels", each read through its row of `V`), the tile kernel over the
/// block's tiles as its depth.
///
/// # Safety
/// AVX2 and FMA are available; `inp` and `out` describe the input and the output gradient,
/// `t0..t1` their tiles.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weight_gradient_tiles_on_kernel(
    inp: &Tiling,
    out: &Tiling,
    (t0, t1): (usize, usize),
    (tile, level): (Tile, Level),
) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let (pc, pm) = (v_plane(c), ops * NT * NT);
        debug_assert!(tile != Tile::S2, "the weight gradients are stride 1");
        let xis = tile.positions();
        let mut du = scratch::take(xis * cgs * ops * OG * NT);
        let mut v = scratch::take(xis * pc);
        // The panels' lanes past m stay zero.
        let mut mg = scratch::take(xis * pm);
        if m % NT != 0 {
            mg.fill(0.0);
        }
        let offs: Vec<usize> = (0..NT).collect();
        let kernel = tile_kernel::<4>(level);
        let mut segs = Vec::new();
        let mut first = true;
        for b0 in (t0..t1).step_by(NT) {
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            inp.segments(t0, t1, &mut segs);
            if tile == Tile::F4 {
                input_transform_f4(inp, &segs, t0, v.as_mut_ptr(), pc);
                output_gradient_transform_f4(out, &segs, t0, mg.as_mut_ptr(), pm);
            } else {
                input_transform(inp, &segs, t0, v.as_mut_ptr(), pc);
                output_gradient_transform_t(out, &segs, t0, mg.as_mut_ptr(), (pm, NT * NT));
            }
            for xi in 0..xis {
                for op in 0..ops {
                    for cg in 0..cgs {
                        // The six input channels' rows of V (the last repeated past c).
                        let src: [usize; OG] =
                            std::array::from_fn(|i| xi * pc + (cg * OG + i).min(c - 1) * NT);
                        kernel(
                            t1 - t0,
                            v.as_ptr(),
                            src.as_ptr(),
                            offs.as_ptr(),
                            std::ptr::null(),
                            mg.as_ptr().add(xi * pm + op * NT * NT),
                            du.as_mut_ptr()
                                .add(du_index(xi, cg * OG, op * NT, cgs, ops)),
                            first,
                        );
                    }
                }
            }
            first = false;
        }
        if first {
            du.fill(0.0);
        }
        scratch::give(v);
        scratch::give(mg);
        du
    }
}

/// Every block's `V` and tile-major `Mg` over all the tiles of a weight gradient, for the
/// products that take all the tiles as their depth ([`weight_gradient_by_positions`],
/// [`weight_gradient_fused`]).
#[cfg(target_arch = "x86_64")]
pub(crate) struct AllTiles {
    /// Per block of [`NT`] tiles, its 16 positions' planes of `pc` floats.
    pub(crate) v: scratch::Buf,
    /// Per position (`pm` floats), per 64-channel panel (`panel` floats), all the tiles.
    pub(crate) mg: scratch::Buf,
    /// Tile `t`'s offset in `v` from its position's and channel's row in block 0.
    pub(crate) offs: Vec<usize>,
    pub(crate) pc: usize,
    pub(crate) pm: usize,
    pub(crate) panel: usize,
    pub(crate) tiles: usize,
    pub(crate) c: usize,
    /// The tile kernel of the products ([`tile_kernel`], four strips).
    pub(crate) kernel: KernelFn,
}

#[cfg(target_arch = "x86_64")]
impl AllTiles {
    /// The transforms of `inp`'s and `out`'s `tiles` tiles, the blocks split among the threads.
    ///
    /// # Safety
    /// AVX2 and FMA are present; the tilings describe live buffers.
    pub(crate) unsafe fn new(inp: &Tiling, out: &Tiling, tiles: usize, level: Level) -> Self {
        let (c, m) = (inp.c, out.c);
        let blocks = tiles.div_ceil(NT);
        let pc = v_plane(c);
        let (vb, panel) = (XI * pc, blocks * NT * NT);
        let pm = m.div_ceil(NT) * panel;
        let mut v = scratch::take(blocks * vb);
        let mut mg = scratch::take(XI * pm);
        if m % NT != 0 {
            // The last panel's lanes past m.
            mg.fill(0.0);
        }
        let (vp, mp) = (v.as_mut_ptr() as usize, mg.as_mut_ptr() as usize);
        (0..blocks)
            .into_par_iter()
            .for_each_init(Vec::new, |segs, b| {
                let (t0, t1) = (b * NT, (b * NT + NT).min(tiles));
                inp.segments(t0, t1, segs);
                // SAFETY: as for the function; block b's planes and columns are its own.
                unsafe {
                    input_transform(inp, segs, t0, (vp as *mut f32).add(b * vb), pc);
                    output_gradient_transform_t(
                        out,
                        segs,
                        t0,
                        (mp as *mut f32).add(b * NT * NT),
                        (pm, panel),
                    );
                }
            });
        // Tile t of channel c at position xi: xi pc + c NT (the kernel's "pixel" rows) plus
        // offs[t], the tile's block and lane.
        let offs = (0..tiles).map(|t| t / NT * vb + t % NT).collect();
        AllTiles {
            v,
            mg,
            offs,
            pc,
            pm,
            panel,
            tiles,
            c,
            kernel: tile_kernel::<4>(level),
        }
    }

    /// The `6 x 64` block of `dU[xi]` for input channels from `6 cg` and output channels from
    /// `64 op`, over all the tiles, written to `acc` (64-byte aligned): one tile kernel call.
    ///
    /// # Safety
    /// AVX2 and FMA are present; `acc` has room for the block.
    #[inline]
    pub(crate) unsafe fn products(&self, (xi, op, cg): (usize, usize, usize), acc: *mut f32) {
        unsafe {
            let c = self.c;
            let src: [usize; OG] =
                std::array::from_fn(|i| xi * self.pc + (cg * OG + i).min(c - 1) * NT);
            (self.kernel)(
                self.tiles,
                self.v.as_ptr(),
                src.as_ptr(),
                self.offs.as_ptr(),
                std::ptr::null(),
                self.mg.as_ptr().add(xi * self.pm + op * self.panel),
                acc,
                true,
            )
        }
    }

    /// Hands the buffers back.
    pub(crate) fn give(self) {
        scratch::give(self.v);
        scratch::give(self.mg);
    }
}

/// The whole `dU` ([`du_index`]'s layout) over all `tiles`, its positions split among the
/// threads: first every block's `V` and tile-major `Mg` ([`AllTiles`]), then per position, per
/// 64-channel panel of `Mg` and per 6 input channels, the tile kernel over all the tiles as its
/// depth, each accumulator block written once. With few tiles the tile split's per-thread
/// `dU`, passed through once per block and then summed across the threads, cost more than its
/// products.
///
/// # Safety
/// AVX2 and FMA are available; `inp` and `out` describe the input and the output gradient over
/// `tiles` tiles.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn weight_gradient_by_positions(
    inp: &Tiling,
    out: &Tiling,
    tiles: usize,
    level: Level,
) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let all = AllTiles::new(inp, out, tiles, level);
        let mut du = scratch::take(XI * cgs * ops * OG * NT);
        let dp = du.as_mut_ptr() as usize;
        (0..XI).into_par_iter().for_each(|xi| {
            for op in 0..ops {
                for cg in 0..cgs {
                    let acc =
                        (dp as *mut f32).wrapping_add(du_index(xi, cg * OG, op * NT, cgs, ops));
                    // SAFETY: as for the function; each position's accumulator blocks are its own.
                    all.products((xi, op, cg), acc);
                }
            }
        });
        all.give();
        du
    }
}

/// The 16 positions' accumulator blocks of one pair of channel groups ([`weight_gradient_fused`]).
#[repr(C, align(64))]
pub(crate) struct PairBlocks([f32; XI * OG * NT]);

/// `gw` straight from the products, with no `dU` in memory: per 64 output channels and 6 input
/// channels (the blocks split among the threads, in order, so that a thread's consecutive
/// blocks share their panels of `Mg`), the 16 positions' products over all the tiles
/// ([`AllTiles`]) into 24 KiB of accumulators, then `G^T dU G` of each channel pair.
///
/// # Safety
/// As for [`weight_gradient_by_positions`]; `gw` holds `c_out x 9 c_in` floats.
#[cfg(target_arch = "x86_64")]
unsafe fn weight_gradient_fused(
    inp: &Tiling,
    out: &Tiling,
    tiles: usize,
    gw: &mut [f32],
    level: Level,
) {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let all = AllTiles::new(inp, out, tiles, level);
        let gwp = gw.as_mut_ptr() as usize;
        (0..ops * cgs).into_par_iter().for_each_init(
            || Box::new(PairBlocks([0.0; XI * OG * NT])),
            |acc, blk| {
                let (op, cg) = (blk / cgs, blk % cgs);
                for xi in 0..XI {
                    // SAFETY: as for the function; the accumulators are this task's own.
                    all.products((xi, op, cg), acc.0.as_mut_ptr().add(xi * OG * NT));
                }
                // SAFETY: gw is m x 9c (the caller's geometry); the block is this task's own.
                put_block_kernels(gwp as *mut f32, (c, m), (op, cg), |i, j| {
                    transform_kernel_adjoint(&std::array::from_fn(|xi| {
                        acc.0[(xi * OG + i) * NT + j]
                    }))
                });
            },
        );
        all.give();
    }
}

/// Where `dU[xi][o][c]` lies in [`weight_gradient_tiles_on_kernel`]'s buffer: per position,
/// per 6 input channels and per 64 output channels, a `6 x 64` accumulator block.
pub(crate) fn du_index(xi: usize, c: usize, o: usize, cgs: usize, ops: usize) -> usize {
    (((xi * cgs + c / OG) * ops + o / NT) * OG + c % OG) * NT + o % NT
}

/// How [`weight_gradient_by`] computes the products `dU`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Products {
    /// All the tiles at once, the positions split among the threads
    /// ([`weight_gradient_by_positions`]).
    ByPositions,
    /// All the tiles at once, the channel groups split among the threads, no `dU` in memory
    /// ([`weight_gradient_fused`]).
    Fused,
    /// The tiles split among the threads, on the tile kernel
    /// ([`weight_gradient_tiles_on_kernel`]).
    TilesOnKernel,
    /// The tiles split among the threads, on `matrixmultiply` ([`weight_gradient_tiles`]).
    TilesOnMatmul,
    /// F(4x4, 3x3)'s tiles split among the threads, on the tile kernel
    /// ([`weight_gradient_tiles_on_kernel`] with [`Tile::F4`]).
    F4TilesOnKernel,
}

/// `gw[o, c] = sum_b` the 3x3 weight gradient of `x[b, c]` and `gy[b, o]` at stride 1 and
/// padding 1 (`gw` is `c_out x 9 c_in`, overwritten), by F(2x2, 3x3) (F(4x4, 3x3) for
/// [`Products::F4TilesOnKernel`]), with its products
/// computed as `products` says.
///
/// # Safety
/// `plan::fits::winograd_weight_fits` holds for `g`; AVX2 and FMA are available
/// (and `level`'s features); the slices hold what `g` describes.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn weight_gradient_by(
    x: &[f32],
    gy: &[f32],
    g: &Conv2dGeom,
    gw: &mut [f32],
    (products, level): (Products, Level),
) {
    unsafe {
        let (c, m) = (g.c_in, g.c_out);
        let tile = if products == Products::F4TilesOnKernel {
            Tile::F4
        } else {
            Tile::F2
        };
        let (tx, ty) = (g.w.div_ceil(tile.side()), g.h.div_ceil(tile.side()));
        let inp = Tiling {
            x: x.as_ptr(),
            c,
            h: g.h,
            w: g.w,
            tx,
            ty,
        };
        let out = Tiling {
            x: gy.as_ptr(),
            c: m,
            ..inp
        };
        let tiles = g.n * tx * ty;
        if products == Products::Fused {
            return weight_gradient_fused(&inp, &out, tiles, gw, level);
        }
        if products == Products::ByPositions {
            let du = weight_gradient_by_positions(&inp, &out, tiles, level);
            adjoint_blocks(std::slice::from_ref(&du), (c, m), gw);
            scratch::give(du);
            return;
        }
        let on_kernel = matches!(
            products,
            Products::TilesOnKernel | Products::F4TilesOnKernel
        );
        let threads = rayon::current_num_threads().max(1).min(tiles.div_ceil(NT));
        let parts: Vec<scratch::Buf> = (0..threads)
            .into_par_iter()
            .map(|t| {
                let (t0, t1) = (t * tiles / threads, (t + 1) * tiles / threads);
                // SAFETY: as for the function; each thread's dU is its own.
                {
                    if on_kernel {
                        weight_gradient_tiles_on_kernel(&inp, &out, (t0, t1), (tile, level))
                    } else {
                        weight_gradient_tiles(&inp, &out, (t0, t1), XI * m * c)
                    }
                }
            })
            .collect();
        if tile == Tile::F4 {
            adjoint_blocks_with::<XI4>(&parts, (c, m), gw, transform_kernel_adjoint_f4);
        } else if on_kernel {
            adjoint_blocks(&parts, (c, m), gw);
        } else {
            adjoint_rows(&parts, (c, m), gw);
        }
        for part in parts {
            scratch::give(part);
        }
    }
}

/// `gw = G^T dU G` per channel pair, `dU` the sum of the threads' `parts` in
/// [`weight_gradient_tiles_on_kernel`]'s layout ([`du_index`]): per block of 6 input channels
/// and 64 output channels, whose 16 positions are 16 contiguous runs of every part, the sum
/// gathered position by position, then each pair's kernel written into its row of `gw`,
/// rather than the threads' separate sum, then a gather pair by pair with each of its 16
/// reads on a line of its own.
pub(crate) fn adjoint_blocks(parts: &[scratch::Buf], (c, m): (usize, usize), gw: &mut [f32]) {
    adjoint_blocks_with::<XI>(parts, (c, m), gw, transform_kernel_adjoint)
}

/// [`adjoint_blocks`] for tiles of `P` positions, each pair's kernel `adjoint(dU)`.
pub(crate) fn adjoint_blocks_with<const P: usize>(
    parts: &[scratch::Buf],
    (c, m): (usize, usize),
    gw: &mut [f32],
    adjoint: fn(&[f32; P]) -> [f32; 9],
) {
    let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
    let gwp = gw.as_mut_ptr() as usize;
    (0..ops * cgs).into_par_iter().for_each(|blk| {
        let (op, cg) = (blk / cgs, blk % cgs);
        // On the heap: F(4x4)'s 36 positions of 384 pairs are 55 KiB.
        #[allow(clippy::useless_vec)]
        let mut d = vec![[0.0f32; P]; OG * NT];
        for xi in 0..P {
            let base = du_index(xi, cg * OG, op * NT, cgs, ops);
            for part in parts {
                let run = &part[base..base + OG * NT];
                for (dj, v) in d.iter_mut().zip(run) {
                    dj[xi] += v;
                }
            }
        }
        // SAFETY: gw is m x 9c (the caller's geometry); the block is this task's own.
        unsafe {
            put_block_kernels(gwp as *mut f32, (c, m), (op, cg), |i, j| {
                adjoint(&d[i * NT + j])
            })
        };
    });
}

/// `gw[o, 9 ci..9 ci + 9] = kernel(i, j)` for the channel pairs of one block (input channels
/// from `6 cg`, output channels from `64 op`, cut at `c` and `m`): `kernel(i, j)` is the 3x3
/// kernel (`G^T dU G`) of input channel `6 cg + i` and output channel `64 op + j`.
///
/// # Safety
/// `gw` holds `m x 9 c` floats, and no other thread writes this block's pairs.
pub(crate) unsafe fn put_block_kernels(
    gw: *mut f32,
    (c, m): (usize, usize),
    (op, cg): (usize, usize),
    kernel: impl Fn(usize, usize) -> [f32; 9],
) {
    unsafe {
        for i in 0..OG.min(c - cg * OG) {
            let ci = cg * OG + i;
            for j in 0..NT.min(m - op * NT) {
                let o = op * NT + j;
                let k = kernel(i, j);
                std::ptr::copy_nonoverlapping(k.as_ptr(), gw.add(o * 9 * c + 9 * ci), 9);
            }
        }
    }
}

/// [`adjoint_blocks`] for [`weight_gradient_tiles`]' layout (`dU[xi][o][c]`): per output
/// channel, its 16 rows of every part summed as they are read.
pub(crate) fn adjoint_rows(parts: &[scratch::Buf], (c, m): (usize, usize), gw: &mut [f32]) {
    let rows = gw.par_chunks_mut(9 * c).enumerate();
    rows.for_each_init(Vec::new, |d, (o, row)| {
        d.clear();
        d.resize(c, [0.0f32; XI]);
        for xi in 0..XI {
            for part in parts {
                let run = &part[(xi * m + o) * c..][..c];
                for (dj, v) in d.iter_mut().zip(run) {
                    dj[xi] += v;
                }
            }
        }
        for (k, dc) in row.chunks_mut(9).zip(d.iter()) {
            k.copy_from_slice(&transform_kernel_adjoint(dc));
        }
    });
}

/// One thread's `dU` (`16 x m x c`, see [`weight_gradient_by`]) over tiles `t0..t1`.
///
/// # Safety
/// As for [`weight_gradient_tiles_on_kernel`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weight_gradient_tiles(
    inp: &Tiling,
    out: &Tiling,
    (t0, t1): (usize, usize),
    du_len: usize,
) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (pc, pm) = (v_plane(c), v_plane(m));
        let mut du = scratch::take(du_len);
        if t0 == t1 {
            du.fill(0.0);
        }
        let mut v = scratch::take(XI * pc);
        let mut mg = scratch::take(XI * pm);
        let mut segs = Vec::new();
        for b0 in (t0..t1).step_by(NT) {
            // The first block's products overwrite dU (beta 0: matrixmultiply reads no c).
            let beta = if b0 == t0 { 0.0 } else { 1.0 };
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            inp.segments(t0, t1, &mut segs);
            input_transform(inp, &segs, t0, v.as_mut_ptr(), pc);
            output_gradient_transform(out, &segs, t0, mg.as_mut_ptr(), pm);
            for xi in 0..XI {
                // dU[xi] (m x c) += Mg[xi] (m x NT) V[xi]^T (NT x c).
                matrixmultiply::sgemm(
                    m,
                    NT,
                    c,
                    1.0,
                    mg.as_ptr().add(xi * pm),
                    NT as isize,
                    1,
                    v.as_ptr().add(xi * pc),
                    1,
                    NT as isize,
                    beta,
                    du.as_mut_ptr().add(xi * m * c),
                    c as isize,
                    1,
                );
            }
        }
        scratch::give(v);
        scratch::give(mg);
        du
    }
}
