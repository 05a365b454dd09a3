//! Tests of the parent module.

use super::forward::*;
use super::weight::*;
use super::*;
use crate::conv::conv2d_forward_naive;
use crate::geom::Conv2dGeom;
use crate::shift_gemm_t::tests::uniform;
use crate::simd::testing;
use crate::simd::Level;

/// How many times F(2x2)'s error bound F(4x4)'s outputs keep to (measured: see
/// `f4_error_against_f2`).
const F4_ERROR: f64 = 24.0;

/// The 3x3 stride-1 padding-1 geometry.
fn geom(n: usize, c_in: usize, h: usize, w: usize, c_out: usize) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
    }
}

/// The tile-kernel levels this run can test (AVX2 always, as the callers check first;
/// AVX-512 where the run has it, else reported skipped under `part`).
fn kernel_levels(part: &str) -> Vec<Level> {
    let mut v = vec![Level::Avx2Fma];
    if testing::part_runs_at(Level::Avx512, part) {
        v.push(Level::Avx512);
    }
    v
}

/// The F(2x2, 3x3) convolution at `stride` against the direct one in f64, forward (with
/// and without bias, row-major and transposed weights) and as a flipped input-gradient
/// kernel, on each tile kernel.
fn check(stride: usize, n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
    for level in kernel_levels("the AVX-512 tile kernel") {
        check_at(level, stride, n, c_in, h, w, c_out);
    }
}

/// [`check`] on the tile kernel at `level`.
fn check_at(level: Level, stride: usize, n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
    assert!(
        Level::Avx2Fma.supported(),
        "the tests check the level first"
    );
    let g = Conv2dGeom {
        stride,
        ..geom(n, c_in, h, w, c_out)
    };
    let mut r = uniform((stride * 7 + n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64);
    let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
    let wt: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
    let bias: Vec<f32> = (0..c_out).map(|_| r()).collect();
    let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let k = 9 * c_in;
    // F(4x4)'s transforms round more (coefficients 1/6, 1/12, 1/24, reach +-5): its bound is
    // F(2x2)'s times F4_ERROR.
    let compare = |got: &[f32], want: &[f64], what: &str, f4: bool| {
        let scale = (k as f64).sqrt() * 0.25 * if f4 { F4_ERROR } else { 1.0 };
        for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
            assert!(
                (a as f64 - b).abs() <= 1e-5 * scale.max(1.0) + 1e-5 * b.abs(),
                "{what} {g:?}: element {i}: {a} against {b}"
            );
        }
    };
    // Forward, row-major weights, with bias.
    let w64: Vec<f64> = wt.iter().map(|&v| v as f64).collect();
    let b64: Vec<f64> = bias.iter().map(|&v| v as f64).collect();
    let mut want = vec![0.0f64; g.y_len()];
    // Both splits at stride 1 (the tiles', the output channels'), whichever the gates
    // would pick for this shape on this machine.
    // And F(4x4) (tiles split) at stride 1.
    let splits: &[(bool, bool)] = if stride == 1 {
        &[(false, false), (true, false), (false, true)]
    } else {
        &[(false, false)]
    };
    for &(panels, f4) in splits {
        let what = |s: &str| format!("{s} (panels {panels}, F(4x4) {f4}, {level})");
        let compare = |got: &[f32], want: &[f64], what: &str| compare(got, want, what, f4);
        // SAFETY: AVX2 and FMA checked above, the level by kernel_levels; the slices hold
        // what g describes.
        let run = |x: &[f32], src, bias, g: &Conv2dGeom, y: &mut [f32]| unsafe {
            conv3x3_split(x, src, bias, g, y, (panels, f4, level))
        };
        let mut y = vec![f32::NAN; g.y_len()];
        let src = WeightSrc::Mat {
            ptr: wt.as_ptr(),
            rs: k as isize,
            cs: 1,
        };
        conv2d_forward_naive(&x64, &w64, Some(&b64), &g, &mut want);
        run(&x, src, Some(&bias), &g, &mut y);
        compare(&y, &want, &what("forward"));
        // Transposed weights (stored [9 c_in, c_out]), no bias.
        let wtr: Vec<f32> = (0..k * c_out)
            .map(|i| wt[(i % c_out) * k + i / c_out])
            .collect();
        conv2d_forward_naive(&x64, &w64, None, &g, &mut want);
        let src = WeightSrc::Mat {
            ptr: wtr.as_ptr(),
            rs: 1,
            cs: c_out as isize,
        };
        y.fill(f32::NAN);
        run(&x, src, None, &g, &mut y);
        compare(&y, &want, &what("transposed weights"));
        // The flipped kernel of an input gradient: weights [c_in (its outputs), c_out, 3, 3]
        // read as w[o, 9 c + t] = wf[c, o, 8 - t].
        let wf: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
        let flipped: Vec<f64> = (0..c_out * k)
            .map(|i| {
                let (o, p) = (i / k, i % k);
                wf[((p / 9) * c_out + o) * 9 + 8 - p % 9] as f64
            })
            .collect();
        conv2d_forward_naive(&x64, &flipped, None, &g, &mut want);
        let src = WeightSrc::Flipped {
            ptr: wf.as_ptr(),
            m: c_out,
            kk: 9,
        };
        y.fill(f32::NAN);
        run(&x, src, None, &g, &mut y);
        compare(&y, &want, &what("flipped"));
    }
}

