//! Batch normalisation over NCHW tensors viewed as `[n, c, hw]`.

use crate::simd::{multiversion, Level};
use crate::Float;
use rayon::prelude::*;

multiversion!(
    /// [`apply_plane`] at a given instruction-set level.
    fn apply_plane_mv = apply_plane<T>(xp: &[T], m: T, s: T, b: T, relu: bool, yp: &mut [T]) -> ()
);
multiversion!(
    /// [`sums_plane`] at a given instruction-set level.
    fn sums_plane_mv = sums_plane<T>(g: &[T], v: &[T], m: T) -> (f64, f64)
);
multiversion!(
    /// [`bwd_input_plane`] at a given instruction-set level.
    fn bwd_input_plane_mv = bwd_input_plane<T>(
        gs: &[T],
        xs: &[T],
        k: T,
        mg: T,
        mu: T,
        smgx: T,
        out: &mut [T],
    ) -> ()
);
multiversion!(
    /// [`dot_lanes`] at a given instruction-set level.
    fn dot_mv = dot_lanes<T>(a: &[T], b: &[T]) -> f64
);

/// Per-channel batch mean and *biased* variance over n and hw.
///
/// Two passes per channel, accumulated in f64, so f32 inputs lose no precision to summation.
pub fn batch_norm_stats<T: Float>(x: &[T], n: usize, c: usize, hw: usize) -> (Vec<T>, Vec<T>) {
    assert_eq!(
        x.len(),
        n * c * hw,
        "batch_norm_stats: x has {} elements, expected {n}x{c}x{hw}",
        x.len()
    );
    let count = (n * hw) as f64;
    let stats: Vec<(T, T)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            if n * hw == 0 {
                return (T::ZERO, T::ZERO);
            }
            let planes = || (0..n).map(move |b| &x[(b * c + ch) * hw..][..hw]);
            let sum: f64 = planes().map(sum_f64).sum();
            let mean = sum / count;
            let var: f64 = planes().map(|p| sq_dev_f64(p, mean)).sum::<f64>() / count;
            (T::from_f64(mean), T::from_f64(var))
        })
        .collect();
    stats.into_iter().unzip()
}

/// Sum in f64 with four independent accumulators.
fn sum_f64<T: Float>(p: &[T]) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut it = p.chunks_exact(4);
    for q in &mut it {
        for i in 0..4 {
            acc[i] += q[i].to_f64();
        }
    }
    let tail: f64 = it.remainder().iter().map(|v| v.to_f64()).sum();
    acc[0] + acc[1] + acc[2] + acc[3] + tail
}

/// Sum of squared deviations from `mean`, in f64.
fn sq_dev_f64<T: Float>(p: &[T], mean: f64) -> f64 {
    let mut acc = [0.0f64; 4];
    let mut it = p.chunks_exact(4);
    for q in &mut it {
        for i in 0..4 {
            let d = q[i].to_f64() - mean;
            acc[i] += d * d;
        }
    }
    let tail: f64 = it
        .remainder()
        .iter()
        .map(|v| (v.to_f64() - mean).powi(2))
        .sum();
    acc[0] + acc[1] + acc[2] + acc[3] + tail
}

