//! Batch norm's second-order pass: the backward of its input gradient, fused.
//!
//! The input gradient is `gx = gamma s P gy` per channel (`s = 1/sqrt(var + eps)`,
//! `xhat = (x - mean) s`, `P v = v - M[v] - xhat M[v xhat]`, `M` the mean over the channel's
//! `m = n hw` values). For an upstream gradient `u` of `gx`, its derivatives are
//! - in `gy`: `gamma s P u`;
//! - in `gamma`: `sum(u s P gy)`;
//! - in `x`: `-gamma s (M[u s P gy] xhat + M[u xhat] s P gy + M[gy xhat] s P u)`.
//!
//! All three come from five sums per channel and one pass that writes both outputs, where the
//! same formula in elementwise ops takes about fifteen passes.

use crate::norm::PlaneOut;
use crate::simd::{multiversion, Level};
use crate::Float;
use rayon::prelude::*;

multiversion!(
    /// [`sums5_plane`] at a given instruction-set level.
    fn sums5_plane_mv = sums5_plane<T>(g: &[T], u: &[T], x: &[T], m: T) -> [f64; 5]
);
multiversion!(
    /// [`write_plane`] at a given instruction-set level.
    fn write_plane_mv = write_plane<T>(
        g: &[T],
        u: &[T],
        x: &[T],
        m: T,
        cx: [T; 4],
        cg: [T; 3],
        d_x: Option<&mut [T]>,
        d_gy: Option<&mut [T]>,
    ) -> ()
);

/// Independent accumulators per sum (so no add waits on the one before).
const LANES: usize = 16;

/// `(sum g, sum u, sum g (x - m), sum u (x - m), sum u g)` over one plane, in `LANES`
/// accumulators of `T` added in f64.
#[inline(always)]
fn sums5_plane<T: Float>(g: &[T], u: &[T], x: &[T], m: T) -> [f64; 5] {
    let mut acc = [[T::ZERO; LANES]; 5];
    let n = g.len() / LANES * LANES;
    for i in (0..n).step_by(LANES) {
        for l in 0..LANES {
            let (gv, uv, d) = (g[i + l], u[i + l], x[i + l] - m);
            acc[0][l] += gv;
            acc[1][l] += uv;
            acc[2][l] += gv * d;
            acc[3][l] += uv * d;
            acc[4][l] += uv * gv;
        }
    }
    let mut out = [0.0f64; 5];
    for (o, a) in out.iter_mut().zip(&acc) {
        *o = a.iter().map(|v| v.to_f64()).sum();
    }
    for i in n..g.len() {
        let (gv, uv, d) = (g[i].to_f64(), u[i].to_f64(), (x[i] - m).to_f64());
        out[0] += gv;
        out[1] += uv;
        out[2] += gv * d;
        out[3] += uv * d;
        out[4] += uv * gv;
    }
    out
}

/// One plane of the outputs: `d_x = cx0 g + cx1 u + cx2 (x - m) + cx3` and
/// `d_gy = cg0 u + cg1 (x - m) + cg2`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn write_plane<T: Float>(
    g: &[T],
    u: &[T],
    x: &[T],
    m: T,
    cx: [T; 4],
    cg: [T; 3],
    d_x: Option<&mut [T]>,
    d_gy: Option<&mut [T]>,
) {
    if let Some(o) = d_x {
        for (((o, &gv), &uv), &xv) in o.iter_mut().zip(g).zip(u).zip(x) {
            *o = cx[0] * gv + cx[1] * uv + cx[2] * (xv - m) + cx[3];
        }
    }
    if let Some(o) = d_gy {
        for ((o, &uv), &xv) in o.iter_mut().zip(u).zip(x) {
            *o = cg[0] * uv + cg[1] * (xv - m) + cg[2];
        }
    }
}

