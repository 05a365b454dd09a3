//! The transforms of the stride-2 input gradient (the transpose of the stride-2 Winograd
//! transform).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::*;

/// [`super::forward::conv3x3_s2_input_gradient`]'s `V[xi][c][t - t0] = (B^T e B)[xi]` for
/// each tile's 3x3 patch `e` of the output gradient (from row and column `2 ty`, `2 tx`), with
/// `B^T = [[1, -1, 0], [0, 1, 0], [0, -1, 1], [1, 0, 0], [0, 1, 0]]`.
///
/// # Safety
/// AVX2 and FMA are available; the tiling describes `gy`; `v` holds 25 planes of `plane`
/// floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn input_transform_s2t(
    inp: &Tiling,
    segs: &[Segment],
    t0: usize,
    v: *mut f32,
    plane: usize,
) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        // Per group of 8 lanes, each of its segments' 3 patch rows and four loads (as in
        // input_transform, whose even and odd columns from 0 and 2 hold e0, e1 and e2).
        let groups = seg_plans::<4, 3>(inp, segs, t0, (0, 2), LOADS, 18);
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            prefetch_rows(inp, &groups, ci, &[0, 17]);
            for (gi, plans) in groups.iter().enumerate() {
                // Patch row a's e B: e0 - e1, e1, e2 - e1, e0, e1.
                let row = |a: usize| {
                    let [e0, e1, e2] = patch_row(chan, plans, a, &LOADS, |l| {
                        let (e0, e1) = split_even_odd(l[0], l[1]);
                        let (e2, _) = split_even_odd(l[2], l[3]);
                        [e0, e1, e2]
                    });
                    [_mm256_sub_ps(e0, e1), e1, _mm256_sub_ps(e2, e1), e0, e1]
                };
                let dst = v.add(ci * NT + 8 * gi);
                let put = |r: usize, vals| put_positions(dst, plane, r, vals);
                // B^T over the rows: V0 = r0 - r1, V1 = r1, V2 = r2 - r1, V3 = r0, V4 = r1.
                let (r0, r1) = (row(0), row(1));
                put(0, sub_vectors(r0, r1));
                put(1, r1);
                put(2, sub_vectors(row(2), r1));
                put(3, r0);
                put(4, r1);
            }
        }
    }
}

/// [`super::forward::conv3x3_s2_input_gradient`]'s `gx = A^T M A` for the block's tiles (from
/// `t0`), each a 4x4 block of the NCHW `gx`, with `A^T = [[0, 0, 0, 1, 0], [1, 1, 0, 0, 0],
/// [0, 0, 0, 0, 1], [0, 1, 1, 0, 0]]`; `acc` holds `M[xi][og][6][NT]`.
///
/// # Safety
/// AVX2 and FMA are available; `acc` holds the block's products; `gx` what the tiling
/// describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn output_transform_s2t(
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
            let at = |xi: usize, t8: usize| acc.add(((xi * ogs + og) * OG + i) * NT + t8);
            let mut s = 0;
            for t8 in (0..NT).step_by(8) {
                let group_end = t0 + t8 + 8;
                if s >= segs.len() || segs[s].t >= group_end {
                    continue;
                }
                // A^T over the columns of M's row r (m3, m0 + m1, m4, m1 + m2), then over the
                // rows; each gx row's four columns per lane interleaved into its 32 pixels.
                let row = |r: usize| {
                    let m: [__m256; 5] = std::array::from_fn(|k| _mm256_load_ps(at(5 * r + k, t8)));
                    [
                        m[3],
                        _mm256_add_ps(m[0], m[1]),
                        m[4],
                        _mm256_add_ps(m[1], m[2]),
                    ]
                };
                let add = |a: [__m256; 4], b: [__m256; 4]| {
                    let v: [__m256; 4] = std::array::from_fn(|k| _mm256_add_ps(a[k], b[k]));
                    join_by4(v)
                };
                let r1 = row(1);
                let out = [
                    join_by4(row(3)),
                    add(row(0), r1),
                    join_by4(row(4)),
                    add(r1, row(2)),
                ];
                store_blocks4(pb, o, (segs, &mut s), (t0, t8), &out);
            }
        }
    }
}