/// `y = (x - mean[c]) * invstd[c] * gamma[c] + beta[c]`, with optional fused ReLU; overwrites `y`.
#[allow(clippy::too_many_arguments)]
pub fn batch_norm_apply<T: Float>(
    x: &[T],
    n: usize,
    c: usize,
    hw: usize,
    mean: &[T],
    invstd: &[T],
    gamma: &[T],
    beta: &[T],
    relu: bool,
    y: &mut [T],
) {
    let len = n * c * hw;
    assert_eq!(
        x.len(),
        len,
        "batch_norm_apply: x has {} elements, expected {n}x{c}x{hw}",
        x.len()
    );
    assert_eq!(
        y.len(),
        len,
        "batch_norm_apply: y has {} elements, expected {n}x{c}x{hw}",
        y.len()
    );
    for (name, v) in [
        ("mean", mean),
        ("invstd", invstd),
        ("gamma", gamma),
        ("beta", beta),
    ] {
        assert_eq!(
            v.len(),
            c,
            "batch_norm_apply: {name} has {} elements, expected c = {c}",
            v.len()
        );
    }
    if hw == 0 {
        return;
    }
    let level = Level::best();
    y.par_chunks_mut(hw)
        .zip(x.par_chunks(hw))
        .enumerate()
        .for_each(|(p, (yp, xp))| {
            let ch = p % c;
            let (m, s, b) = (mean[ch], invstd[ch] * gamma[ch], beta[ch]);
            apply_plane_mv(level, xp, m, s, b, relu, yp)
        });
}

/// One plane of [`batch_norm_apply`]: `y = (x - m) s + b`, then ReLU if asked.
#[inline(always)]
fn apply_plane<T: Float>(xp: &[T], m: T, s: T, b: T, relu: bool, yp: &mut [T]) {
    if relu {
        for (o, &v) in yp.iter_mut().zip(xp) {
            let t = (v - m) * s + b;
            *o = if t > T::ZERO { t } else { T::ZERO };
        }
    } else {
        for (o, &v) in yp.iter_mut().zip(xp) {
            *o = (v - m) * s + b;
        }
    }
}

/// Lanes of the per-plane reductions (independent accumulators, so the loops vectorise and
/// no add waits on the one before).
const LANES: usize = 32;

/// `(sum g, sum g (v - m))` over one plane, in `LANES` accumulators of `T`, added in f64.
#[inline(always)]
fn sums_plane<T: Float>(g: &[T], v: &[T], m: T) -> (f64, f64) {
    let mut a = [T::ZERO; LANES];
    let mut d = [T::ZERO; LANES];
    let mut gc = g.chunks_exact(LANES);
    let mut vc = v.chunks_exact(LANES);
    for (gg, vv) in (&mut gc).zip(&mut vc) {
        for l in 0..LANES {
            a[l] += gg[l];
            d[l] += gg[l] * (vv[l] - m);
        }
    }
    for (&gg, &vv) in gc.remainder().iter().zip(vc.remainder()) {
        a[0] += gg;
        d[0] += gg * (vv - m);
    }
    (
        a.iter().map(|v| v.to_f64()).sum::<f64>(),
        d.iter().map(|v| v.to_f64()).sum::<f64>(),
    )
}

/// [`batch_norm_backward_sums`] and, when `gx` is given, [`batch_norm_backward_input`] in one
/// pass per channel: a channel's planes are still in cache when its input gradient is written
/// (half the memory traffic of the two calls). Returns `(sum gy, sum gy * xhat)`.
#[allow(clippy::too_many_arguments)]
pub fn batch_norm_backward<T: Float>(
    x: &[T],
    gy: &[T],
    n: usize,
    c: usize,
    hw: usize,
    mean: &[T],
    invstd: &[T],
    gamma: &[T],
    gx: Option<&mut [T]>,
) -> (Vec<T>, Vec<T>) {
    let len = n * c * hw;
    assert!(
        x.len() == len && gy.len() == len && gx.as_ref().is_none_or(|g| g.len() == len),
        "batch_norm_backward: x/gy/gx have {}/{}/{:?} elements, expected {n}x{c}x{hw}",
        x.len(),
        gy.len(),
        gx.as_ref().map(|g| g.len())
    );
    assert!(
        mean.len() == c && invstd.len() == c && gamma.len() == c,
        "batch_norm_backward: per-channel vectors must have {c} elements"
    );
    let out = gx.map(|g| PlaneOut(g.as_mut_ptr()));
    let out = &out;
    let m_count = T::from_usize((n * hw).max(1));
    let level = Level::best();
    let sums: Vec<(T, T)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (m, s) = (mean[ch], invstd[ch]);
            let (mut sg, mut sgx) = (0.0f64, 0.0f64);
            for b in 0..n {
                let o = (b * c + ch) * hw;
                let (g, v) = (&gy[o..o + hw], &x[o..o + hw]);
                let (a, d) = sums_plane_mv(level, g, v, m);
                sg += a;
                sgx += d;
            }
            let (sum_g, sum_gx) = (T::from_f64(sg), T::from_f64(sgx * s.to_f64()));
            if let Some(out) = out {
                let (k, mg, smgx) = bwd_input_coeffs(gamma[ch], s, sum_g, sum_gx, m_count);
                for b in 0..n {
                    let o = (b * c + ch) * hw;
                    // SAFETY: plane (b, ch) is written by this task only; gx has len elements.
                    let dst = unsafe { std::slice::from_raw_parts_mut(out.0.add(o), hw) };
                    let (g, v) = (&gy[o..o + hw], &x[o..o + hw]);
                    bwd_input_plane_mv(level, g, v, k, mg, m, smgx, dst);
                }
            }
            (sum_g, sum_gx)
        })
        .collect();
    sums.into_iter().unzip()
}