/// `(n, c_in, h, w, c_out)` of the forward tests: odd and even sizes, one image and
/// several, channel counts off the 6-channel groups and the 96-deep blocks, tile rows of
/// 1-11 tiles, blocks that end mid-row.
const FORWARD_SHAPES: [(usize, usize, usize, usize, usize); 6] = [
    (1, 1, 1, 1, 16),
    (1, 3, 5, 7, 17),
    (2, 8, 6, 9, 20),
    (1, 100, 7, 10, 64),
    (3, 16, 13, 22, 23),
    (2, 5, 17, 3, 16),
];

#[test]
fn matches_the_direct_convolution() {
    // Winograd's transforms are AVX2 code (the tile kernel AVX2 or AVX-512).
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    for (n, c_in, h, w, c_out) in FORWARD_SHAPES {
        check(1, n, c_in, h, w, c_out);
    }
    check(1, 1, 200, 4, 5, 40);
    // Three output panels (the last of 22 channels), two depth blocks of the panels'
    // products.
    check(1, 2, 70, 4, 5, 150);
}

#[test]
fn stride_2_matches_the_direct_convolution() {
    // Winograd's transforms are AVX2 code (the tile kernel AVX2 or AVX-512).
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    // The same shapes at stride 2 (an odd input size has a last output row and column
    // whose patches end in the padding), and rows of 33 columns and more (unmasked
    // loads).
    for (n, c_in, h, w, c_out) in FORWARD_SHAPES {
        check(2, n, c_in, h, w, c_out);
    }
    check(2, 1, 24, 12, 70, 30);
    check(2, 2, 9, 36, 37, 18);
}

/// The stride-2 input gradient against the generic path's in f64.
fn check_s2_input_gradient(n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
    assert!(
        Level::Avx2Fma.supported(),
        "the tests check the level first"
    );
    let g = Conv2dGeom {
        stride: 2,
        ..geom(n, c_in, h, w, c_out)
    };
    let mut r = uniform((n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64 + 11);
    let gy: Vec<f32> = (0..g.y_len()).map(|_| r()).collect();
    let wt: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
    let mut want = vec![0.0f64; g.x_len()];
    crate::conv::conv2d_backward_input(&widen(&gy), &widen(&wt), &g, &mut want);
    for level in kernel_levels("the AVX-512 tile kernel") {
        let mut gx = vec![f32::NAN; g.x_len()];
        // SAFETY: AVX2 and FMA checked above, the level by kernel_levels.
        unsafe { conv3x3_s2_input_gradient(&gy, &wt, &g, &mut gx, level) };
        assert_near(
            &gx,
            &want,
            1e-5 * ((4 * c_out) as f64).sqrt(),
            &format!("{g:?} ({level})"),
        );
    }
}

/// `(n, c_in, h, w, c_out)` of the gradient tests: odd and even sizes, one image and
/// several, tile rows of 1-11 tiles, blocks that end mid-row, channel counts off the
/// 6-channel groups (at least the 16 input channels both gradients need).
const GRADIENT_SHAPES: [(usize, usize, usize, usize, usize); 6] = [
    (1, 16, 1, 1, 16),
    (1, 17, 5, 7, 19),
    (2, 24, 6, 9, 20),
    (3, 16, 13, 22, 23),
    (2, 40, 17, 3, 16),
    (1, 100, 16, 21, 64),
];

/// `v` in f64.
fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&a| a as f64).collect()
}

/// Each `got[i]` within `tol (1 + |want[i]|)` of `want[i]`.
fn assert_near(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
        assert!(
            (a as f64 - b).abs() <= tol * (1.0 + b.abs()),
            "{what}: element {i}: {a} against {b}"
        );
    }
}

