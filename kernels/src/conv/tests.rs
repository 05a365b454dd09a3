//! Tests of the convolution paths against naive references and the f64 generic path.

use super::input::*;
use super::shifted::*;
use super::weight::*;
use super::*;
use crate::geom::*;
use crate::im2col::*;
use crate::plan::builtin::{
    channel_vectors_ok, forward_channel_vectors_ok, in_place_ok, phased_ok, shifted_ok,
    shifted_weight_level, stem_channel_vectors_ok, winograd_ok,
};
use crate::rows::*;
use crate::shift_gemm_t::product::shift_gemm_t;
use crate::shift_gemm_t::{JitInput, WeightSrc};
use crate::simd::testing;
use crate::simd::Level;

/// A geometry with a square `k x k` kernel.
#[allow(clippy::too_many_arguments)]
fn square(
    n: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: k,
        kw: k,
        stride,
        pad,
    }
}

fn rnd(len: usize, seed: u64) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn geoms() -> Vec<Conv2dGeom> {
    let g = |n, c_in, h, w, c_out, kh, kw, stride, pad| Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh,
        kw,
        stride,
        pad,
    };
    vec![
        g(1, 1, 5, 5, 1, 3, 3, 1, 1),
        g(2, 3, 7, 9, 4, 3, 3, 1, 1),
        g(2, 3, 7, 9, 4, 3, 3, 2, 1),
        g(1, 2, 11, 8, 3, 7, 7, 2, 3),
        g(3, 4, 6, 5, 5, 1, 1, 1, 0),
        g(2, 4, 9, 7, 6, 1, 1, 2, 0),
        g(2, 3, 5, 6, 2, 3, 3, 1, 0),
        g(1, 5, 4, 13, 3, 3, 1, 1, 1),
        g(2, 2, 8, 8, 3, 2, 3, 2, 1),
        g(5, 8, 3, 4, 16, 3, 3, 1, 1),
        g(1, 3, 2, 2, 2, 3, 3, 2, 1),
        g(3, 2, 9, 9, 2, 3, 3, 3, 2),
        // Few output pixels, many tap rows: the transposed input-gradient product.
        g(2, 48, 3, 4, 5, 3, 3, 1, 1),
        g(1, 20, 5, 6, 4, 3, 3, 2, 1),
        g(1, 40, 3, 3, 3, 2, 3, 1, 0),
    ]
}

/// The parallel transpose (8x8 register blocks at AVX2 and above) at every supported
/// level against the scalar one, at sizes with and without partial blocks.
#[test]
fn transpose_par_matches_the_scalar_transpose_at_every_level() {
    let levels = testing::every_level();
    for (rows, cols) in [
        (1, 1),
        (8, 8),
        (17, 64),
        (576, 64),
        (147, 20),
        (3, 9),
        (64, 13),
    ] {
        let src: Vec<f32> = (0..rows * cols).map(|i| i as f32 * 0.5 - 3.0).collect();
        let mut want = vec![f32::NAN; rows * cols];
        transpose_scalar(&src, (rows, cols), &mut want);
        for &level in &levels {
            let mut got = vec![f32::NAN; rows * cols];
            transpose_par(level, &src, (rows, cols), &mut got);
            assert_eq!(got, want, "{level:?} {rows} x {cols}");
        }
    }
}

/// The stride-2 column split at every supported level against the scalar rule: odd and
/// even widths and paddings, rows shorter than a vector, and nothing written outside
/// the phase rows.
#[test]
fn split_row2_matches_the_scalar_rule_at_every_level() {
    let src: Vec<f32> = (0..200).map(|i| i as f32 + 1.0).collect();
    for level in testing::every_level() {
        for (w, pad) in [
            (160usize, 1usize),
            (161, 1),
            (80, 2),
            (47, 3),
            (15, 1),
            (16, 0),
            (1, 1),
            (33, 0),
        ] {
            let half = (w + 2 * pad).div_ceil(2);
            // Each phase row with a guard element either side.
            let mut got = [vec![f32::NAN; half + 2], vec![f32::NAN; half + 2]];
            let mut want = got.clone();
            let split = |rows: &mut [Vec<f32>; 2], f: &dyn Fn(*mut f32, *mut f32)| {
                let [a, b] = rows;
                f(a[1..].as_mut_ptr(), b[1..].as_mut_ptr())
            };
            split(&mut want, &|a, b| unsafe {
                split_row2_scalar(src.as_ptr(), w, pad, (a, b))
            });
            // SAFETY: the level is supported; the rows hold `half` elements past their
            // guards.
            split(&mut got, &|a, b| unsafe {
                split_row2_at(level, src.as_ptr(), w, pad, (a, b))
            });
            let bits = |r: &[Vec<f32>; 2]| {
                r.iter()
                    .flatten()
                    .map(|v| v.to_bits())
                    .collect::<Vec<u32>>()
            };
            assert_eq!(bits(&got), bits(&want), "{level:?} w {w} pad {pad}");
            assert!(
                got.iter().all(|r| r[0].is_nan()),
                "{level:?}: wrote before a row"
            );
        }
    }
}

