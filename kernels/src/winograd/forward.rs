//! Winograd F(2x2, 3x3) products: forwards (and stride-1 input gradients, the flipped
//! kernel over `gy`) with the tiles split among the threads or output-channel panels
//! (`run_panels`), and the stride-2 input gradient.

use crate::geom::Conv2dGeom;
use crate::scratch;
use crate::shift_gemm_t::WeightSrc;
use crate::simd::Level;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::s2_input::*;
use super::*;

/// Tiles `t0..t1` in blocks of up to [`NT`]: input transform, the 16 (at stride 2, 25)
/// products, output transform.
///
/// # Safety
/// AVX2 and FMA are available; `pb` describes the convolution's buffers and `t0..t1` its tiles.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn run_tiles(pb: &Problem, (t0, t1): (usize, usize)) {
    unsafe {
        let (c, m) = (pb.inp.c, pb.m);
        let ogs = m.div_ceil(OG);
        let plane = v_plane(c);
        let xis = pb.tile.positions();
        let mut v = scratch::take(xis * plane);
        let mut acc = scratch::take(xis * ogs * OG * NT);
        // The kernel's depth offsets (input channel p of a depth block's row of U).
        let offs: Vec<usize> = (0..TKC.min(c)).collect();
        let mut segs = Vec::new();
        for b0 in (t0..t1).step_by(NT) {
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            pb.inp.segments(t0, t1, &mut segs);
            let vp = v.as_mut_ptr();
            match pb.tile {
                _ if pb.transposed => input_transform_s2t(&pb.inp, &segs, t0, vp, plane),
                Tile::S2 => input_transform_s2(&pb.inp, &segs, t0, vp, plane),
                Tile::F4 => input_transform_f4(&pb.inp, &segs, t0, vp, plane),
                Tile::F2 => input_transform(&pb.inp, &segs, t0, vp, plane),
            }
            // Only the 16-lane strips that hold tiles: a thread's last block is often partial
            // (200 tiles a thread on the 16x20 and 32x40 maps: 64, 64, 64 and 8).
            let (vp, ap) = (v.as_ptr(), acc.as_mut_ptr());
            match (t1 - t0).div_ceil(16) {
                1 => products::<1>(pb, vp, &offs, ap),
                2 => products::<2>(pb, vp, &offs, ap),
                3 => products::<3>(pb, vp, &offs, ap),
                _ => products::<4>(pb, vp, &offs, ap),
            }
            let ap = acc.as_ptr();
            match pb.tile {
                _ if pb.transposed => output_transform_s2t(pb, &segs, t0, ap, ogs),
                Tile::S2 => output_transform::<true>(pb, &segs, t0, ap, ogs),
                Tile::F4 => output_transform_f4(pb, &segs, t0, ap, ogs),
                Tile::F2 => output_transform::<false>(pb, &segs, t0, ap, ogs),
            }
        }
        scratch::give(v);
        scratch::give(acc);
    }
}

/// A block's products `M[xi][o][t] = sum_c U[xi][o][c] V[xi][c][t]` into `acc`
/// (`M[xi][og][6][NT]`), over the first `16 NV` tiles of the block's `V` (`v`).
///
/// # Safety
/// AVX2 and FMA are available; `v` holds the block's transformed input, `offs` its rows, `acc`
/// the block's accumulators.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
pub(crate) unsafe fn products<const NV: usize>(
    pb: &Problem,
    v: *const f32,
    offs: &[usize],
    acc: *mut f32,
) {
    unsafe {
        let (c, m) = (pb.inp.c, pb.m);
        let (ogs, plane) = (m.div_ceil(OG), v_plane(c));
        let kernel = tile_kernel::<NV>(pb.level);
        for xi in 0..pb.tile.positions() {
            for pc in (0..c).step_by(TKC) {
                let kc = TKC.min(c - pc);
                let panel = v.add(xi * plane + pc * NT);
                for og in 0..ogs {
                    let ct = acc.add((xi * ogs + og) * OG * NT);
                    // The six output channels' rows of U (the last channel repeated past m).
                    let src: [usize; OG] =
                        std::array::from_fn(|i| u_index(xi, (og * OG + i).min(m - 1), pc, m, c));
                    let (sp, op, none) = (src.as_ptr(), offs.as_ptr(), std::ptr::null());
                    kernel(kc, pb.u, sp, op, none, panel, ct, pc == 0);
                }
            }
        }
    }
}

