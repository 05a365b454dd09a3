//! Tests of the parent module.

use super::product::*;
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