/// The backward of batch norm's input gradient (module notes) for the upstream gradient `u`:
/// writes the derivatives in `x` and in `gy` where their buffers are given and returns the
/// one in `gamma` (`[c]`). `x`, `gy`, `u` are `[n, c, hw]`; `mean` and `invstd` are `x`'s.
#[allow(clippy::too_many_arguments)]
pub fn batch_norm_input_grad_backward<T: Float>(
    x: &[T],
    gy: &[T],
    u: &[T],
    n: usize,
    c: usize,
    hw: usize,
    mean: &[T],
    invstd: &[T],
    gamma: &[T],
    d_x: Option<&mut [T]>,
    d_gy: Option<&mut [T]>,
) -> Vec<T> {
    let len = n * c * hw;
    assert!(
        x.len() == len
            && gy.len() == len
            && u.len() == len
            && d_x.as_ref().is_none_or(|o| o.len() == len)
            && d_gy.as_ref().is_none_or(|o| o.len() == len),
        "batch_norm_input_grad_backward: x/gy/u/d_x/d_gy lengths differ from {n}x{c}x{hw}"
    );
    assert!(
        mean.len() == c && invstd.len() == c && gamma.len() == c,
        "batch_norm_input_grad_backward: per-channel vectors must have {c} elements"
    );
    let (ox, og) = (
        d_x.map(|o| PlaneOut(o.as_mut_ptr())),
        d_gy.map(|o| PlaneOut(o.as_mut_ptr())),
    );
    let (ox, og) = (&ox, &og);
    let level = Level::best();
    let inv_m = 1.0 / (n * hw).max(1) as f64;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let (m, s, gm) = (mean[ch], invstd[ch].to_f64(), gamma[ch].to_f64());
            let plane = |b: usize| (b * c + ch) * hw;
            let mut t = [0.0f64; 5];
            for b in 0..n {
                let o = plane(b);
                let p = sums5_plane_mv(level, &gy[o..o + hw], &u[o..o + hw], &x[o..o + hw], m);
                t.iter_mut().zip(p).for_each(|(a, v)| *a += v);
            }
            // Means: M[gy], M[u], M[gy xhat], M[u xhat], M[u gy].
            let (mg, mu) = (t[0] * inv_m, t[1] * inv_m);
            let (mgx, mux, mug) = (t[2] * s * inv_m, t[3] * s * inv_m, t[4] * inv_m);
            // M[u s P gy], which times m is the gamma derivative.
            let m1 = s * (mug - mu * mg - mux * mgx);
            let k = -gm * s;
            let cx = [
                k * s * mux,
                k * s * mgx,
                k * s * (m1 - 2.0 * s * mux * mgx),
                -k * s * (mux * mg + mgx * mu),
            ];
            let cg = [gm * s, -gm * s * s * mux, -gm * s * mu];
            let (cx, cg) = (cx.map(T::from_f64), cg.map(T::from_f64));
            for b in 0..n {
                let o = plane(b);
                // SAFETY: plane (b, ch) is written by this task only; both buffers have len
                // elements (asserted above).
                let dx = ox
                    .as_ref()
                    .map(|p| unsafe { std::slice::from_raw_parts_mut(p.0.add(o), hw) });
                // SAFETY: as above.
                let dg = og
                    .as_ref()
                    .map(|p| unsafe { std::slice::from_raw_parts_mut(p.0.add(o), hw) });
                let (g, uu, xx) = (&gy[o..o + hw], &u[o..o + hw], &x[o..o + hw]);
                write_plane_mv(level, g, uu, xx, m, cx, cg, dx, dg);
            }
            T::from_f64(m1 / inv_m)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, k: usize) -> Vec<f64> {
        (0..len)
            .map(|i| (((i * 37 + k * 11) % 101) as f64) * 0.03 - 1.2 + ((i + k) % 7) as f64 * 0.1)
            .collect()
    }

    /// The module's formula, term by term in f64 (the reference).
    #[allow(clippy::type_complexity, clippy::too_many_arguments)]
    fn reference(
        x: &[f64],
        gy: &[f64],
        u: &[f64],
        n: usize,
        c: usize,
        hw: usize,
        gamma: &[f64],
        eps: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let len = n * c * hw;
        let (mut dx, mut dg, mut dgm) = (vec![0.0; len], vec![0.0; len], vec![0.0; c]);
        let (mut mean, mut inv) = (vec![0.0; c], vec![0.0; c]);
        for ch in 0..c {
            let idx: Vec<usize> = (0..n)
                .flat_map(|b| ((b * c + ch) * hw)..((b * c + ch + 1) * hw))
                .collect();
            let mm = idx.len() as f64;
            let avg = |f: &dyn Fn(usize) -> f64| idx.iter().map(|&i| f(i)).sum::<f64>() / mm;
            let mu = avg(&|i| x[i]);
            let var = avg(&|i| (x[i] - mu).powi(2));
            let s = 1.0 / (var + eps).sqrt();
            let xh = |i: usize| (x[i] - mu) * s;
            let sp = |v: &[f64], i: usize, mv: f64, mvx: f64| s * (v[i] - mv - xh(i) * mvx);
            let (mg, mgx) = (avg(&|i| gy[i]), avg(&|i| gy[i] * xh(i)));
            let (mu_, mux) = (avg(&|i| u[i]), avg(&|i| u[i] * xh(i)));
            let m1 = avg(&|i| u[i] * sp(gy, i, mg, mgx));
            for &i in &idx {
                dg[i] = gamma[ch] * sp(u, i, mu_, mux);
                dx[i] = -gamma[ch]
                    * s
                    * (m1 * xh(i) + mux * sp(gy, i, mg, mgx) + mgx * sp(u, i, mu_, mux));
            }
            dgm[ch] = m1 * mm;
            mean[ch] = mu;
            inv[ch] = s;
        }
        (dx, dg, dgm, mean, inv)
    }

    #[test]
    fn matches_the_formula_at_every_level() {
        let levels = crate::simd::testing::every_level();
        for &(n, c, hw) in &[(1, 1, 2), (2, 3, 5), (3, 2, 37), (5, 4, 70)] {
            let len = n * c * hw;
            let (x, gy, u) = (data(len, 0), data(len, 1), data(len, 2));
            let gamma: Vec<f64> = (0..c).map(|k| 0.8 + 0.1 * k as f64).collect();
            let (rx, rg, rgm, mean, inv) = reference(&x, &gy, &u, n, c, hw, &gamma, 1e-5);
            let (mut dx, mut dg) = (vec![0.0; len], vec![0.0; len]);
            let dgm = batch_norm_input_grad_backward(
                &x,
                &gy,
                &u,
                n,
                c,
                hw,
                &mean,
                &inv,
                &gamma,
                Some(&mut dx),
                Some(&mut dg),
            );
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * (1.0 + b.abs());
            assert!(
                dx.iter().zip(&rx).all(|(a, b)| close(*a, *b)),
                "d_x {n}x{c}x{hw}"
            );
            assert!(
                dg.iter().zip(&rg).all(|(a, b)| close(*a, *b)),
                "d_gy {n}x{c}x{hw}"
            );
            assert!(dgm.iter().zip(&rgm).all(|(a, b)| close(*a, *b)), "d_gamma");
            // f32 plane loops at every level against the scalar build.
            let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
            let (x32, g32, u32_) = (f(&x), f(&gy), f(&u));
            for &level in &levels {
                let m = mean[0] as f32;
                let s0 = sums5_plane_mv(Level::Scalar, &g32, &u32_, &x32, m);
                let s1 = sums5_plane_mv(level, &g32, &u32_, &x32, m);
                for (a, b) in s0.iter().zip(&s1) {
                    assert!((a - b).abs() <= 1e-4 * (1.0 + a.abs()), "{level:?} sums");
                }
                let (cx, cg) = ([0.3f32, -0.2, 0.7, 0.1], [1.1f32, -0.4, 0.05]);
                let (mut a0, mut b0) = (vec![0.0f32; len], vec![0.0f32; len]);
                let (mut a1, mut b1) = (vec![0.0f32; len], vec![0.0f32; len]);
                write_plane_mv(
                    Level::Scalar,
                    &g32,
                    &u32_,
                    &x32,
                    m,
                    cx,
                    cg,
                    Some(&mut a0),
                    Some(&mut b0),
                );
                write_plane_mv(
                    level,
                    &g32,
                    &u32_,
                    &x32,
                    m,
                    cx,
                    cg,
                    Some(&mut a1),
                    Some(&mut b1),
                );
                for (p, q) in a0.iter().zip(&a1).chain(b0.iter().zip(&b1)) {
                    assert!((p - q).abs() <= 1e-5 * (1.0 + p.abs()), "{level:?} write");
                }
            }
        }
    }

    #[test]
    fn buffers_are_optional() {
        let (n, c, hw) = (2, 2, 3);
        let len = n * c * hw;
        let (x, gy, u) = (data(len, 3), data(len, 4), data(len, 5));
        let gamma = [1.0, 2.0];
        let (_, _, rgm, mean, inv) = reference(&x, &gy, &u, n, c, hw, &gamma, 1e-5);
        let dgm =
            batch_norm_input_grad_backward(&x, &gy, &u, n, c, hw, &mean, &inv, &gamma, None, None);
        assert!(dgm.iter().zip(&rgm).all(|(a, b)| (a - b).abs() < 1e-10));
    }
}