/// Input channels per kernel call on the few-tile path ([`run_panels`]): a position's
/// weight panel for them (`PKC x 64` floats, 16 KiB) stays in L1 while the calls pass over
/// the tile groups.
pub(crate) const PKC: usize = 64;

/// Input channels ahead of the weights' transform ([`filter_panel`]) that it prefetches.
pub(crate) const PF_AHEAD: isize = 16;

/// Output channels `o0..o0 + 64` (a panel) of the stride-1 transformed weights, as the tile
/// kernel's panels, one per position: `u[xi v_plane(c) + 64 p + j] = U[xi][o0 + j][p]`
/// (zero past `m`). The positions' planes are a line apart from a multiple of 4 KiB, as
/// [`v_plane`]'s, so that the 16 stores of a step do not all fall into one L1 set (as they
/// would with planes 128 KiB apart).
///
/// Eight output channels at a time where their kernels are nine floats a constant stride
/// apart (row-major weights, and the flipped kernel of an input gradient): eight kernels
/// through an 8x8 transpose, so that the taps are vectors over the output channels.
///
/// # Safety
/// `src` describes an `m x 9 c` matrix; `u` holds `XI x v_plane(c)` floats; AVX2 and FMA are
/// present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn filter_panel(src: &WeightSrc, (o0, m): (usize, usize), c: usize, u: *mut f32) {
    unsafe {
        let half = _mm256_set1_ps(0.5);
        // Output channels o..o + 8 of input channel p: their kernels' first float, the stride
        // from one to the next and from one input channel to the next, reversed or not.
        let run = |o: usize, p: usize| match *src {
            WeightSrc::Mat { ptr, rs, cs: 1 } if o + 8 <= m => {
                Some((ptr.offset(o as isize * rs).add(9 * p), rs, 9, false))
            }
            WeightSrc::Flipped { ptr, m: mf, kk: 9 } if o + 8 <= m => {
                Some((ptr.add((p * mf + o) * 9), 9, 9 * mf as isize, true))
            }
            _ => None,
        };
        let one = |p: usize, j: usize| {
            let o = o0 + j;
            let g: [__m256; 9] = if let Some((base, step, next, rev)) = run(o, p) {
                // The same kernels PF_AHEAD input channels on, into L1.
                for i in 0..8 {
                    let ahead = base.wrapping_offset(i as isize * step + PF_AHEAD * next);
                    _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
                }
                kernels8(base, step, rev)
            } else {
                // Channels past m (zero) or a layout without the constant stride.
                std::array::from_fn(|tap| {
                    let lane: [f32; 8] = std::array::from_fn(|i| {
                        if o + i < m {
                            src.at(o + i, 9 * p + tap)
                        } else {
                            0.0
                        }
                    });
                    _mm256_loadu_ps(lane.as_ptr())
                })
            };
            let add = |a, b| _mm256_add_ps(a, b);
            let sub = |a, b| _mm256_sub_ps(a, b);
            let vals = transform_kernel(&g, add, sub, |a| _mm256_mul_ps(a, half));
            for (xi, v) in vals.iter().enumerate() {
                _mm256_store_ps(u.add(xi * v_plane(c) + p * NT + j), *v);
            }
        };
        // The flipped kernels of one input channel (the convolution's output channel) are one
        // contiguous run over the panel's channels: input channels outside. Row-major weights
        // are read eight rows at a time along the depth: eight streams (64 at a time, one per
        // channel of the panel, would be more than the prefetchers follow). (One loop, so that
        // `one` is inlined once: with two call sites it stays a call, its values spilled to the
        // stack.)
        let by_depth = matches!(src, WeightSrc::Flipped { .. });
        let (outer, inner) = if by_depth { (c, NT / 8) } else { (NT / 8, c) };
        for a in 0..outer {
            for b in 0..inner {
                let (p, j) = if by_depth { (a, 8 * b) } else { (b, 8 * a) };
                one(p, j);
            }
        }
    }
}

