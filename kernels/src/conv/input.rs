//! Input gradients by a given plan: gemm + col2im, the phased products, stride-2 Winograd,
//! and the flipped-kernel forward forms.

use super::common::*;
use super::forward::*;
use crate::algo::Algo;
use crate::float::{as_f32, as_f32_mut};
use crate::gemm::gemm;
use crate::geom::*;
use crate::im2col::*;
use crate::shift_gemm_t::WeightSrc;
use crate::Float;
use rayon::prelude::*;

/// Rows `ci0..ci0 + rows` of the flipped, channel-transposed weights:
/// `dst[(ci - ci0) * c_out kk + co * kk + t] = w[(co * c_in + ci) * kk + kk - 1 - t]`, one
/// masked load, lane reversal and store per `(co, ci)` block (kernels up to 4x4; larger ones
/// are copied element by element).
///
/// For each `co` the rows' blocks are one contiguous stretch of `w`: reading one row at a time
/// would stride by `c_in kk` floats, which for 768 channels maps every read to four L1 sets.
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn flip_rows_f32(
    w: &[f32],
    (c_out, c_in, kk): (usize, usize, usize),
    (ci0, rows): (usize, usize),
    dst: &mut [std::mem::MaybeUninit<f32>],
) {
    unsafe {
        use std::arch::x86_64::*;
        let row = c_out * kk;
        assert!(
            w.len() >= c_out * c_in * kk && dst.len() >= rows * row && ci0 + rows <= c_in,
            "flip_rows_f32: buffers too small"
        );
        let d = dst.as_mut_ptr() as *mut f32;
        if kk > 16 {
            for co in 0..c_out {
                for r in 0..rows {
                    let src = &w[(co * c_in + ci0 + r) * kk..][..kk];
                    for (t, v) in src.iter().rev().enumerate() {
                        *d.add(r * row + co * kk + t) = *v;
                    }
                }
            }
            return;
        }
        // Lane j takes source lane kk - 1 - j.
        let rev: [i32; 16] = std::array::from_fn(|j| (kk as i32 - 1 - j as i32).max(0));
        let rev = _mm512_loadu_si512(rev.as_ptr() as *const _);
        let m = ((1u32 << kk) - 1) as __mmask16;
        for co in 0..c_out {
            let src = w.as_ptr().add((co * c_in + ci0) * kk);
            for r in 0..rows {
                let v = _mm512_maskz_loadu_ps(m, src.add(r * kk));
                _mm512_mask_storeu_ps(d.add(r * row + co * kk), m, _mm512_permutexvar_ps(rev, v));
            }
        }
    }
}

/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn flip_rows_f32(
    _: &[f32],
    _: (usize, usize, usize),
    _: (usize, usize),
    _: &mut [std::mem::MaybeUninit<f32>],
) {
    unreachable!("flip_rows_f32 without AVX-512")
}