/// Largest error against the f64 direct sum of F(2x2) and of F(4x4) (tiles split) on the
/// net's 64->64 32x40 layer, inputs and weights in [-1, 1).
fn f2_and_f4_errors(level: Level) -> (f64, f64) {
    let g = geom(5, 64, 32, 40, 64);
    let mut r = uniform(41);
    let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
    let wt: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
    let mut want = vec![0.0f64; g.y_len()];
    conv2d_forward_naive(&widen(&x), &widen(&wt), None, &g, &mut want);
    let err = |f4: bool| {
        let src = WeightSrc::Mat {
            ptr: wt.as_ptr(),
            rs: g.k_len() as isize,
            cs: 1,
        };
        let mut y = vec![f32::NAN; g.y_len()];
        // SAFETY: AVX2 and FMA checked by the caller, the level by kernel_levels; the slices
        // hold what g describes.
        unsafe { conv3x3_split(&x, src, None, &g, &mut y, (false, f4, level)) };
        max_error(&y, &want)
    };
    (err(false), err(true))
}

/// The largest errors of the F(2x2) and F(4x4) weight gradients (tiles on the tile kernel)
/// against the f64 direct sum on the 64->64 32x40 layer (batch 5).
fn f2_and_f4_weight_errors(level: Level) -> (f64, f64) {
    let g = geom(5, 64, 32, 40, 64);
    let mut r = uniform(43);
    let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
    let gy: Vec<f32> = (0..g.y_len()).map(|_| r()).collect();
    let mut want = vec![0.0f64; g.w_len()];
    crate::conv::conv2d_backward_weight(&widen(&x), &widen(&gy), &g, &mut want);
    let err = |f4: bool| {
        let mut gw = vec![f32::NAN; g.w_len()];
        let products = if f4 {
            Products::F4TilesOnKernel
        } else {
            Products::TilesOnKernel
        };
        // SAFETY: AVX2 and FMA checked by the caller, the level by kernel_levels; the slices
        // hold what g describes.
        unsafe { weight_gradient_by(&x, &gy, &g, &mut gw, (products, level)) };
        max_error(&gw, &want)
    };
    (err(false), err(true))
}

/// The largest `|got - want|`.
fn max_error(got: &[f32], want: &[f64]) -> f64 {
    got.iter()
        .zip(want)
        .map(|(&a, &b)| (a as f64 - b).abs())
        .fold(0.0, f64::max)
}

/// At each tile-kernel level, `errors`' F(2x2) error is positive and under `e2_max`, and its
/// F(4x4) error within [`F4_ERROR`] times it.
fn assert_f4_within_f2(what: &str, e2_max: f64, errors: fn(Level) -> (f64, f64)) {
    for level in kernel_levels("the AVX-512 tile kernel") {
        let (e2, e4) = errors(level);
        eprintln!("{what}: F(2x2) error {e2:e}, F(4x4) {e4:e} ({level})");
        assert!(
            e2 > 0.0 && e2 < e2_max,
            "{what}: F(2x2) error {e2:e} ({level})"
        );
        assert!(
            e4 <= F4_ERROR * e2,
            "{what}: F(4x4) error {e4:e} against F(2x2)'s {e2:e} ({level})"
        );
    }
}

#[test]
fn f4_weight_gradient_error_against_f2() {
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    assert_f4_within_f2("weight gradient", 1e-3, f2_and_f4_weight_errors);
}

#[test]
fn f4_error_against_f2() {
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    assert_f4_within_f2("forward", 3e-5, f2_and_f4_errors);
}

#[test]
fn s2_input_gradient_matches_the_direct_one() {
    // Winograd's transforms are AVX2 code (the tile kernel AVX2 or AVX-512).
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    // Odd and even sizes (an odd one's last input row and column get one tap only),
    // one image and several, tile rows of 1-10 tiles, blocks that end mid-row, rows of
    // 32 pixels and more (whole stores), channel counts off the 6-channel groups.
    for (n, c_in, h, w, c_out) in GRADIENT_SHAPES {
        check_s2_input_gradient(n, c_in, h, w, c_out);
    }
    check_s2_input_gradient(2, 20, 36, 40, 18);
    check_s2_input_gradient(1, 30, 9, 70, 110);
}