/// [`conv3x3_split`] at stride 1 for the output-channel panels `jp0..jp1` (64 channels each) and
/// all `tiles`: the products with the operands the other way round from [`run_tiles`]'s,
/// the transformed weights along the vectors and six tiles the tile kernel's "pixels", as in
/// the direct channel-vector product.
///
/// With fewer tiles than two blocks per thread (the 4x5 maps' 30, the 7x10 and 8x10 maps'
/// 100), splitting the tiles left threads idle or each reading all of `U` for one block.
/// Here each thread transforms the input of every tile (few tiles: cheap) and the weights of
/// its own channels only, a panel at a time (never the whole `U` to memory and back), and
/// reads each weight panel once per six tiles.
///
/// # Safety
/// `pb` (stride 1) describes valid input and output and `src` its `m x 9 c` weights; AVX2
/// and FMA are present; no other thread writes panels `jp0..jp1`' channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_panels(pb: &Problem, src: &WeightSrc, tiles: usize, (jp0, jp1): (usize, usize)) {
    unsafe {
        debug_assert!(pb.tile == Tile::F2 && !pb.transposed);
        if tiles == 0 {
            return;
        }
        let (c, m) = (pb.inp.c, pb.m);
        let plane = v_plane(c);
        // Each block of NT tiles' V, one after another.
        let blocks = tiles.div_ceil(NT);
        let mut v = scratch::take(blocks * XI * plane);
        let mut segs = Vec::new();
        for blk in 0..blocks {
            let (t0, t1) = (blk * NT, (blk * NT + NT).min(tiles));
            pb.inp.segments(t0, t1, &mut segs);
            input_transform(
                &pb.inp,
                &segs,
                t0,
                v.as_mut_ptr().add(blk * XI * plane),
                plane,
            );
        }
        // Tile t's lane of position 0, input channel 0 in v.
        let lane = |t: usize| (t / NT) * XI * plane + t % NT;
        let groups = tiles.div_ceil(OG);
        let mut acc = scratch::take(XI * groups * OG * NT);
        let mut u = scratch::take(XI * plane);
        let offs: Vec<usize> = (0..PKC.min(c)).map(|p| p * NT).collect();
        for jp in jp0..jp1 {
            let kernel: KernelFn = match (m - jp * NT).min(NT).div_ceil(16) {
                1 => tile_kernel::<1>(pb.level),
                2 => tile_kernel::<2>(pb.level),
                3 => tile_kernel::<3>(pb.level),
                _ => tile_kernel::<4>(pb.level),
            };
            filter_panel(src, (jp * NT, m), c, u.as_mut_ptr());
            for pc in (0..c).step_by(PKC) {
                let kc = PKC.min(c - pc);
                for xi in 0..XI {
                    let panel = u.as_ptr().add(xi * plane + pc * NT);
                    for tg in 0..groups {
                        // The group's six tiles (the last one repeated past the end).
                        let at: [usize; OG] = std::array::from_fn(|i| {
                            lane((tg * OG + i).min(tiles - 1)) + xi * plane + pc * NT
                        });
                        let ct = acc.as_mut_ptr().add((xi * groups + tg) * OG * NT);
                        let (vp, ap, op) = (v.as_ptr(), at.as_ptr(), offs.as_ptr());
                        kernel(kc, vp, ap, op, std::ptr::null(), panel, ct, pc == 0);
                    }
                }
            }
            output_panel(pb, jp, acc.as_ptr(), tiles);
        }
        scratch::give(v);
        scratch::give(acc);
        scratch::give(u);
    }
}

/// [`run_panels`] over `tiles` tiles with the 64-channel output panels split evenly among
/// the threads.
///
/// # Safety
/// As for [`run_panels`], over all of `pb`'s output channels.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn split_panels(pb: &Problem, src: &WeightSrc, tiles: usize) {
    let panels = pb.m.div_ceil(NT);
    let threads = rayon::current_num_threads().max(1).min(panels);
    (0..threads).into_par_iter().for_each(|t| {
        let (j0, j1) = (t * panels / threads, (t + 1) * panels / threads);
        // SAFETY: as for the function; each thread writes its own panels' channels.
        unsafe { run_panels(pb, src, tiles, (j0, j1)) }
    });
}