/// An output buffer shared by per-channel tasks, each writing only its own planes.
pub(crate) struct PlaneOut<T>(pub(crate) *mut T);
// SAFETY: the tasks write disjoint planes.
unsafe impl<T> Send for PlaneOut<T> {}
// SAFETY: as above.
unsafe impl<T> Sync for PlaneOut<T> {}

/// Per-channel coefficients of the input gradient, `(gamma invstd, sum_gy / m, invstd *
/// sum_gyxhat / m)`, as [`bwd_input_plane`] takes them (`k`, `mg`, `smgx`).
fn bwd_input_coeffs<T: Float>(gamma: T, invstd: T, sum_gy: T, sum_gyxhat: T, m: T) -> (T, T, T) {
    (gamma * invstd, sum_gy / m, invstd * (sum_gyxhat / m))
}

/// `sum a b` in `LANES` accumulators of `T`, added in f64 (AVX-512 build where available).
pub(crate) fn dot<T: Float>(a: &[T], b: &[T]) -> f64 {
    dot_mv(Level::best(), a, b)
}

#[inline(always)]
fn dot_lanes<T: Float>(a: &[T], b: &[T]) -> f64 {
    let mut acc = [T::ZERO; LANES];
    let mut ac = a.chunks_exact(LANES);
    let mut bc = b.chunks_exact(LANES);
    for (x, y) in (&mut ac).zip(&mut bc) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f64 = ac
        .remainder()
        .iter()
        .zip(bc.remainder())
        .map(|(x, y)| (*x * *y).to_f64())
        .sum();
    acc.iter().map(|v| v.to_f64()).sum::<f64>() + tail
}

/// One plane of [`batch_norm_backward_input`]: `gx = k (g - mg - (v - mu) s mgx)`.
#[inline(always)]
fn bwd_input_plane<T: Float>(gs: &[T], xs: &[T], k: T, mg: T, mu: T, smgx: T, out: &mut [T]) {
    for ((o, &g), &v) in out.iter_mut().zip(gs).zip(xs) {
        *o = k * (g - mg - (v - mu) * smgx);
    }
}