/// [`super::conv2d_backward_input`] for strided convolutions, as `stride^2` stride-1 products.
///
/// Input pixel `(iy, ix)` with `iy + pad = s qy + py`, `ix + pad = s qx + px` collects
/// `gy[co, qy - t, qx - u] w[co, ci, py + s t, px + s u]`: for each phase `(py, px)` a
/// correlation of `gy` with that phase's taps, i.e. a product of the phase's weights
/// `[c_in, c_out taps]` with a shifted view of a zero-padded `gy` (as in
/// [`super::shifted::Shifted`]; the rows of the view are `(co, t, u)`). Each input pixel is in
/// exactly one phase, so the phases' results are scattered into `gx` with no accumulation (no
/// col2im).
pub(crate) fn backward_input_phased<T: Float>(gy: &[T], w: &[T], g: &Conv2dGeom, gx: &mut [T]) {
    let (gy, w, gx) = (as_f32(gy), as_f32(w), as_f32_mut(gx));
    let s = g.stride;
    let (oh, ow) = (g.out_h(), g.out_w());
    let (ly, lx, hg, wg) = phased_dims(g);
    let (l, hw, pg) = (oh * ow, g.h * g.w, hg * wg);
    let kk = g.kh * g.kw;
    // gy zero padded: [n, c_out, hg, wg], gy[oy, ox] at (ly + oy, lx + ox), then slack.
    let slack = wg + 16;
    let mut gyp = crate::scratch::take(g.n * g.c_out * pg + slack);
    {
        let (planes, tail) = gyp.split_at_mut(g.n * g.c_out * pg);
        tail.fill(0.0);
        planes
            .par_chunks_mut(pg)
            .zip(gy.par_chunks(l))
            .for_each(|(d, src)| {
                d[..ly * wg].fill(0.0);
                d[(ly + oh) * wg..].fill(0.0);
                for (dr, sr) in d[ly * wg..(ly + oh) * wg]
                    .chunks_exact_mut(wg)
                    .zip(src.chunks_exact(ow))
                {
                    dr[..lx].fill(0.0);
                    dr[lx..lx + ow].copy_from_slice(sr);
                    dr[lx + ow..].fill(0.0);
                }
            });
    }
    // Per phase with taps: its weights [c_in, (co, t, u)], view row offsets and valid
    // columns (phases no tap reaches get zeros).
    struct Prod {
        ph: Phase,
        wp: Vec<f32>,
        offs: Vec<usize>,
        valid: usize,
        img_cols: usize,
    }
    let mut prods = Vec::new();
    for ph in Phase::all(g) {
        let (qy0, qy1) = ph.qy;
        let (qx0, qx1) = ph.qx;
        if qy0 >= qy1 || qx0 >= qx1 {
            continue;
        }
        let taps = ph.taps_y * ph.taps_x;
        if taps == 0 {
            // No tap reaches this phase: its pixels get no gradient.
            gx.par_chunks_mut(hw).for_each(|plane| {
                for qy in qy0..qy1 {
                    let iy = s * qy + ph.py - g.pad;
                    for qx in qx0..qx1 {
                        plane[iy * g.w + s * qx + ph.px - g.pad] = 0.0;
                    }
                }
            });
            continue;
        }
        // Phase weights [c_in, (co, t, u)].
        let k = g.c_out * taps;
        let mut wp = vec![0.0f32; g.c_in * k];
        wp.par_chunks_mut(k).enumerate().for_each(|(ci, row)| {
            for co in 0..g.c_out {
                for t in 0..ph.taps_y {
                    for u in 0..ph.taps_x {
                        let (ki, kj) = (ph.py + s * t, ph.px + s * u);
                        row[(co * ph.taps_y + t) * ph.taps_x + u] =
                            w[(co * g.c_in + ci) * kk + ki * g.kw + kj];
                    }
                }
            }
        });
        // Row (co, t, u) reads padded gy at (qy - t + ly, qx - u + lx), from qy0, qx0 on.
        let mut offs = Vec::with_capacity(k);
        for co in 0..g.c_out {
            for t in 0..ph.taps_y {
                for u in 0..ph.taps_x {
                    offs.push(co * pg + (qy0 + ly - t) * wg + qx0 + lx - u);
                }
            }
        }
        // Exact columns: each phase row's valid qx0..qx1 of the wg-wide padded row.
        let valid = qx1 - qx0;
        prods.push(Prod {
            img_cols: (qy1 - qy0) * valid,
            ph,
            wp,
            offs,
            valid,
        });
    }
    // Stride 2 with all four phases computed: every input row interleaves two phase rows,
    // written in one pass of paired stores rather than by the element-wise strided scatter
    // below.
    let paired = s == 2 && prods.len() == 4;
    let most_cols = prods.iter().map(|p| p.img_cols).max().unwrap_or(1);
    let nbmax = (COLS_BUDGET / (g.c_in * most_cols).max(1)).clamp(1, g.n);
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let mut wides = Vec::with_capacity(prods.len());
        for pr in &prods {
            let v = crate::gemm_avx512::ShiftView {
                // SAFETY (pointer arithmetic): image b0 lies inside gyp.
                x: unsafe { gyp.as_ptr().add(b0 * g.c_out * pg) },
                offs: pr.offs.as_ptr(),
                rows: pr.offs.len(),
                img_cols: pr.img_cols,
                img_stride: g.c_out * pg,
                row_len: pr.valid,
                pitch: wg,
            };
            // SAFETY: fast_f32 holds (phased_ok); every row of the view over nb images stays
            // inside gyp (rows below qy1 + ly < hg, the slack covers the last row's spill).
            let wide = unsafe {
                wide_product(
                    (g.c_in, pr.offs.len(), nb * pr.img_cols),
                    &pr.wp,
                    false,
                    crate::gemm_avx512::BSrc::Shift(v),
                )
            };
            if !paired {
                let (ph, valid, img_cols) = (&pr.ph, pr.valid, pr.img_cols);
                let wref = &wide;
                gx[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw]
                    .par_chunks_mut(hw)
                    .enumerate()
                    .for_each(|(p, plane)| {
                        let (b, ci) = (p / g.c_in, p % g.c_in);
                        let src = &wref[(ci * nb + b) * img_cols..][..img_cols];
                        for (r, sr) in src.chunks_exact(valid).enumerate() {
                            let iy = s * (ph.qy.0 + r) + ph.py - g.pad;
                            let ix0 = s * ph.qx.0 + ph.px - g.pad;
                            let dst = &mut plane[iy * g.w..][..g.w];
                            for (q, v) in sr.iter().enumerate() {
                                dst[ix0 + s * q] = *v;
                            }
                        }
                    });
                crate::scratch::give(wide);
            } else {
                wides.push(wide);
            }
        }
        if paired {
            // Phase (py, px) is prods[2 py + px] (Phase::all's order, none skipped).
            let (prods, wides) = (&prods, &wides);
            gx[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw]
                .par_chunks_mut(hw)
                .enumerate()
                .for_each(|(p, plane)| {
                    let (b, ci) = (p / g.c_in, p % g.c_in);
                    for (iy, row) in plane.chunks_exact_mut(g.w).enumerate() {
                        let (py, qy) = ((iy + g.pad) % 2, (iy + g.pad) / 2);
                        // Column 2i is phase pad % 2's first valid column plus i, column
                        // 2i + 1 the other phase's (see col2im_strided).
                        let part = |px: usize| {
                            let pr = &prods[2 * py + px];
                            let start = (ci * nb + b) * pr.img_cols + (qy - pr.ph.qy.0) * pr.valid;
                            &wides[2 * py + px][start..start + pr.valid]
                        };
                        interleave2(row, part(g.pad % 2), part((g.pad + 1) % 2));
                    }
                });
        }
        for wide in wides {
            crate::scratch::give(wide);
        }
        b0 += nb;
    }
    crate::scratch::give(gyp);
}