/// [`run_panels`]' output transform for panel `jp`: per tile and eight channels `y = A^T M
/// A + bias`, `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]`, from the accumulator blocks `acc`
/// (`M[xi][group][6][64]`, the channels along the vectors) into the NCHW output.
///
/// # Safety
/// AVX2 and FMA are available; `acc` holds panel `jp`'s products over `tiles`, and `pb`'s
/// output what it describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn output_panel(pb: &Problem, jp: usize, acc: *const f32, tiles: usize) {
    unsafe {
        let ((h, w), m) = (pb.out_hw, pb.m);
        let groups = tiles.div_ceil(OG);
        let (add, sub) = (|a, b| _mm256_add_ps(a, b), |a, b| _mm256_sub_ps(a, b));
        let a_t = |v: [__m256; 4]| [add(add(v[0], v[1]), v[2]), sub(sub(v[1], v[2]), v[3])];
        let mut vals = [[0.0f32; 8]; 4];
        for t in 0..tiles {
            let (b, ty, tx) = pb.inp.at(t);
            let (oy, ox) = (2 * ty, 2 * tx);
            let (g, i) = (t / OG, t % OG);
            for o0 in (jp * NT..m.min(jp * NT + NT)).step_by(8) {
                let at = |xi: usize| {
                    _mm256_load_ps(acc.add(((xi * groups + g) * OG + i) * NT + o0 - jp * NT))
                };
                // A^T over the columns of each of M's rows, then over the rows.
                let rows: [[__m256; 2]; 4] =
                    std::array::from_fn(|r| a_t(std::array::from_fn(|k| at(4 * r + k))));
                let lanes = 8.min(m - o0);
                let bias = match pb.bias {
                    Some(bv) => {
                        let l: [f32; 8] =
                            std::array::from_fn(|k| if k < lanes { bv[o0 + k] } else { 0.0 });
                        _mm256_loadu_ps(l.as_ptr())
                    }
                    None => _mm256_setzero_ps(),
                };
                for dx in 0..2 {
                    let out = a_t(std::array::from_fn(|r| rows[r][dx]));
                    for dy in 0..2 {
                        _mm256_storeu_ps(vals[2 * dy + dx].as_mut_ptr(), add(out[dy], bias));
                    }
                }
                for (px, lane_vals) in vals.iter().enumerate() {
                    let (y0, x0) = (oy + px / 2, ox + px % 2);
                    if y0 < h && x0 < w {
                        let first = pb.y.add((b * m + o0) * h * w + y0 * w + x0);
                        for (k, &val) in lane_vals[..lanes].iter().enumerate() {
                            *first.add(k * h * w) = val;
                        }
                    }
                }
            }
        }
    }
}