#[test]
fn join_by4_inverts_split_by4() {
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    let v: Vec<f32> = (0..32).map(|i| i as f32).collect();
    let mut out = [0.0f32; 32];
    unsafe {
        let l = |q: usize| _mm256_loadu_ps(v.as_ptr().add(8 * q));
        let back = join_by4(split_by4(l(0), l(1), l(2), l(3)));
        for (q, b) in back.into_iter().enumerate() {
            _mm256_storeu_ps(out.as_mut_ptr().add(8 * q), b);
        }
    }
    assert_eq!(out.to_vec(), v);
}

#[test]
fn split_by4_matches_the_scalar_rule() {
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    let v: Vec<f32> = (0..32).map(|i| i as f32).collect();
    let mut out = [[0.0f32; 8]; 4];
    unsafe {
        let p = split_by4(
            _mm256_loadu_ps(v.as_ptr()),
            _mm256_loadu_ps(v.as_ptr().add(8)),
            _mm256_loadu_ps(v.as_ptr().add(16)),
            _mm256_loadu_ps(v.as_ptr().add(24)),
        );
        for (o, p) in out.iter_mut().zip(p) {
            _mm256_storeu_ps(o.as_mut_ptr(), p);
        }
    }
    for (r, o) in out.iter().enumerate() {
        assert_eq!(*o, std::array::from_fn(|j| (4 * j + r) as f32));
    }
}

/// The F(2x2, 3x3) weight gradient against the generic path's in f64.
fn check_weight_gradient(n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
    assert!(
        Level::Avx2Fma.supported(),
        "the tests check the level first"
    );
    let g = geom(n, c_in, h, w, c_out);
    let mut r = uniform((n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64 + 7);
    let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
    let gy: Vec<f32> = (0..g.y_len()).map(|_| r()).collect();
    let mut want = vec![0.0f64; g.w_len()];
    crate::conv::conv2d_backward_weight(&widen(&x), &widen(&gy), &g, &mut want);
    // Sums of n h w products of values in [-1, 1).
    let tol = 2e-5 * ((n * h * w) as f64).sqrt();
    // The products split by positions, and by tiles on the tile kernel and on
    // matrixmultiply; F(4x4)'s tiles on the tile kernel, within F4_ERROR times the bound.
    for products in [
        Products::Fused,
        Products::ByPositions,
        Products::TilesOnKernel,
        Products::TilesOnMatmul,
    ] {
        for level in kernel_levels("the AVX-512 tile kernel") {
            let mut gw = vec![f32::NAN; g.w_len()];
            // SAFETY: AVX2 and FMA checked above, the level by kernel_levels.
            unsafe { weight_gradient_by(&x, &gy, &g, &mut gw, (products, level)) };
            assert_near(&gw, &want, tol, &format!("{g:?} ({products:?}, {level})"));
        }
    }
    for level in kernel_levels("the AVX-512 tile kernel") {
        let mut gw = vec![f32::NAN; g.w_len()];
        let products = Products::F4TilesOnKernel;
        // SAFETY: as above.
        unsafe { weight_gradient_by(&x, &gy, &g, &mut gw, (products, level)) };
        let what = format!("{g:?} (F(4x4), {level})");
        assert_near(&gw, &want, F4_ERROR * tol, &what);
    }
}

#[test]
fn weight_gradient_matches_the_direct_one() {
    // Winograd's transforms are AVX2 code (the tile kernel AVX2 or AVX-512).
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    // Odd and even sizes, one image and several, tile rows of 1-11 tiles, blocks that end
    // mid-row, channel counts off the 6-channel groups and the 8- and 64-channel panels.
    for (n, c_in, h, w, c_out) in GRADIENT_SHAPES {
        check_weight_gradient(n, c_in, h, w, c_out);
    }
    check_weight_gradient(1, 33, 40, 44, 130);
}

#[test]
fn split_even_odd_matches_the_scalar_rule() {
    if !testing::runs_at(Level::Avx2Fma) {
        return;
    }
    let v: Vec<f32> = (0..16).map(|i| i as f32).collect();
    let (mut e, mut o) = ([0.0f32; 8], [0.0f32; 8]);
    unsafe {
        let (a, b) = split_even_odd(
            _mm256_loadu_ps(v.as_ptr()),
            _mm256_loadu_ps(v.as_ptr().add(8)),
        );
        _mm256_storeu_ps(e.as_mut_ptr(), a);
        _mm256_storeu_ps(o.as_mut_ptr(), b);
    }
    assert_eq!(e, std::array::from_fn(|i| (2 * i) as f32));
    assert_eq!(o, std::array::from_fn(|i| (2 * i + 1) as f32));
}