/// Rows of the flipped weights built per task (see [`flip_rows_f32`]).
pub(crate) const FLIP_ROWS: usize = 16;

/// [`super::conv2d_backward_input`] by the plan `algo` (one [`crate::plan::candidates`] offers for
/// `g`); sizes checked by the caller, `gx` not empty, some output.
pub(crate) fn backward_input_by<T: Float>(
    algo: Algo,
    gy: &[T],
    w: &[T],
    g: &Conv2dGeom,
    gx: &mut [T],
) {
    let l = g.out_h() * g.out_w();
    let (k, hw) = (g.k_len(), g.h * g.w);
    if algo == Algo::Phased {
        return backward_input_phased(gy, w, g, gx);
    }
    #[cfg(target_arch = "x86_64")]
    if let Algo::WinogradS2Input(level) = algo {
        // SAFETY: the planner offers it only for f32 3x3 stride-2 padding-1 geometries with
        // AVX2 and FMA supported (and AVX-512 at that level); the sizes were checked by the
        // caller.
        unsafe {
            crate::winograd::forward::conv3x3_s2_input_gradient(
                as_f32(gy),
                as_f32(w),
                g,
                as_f32_mut(gx),
                level,
            )
        };
        return;
    }
    // Stride 1: the transposed convolution is a forward convolution of gy with the spatially
    // flipped, channel-transposed kernel and padding kh - 1 - pad (no col2im).
    let gt = flipped_geometry(g);
    let kk = g.kh * g.kw;
    if algo.is_channel_vector_forward() {
        debug_assert_eq!((gt.out_h(), gt.out_w()), (g.h, g.w));
        // The channel-vector product packs its panels straight from w, flipping and
        // transposing on the way: no flipped copy of the weights, which is why the tiny
        // maps take this path too.
        let src = WeightSrc::Flipped {
            ptr: as_f32(w).as_ptr(),
            m: g.c_in,
            kk,
        };
        return forward_channel_vectors(algo, as_f32(gy), src, None, &gt, as_f32_mut(gx));
    }
    if let Some(inner) = algo.flipped_forward() {
        // The forward convolution's weight matrix is wt[ci, (co, t)] = w[co, ci, kk-1-t]
        // (channels transposed, both spatial flips at once). On the f32 path it is built as
        // is (row-major: each (co, ci) block of kk taps reversed in registers; the gemm packs
        // it with register transposes); elsewhere as its transpose wtt[(co, t), ci] (each
        // co block a local [c_in, kk] -> [kk, c_in] transpose of contiguous memory), which
        // the product reads as a transposed left operand.
        let fast = fast_f32::<T>();
        // Every element is written below, so the buffer skips the zero fill.
        let mut wtt: Vec<T> = Vec::with_capacity(w.len());
        if fast {
            wtt.spare_capacity_mut()
                .par_chunks_mut(FLIP_ROWS * kk * g.c_out)
                .enumerate()
                .for_each(|(blk, dst)| {
                    let ci0 = blk * FLIP_ROWS;
                    let rows = FLIP_ROWS.min(g.c_in - ci0);
                    // SAFETY: T is f32 (fast_f32), AVX-512 detected; w holds c_out c_in kk
                    // elements and dst rows c_out kk.
                    unsafe {
                        flip_rows_f32(
                            as_f32(w),
                            (g.c_out, g.c_in, kk),
                            (ci0, rows),
                            &mut *(dst as *mut [std::mem::MaybeUninit<T>]
                                as *mut [std::mem::MaybeUninit<f32>]),
                        )
                    }
                });
        } else {
            wtt.spare_capacity_mut()
                .par_chunks_mut(kk * g.c_in)
                .enumerate()
                .for_each(|(co, dst)| {
                    let src = &w[co * g.c_in * kk..][..g.c_in * kk];
                    // Contiguous reads, kk contiguous write streams.
                    for (ci, blk) in src.chunks_exact(kk).enumerate() {
                        for (t, v) in blk.iter().rev().enumerate() {
                            dst[t * g.c_in + ci].write(*v);
                        }
                    }
                });
        }
        // SAFETY: the chunks cover all w.len() elements (c_in rows of c_out kk, or c_out
        // blocks of kk c_in), and each writes every one of its positions exactly once.
        unsafe { wtt.set_len(w.len()) };
        forward_by(inner, gy, &wtt, !fast, None, &gt, gx);
        return;
    }
    let nbmax = g.group();
    // Few output pixels, many (ci, tap) rows: the product runs transposed (below); on
    // matrixmultiply by blocks of input channels with their own buffers, so no column
    // matrix is taken (every group, at most nbmax images, is then transposed too).
    let transposed = |nb: usize| 16 * nb * l <= k;
    let by_channels = crate::gemm::is_portable::<T>() && transposed(nbmax);
    let (mut cols, mut tmp) = group_scratch::<T>(g, by_channels, nbmax, k, l);
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let gys = &gy[b0 * g.c_out * l..(b0 + nb) * g.c_out * l];
        let gxs = &mut gx[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw];
        let a: &[T] = if nb == 1 {
            gys
        } else {
            pack_group(gys, nb, g.c_out, l, &mut tmp[..g.c_out * nb * l]);
            &tmp[..g.c_out * nb * l]
        };
        if g.is_pointwise() {
            gemm(k, g.c_out, l, T::ONE, w, true, a, false, T::ZERO, gxs);
        } else if transposed(nb) {
            // Few output pixels, many (ci, tap) rows (the 4x5 maps): the product
            // transposed, so that its short side is the row count (whole register
            // panels of columns, the small gy operand packed once) and col2im reads
            // rows of taps; at the lower ratios of 3-13 (16x20 stride 2, 7x10) it does
            // not pay.
            if crate::gemm::is_portable::<T>() {
                transposed_input_gradient_by_channels(a, w, nb, g, gxs);
            } else {
                let c = &mut cols[..k * nb * l];
                gemm(nb * l, g.c_out, k, T::ONE, a, true, w, false, T::ZERO, c);
                col2im_t(c, nb, g, gxs);
            }
        } else {
            let c = &mut cols[..k * nb * l];
            gemm(k, g.c_out, nb * l, T::ONE, w, true, a, false, T::ZERO, c);
            col2im(c, nb, g, gxs);
        }
        b0 += nb;
    }
    crate::scratch::give_any(cols);
    crate::scratch::give_any(tmp);
}