/// `y = A^T M A (+ bias)` for the block's tiles (from `t0`), written into the NCHW output,
/// with `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]` (`S2`: `[[1, 1, 0, 1, 0], [0, 1, 1, 0, 1]]`,
/// [`transform_kernel_s2`]); `acc` holds `M[xi][og][6][NT]`.
///
/// # Safety
/// AVX2 and FMA are available; `acc` holds the block's products; `pb`'s output what it
/// describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn output_transform<const S2: bool>(
    pb: &Problem,
    segs: &[Segment],
    t0: usize,
    acc: *const f32,
    ogs: usize,
) {
    unsafe {
        let ((h, w), m) = (pb.out_hw, pb.m);
        let mut rows = [[0.0f32; 16]; 2];
        for o in 0..m {
            let (og, i) = (o / OG, o % OG);
            let bias = _mm256_set1_ps(pb.bias.map_or(0.0, |b| b[o]));
            let at = |xi: usize, t8: usize| acc.add(((xi * ogs + og) * OG + i) * NT + t8);
            let mut s = 0;
            for t8 in (0..NT).step_by(8) {
                let group_end = t0 + t8 + 8;
                if s >= segs.len() || segs[s].t >= group_end {
                    continue;
                }
                let [y00, y01, y10, y11] = if S2 {
                    // A^T over the rows (m0 + m1 + m3, m1 + m2 + m4 of each), then over the
                    // columns, one row loaded at a time.
                    let row = |r: usize| {
                        let m: [__m256; 5] =
                            std::array::from_fn(|k| _mm256_load_ps(at(5 * r + k, t8)));
                        (
                            _mm256_add_ps(_mm256_add_ps(m[0], m[1]), m[3]),
                            _mm256_add_ps(_mm256_add_ps(m[1], m[2]), m[4]),
                        )
                    };
                    let r1 = row(1);
                    let (a0, a1) = (_mm256_add_ps(r1.0, bias), _mm256_add_ps(r1.1, bias));
                    let (r0, r3) = (row(0), row(3));
                    let y0 = (
                        _mm256_add_ps(_mm256_add_ps(a0, r0.0), r3.0),
                        _mm256_add_ps(_mm256_add_ps(a1, r0.1), r3.1),
                    );
                    let (r2, r4) = (row(2), row(4));
                    let y1 = (
                        _mm256_add_ps(_mm256_add_ps(a0, r2.0), r4.0),
                        _mm256_add_ps(_mm256_add_ps(a1, r2.1), r4.1),
                    );
                    [y0.0, y0.1, y1.0, y1.1]
                } else {
                    // A^T over the rows (m0 + m1 + m2, m1 - m2 - m3 of each), then over the
                    // columns, loading one row at a time (the 16 loads at once spilled registers).
                    let row = |r: usize| {
                        let m: [__m256; 4] =
                            std::array::from_fn(|k| _mm256_load_ps(at(4 * r + k, t8)));
                        (
                            _mm256_add_ps(_mm256_add_ps(m[0], m[1]), m[2]),
                            _mm256_sub_ps(_mm256_sub_ps(m[1], m[2]), m[3]),
                        )
                    };
                    let (r1, r2) = (row(1), row(2));
                    let sum = (_mm256_add_ps(r1.0, r2.0), _mm256_add_ps(r1.1, r2.1));
                    let dif = (_mm256_sub_ps(r1.0, r2.0), _mm256_sub_ps(r1.1, r2.1));
                    let r0 = row(0);
                    let r3 = row(3);
                    [
                        _mm256_add_ps(_mm256_add_ps(r0.0, sum.0), bias),
                        _mm256_add_ps(_mm256_add_ps(r0.1, sum.1), bias),
                        _mm256_add_ps(_mm256_sub_ps(dif.0, r3.0), bias),
                        _mm256_add_ps(_mm256_sub_ps(dif.1, r3.1), bias),
                    ]
                };
                // Interleaved: each output row's 16 pixels of the eight tiles.
                let inter = |e: __m256, o: __m256| {
                    let (lo, hi) = (_mm256_unpacklo_ps(e, o), _mm256_unpackhi_ps(e, o));
                    (
                        _mm256_permute2f128_ps::<0x20>(lo, hi),
                        _mm256_permute2f128_ps::<0x31>(lo, hi),
                    )
                };
                let (a0, a1) = inter(y00, y01);
                let (b0, b1) = inter(y10, y11);
                while s < segs.len() && segs[s].t < group_end {
                    let Segment { t, b, ty, tx, n } = segs[s];
                    let lane = t - (t0 + t8);
                    let (oy, ox) = (2 * ty, 2 * tx);
                    let plane = pb.y.add((b * m + o) * h * w);
                    let width = (2 * n).min(w - ox);
                    if lane == 0 && width == 16 && oy + 1 < h {
                        let (d0, d1) = (plane.add(oy * w + ox), plane.add((oy + 1) * w + ox));
                        // (Not streamed past the caches at 8 MiB shares, as the channel-vector
                        // product's are: here that gained nothing.)
                        _mm256_storeu_ps(d0, a0);
                        _mm256_storeu_ps(d0.add(8), a1);
                        _mm256_storeu_ps(d1, b0);
                        _mm256_storeu_ps(d1.add(8), b1);
                    } else {
                        _mm256_storeu_ps(rows[0].as_mut_ptr(), a0);
                        _mm256_storeu_ps(rows[0].as_mut_ptr().add(8), a1);
                        _mm256_storeu_ps(rows[1].as_mut_ptr(), b0);
                        _mm256_storeu_ps(rows[1].as_mut_ptr().add(8), b1);
                        for (dy, r) in rows.iter().enumerate().take(h - oy) {
                            let d = plane.add((oy + dy) * w + ox);
                            std::ptr::copy_nonoverlapping(r.as_ptr().add(2 * lane), d, width);
                        }
                    }
                    s += 1;
                }
            }
        }
    }
}