/// A phase row at every supported level against the rule (`dr[q]` is input column
/// `s q + px - pad`, zero outside the row): strides 1-3, every phase, paddings 0-3, widths
/// on both sides of the 8- and 16-lane vectors, rows outside the input, and nothing
/// written outside the phase row.
#[test]
fn phase_row_matches_the_rule_at_every_level() {
    let src: Vec<f32> = (0..200).map(|i| i as f32 + 1.0).collect();
    for level in testing::every_level() {
        for s in 1..=3 {
            for (w, pad) in [
                (1, 1),
                (5, 0),
                (7, 2),
                (15, 1),
                (16, 0),
                (17, 3),
                (33, 1),
                (80, 1),
                (161, 2),
            ] {
                for px in 0..s {
                    let n = phase_len(w, pad, s);
                    let cols = valid_range(n, w, s, px, pad);
                    for row in [Some(&src[..w]), None] {
                        // The phase row with a guard element either side.
                        let mut got = vec![f32::NAN; n + 2];
                        // SAFETY: the level is supported; cols is the row's valid range.
                        unsafe { phase_row_at(level, &mut got[1..=n], row, (s, px, pad), cols) };
                        let want: Vec<f32> = (0..n)
                            .map(|q| {
                                (s * q + px)
                                    .checked_sub(pad)
                                    .filter(|&i| i < w && row.is_some())
                                    .map_or(0.0, |i| src[i])
                            })
                            .collect();
                        let what = format!(
                            "{level:?} s {s} px {px} w {w} pad {pad} row {}",
                            row.is_some()
                        );
                        assert_eq!(&got[1..=n], &want[..], "{what}");
                        assert!(
                            got[0].is_nan() && got[n + 1].is_nan(),
                            "{what}: wrote outside the row"
                        );
                    }
                }
            }
        }
    }
}

/// The stride-2 im2col (rows copied from split input rows) at every supported level
/// against the gathered one (f64, exact): kernels 3-7, odd and even sizes and paddings,
/// maps narrower than the kernel's reach and rows past a vector, one image and several.
#[test]
fn stride2_im2col_matches_the_gather_at_every_level() {
    let levels = testing::every_level();
    let g = square;
    for g in [
        g(2, 3, 7, 9, 1, 3, 2, 1),
        g(1, 2, 8, 8, 1, 3, 2, 0),
        g(2, 2, 11, 40, 1, 3, 2, 1),
        g(1, 1, 9, 35, 1, 5, 2, 2),
        g(1, 2, 12, 37, 1, 7, 2, 3),
        g(3, 1, 5, 3, 1, 3, 2, 1),
        g(1, 1, 13, 70, 1, 4, 2, 2),
    ] {
        let x: Vec<f64> = (0..g.x_len()).map(|i| i as f64 + 1.0).collect();
        let (k, len) = (g.k_len(), g.n * g.out_h() * g.out_w());
        let mut want = vec![f64::NAN; k * len];
        im2col(&x, g.n, &g, &mut want);
        let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        for &level in &levels {
            let mut got = vec![f32::NAN; k * len];
            im2col_stride2(&x32, g.n, &g, &mut got, level);
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!(*a as f64 == *b, "{level:?} {g:?} [{i}]: {a} vs {b}");
            }
        }
    }
}

#[test]
fn pad_row_matches_scalar() {
    // pad_row is AVX-512 code (the other levels' is pad_row_scalar, the reference).
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    let src: Vec<f32> = (0..100).map(|i| i as f32 + 1.0).collect();
    for (n, len, pad) in [
        (7, 5, 1),
        (22, 20, 1),
        (82, 80, 1),
        (16, 16, 0),
        (40, 33, 3),
        (5, 9, 2),
        (33, 0, 1),
    ] {
        let mut got = vec![f32::NAN; n];
        // SAFETY: AVX-512 checked above.
        unsafe { pad_row(&mut got, &src[..len], pad) };
        let want: Vec<f32> = (0..n)
            .map(|q| {
                q.checked_sub(pad)
                    .filter(|&i| i < len)
                    .map_or(0.0, |i| src[i])
            })
            .collect();
        assert_eq!(got, want, "n {n} len {len} pad {pad}");
    }
}

#[test]
fn flip_rows_f32_matches_scalar() {
    // AVX-512 code only.
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    for (c_out, c_in) in [(1, 1), (3, 17), (16, 2)] {
        for kk in [1, 4, 9, 16, 49] {
            let w: Vec<f32> = (0..c_out * c_in * kk).map(|i| i as f32).collect();
            for (ci0, rows) in [(0, c_in), (c_in - 1, 1), (c_in / 2, c_in - c_in / 2)] {
                let row = c_out * kk;
                let mut dst = vec![std::mem::MaybeUninit::new(-1.0f32); rows * row + 3];
                // SAFETY: AVX-512 checked; buffers hold the sizes flip_rows_f32 asserts.
                unsafe { flip_rows_f32(&w, (c_out, c_in, kk), (ci0, rows), &mut dst) };
                for r in 0..rows {
                    for co in 0..c_out {
                        for t in 0..kk {
                            // SAFETY: every element was initialised above.
                            let v = unsafe { dst[r * row + co * kk + t].assume_init() };
                            let want = w[(co * c_in + ci0 + r) * kk + kk - 1 - t];
                            assert_eq!(v, want, "c_out {c_out} c_in {c_in} kk {kk} ci0 {ci0}");
                        }
                    }
                }
                // SAFETY: initialised above; nothing past the rows is written.
                assert_eq!(unsafe { dst[rows * row].assume_init() }, -1.0);
            }
        }
    }
}