/// Per-channel sums `(sum gy, sum gy * xhat)` over n and hw, where `xhat = (x - mean) * invstd`.
///
/// These are the two reductions the batch-norm backward pass needs (accumulated in f64).
pub fn batch_norm_backward_sums<T: Float>(
    x: &[T],
    gy: &[T],
    n: usize,
    c: usize,
    hw: usize,
    mean: &[T],
    invstd: &[T],
) -> (Vec<T>, Vec<T>) {
    let len = n * c * hw;
    assert_eq!(
        x.len(),
        len,
        "batch_norm_backward_sums: x has {} elements, expected {n}x{c}x{hw}",
        x.len()
    );
    assert_eq!(
        gy.len(),
        len,
        "batch_norm_backward_sums: gy has {} elements, expected {n}x{c}x{hw}",
        gy.len()
    );
    assert_eq!(
        mean.len(),
        c,
        "batch_norm_backward_sums: mean has {} elements, expected {c}",
        mean.len()
    );
    assert_eq!(
        invstd.len(),
        c,
        "batch_norm_backward_sums: invstd has {} elements, expected {c}",
        invstd.len()
    );
    // The fused pass without the input gradient (gamma is then unused).
    let ones = vec![T::ONE; c];
    batch_norm_backward(x, gy, n, c, hw, mean, invstd, &ones, None)
}