/// [`output_transform`] for F(4x4, 3x3): `y = A^T M A (+ bias)` for the block's tiles (from
/// `t0`) into the NCHW output, with `A^T = [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0],
/// [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]]` ([`at6`]); `acc` holds `M[xi][og][6][NT]`.
///
/// Eight tiles at a time: each output row's 32 pixels of the eight tiles are their four
/// columns' vectors interleaved ([`join_by4`]).
///
/// # Safety
/// As for [`output_transform`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn output_transform_f4(
    pb: &Problem,
    segs: &[Segment],
    t0: usize,
    acc: *const f32,
    ogs: usize,
) {
    unsafe {
        let m = pb.m;
        for o in 0..m {
            let (og, i) = (o / OG, o % OG);
            let bias = _mm256_set1_ps(pb.bias.map_or(0.0, |b| b[o]));
            let at = |xi: usize, t8: usize| acc.add(((xi * ogs + og) * OG + i) * NT + t8);
            let mut s = 0;
            for t8 in (0..NT).step_by(8) {
                let group_end = t0 + t8 + 8;
                if s >= segs.len() || segs[s].t >= group_end {
                    continue;
                }
                // A^T over each row of M, then over the rows, column by column.
                let mut rows = [[_mm256_setzero_ps(); 4]; 6];
                for (r, row) in rows.iter_mut().enumerate() {
                    let p = at(6 * r, t8);
                    let ld = |k: usize| _mm256_load_ps(p.add(k * ogs * OG * NT));
                    *row = at6([ld(0), ld(1), ld(2), ld(3), ld(4), ld(5)]);
                }
                let mut y = [[_mm256_setzero_ps(); 4]; 4];
                for dx in 0..4 {
                    let col = at6([
                        rows[0][dx],
                        rows[1][dx],
                        rows[2][dx],
                        rows[3][dx],
                        rows[4][dx],
                        rows[5][dx],
                    ]);
                    for (dy, v) in col.into_iter().enumerate() {
                        y[dy][dx] = _mm256_add_ps(v, bias);
                    }
                }
                let out = [
                    join_by4(y[0]),
                    join_by4(y[1]),
                    join_by4(y[2]),
                    join_by4(y[3]),
                ];
                store_blocks4(pb, o, (segs, &mut s), (t0, t8), &out);
            }
        }
    }
}

/// `A^T m` for F(4x4, 3x3) over six vectors ([`output_transform_f4`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn at6(m: [__m256; 6]) -> [__m256; 4] {
    let (s12, d12) = (_mm256_add_ps(m[1], m[2]), _mm256_sub_ps(m[1], m[2]));
    let (s34, d34) = (_mm256_add_ps(m[3], m[4]), _mm256_sub_ps(m[3], m[4]));
    [
        _mm256_add_ps(_mm256_add_ps(m[0], s12), s34),
        _mm256_fmadd_ps(_mm256_set1_ps(2.0), d34, d12),
        _mm256_fmadd_ps(_mm256_set1_ps(4.0), s34, s12),
        _mm256_add_ps(_mm256_fmadd_ps(_mm256_set1_ps(8.0), d34, d12), m[5]),
    ]
}

/// `y[b, o] = bias[o] + sum_c conv3x3(x[b, c], w[o, c])` at stride 1 or 2 and padding 1 for
/// the `n x c_in x h x w` input `x` and the weights `src` (`c_out x 9 c_in`), into the
/// `n x c_out x oh x ow` output `y`, by F(2x2, 3x3) (or F(4x4, 3x3) when `f4`, stride 1),
/// with the output channels split among the threads ([`run_panels`], F(2x2) at stride 1)
/// when `panels`, else the tiles.
///
/// # Safety
/// `plan::fits::winograd_fits` holds for `g`, and stride 1 when `panels` or `f4`; AVX2 and
/// FMA are available (and `level`'s features); `x`, `src` and `y` hold what `g` describes.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn conv3x3_split(
    x: &[f32],
    src: WeightSrc,
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    y: &mut [f32],
    (panels, f4, level): (bool, bool, Level),
) {
    unsafe {
        let (c, m) = (g.c_in, g.c_out);
        let out_hw = (g.out_h(), g.out_w());
        let tile = if f4 {
            assert_eq!(g.stride, 1, "conv3x3_split: F(4x4) is for stride 1");
            Tile::F4
        } else {
            Tile::of_stride(g.stride)
        };
        let inp = Tiling {
            x: x.as_ptr(),
            c,
            h: g.h,
            w: g.w,
            tx: out_hw.1.div_ceil(tile.side()),
            ty: out_hw.0.div_ceil(tile.side()),
        };
        let tiles = g.n * inp.tx * inp.ty;
        let mut pb = Problem {
            inp,
            tile,
            transposed: false,
            u: std::ptr::null(),
            m,
            bias,
            y: y.as_mut_ptr(),
            out_hw,
            level,
        };
        if panels {
            assert_eq!(
                tile,
                Tile::F2,
                "conv3x3_split: the panels are F(2x2) at stride 1"
            );
            return split_panels(&pb, &src, tiles);
        }
        let u = filter_transform(&src, m, c, tile);
        pb.u = u.as_ptr();
        split_tiles(&pb, tiles);
        scratch::give(u);
    }
}

