//! The forward product of a shifted convolution with its im2col operand read in place.
//!
//! `c[m, nimg oh ow] = a[m, k] * cols` where row `r` of `cols` is the stretch of a zero-padded
//! input copy at `offs[r]` ([`ShiftView`], see `conv::Shifted`). The packed gemm copies every
//! 48-column panel of `cols` before its 8-row kernels run; with 64 output channels a panel
//! serves only eight kernel calls, too few to pay for the copy.
//! Here the kernel loads its three vectors per depth step straight from the copy, one row
//! pointer per step, so nothing but `a` is packed.
//!
//! The kernel works on "wide" columns (each output row at the copy's pitch, `wq >= ow`): a
//! tile is 48 consecutive wide columns of one image, whatever output rows they span, and the
//! few garbage columns past `ow` in each row are computed and then dropped when the tile is
//! stored: each vector's valid lanes are compressed together, since they are consecutive
//! outputs. The garbage share is `(wq - ow) / wq`, so the caller keeps this path to maps
//! whose rows are much wider than the padding.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::gemm_avx512::pack::{prepack_a, PackedA};
use crate::gemm_avx512::{ShiftView, KC, MC, MR};
use crate::scratch;
use rayon::prelude::*;

/// Wide columns per tile (three 16-lane vectors).
const TN: usize = 48;

/// Tiles per column block: the block's slice of the copy stays in L2 while every row block
/// of `a` passes over it.
const TILES_PER_BLOCK: usize = 12;

/// A tile of up to 48 wide columns of one image, and where its valid lanes go.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Tile {
    /// Offset of the tile's first wide column in the copy (row offsets are added to it).
    src: usize,
    /// Vectors holding at least one valid lane (1 to 3).
    nv: usize,
    /// Valid lanes of each vector (columns within an output row and within the image).
    masks: [u16; 3],
    /// Output column of each vector's first valid lane.
    outs: [usize; 3],
}

/// The tiles covering `nimg` images of the exact view `v` (`row_len = ow`, `pitch = wq`);
/// image `b`'s outputs start at column `b * c_img` of `c`.
fn tiles(v: &ShiftView, nimg: usize, c_img: usize) -> Vec<Tile> {
    let (ow, pitch) = (v.row_len, v.pitch);
    let oh = v.img_cols / ow.max(1);
    // The last row's garbage columns are never computed.
    let wide_end = if oh == 0 { 0 } else { (oh - 1) * pitch + ow };
    let mut out = Vec::with_capacity(nimg * wide_end.div_ceil(TN));
    for b in 0..nimg {
        for w0 in (0..wide_end).step_by(TN) {
            let mut t = Tile {
                src: b * v.img_stride + w0,
                nv: 0,
                masks: [0; 3],
                outs: [0; 3],
            };
            for vi in 0..3 {
                for lane in 0..16 {
                    let w = w0 + 16 * vi + lane;
                    if w < wide_end && w % pitch < ow {
                        if t.masks[vi] == 0 {
                            t.outs[vi] = b * c_img + (w / pitch) * ow + w % pitch;
                        }
                        t.masks[vi] |= 1 << lane;
                    }
                }
                if t.masks[vi] != 0 {
                    t.nv = vi + 1;
                }
            }
            if t.nv > 0 {
                out.push(t);
            }
        }
    }
    out
}

/// `c[i, tile outputs] = acc + scale * c[i, tile outputs]` for `i < mr`, where `acc` is
/// `a_panel * cols[pc.., tile]` over depth `kc` (`scale == 0`: `c` is not read).
///
/// `x` points at the tile's first wide column in the copy and `offs` at the row offsets of
/// depth `pc`; `c` at row 0, column 0 of the output block (row stride `ldc`).
///
/// # Safety
/// AVX-512F is available; `x` plus every offset of `offs` and the tile's 47 columns past it
/// stay inside the shifted copy; the panel holds `kc` steps; `c` is valid for the tile's
/// outputs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_shift<const NV: usize, const PF: bool>(
    kc: usize,
    a: *const f32,
    x: *const f32,
    offs: *const usize,
    c: *mut f32,
    ldc: usize,
    mr: usize,
    t: &Tile,
    scale: f32,
) {
    unsafe {
        debug_assert!(NV <= 3 && NV >= t.nv);
        for i in 0..mr {
            for v in 0..NV {
                _mm_prefetch::<_MM_HINT_T0>(c.add(i * ldc + t.outs[v]) as *const i8);
            }
        }
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        let mut a = a;
        for p in 0..kc {
            let b = x.add(*offs.add(p));
            if PF {
                // The next tile's stretch of this row (tiles advance by TN within an image).
                _mm_prefetch::<_MM_HINT_T0>(b.add(TN) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(b.add(TN + 32) as *const i8);
            }
            let mut bv = [_mm512_setzero_ps(); NV];
            for (v, r) in bv.iter_mut().enumerate() {
                *r = _mm512_loadu_ps(b.add(16 * v));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a.add(i));
                for v in 0..NV {
                    row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
                }
            }
            a = a.add(MR);
        }
        let scalev = _mm512_set1_ps(scale);
        for v in 0..NV {
            let lanes = t.masks[v];
            if lanes == 0 {
                continue;
            }
            // The valid lanes, packed to the front: consecutive outputs from outs[v].
            let dense = ((1u32 << lanes.count_ones()) - 1) as __mmask16;
            for (i, row) in acc.iter().enumerate().take(mr) {
                let p = c.add(i * ldc + t.outs[v]);
                let mut r = _mm512_maskz_compress_ps(lanes, row[v]);
                if scale != 0.0 {
                    r = _mm512_fmadd_ps(scalev, _mm512_maskz_loadu_ps(dense, p), r);
                }
                _mm512_mask_storeu_ps(p, dense, r);
            }
        }
    }
}