/// Input-channel blocks per thread of [`transposed_input_gradient_by_channels`]: two, so
/// that each block's tap matrix (460 KB for the 256->512 8x10 stride-2 layer with one) stays
/// in L2, and both threads get equal shares (three blocks on two threads would not).
pub(crate) const TRANSPOSED_BLOCKS_PER_THREAD: usize = 2;

/// The transposed product of [`super::conv2d_backward_input`] (`a` is `gy` as `[c_out, nb oh ow]`)
/// and its col2im, one block of input channels per task: each task multiplies out the taps
/// of its channels (`[nb oh ow, block kh kw]`) and sums them into their planes while they
/// are still in its cache, rather than sending the whole product to memory and back, after
/// a barrier, for col2im.
pub(crate) fn transposed_input_gradient_by_channels<T: Float>(
    a: &[T],
    w: &[T],
    nb: usize,
    g: &Conv2dGeom,
    gx: &mut [T],
) {
    let ch = g
        .c_in
        .div_ceil(TRANSPOSED_BLOCKS_PER_THREAD * rayon::current_num_threads());
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw, kk, k) = (oh * ow, g.h * g.w, g.kh * g.kw, g.k_len());
    let rows = nb * l;
    assert!(a.len() >= rows * g.c_out && w.len() >= g.c_out * k && gx.len() >= nb * g.c_in * hw);
    let (ys, xs) = tap_ranges(g);
    let gxp = gx.as_mut_ptr() as usize;
    (0..g.c_in.div_ceil(ch)).into_par_iter().for_each(|c| {
        let ci0 = c * ch;
        let nc = ch.min(g.c_in - ci0);
        let cols = nc * kk;
        let mut buf = crate::scratch::take_any::<T>(rows * cols);
        // SAFETY: a is [c_out, rows], w [c_out, k] with columns ci0 kk.. ci0 kk + cols, buf
        // rows x cols; lengths asserted above.
        unsafe {
            T::gemm_raw(
                rows,
                g.c_out,
                cols,
                T::ONE,
                a.as_ptr(),
                1,
                rows as isize,
                w.as_ptr().add(ci0 * kk),
                k as isize,
                1,
                T::ZERO,
                buf.as_mut_ptr(),
                cols as isize,
                1,
            )
        };
        for b in 0..nb {
            for ci in ci0..ci0 + nc {
                // SAFETY: plane (b, ci) of gx, written by this task only (its channels).
                let plane = unsafe {
                    std::slice::from_raw_parts_mut((gxp as *mut T).add((b * g.c_in + ci) * hw), hw)
                };
                col2im_t_plane(&buf, (cols, (ci - ci0) * kk), b * l, g, (&ys, &xs), plane);
            }
        }
        crate::scratch::give_any(buf);
    });
}