/// [`run_tiles`] over `tiles` tiles in equal shares among the threads, each in blocks of up
/// to [`NT`] (whole blocks per thread left the 14x20 maps' 350 tiles split 192 / 158).
///
/// # Safety
/// As for [`run_tiles`], over all of `pb`'s tiles.
#[cfg(target_arch = "x86_64")]
unsafe fn split_tiles(pb: &Problem, tiles: usize) {
    let threads = rayon::current_num_threads().max(1).min(tiles.div_ceil(NT));
    (0..threads).into_par_iter().for_each(|t| {
        let (t0, t1) = (t * tiles / threads, (t + 1) * tiles / threads);
        if t0 < t1 {
            // SAFETY: as for the function (AVX2 and FMA present); tiles t0..t1 own their
            // output pixels.
            unsafe { run_tiles(pb, (t0, t1)) }
        }
    });
}

/// `gx[b, c] = sum_o` the input gradient of the 3x3 stride-2 padding-1 convolution of
/// `w[o, c]` for the output gradient `gy[b, o]` (`n x c_out x oh x ow`), into the
/// `n x c_in x h x w` `gx` (overwritten): the transpose of [`transform_kernel_s2`]'s
/// F(2x2, 3x3).
///
/// Along a row, `gx[2j] = w1 gy[j]` and `gx[2j + 1] = w0 gy[j + 1] + w2 gy[j]`: per 4 input
/// pixels from 3 of `gy` (`e0..e2`), an F(2, 2) over `e` with taps `w2, w0` for the odd
/// ones (three products) and `w1` times `e0`, `e1` for the even ones (two). The products'
/// weights are [`transform_kernel_s2`] of the flipped kernel, `V = [e0 - e1, e1, e2 - e1,
/// e0, e1]` ([`input_transform_s2t`]) and `gx = [M3, M0 + M1, M4, M1 + M2]`
/// ([`output_transform_s2t`]), each along both axes: 25 products per 4x4 block where the
/// direct sums take 36.
///
/// # Safety
/// `plan::fits::winograd_s2_input_fits` holds for `g`; AVX2 and FMA are available
/// (and `level`'s features); the slices hold what `g` describes.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn conv3x3_s2_input_gradient(
    gy: &[f32],
    w: &[f32],
    g: &Conv2dGeom,
    gx: &mut [f32],
    level: Level,
) {
    unsafe {
        // The product's output channels are the convolution's inputs, its depth the outputs.
        let (c, m) = (g.c_out, g.c_in);
        let src = WeightSrc::Flipped {
            ptr: w.as_ptr(),
            m,
            kk: 9,
        };
        let inp = Tiling {
            x: gy.as_ptr(),
            c,
            h: g.out_h(),
            w: g.out_w(),
            tx: g.w.div_ceil(4),
            ty: g.h.div_ceil(4),
        };
        let tiles = g.n * inp.tx * inp.ty;
        let u = filter_transform(&src, m, c, Tile::S2);
        let pb = Problem {
            inp,
            tile: Tile::S2,
            transposed: true,
            u: u.as_ptr(),
            m,
            bias: None,
            y: gx.as_mut_ptr(),
            out_hw: (g.h, g.w),
            level,
        };
        split_tiles(&pb, tiles);
        scratch::give(u);
    }
}