#[test]
fn forward_matches_naive() {
    for g in geoms() {
        let x = rnd(g.x_len(), 1);
        let w = rnd(g.w_len(), 2);
        let bias = rnd(g.c_out, 3);
        for bo in [None, Some(&bias[..])] {
            // NaN: every path must overwrite its output (beta 0 without a bias).
            let mut y = vec![f64::NAN; g.y_len()];
            let mut yr = vec![0.0; g.y_len()];
            conv2d_forward(&x, &w, bo, &g, &mut y);
            conv2d_forward_naive(&x, &w, bo, &g, &mut yr);
            for (a, b) in y.iter().zip(&yr) {
                assert!((a - b).abs() < 1e-12, "{g:?}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn backward_adjoint_identities() {
    for g in geoms() {
        let x = rnd(g.x_len(), 4);
        let w = rnd(g.w_len(), 5);
        let gy = rnd(g.y_len(), 6);
        let mut y = vec![0.0; g.y_len()];
        conv2d_forward(&x, &w, None, &g, &mut y);
        let mut gx = vec![3.0; g.x_len()];
        conv2d_backward_input(&gy, &w, &g, &mut gx);
        let mut gw = vec![3.0; g.w_len()];
        conv2d_backward_weight(&x, &gy, &g, &mut gw);
        let (a, b, c) = (dot(&gy, &y), dot(&gx, &x), dot(&gw, &w));
        let scale = a.abs().max(1e-3);
        assert!(
            (a - b).abs() / scale < 1e-10,
            "{g:?}: input adjoint {a} vs {b}"
        );
        assert!(
            (a - c).abs() / scale < 1e-10,
            "{g:?}: weight adjoint {a} vs {c}"
        );
    }
}

/// Backward results against the naive forward applied to basis directions (finite, exact).
#[test]
fn backward_matches_naive_elementwise() {
    let g = Conv2dGeom {
        n: 2,
        c_in: 2,
        h: 5,
        w: 4,
        c_out: 3,
        kh: 3,
        kw: 3,
        stride: 2,
        pad: 1,
    };
    let x = rnd(g.x_len(), 7);
    let w = rnd(g.w_len(), 8);
    let gy = rnd(g.y_len(), 9);
    let mut gx = vec![0.0; g.x_len()];
    conv2d_backward_input(&gy, &w, &g, &mut gx);
    let mut gw = vec![0.0; g.w_len()];
    conv2d_backward_weight(&x, &gy, &g, &mut gw);
    let mut y = vec![0.0; g.y_len()];
    for i in 0..g.x_len() {
        let mut e = vec![0.0; g.x_len()];
        e[i] = 1.0;
        conv2d_forward_naive(&e, &w, None, &g, &mut y);
        assert!((dot(&y, &gy) - gx[i]).abs() < 1e-12);
    }
    for i in 0..g.w_len() {
        let mut e = vec![0.0; g.w_len()];
        e[i] = 1.0;
        conv2d_forward_naive(&x, &e, None, &g, &mut y);
        assert!((dot(&y, &gy) - gw[i]).abs() < 1e-12);
    }
}

/// `gw[co, ci, ki, kj] = sum_{b, oy, ox} gy[b, co, oy, ox] x[b, ci, iy, ix]`, directly.
fn naive_weight_gradient(x: &[f64], gy: &[f64], g: &Conv2dGeom) -> Vec<f64> {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut gw = vec![0.0; g.w_len()];
    for (i, v) in gw.iter_mut().enumerate() {
        let (kj, ki) = (i % g.kw, (i / g.kw) % g.kh);
        let (ci, co) = ((i / (g.kw * g.kh)) % g.c_in, i / (g.kw * g.kh * g.c_in));
        for b in 0..g.n {
            for oy in 0..oh {
                for ox in 0..ow {
                    let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                    let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                    if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                        continue;
                    }
                    let xv = x[((b * g.c_in + ci) * g.h + iy as usize) * g.w + ix as usize];
                    *v += gy[((b * g.c_out + co) * oh + oy) * ow + ox] * xv;
                }
            }
        }
    }
    gw
}

/// The chunked weight gradient (per-thread pixel shares, chunks cut at image ends and in
/// mid-row) against the direct sum, in f64 and f32, with a garbage-filled output.
#[test]
fn chunked_weight_gradient_matches_the_direct_sum() {
    let big = |stride, pad, kh| Conv2dGeom {
        n: 3,
        c_in: 2,
        h: 45,
        w: 61,
        c_out: 3,
        kh,
        kw: kh,
        stride,
        pad,
    };
    let mut all = geoms();
    all.extend([big(1, 1, 3), big(2, 1, 3), big(2, 3, 7), big(1, 0, 2)]);
    for g in all {
        if g.k_len() == 0 || g.out_h() * g.out_w() == 0 || g.n == 0 {
            continue;
        }
        let x = rnd(g.x_len(), 21);
        let gy = rnd(g.y_len(), 22);
        let want = naive_weight_gradient(&x, &gy, &g);
        let mut gw = vec![f64::NAN; g.w_len()];
        backward_weight_chunked(&x, &gy, &g, &mut gw);
        for (i, (a, b)) in gw.iter().zip(&want).enumerate() {
            assert!((a - b).abs() < 1e-10, "{g:?}: gw[{i}] = {a}, want {b}");
        }
        let (x32, gy32): (Vec<f32>, Vec<f32>) = (
            x.iter().map(|&v| v as f32).collect(),
            gy.iter().map(|&v| v as f32).collect(),
        );
        let mut gw32 = vec![f32::NAN; g.w_len()];
        backward_weight_chunked(&x32, &gy32, &g, &mut gw32);
        for (i, (a, b)) in gw32.iter().zip(&want).enumerate() {
            assert!(
                (*a as f64 - b).abs() < 1e-3 * (1.0 + b.abs()),
                "{g:?} f32: gw[{i}] = {a}, want {b}"
            );
        }
    }
}

#[test]
fn grouped_batches_match_single_images() {
    // Large enough that group() > 1 and < n is exercised via a tiny budget is not possible
    // (const), so check a deep-layer-like shape where the whole batch forms one group.
    let g = Conv2dGeom {
        n: 5,
        c_in: 16,
        h: 7,
        w: 10,
        c_out: 8,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
    };
    assert!(g.group() == 5);
    let x = rnd(g.x_len(), 10);
    let w = rnd(g.w_len(), 11);
    let mut y = vec![0.0; g.y_len()];
    let mut yr = vec![0.0; g.y_len()];
    conv2d_forward(&x, &w, None, &g, &mut y);
    conv2d_forward_naive(&x, &w, None, &g, &mut yr);
    for (a, b) in y.iter().zip(&yr) {
        assert!((a - b).abs() < 1e-12);
    }
}

#[test]
fn f32_matches_f64() {
    for g in geoms() {
        let x = rnd(g.x_len(), 12);
        let w = rnd(g.w_len(), 13);
        let gy = rnd(g.y_len(), 14);
        let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        let (x32, w32, gy32) = (f(&x), f(&w), f(&gy));
        let mut y = vec![0.0; g.y_len()];
        let mut y32 = vec![0.0f32; g.y_len()];
        conv2d_forward_naive(&x, &w, None, &g, &mut y);
        conv2d_forward(&x32, &w32, None, &g, &mut y32);
        let mut gx = vec![0.0; g.x_len()];
        let mut gx32 = vec![0.0f32; g.x_len()];
        conv2d_backward_input(&gy, &w, &g, &mut gx);
        conv2d_backward_input(&gy32, &w32, &g, &mut gx32);
        let mut gw = vec![0.0; g.w_len()];
        let mut gw32 = vec![0.0f32; g.w_len()];
        conv2d_backward_weight(&x, &gy, &g, &mut gw);
        conv2d_backward_weight(&x32, &gy32, &g, &mut gw32);
        for (a, b) in y
            .iter()
            .chain(&gx)
            .chain(&gw)
            .zip(y32.iter().chain(&gx32).chain(&gw32))
        {
            assert!((a - *b as f64).abs() < 1e-4, "{g:?}: {a} vs {b}");
        }
    }
}

/// Channel-vector convolutions over several image groups (a padded copy of over half of
/// COLS_BUDGET per image), forward and input gradient, against the generic f64 path.
#[test]
fn channel_vector_image_groups_match_f64() {
    let g = Conv2dGeom {
        n: 2,
        c_in: 16,
        h: 363,
        w: 365,
        c_out: 16,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
    };
    assert!(shifted_group(&g) < g.n, "{g:?}: one group");
    // The input gradient's forward convolution (square channels: the same geometry).
    let gt = g;
    assert!(channel_vectors_ok(&g, false) && channel_vectors_ok(&gt, true));
    let x = rnd(g.x_len(), 21);
    let w = rnd(g.w_len(), 22);
    let gy = rnd(g.y_len(), 23);
    let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let mut y = vec![0.0; g.y_len()];
    let mut y32 = vec![0.0f32; g.y_len()];
    conv2d_forward(&x, &w, None, &g, &mut y);
    conv2d_forward(&f(&x), &f(&w), None, &g, &mut y32);
    let mut gx = vec![0.0; g.x_len()];
    let mut gx32 = vec![0.0f32; g.x_len()];
    conv2d_backward_input(&gy, &w, &g, &mut gx);
    conv2d_backward_input(&f(&gy), &f(&w), &g, &mut gx32);
    for (i, (a, b)) in y.iter().chain(&gx).zip(y32.iter().chain(&gx32)).enumerate() {
        assert!((a - *b as f64).abs() < 1e-4, "element {i}: {a} vs {b}");
    }
}

/// Winograd's rounding on a layer of the net's size: its largest error against the f64
/// direct sum at most 3x the direct f32 channel-vector product's (both AVX2 code, called
/// directly; and, where AVX2 with FMA is the best level, the layer's dispatch picks it).
#[test]
fn winograd_rounding_stays_near_the_direct_products() {
    let g = square(1, 64, 56, 80, 64, 3, 1, 1);
    #[cfg(target_arch = "x86_64")]
    if testing::runs_at(Level::Avx2Fma) {
        if testing::part_runs_at_best(Level::Avx2Fma, "the AVX2 dispatch check") {
            assert_eq!(
                conv2d_algorithm::<f32>(&g, ConvDirection::Forward),
                ConvAlgorithm::WinogradF2x2
            );
        }
        assert!(winograd_ok(&g, Level::Avx2Fma), "{g:?}");
        let x = rnd(g.x_len(), 81);
        let w = rnd(g.w_len(), 82);
        let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        let (x32, w32) = (f(&x), f(&w));
        let mut want = vec![0.0; g.y_len()];
        conv2d_forward(&x, &w, None, &g, &mut want);
        let src = WeightSrc::Mat {
            ptr: w32.as_ptr(),
            rs: g.k_len() as isize,
            cs: 1,
        };
        let mut wino = vec![f32::NAN; g.y_len()];
        // SAFETY: AVX2 and FMA supported, winograd::ok holds; the buffers hold what g
        // describes.
        unsafe {
            crate::winograd::forward::conv3x3_split(
                &x32,
                src,
                None,
                &g,
                &mut wino,
                (false, false, Level::Avx2Fma),
            )
        };
        // The direct product.
        let mut direct = vec![f32::NAN; g.y_len()];
        let inp = JitInput {
            x: x32.as_ptr(),
            c: g.c_in,
            h: g.h,
            w: g.w,
            kh: 3,
            kw: 3,
            pad: 1,
            stride: 1,
        };
        // SAFETY: AVX2 and FMA supported; the buffers hold what g describes.
        unsafe {
            shift_gemm_t(
                Level::Avx2Fma,
                g.c_out,
                g.k_len(),
                src,
                &inp,
                g.n,
                None,
                direct.as_mut_ptr(),
                usize::MAX,
            )
        };
        let err = |got: &[f32]| {
            got.iter()
                .zip(&want)
                .map(|(&a, &b)| (a as f64 - b).abs())
                .fold(0.0f64, f64::max)
        };
        let (ew, ed) = (err(&wino), err(&direct));
        assert!(ed > 0.0 && ew <= 3.0 * ed, "Winograd {ew:e}, direct {ed:e}");
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = g;
}

/// 3x3 stride-1 and stride-2 layers in f32 (by Winograd's F(2x2, 3x3) on AVX2 with FMA,
/// else the channel-vector product and the direct weight gradients) against the generic
/// f64 path: forward with bias, input and weight gradients, odd sizes, channel counts off
/// the 6-channel groups, depth past one block; and the algorithm each call reports.
#[test]
fn winograd_layers_match_f64() {
    // (Asked here, on the test's own thread, which the skip line names.)
    let dispatch_checks = testing::part_runs_at_best(Level::Avx2Fma, "the AVX2 dispatch checks");
    // On two threads, whatever the machine: the paths taken depend on the tiles per
    // thread.
    rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("a pool of two threads")
        .install(|| winograd_layers_match_f64_on_this_pool(dispatch_checks));
}

/// [`winograd_layers_match_f64`] on the current pool (`dispatch_checks`: AVX2 with FMA is
/// the best level, and the algorithms the dispatch picks there are checked too).
fn winograd_layers_match_f64_on_this_pool(dispatch_checks: bool) {
    let g = square;
    let cases = [
        g(1, 20, 17, 30, 24, 3, 1, 1),
        g(3, 7, 11, 25, 17, 3, 1, 1),
        g(2, 130, 14, 20, 40, 3, 1, 1),
        g(2, 24, 33, 34, 20, 3, 1, 1),
        g(2, 20, 58, 66, 24, 3, 2, 1),
        g(2, 100, 62, 70, 18, 3, 2, 1),
        g(2, 70, 4, 5, 150, 3, 1, 1),
        // 240 tiles and 33124 channel pairs: the weight gradient split by positions.
        g(1, 182, 30, 31, 182, 3, 1, 1),
    ];
    #[cfg(target_arch = "x86_64")]
    if dispatch_checks {
        for geom in &cases {
            assert!(winograd_ok(geom, Level::Avx2Fma), "{geom:?}");
            let algo = |dir| conv2d_algorithm::<f32>(geom, dir);
            assert_eq!(algo(ConvDirection::Forward), ConvAlgorithm::WinogradF2x2);
            // The input gradient's product has c_in output channels (7 in the second
            // case: under the 16 that Winograd and the channel-vector product need).
            // At stride 2 with two blocks of 64 4x4 input tiles a thread.
            let s2_tiles = geom.n * geom.h.div_ceil(4) * geom.w.div_ceil(4);
            let input_grad = if geom.c_in >= 16
                && (geom.stride == 1 || s2_tiles.div_ceil(64) >= 2 * rayon::current_num_threads())
            {
                ConvAlgorithm::WinogradF2x2
            } else {
                ConvAlgorithm::Direct
            };
            assert_eq!(algo(ConvDirection::BackwardInput), input_grad);
            // The weight gradient needs 16 input channels too, and 24-224 tiles, or up
            // to 512 and 32768-196608 channel pairs, or 128 tiles per thread.
            let tiles = geom.n * geom.h.div_ceil(2) * geom.w.div_ceil(2);
            let pairs = geom.c_in * geom.c_out;
            let weight_grad = if geom.c_in >= 16
                && geom.stride == 1
                && ((24..=224).contains(&tiles)
                    || (tiles <= 512 && (32768..=196608).contains(&pairs))
                    || tiles >= 128 * rayon::current_num_threads())
            {
                ConvAlgorithm::WinogradF2x2
            } else {
                ConvAlgorithm::Direct
            };
            assert_eq!(algo(ConvDirection::BackwardWeight), weight_grad);
            assert_eq!(
                conv2d_algorithm::<f64>(geom, ConvDirection::Forward),
                ConvAlgorithm::Direct
            );
        }
        // The 4x5 maps' 30 tiles: the output channels split among the threads, a
        // 64-channel panel each at least.
        let tiny = g(5, 512, 4, 5, 512, 3, 1, 1);
        for dir in [ConvDirection::Forward, ConvDirection::BackwardInput] {
            assert_eq!(
                conv2d_algorithm::<f32>(&tiny, dir),
                ConvAlgorithm::WinogradF2x2
            );
        }
        assert!(!winograd_ok(&g(5, 512, 4, 5, 64, 3, 1, 1), Level::Avx2Fma));
        assert!(!winograd_ok(&g(5, 64, 32, 40, 64, 3, 2, 0), Level::Avx2Fma));
        // At stride 2, two blocks of 64 tiles a thread: on two threads the 256->512 14x20
        // layer's 100 tiles keep the product, both forward and for the input gradient.
        let s2 = g(5, 256, 14, 20, 512, 3, 2, 1);
        for dir in [ConvDirection::Forward, ConvDirection::BackwardInput] {
            assert_eq!(conv2d_algorithm::<f32>(&s2, dir), ConvAlgorithm::Direct);
        }
    }
    for geom in &cases {
        let x = rnd(geom.x_len(), 71);
        let w = rnd(geom.w_len(), 72);
        let b = rnd(geom.c_out, 73);
        let gy = rnd(geom.y_len(), 74);
        let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        let mut y = vec![0.0; geom.y_len()];
        let mut y32 = vec![f32::NAN; geom.y_len()];
        conv2d_forward(&x, &w, Some(&b), geom, &mut y);
        conv2d_forward(&f(&x), &f(&w), Some(&f(&b)), geom, &mut y32);
        let mut gx = vec![0.0; geom.x_len()];
        let mut gx32 = vec![f32::NAN; geom.x_len()];
        conv2d_backward_input(&gy, &w, geom, &mut gx);
        conv2d_backward_input(&f(&gy), &f(&w), geom, &mut gx32);
        // f32 rounding grows with the square root of the terms per element.
        let tol = 2e-6 * ((9 * geom.c_in.max(geom.c_out)) as f64).sqrt();
        for (i, (a, b)) in y.iter().chain(&gx).zip(y32.iter().chain(&gx32)).enumerate() {
            assert!((a - *b as f64).abs() < tol, "{geom:?} [{i}]: {a} vs {b}");
        }
        let mut gw = vec![0.0; geom.w_len()];
        let mut gw32 = vec![f32::NAN; geom.w_len()];
        conv2d_backward_weight(&x, &gy, geom, &mut gw);
        conv2d_backward_weight(&f(&x), &f(&gy), geom, &mut gw32);
        let tol = 2e-6 * ((geom.n * geom.h * geom.w) as f64).sqrt();
        for (i, (a, b)) in gw.iter().zip(&gw32).enumerate() {
            assert!(
                (a - *b as f64).abs() < tol * (1.0 + a.abs()),
                "{geom:?} gw [{i}]: {a} vs {b}"
            );
        }
    }
}

/// The shifted weight gradient (row-pointer product) at every supported instruction set
/// against the f64 direct sum: odd sizes, stride 2, several image groups, channel counts
/// that leave partial 16-channel strips and 64-channel panels, depth past one block.
#[test]
fn shifted_weight_gradient_matches_the_direct_sum_at_every_level() {
    let g = square;
    let cases = [
        g(2, 5, 13, 11, 20, 3, 1, 1),
        g(3, 4, 17, 23, 70, 3, 2, 1),
        g(1, 3, 30, 41, 16, 7, 2, 3),
        g(2, 7, 9, 300, 9, 3, 1, 0),
        // 1x1 stride 2: odd and even sizes, partial 16- and 64-channel panels.
        g(3, 20, 23, 31, 70, 1, 2, 0),
        g(2, 64, 32, 40, 128, 1, 2, 0),
        // Several image groups (a copy of over half of COLS_BUDGET per image), for a 3x3
        // kernel and a 1x1 stride-2 one (whose AVX-512 product writes gw directly: the
        // first group overwrites it, the second adds).
        g(2, 2, 363, 365, 17, 3, 1, 1),
        g(2, 3, 256, 256, 130, 1, 2, 0),
    ];
    for geom in &cases[6..] {
        assert!(shifted_group(geom) < geom.n, "{geom:?}: one group");
    }
    let levels = testing::every_level();
    if testing::part_runs_at_best(Level::Avx2Fma, "the AVX2 dispatch checks") {
        let on = |g: Conv2dGeom| shifted_weight_level::<f32>(&g).is_some();
        assert!(on(g(5, 128, 16, 20, 128, 3, 1, 1)) && on(g(5, 3, 128, 160, 64, 7, 2, 3)));
        assert!(!on(g(5, 512, 4, 5, 512, 3, 1, 1)) && on(g(5, 3, 224, 320, 64, 7, 2, 3)));
        assert!(on(g(5, 64, 32, 40, 128, 1, 2, 0)) && !on(g(5, 256, 8, 10, 512, 1, 2, 0)));
    }
    for geom in &cases {
        let x = rnd(geom.x_len(), 61);
        let gy = rnd(geom.y_len(), 62);
        let want = naive_weight_gradient(&x, &gy, geom);
        let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        let (x32, gy32) = (f(&x), f(&gy));
        // f32 rounding grows with the square root of the terms per element.
        let tol = 1e-5 + 2e-6 * ((geom.n * geom.out_h() * geom.out_w()) as f64).sqrt();
        for &level in &levels {
            let mut gw = vec![f32::NAN; geom.w_len()];
            backward_weight_shifted(&x32, &gy32, geom, &mut gw, level);
            for (i, (a, b)) in want.iter().zip(&gw).enumerate() {
                assert!(
                    (a - *b as f64).abs() < tol,
                    "{geom:?} {level:?} [{i}]: {a} vs {b}"
                );
            }
        }
    }
}

/// The 7x7 stride-2 stem in f32 against the generic f64 path: odd and even sizes, 64
/// and 20 output channels (a partial 16-channel vector), with and without bias. Where
/// AVX2+FMA is the best level, three input channels run by [`crate::stem`] and eight as
/// a channel-vector product; on AVX-512 both by implicit im2col.
#[test]
fn stem_channel_vectors_match_f64() {
    let stem = |n, c_in, h, w, c_out| Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: 7,
        kw: 7,
        stride: 2,
        pad: 3,
    };
    assert!(forward_channel_vectors_ok(
        &stem(1, 3, 8, 8, 64),
        Level::Avx2Fma
    ));
    assert!(!forward_channel_vectors_ok(
        &stem(1, 3, 8, 8, 8),
        Level::Avx2Fma
    ));
    assert!(!stem_channel_vectors_ok(
        &stem(1, 3, 8, 8, 64),
        Level::Avx512
    ));
    #[cfg(target_arch = "x86_64")]
    {
        assert!(crate::stem::ok(&stem(1, 3, 8, 8, 64), Level::Avx2Fma));
        assert!(!crate::stem::ok(&stem(3, 8, 9, 14, 33), Level::Avx2Fma));
    }
    let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    for (i, g) in [
        stem(2, 3, 37, 45, 64),
        stem(1, 3, 64, 80, 20),
        stem(3, 8, 9, 14, 33),
    ]
    .iter()
    .enumerate()
    {
        let x = rnd(g.x_len(), 31 + i as u64);
        let w = rnd(g.w_len(), 41 + i as u64);
        let b = rnd(g.c_out, 51 + i as u64);
        for bias in [None, Some(&b[..])] {
            let mut y = vec![0.0; g.y_len()];
            conv2d_forward(&x, &w, bias, g, &mut y);
            let mut y32 = vec![f32::NAN; g.y_len()];
            let b32 = bias.map(f);
            conv2d_forward(&f(&x), &f(&w), b32.as_deref(), g, &mut y32);
            for (j, (a, c)) in y.iter().zip(&y32).enumerate() {
                assert!(
                    (a - *c as f64).abs() < 1e-4,
                    "{g:?} element {j}: {a} vs {c}"
                );
            }
        }
    }
}

/// The f32 implicit-im2col (AVX-512) path against the generic f64 path, at shapes that
/// cross the packing block sizes (depth > 256, several 48-column panels, > 192 rows).
#[test]
fn register_transposes_match_the_scalar_transpose() {
    // AVX-512 code only.
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    // Whole 16x16 blocks, row and column tails, a single row and a single column.
    for (rows, cols) in [(32, 16), (1152, 256), (37, 21), (5, 40), (1, 17), (19, 1)] {
        let src: Vec<f32> = (0..rows * cols).map(|i| i as f32 * 0.5 - 3.0).collect();
        let (mut want, mut got) = (vec![0.0; rows * cols], vec![f32::NAN; rows * cols]);
        transpose_scalar(&src, (rows, cols), &mut want);
        // SAFETY: AVX-512 checked above.
        unsafe { transpose_into(&src, (rows, cols), &mut got) };
        assert_eq!(got, want, "{rows}x{cols}");
    }
}

#[test]
fn f32_fast_path_matches_f64_generic_at_larger_shapes() {
    let g = square;
    let implicit = [
        g(2, 40, 12, 17, 20, 3, 1, 1),
        g(2, 33, 13, 11, 200, 3, 2, 1),
        g(1, 3, 30, 22, 16, 7, 2, 3),
        g(5, 64, 7, 10, 24, 3, 1, 1),
        g(1, 20, 9, 9, 8, 3, 1, 0),
        g(2, 3, 40, 40, 8, 7, 2, 3),
        // Over 1024 outputs per image: one product per image (beta 0, then 1).
        g(2, 3, 64, 64, 8, 7, 2, 3),
        // Pointwise with few outputs (the head): dot-product weight gradient.
        g(2, 20, 9, 40, 3, 1, 1, 0),
        // Few output pixels, many tap rows at stride 2: the transposed input-gradient
        // product, in blocks of input channels that do not divide 130.
        g(2, 130, 8, 10, 24, 3, 2, 1),
    ];
    let shifted = [
        // Shifted path (wide maps, stride 1): image groups, panel edges, depth blocks.
        g(2, 40, 6, 40, 20, 3, 1, 1),
        g(3, 24, 5, 36, 56, 3, 1, 0),
        g(1, 8, 8, 70, 12, 5, 1, 2),
        g(2, 70, 4, 50, 9, 3, 1, 1),
        // Shifted path at stride 2 (phase-split input): 3x3, odd width, 7x7, 1x1.
        g(2, 8, 12, 80, 20, 3, 2, 1),
        g(1, 5, 9, 81, 7, 3, 2, 1),
        g(1, 3, 20, 150, 16, 7, 2, 3),
        g(2, 16, 9, 64, 24, 1, 2, 0),
        g(2, 130, 4, 64, 20, 1, 2, 0),
        // Forward read in place at 90 rows (a row tail), and packed at 100 rows with
        // depth over 1152 (see IN_PLACE_MAX_ROWS).
        g(2, 20, 6, 40, 90, 3, 1, 1),
        g(1, 130, 6, 40, 100, 3, 1, 1),
        // Stride 2 with output channels along the vectors, on many output pixels or
        // many input channels.
        g(2, 8, 130, 71, 20, 3, 2, 1),
        g(2, 130, 6, 80, 20, 3, 2, 1),
    ];
    // Phased input gradient (>= 32 input channels), even and odd sizes: paired rows at
    // stride 2 (odd and even padding), phase by phase at stride 3.
    let phased = [
        g(2, 40, 12, 80, 20, 3, 2, 1),
        g(1, 33, 9, 81, 50, 3, 2, 1),
        g(1, 32, 8, 80, 8, 4, 2, 2),
        g(1, 32, 9, 100, 8, 3, 3, 1),
    ];
    let cases = implicit.iter().map(|g| (g, false));
    let avx512 = testing::part_runs_at(Level::Avx512, "the AVX-512 dispatch checks");
    if avx512 {
        for g in &phased {
            assert!(phased_ok::<f32>(g), "{g:?}: phased input gradient");
        }
        let in_place: Vec<bool> = shifted.iter().map(in_place_ok).collect();
        assert!(
            in_place[9] && !in_place[10],
            "in-place choice: {in_place:?}"
        );
        assert!(in_place.iter().filter(|&&b| b).count() >= 5);
        // Channel vectors at stride 2 for 3x3 kernels with >= 16 output channels; the
        // 7-channel one keeps the pixel vectors.
        let cv: Vec<bool> = shifted
            .iter()
            .map(|g| channel_vectors_ok(g, false))
            .collect();
        assert!(
            cv[11] && cv[12] && cv[4] && !cv[5] && !cv[6] && cv[9],
            "channel-vector choice: {cv:?}"
        );
    }
    let cases = cases.chain(shifted.iter().map(|g| (g, true)));
    for (g, is_shifted) in cases.chain(phased.iter().map(|g| (g, true))) {
        let g = *g;
        if avx512 {
            assert_eq!(shifted_ok::<f32>(&g), is_shifted, "{g:?}: path");
        }
        let x = rnd(g.x_len(), 21);
        let w = rnd(g.w_len(), 22);
        let gy = rnd(g.y_len(), 23);
        let bias = rnd(g.c_out, 24);
        let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
        let mut y = vec![0.0; g.y_len()];
        let mut y32 = vec![0.0f32; g.y_len()];
        conv2d_forward(&x, &w, Some(&bias), &g, &mut y);
        conv2d_forward(&f(&x), &f(&w), Some(&f(&bias)), &g, &mut y32);
        let mut gx = vec![0.0; g.x_len()];
        // Both gradients overwrite their outputs: stale NaNs must not leak either.
        let mut gx32 = vec![f32::NAN; g.x_len()];
        conv2d_backward_input(&gy, &w, &g, &mut gx);
        conv2d_backward_input(&f(&gy), &f(&w), &g, &mut gx32);
        let mut gw = vec![0.0; g.w_len()];
        let mut gw32 = vec![f32::NAN; g.w_len()];
        conv2d_backward_weight(&x, &gy, &g, &mut gw);
        conv2d_backward_weight(&f(&x), &f(&gy), &g, &mut gw32);
        // Without a bias the fast path overwrites y (beta 0): stale NaNs must not leak.
        let mut y0 = vec![0.0; g.y_len()];
        let mut y032 = vec![f32::NAN; g.y_len()];
        conv2d_forward(&x, &w, None, &g, &mut y0);
        conv2d_forward(&f(&x), &f(&w), None, &g, &mut y032);
        for (name, a, b) in [
            ("y", &y, &y32),
            ("y_nobias", &y0, &y032),
            ("gx", &gx, &gx32),
            ("gw", &gw, &gw32),
        ] {
            let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (p, q) in a.iter().zip(b.iter()) {
                assert!(
                    (p - *q as f64).abs() <= 1e-5 * scale,
                    "{g:?} {name}: {p} vs {q}"
                );
            }
        }
    }
}