/// Rows `rows` of `c` over the tiles `tiles`, with `a` prepacked (`pk`).
///
/// # Safety
/// As for [`shift_gemm`], `rows` within `m` and `tiles` within the view.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn run(
    pk: PackedA,
    (r0, r1): (usize, usize),
    k: usize,
    v: &ShiftView,
    tiles: &[Tile],
    beta: f32,
    c: *mut f32,
    ldc: usize,
) {
    unsafe {
        for block in tiles.chunks(TILES_PER_BLOCK) {
            for pc in (0..k).step_by(KC) {
                let kc = KC.min(k - pc);
                let scale = if pc == 0 { beta } else { 1.0 };
                let offs = v.offs.add(pc);
                for ic in (r0..r1).step_by(MC) {
                    let ie = (ic + MC).min(r1);
                    for t in block {
                        let x = v.x.add(t.src);
                        for ir in (ic..ie).step_by(MR) {
                            let ap = pk.block(pc, kc, ir);
                            let (cp, mr) = (c.add(ir * ldc), MR.min(ie - ir));
                            // The first row panel over a tile fetches the next tile's rows.
                            match (t.nv, ir == ic) {
                                (3, false) => {
                                    kernel_shift::<3, false>(kc, ap, x, offs, cp, ldc, mr, t, scale)
                                }
                                (3, true) => {
                                    kernel_shift::<3, true>(kc, ap, x, offs, cp, ldc, mr, t, scale)
                                }
                                (2, _) => {
                                    kernel_shift::<2, false>(kc, ap, x, offs, cp, ldc, mr, t, scale)
                                }
                                _ => {
                                    kernel_shift::<1, false>(kc, ap, x, offs, cp, ldc, mr, t, scale)
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `c = a[m, k] * view + beta * c` for an exact shifted view (`row_len` output columns per
/// row at source pitch `pitch`), reading the view in place.
///
/// `c`'s row `i` starts at `i * ldc` and image `b`'s columns at `b * c_img` within it: the
/// group layout `[m, nimg * img_cols]` is `(ldc, c_img) = (nimg * img_cols, img_cols)`, and
/// NCHW output `[nimg, m, img_cols]` is `(img_cols, m * img_cols)`.
///
/// # Safety
/// Requires AVX-512F. The view has `k` rows over `nimg` images, and every read of a tile's
/// three vectors, up to 47 elements past an image's last valid column, stays inside the
/// copy (the copy keeps that much slack). `a` (strides `rsa`, `csa`) is `m x k`; `c` holds
/// the `m * nimg * img_cols` outputs at the given strides and aliases neither.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn shift_gemm(
    m: usize,
    k: usize,
    a: *const f32,
    rsa: isize,
    csa: isize,
    v: &ShiftView,
    nimg: usize,
    beta: f32,
    c: *mut f32,
    (ldc, c_img): (usize, usize),
) {
    unsafe {
        v.check_exact(k, "shift_gemm");
        #[cfg(target_arch = "x86_64")]
        {
            if m == 0 || nimg * v.img_cols == 0 {
                return;
            }
            assert!(k > 0, "shift_gemm: depth 0");
            let tiles = tiles(v, nimg, c_img);
            let packed = prepack_a(m, k, a, rsa, csa);
            let pk = PackedA {
                ptr: packed.as_ptr(),
                m_pad: m.next_multiple_of(MR),
                row0: 0,
            };
            let threads = rayon::current_num_threads().max(1);
            let (cp, vv) = (c as usize, *v);
            if threads == 1 {
                run(pk, (0, m), k, v, &tiles, beta, c, ldc);
            } else if tiles.len() * TN >= 2 * m || m < 2 * MR {
                // Column split: each thread its own run of tiles (whole output rows of c).
                let per = tiles.len().div_ceil(threads);
                tiles.par_chunks(per.max(1)).for_each(|ts| {
                    // SAFETY: tiles write disjoint output columns.
                    run(pk, (0, m), k, &vv, ts, beta, cp as *mut f32, ldc)
                });
            } else {
                let rows = m.div_ceil(threads).next_multiple_of(MR).min(m);
                (0..m.div_ceil(rows)).into_par_iter().for_each(|bi| {
                    let r0 = bi * rows;
                    let r1 = (r0 + rows).min(m);
                    // SAFETY: disjoint row ranges of c.
                    run(pk, (r0, r1), k, &vv, &tiles, beta, cp as *mut f32, ldc)
                });
            }
            scratch::give(packed);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (m, k, a, rsa, csa, v, nimg, beta, c);
            unreachable!("shift_gemm without AVX-512");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(offs: &[usize], x: &[f32], row_len: usize, pitch: usize, oh: usize) -> ShiftView {
        ShiftView {
            x: x.as_ptr(),
            offs: offs.as_ptr(),
            rows: offs.len(),
            img_cols: oh * row_len,
            img_stride: 1000,
            row_len,
            pitch,
        }
    }

    #[test]
    fn tiles_cover_each_output_once() {
        let x = [0.0f32];
        for &(ow, pitch, oh, nimg) in &[(5, 7, 4, 2), (80, 82, 3, 1), (16, 16, 3, 2), (1, 3, 5, 1)]
        {
            let v = view(&[0], &x, ow, pitch, oh);
            let mut seen = vec![0u32; nimg * oh * ow];
            for t in tiles(&v, nimg, oh * ow) {
                for vi in 0..t.nv {
                    for q in 0..t.masks[vi].count_ones() as usize {
                        seen[t.outs[vi] + q] += 1;
                    }
                }
                assert!(t.masks[t.nv - 1] != 0);
            }
            assert!(seen.iter().all(|&s| s == 1), "{ow} {pitch} {oh} {nimg}");
        }
    }

    #[test]
    fn matches_a_naive_product() {
        if !crate::simd::testing::runs_at(crate::simd::Level::Avx512) {
            return;
        }
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        // (m, k, ow, pitch, oh, nimg): tails of rows (m % 8), depth blocks (k > KC), tiles
        // spanning rows and images, narrow and single-column maps.
        for &(m, k, ow, pitch, oh, nimg) in &[
            (13, 9, 5, 7, 4, 2),
            (64, 200, 20, 22, 6, 3),
            (24, 400, 80, 82, 3, 2),
            (8, 5, 1, 3, 5, 1),
            (70, 30, 10, 11, 7, 2),
        ] {
            let img_stride = 300;
            let offs: Vec<usize> = (0..k).map(|r| (r * 37) % 200).collect();
            // Every tile read (up to 47 past an image's last wide column) stays in x.
            let x: Vec<f32> = (0..nimg * img_stride + 300).map(|_| rnd()).collect();
            let a: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
            let mut v = view(&offs, &x, ow, pitch, oh);
            v.img_stride = img_stride;
            let n = nimg * oh * ow;
            let l = oh * ow;
            // Group layout [m, nimg l] and NCHW [nimg, m, l], as (ldc, c_img).
            for (&beta, nchw) in [0.0f32, 1.0, 0.5, 0.0]
                .iter()
                .zip([false, true, false, true])
            {
                let strides = if nchw { (l, m * l) } else { (n, l) };
                let at = |i: usize, b: usize| if nchw { (b * m + i) * l } else { i * n + b * l };
                let c0: Vec<f32> = (0..m * n).map(|_| rnd()).collect();
                let mut c = c0.clone();
                // SAFETY: AVX-512 checked; x has the slack the tiles read.
                unsafe {
                    shift_gemm(
                        m,
                        k,
                        a.as_ptr(),
                        k as isize,
                        1,
                        &v,
                        nimg,
                        beta,
                        c.as_mut_ptr(),
                        strides,
                    )
                };
                for i in 0..m {
                    for b in 0..nimg {
                        for oy in 0..oh {
                            for ox in 0..ow {
                                let j = at(i, b) + oy * ow + ox;
                                let src = b * img_stride + oy * pitch + ox;
                                let want: f32 =
                                    (0..k).map(|r| a[i * k + r] * x[src + offs[r]]).sum::<f32>()
                                        + beta * c0[j];
                                let got = c[j];
                                assert!(
                                    (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                                    "m {m} k {k} ow {ow} beta {beta}: c[{j}] = {got}, want {want}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