/// The input gradient of training-mode batch norm from the two sums of
/// [`batch_norm_backward_sums`]: `gx = gamma invstd (gy - sum_gy/m - xhat sum_gyxhat/m)` with
/// `m = n hw` and `xhat = (x - mean) invstd`; overwrites `gx`. Parallel over planes.
#[allow(clippy::too_many_arguments)]
pub fn batch_norm_backward_input<T: Float>(
    x: &[T],
    gy: &[T],
    n: usize,
    c: usize,
    hw: usize,
    mean: &[T],
    invstd: &[T],
    gamma: &[T],
    sum_gy: &[T],
    sum_gyxhat: &[T],
    gx: &mut [T],
) {
    let len = n * c * hw;
    assert!(
        x.len() == len && gy.len() == len && gx.len() == len,
        "batch_norm_backward_input: x/gy/gx have {}/{}/{} elements, expected {n}x{c}x{hw}",
        x.len(),
        gy.len(),
        gx.len()
    );
    assert!(
        [
            mean.len(),
            invstd.len(),
            gamma.len(),
            sum_gy.len(),
            sum_gyxhat.len()
        ]
        .iter()
        .all(|&l| l == c),
        "batch_norm_backward_input: per-channel vectors must have {c} elements"
    );
    if hw == 0 {
        return;
    }
    let m = T::from_usize(n * hw);
    let level = Level::best();
    gx.par_chunks_mut(hw).enumerate().for_each(|(p, out)| {
        let ch = p % c;
        let (xs, gs) = (&x[p * hw..(p + 1) * hw], &gy[p * hw..(p + 1) * hw]);
        let (k, mg, smgx) = bwd_input_coeffs(gamma[ch], invstd[ch], sum_gy[ch], sum_gyxhat[ch], m);
        bwd_input_plane_mv(level, gs, xs, k, mg, mean[ch], smgx, out);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize) -> Vec<f64> {
        (0..len)
            .map(|i| ((i * 37 % 101) as f64) * 0.03 - 1.2 + (i % 7) as f64)
            .collect()
    }

    #[test]
    fn stats_match_two_pass_naive() {
        for &(n, c, hw) in &[(1, 1, 1), (2, 3, 5), (5, 4, 37), (1, 7, 1), (3, 2, 0)] {
            let x = data(n * c * hw);
            let (mean, var) = batch_norm_stats(&x, n, c, hw);
            for ch in 0..c {
                let vals: Vec<f64> = (0..n)
                    .flat_map(|b| x[(b * c + ch) * hw..][..hw].to_vec())
                    .collect();
                let cnt = vals.len().max(1) as f64;
                let m: f64 = vals.iter().sum::<f64>() / cnt;
                let v: f64 = vals.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / cnt;
                assert!((mean[ch] - m).abs() < 1e-12, "mean n{n} c{c} hw{hw}");
                assert!((var[ch] - v).abs() < 1e-12, "var n{n} c{c} hw{hw}");
            }
        }
    }

    #[test]
    fn stats_f32_precise_with_offset() {
        // A large common offset: naive one-pass E[x^2]-E[x]^2 in f32 would fail this.
        let (n, c, hw) = (5, 2, 10000);
        let x: Vec<f32> = (0..n * c * hw)
            .map(|i| 1000.0 + ((i % 10) as f32) * 0.1)
            .collect();
        let (_, var) = batch_norm_stats(&x, n, c, hw);
        // values 1000 + {0, .1, ..., .9}: variance 0.0825
        for v in var {
            assert!((v - 0.0825).abs() < 1e-4, "{v}");
        }
    }

    #[test]
    fn apply_matches_formula() {
        let (n, c, hw) = (3, 4, 6);
        let x = data(n * c * hw);
        let mean = vec![0.5, -0.2, 1.0, 0.0];
        let invstd = vec![2.0, 0.5, 1.5, 1.0];
        let gamma = vec![1.0, -1.0, 0.3, 2.0];
        let beta = vec![0.1, 0.2, -3.0, 0.0];
        for relu in [false, true] {
            let mut y = vec![9.0; x.len()];
            batch_norm_apply(&x, n, c, hw, &mean, &invstd, &gamma, &beta, relu, &mut y);
            for (i, (&yv, &xv)) in y.iter().zip(&x).enumerate() {
                let ch = (i / hw) % c;
                let mut r = (xv - mean[ch]) * invstd[ch] * gamma[ch] + beta[ch];
                if relu {
                    r = r.max(0.0);
                }
                assert!((yv - r).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn backward_sums_match_naive() {
        let (n, c, hw) = (2, 3, 5);
        let x = data(n * c * hw);
        let gy: Vec<f64> = data(n * c * hw).iter().map(|v| v * 0.7 - 1.0).collect();
        let (mean, var) = batch_norm_stats(&x, n, c, hw);
        let invstd: Vec<f64> = var.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
        let (sg, sgx) = batch_norm_backward_sums(&x, &gy, n, c, hw, &mean, &invstd);
        for ch in 0..c {
            let (mut a, mut b) = (0.0, 0.0);
            for i in 0..x.len() {
                if (i / hw) % c == ch {
                    a += gy[i];
                    b += gy[i] * (x[i] - mean[ch]) * invstd[ch];
                }
            }
            assert!((sg[ch] - a).abs() < 1e-12 && (sgx[ch] - b).abs() < 1e-12);
        }
    }

    #[test]
    fn backward_input_matches_formula() {
        let (n, c, hw) = (2, 3, 5);
        let x = data(n * c * hw);
        let gy: Vec<f64> = data(n * c * hw).iter().map(|v| v * 0.5 - 0.3).collect();
        let (mean, var) = batch_norm_stats(&x, n, c, hw);
        let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
        let gamma = vec![0.5, 1.0, 2.0];
        let (sg, sgx) = batch_norm_backward_sums(&x, &gy, n, c, hw, &mean, &inv);
        let mut gx = vec![0.0; n * c * hw];
        batch_norm_backward_input(&x, &gy, n, c, hw, &mean, &inv, &gamma, &sg, &sgx, &mut gx);
        let m = (n * hw) as f64;
        for b in 0..n {
            for ch in 0..c {
                for i in 0..hw {
                    let j = (b * c + ch) * hw + i;
                    let xh = (x[j] - mean[ch]) * inv[ch];
                    let want = gamma[ch] * inv[ch] * (gy[j] - sg[ch] / m - xh * sgx[ch] / m);
                    assert!((gx[j] - want).abs() < 1e-12);
                }
            }
        }
    }

    /// Every instruction-set build of the plane loops against the scalar one (f32, sizes off
    /// the lane count).
    #[test]
    fn simd_levels_match_scalar() {
        let levels = crate::simd::testing::every_level();
        for len in [1usize, 31, 32, 33, 100, 1000] {
            let a: Vec<f32> = data(len).iter().map(|v| *v as f32).collect();
            let b: Vec<f32> = data(len).iter().map(|v| (*v * 0.7 - 0.2) as f32).collect();
            for &level in &levels {
                let close = |p: f64, q: f64| (p - q).abs() <= 1e-5 * (1.0 + p.abs());
                let (d0, d1) = (dot_mv(Level::Scalar, &a, &b), dot_mv(level, &a, &b));
                assert!(close(d0, d1), "{level:?} dot {d0} vs {d1}");
                let s0 = sums_plane_mv(Level::Scalar, &a, &b, 0.3);
                let s1 = sums_plane_mv(level, &a, &b, 0.3);
                assert!(close(s0.0, s1.0) && close(s0.1, s1.1), "{level:?} sums");
                for relu in [false, true] {
                    let (mut y0, mut y1) = (vec![0.0f32; len], vec![0.0f32; len]);
                    apply_plane_mv(Level::Scalar, &a, 0.1, 1.5, -0.2, relu, &mut y0);
                    apply_plane_mv(level, &a, 0.1, 1.5, -0.2, relu, &mut y1);
                    assert_eq!(y0, y1, "{level:?} apply relu {relu}");
                }
                let (mut g0, mut g1) = (vec![0.0f32; len], vec![0.0f32; len]);
                bwd_input_plane_mv(Level::Scalar, &a, &b, 0.9, 0.1, 0.2, 0.3, &mut g0);
                bwd_input_plane_mv(level, &a, &b, 0.9, 0.1, 0.2, 0.3, &mut g1);
                for (p, q) in g0.iter().zip(&g1) {
                    assert!((p - q).abs() <= 1e-6 * (1.0 + p.abs()), "{level:?} bwd");
                }
            }
        }
    }

    /// The fused pass equals the two separate calls, in f64 and in f32 (whose plane loops
    /// take the AVX-512 build where the CPU has it), at sizes off the lane count.
    #[test]
    fn fused_backward_matches_separate_calls() {
        for (n, c, hw) in [(2, 3, 5), (3, 4, 77), (1, 2, 1000)] {
            let x = data(n * c * hw);
            let gy: Vec<f64> = data(n * c * hw).iter().map(|v| v * 0.5 - 0.3).collect();
            let (mean, var) = batch_norm_stats(&x, n, c, hw);
            let inv: Vec<f64> = var.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
            let gamma: Vec<f64> = (0..c).map(|i| 0.5 + i as f64).collect();
            let (sg, sgx) = batch_norm_backward_sums(&x, &gy, n, c, hw, &mean, &inv);
            let mut gx = vec![0.0; n * c * hw];
            batch_norm_backward_input(&x, &gy, n, c, hw, &mean, &inv, &gamma, &sg, &sgx, &mut gx);
            let mut gx2 = vec![f64::NAN; n * c * hw];
            let (sg2, sgx2) =
                batch_norm_backward(&x, &gy, n, c, hw, &mean, &inv, &gamma, Some(&mut gx2));
            assert_eq!((&sg, &sgx), (&sg2, &sgx2));
            assert_eq!(gx, gx2);
            let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
            let mut gx3 = vec![f32::NAN; n * c * hw];
            let (sg3, _) = batch_norm_backward(
                &f(&x),
                &f(&gy),
                n,
                c,
                hw,
                &f(&mean),
                &f(&inv),
                &f(&gamma),
                Some(&mut gx3),
            );
            // Relative to the size of the terms (gx itself may cancel to nearly zero).
            let scale = (0..n * c * hw).fold(0.0f64, |m, j| {
                let ch = (j / hw) % c;
                m.max((gamma[ch] * inv[ch] * gy[j]).abs())
            });
            for (a, b) in gx.iter().zip(&gx3) {
                assert!((a - *b as f64).abs() <= 1e-4 * scale, "{a} vs {b}");
            }
            for (a, b) in sg.iter().zip(&sg3) {
                assert!(
                    (a - *b as f64).abs() <= 1e-4 * (1.0 + a.abs()),
                    "{a} vs {b}"
                );
            }
        }
    }
}
