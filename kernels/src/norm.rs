//! Batch normalisation over NCHW tensors viewed as `[n, c, hw]`.

use crate::Float;
use rayon::prelude::*;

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
    y.par_chunks_mut(hw)
        .zip(x.par_chunks(hw))
        .enumerate()
        .for_each(|(p, (yp, xp))| {
            let ch = p % c;
            let (m, s, b) = (mean[ch], invstd[ch] * gamma[ch], beta[ch]);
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
        });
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
    let sums: Vec<(T, T)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            // Per plane: 8 independent lanes in T (so the loop vectorises), then the planes
            // are added in f64. sum(gy * xhat) = invstd * sum(gy * (x - mean)).
            let (m, s) = (mean[ch], invstd[ch]);
            let (mut sg, mut sgx) = (0.0f64, 0.0f64);
            for b in 0..n {
                let o = (b * c + ch) * hw;
                let (g, v) = (&gy[o..o + hw], &x[o..o + hw]);
                let mut a = [T::ZERO; 8];
                let mut d = [T::ZERO; 8];
                let mut gc = g.chunks_exact(8);
                let mut vc = v.chunks_exact(8);
                for (gg, vv) in (&mut gc).zip(&mut vc) {
                    for l in 0..8 {
                        a[l] += gg[l];
                        d[l] += gg[l] * (vv[l] - m);
                    }
                }
                for (&gg, &vv) in gc.remainder().iter().zip(vc.remainder()) {
                    a[0] += gg;
                    d[0] += gg * (vv - m);
                }
                sg += a.iter().map(|v| v.to_f64()).sum::<f64>();
                sgx += d.iter().map(|v| v.to_f64()).sum::<f64>();
            }
            (T::from_f64(sg), T::from_f64(sgx * s.to_f64()))
        })
        .collect();
    sums.into_iter().unzip()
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
    gx.par_chunks_mut(hw).enumerate().for_each(|(p, out)| {
        let ch = p % c;
        let (xs, gs) = (&x[p * hw..(p + 1) * hw], &gy[p * hw..(p + 1) * hw]);
        let k = gamma[ch] * invstd[ch];
        let (mg, mgx) = (sum_gy[ch] / m, sum_gyxhat[ch] / m);
        let (mu, s) = (mean[ch], invstd[ch]);
        for ((o, &g), &v) in out.iter_mut().zip(gs).zip(xs) {
            *o = k * (g - mg - (v - mu) * s * mgx);
        }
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
}
