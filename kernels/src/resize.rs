//! Bilinear resizing of image planes (PyTorch `interpolate(mode="bilinear")` semantics), its
//! exact adjoint, and channel concatenation helpers.

use crate::Float;
use rayon::prelude::*;

/// Source taps along one axis: for each output index, `(i0, i1, w0, w1)`.
fn taps<T: Float>(inp: usize, out: usize, align_corners: bool) -> Vec<(usize, usize, T, T)> {
    let scale: T = if align_corners {
        if out > 1 {
            T::from_usize(inp.saturating_sub(1)) / T::from_usize(out - 1)
        } else {
            T::ZERO
        }
    } else {
        T::from_usize(inp) / T::from_usize(out.max(1))
    };
    let half = T::from_f64(0.5);
    (0..out)
        .map(|o| {
            let src = if align_corners {
                scale * T::from_usize(o)
            } else {
                let s = scale * (T::from_usize(o) + half) - half;
                if s < T::ZERO {
                    T::ZERO
                } else {
                    s
                }
            };
            let i0 = (src.to_f64() as usize).min(inp - 1);
            let i1 = if i0 + 1 < inp { i0 + 1 } else { i0 };
            let l1 = src - T::from_usize(i0);
            (i0, i1, T::ONE - l1, l1)
        })
        .collect()
}

/// Bilinear resize of [n*c planes of h x w] to oh x ow, PyTorch semantics for align_corners true and false (for align_corners=false use scale = in/out, src = (dst+0.5)*scale-0.5 clamped at 0, as torch.nn.functional.interpolate with size given); overwrites y.
#[allow(clippy::too_many_arguments)]
pub fn upsample_bilinear2d<T: Float>(
    x: &[T],
    planes: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    align_corners: bool,
    y: &mut [T],
) {
    assert_eq!(
        x.len(),
        planes * h * w,
        "upsample_bilinear2d: x has {} elements, expected {planes}x{h}x{w}",
        x.len()
    );
    assert_eq!(
        y.len(),
        planes * oh * ow,
        "upsample_bilinear2d: y has {} elements, expected {planes}x{oh}x{ow}",
        y.len()
    );
    if y.is_empty() {
        return;
    }
    assert!(
        h > 0 && w > 0,
        "upsample_bilinear2d: empty input {h}x{w} for output {oh}x{ow}"
    );
    let ty = taps::<T>(h, oh, align_corners);
    let tx = taps::<T>(w, ow, align_corners);
    // Separable: each input row at the output's columns once, then each output row from two
    // of those (contiguous, so it vectorises). The same operations in the same order as
    // interpolating each output pixel from its four taps, at 3 instead of 6 multiplies per
    // output for a 2x upsample (1 for the input rows, 2 for the blend).
    y.par_chunks_mut(oh * ow).enumerate().for_each_init(
        || vec![T::ZERO; h * ow],
        |hrows, (p, yp)| {
            let xp = &x[p * h * w..][..h * w];
            for (hr, xr) in hrows.chunks_exact_mut(ow).zip(xp.chunks_exact(w)) {
                for (o, &(x0, x1, wx0, wx1)) in hr.iter_mut().zip(&tx) {
                    *o = wx0 * xr[x0] + wx1 * xr[x1];
                }
            }
            for (yr, &(y0, y1, wy0, wy1)) in yp.chunks_exact_mut(ow).zip(&ty) {
                let (r0, r1) = (&hrows[y0 * ow..][..ow], &hrows[y1 * ow..][..ow]);
                for ((o, &a), &b) in yr.iter_mut().zip(r0).zip(r1) {
                    *o = wy0 * a + wy1 * b;
                }
            }
        },
    );
}

/// The exact adjoint (transpose) of [`upsample_bilinear2d`]: `gx[planes,h,w]` (overwritten) from `gy[planes,oh,ow]`.
#[allow(clippy::too_many_arguments)]
pub fn upsample_bilinear2d_adjoint<T: Float>(
    gy: &[T],
    planes: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    align_corners: bool,
    gx: &mut [T],
) {
    assert_eq!(
        gy.len(),
        planes * oh * ow,
        "upsample_bilinear2d_adjoint: gy has {} elements, expected {planes}x{oh}x{ow}",
        gy.len()
    );
    assert_eq!(
        gx.len(),
        planes * h * w,
        "upsample_bilinear2d_adjoint: gx has {} elements, expected {planes}x{h}x{w}",
        gx.len()
    );
    if gy.is_empty() || gx.is_empty() {
        gx.fill(T::ZERO);
        return;
    }
    let ty = taps::<T>(h, oh, align_corners);
    let tx = taps::<T>(w, ow, align_corners);
    // Gather form of the horizontal transpose: per input column, the output taps that read it.
    let (xo, xe) = transpose_taps(&tx, w);
    // Vertical first, so that the scalar gathers run over h rows, not oh (2x fewer for a 2x
    // upsample); the vertical pass adds whole rows (vectorised). One buffer per task.
    gx.par_chunks_mut(h * w).enumerate().for_each_init(
        || vec![T::ZERO; h * ow],
        |vrows, (p, gp)| {
            let gyp = &gy[p * oh * ow..][..oh * ow];
            // Vertical adjoint: vrow[y] = sum_oy wy(oy, y) gy[oy] (each output row into the
            // two input rows it reads).
            vrows.fill(T::ZERO);
            for (gr, &(y0, y1, wy0, wy1)) in gyp.chunks_exact(ow).zip(&ty) {
                for (o, &g) in vrows[y0 * ow..][..ow].iter_mut().zip(gr) {
                    *o += wy0 * g;
                }
                for (o, &g) in vrows[y1 * ow..][..ow].iter_mut().zip(gr) {
                    *o += wy1 * g;
                }
            }
            // Horizontal adjoint of each: gx[y, x] = sum_ox wx(ox, x) vrow[y, ox].
            for (gr, vr) in gp.chunks_exact_mut(w).zip(vrows.chunks_exact(ow)) {
                for (x, o) in gr.iter_mut().enumerate() {
                    *o = xe[xo[x]..xo[x + 1]]
                        .iter()
                        .map(|&(ox, wt)| wt * vr[ox])
                        .sum();
                }
            }
        },
    );
}

/// For each input index `i`, the `(output index, weight)` pairs of `taps` that read `i` (CSR).
#[allow(clippy::type_complexity)]
fn transpose_taps<T: Float>(
    taps: &[(usize, usize, T, T)],
    inp: usize,
) -> (Vec<usize>, Vec<(usize, T)>) {
    let mut lists: Vec<Vec<(usize, T)>> = vec![Vec::new(); inp];
    for (o, &(i0, i1, w0, w1)) in taps.iter().enumerate() {
        lists[i0].push((o, w0));
        lists[i1].push((o, w1));
    }
    let mut offsets = Vec::with_capacity(inp + 1);
    offsets.push(0);
    let mut entries = Vec::new();
    for l in lists {
        entries.extend(l);
        offsets.push(entries.len());
    }
    (offsets, entries)
}

/// Concatenates NCHW tensors `[n, channels[i], hw]` along channels into `out` `[n, sum, hw]`.
pub fn concat_channels<T: Float>(
    inputs: &[&[T]],
    channels: &[usize],
    n: usize,
    hw: usize,
    out: &mut [T],
) {
    assert_eq!(
        inputs.len(),
        channels.len(),
        "concat_channels: {} inputs but {} channel counts",
        inputs.len(),
        channels.len()
    );
    let total: usize = channels.iter().sum();
    assert_eq!(
        out.len(),
        n * total * hw,
        "concat_channels: out has {} elements, expected {n}x{total}x{hw}",
        out.len()
    );
    for (i, (inp, &c)) in inputs.iter().zip(channels).enumerate() {
        assert_eq!(
            inp.len(),
            n * c * hw,
            "concat_channels: input {i} has {} elements, expected {n}x{c}x{hw}",
            inp.len()
        );
    }
    if out.is_empty() {
        return;
    }
    out.par_chunks_mut(total * hw)
        .enumerate()
        .for_each(|(b, ob)| {
            let mut off = 0;
            for (inp, &c) in inputs.iter().zip(channels) {
                ob[off..off + c * hw].copy_from_slice(&inp[b * c * hw..][..c * hw]);
                off += c * hw;
            }
        });
}

/// Splits `x` `[n, sum, hw]` along channels into `outputs[i]` `[n, channels[i], hw]` (concat's adjoint).
pub fn split_channels<T: Float>(
    x: &[T],
    channels: &[usize],
    n: usize,
    hw: usize,
    outputs: &mut [&mut [T]],
) {
    assert_eq!(
        outputs.len(),
        channels.len(),
        "split_channels: {} outputs but {} channel counts",
        outputs.len(),
        channels.len()
    );
    let total: usize = channels.iter().sum();
    assert_eq!(
        x.len(),
        n * total * hw,
        "split_channels: x has {} elements, expected {n}x{total}x{hw}",
        x.len()
    );
    let mut off = 0;
    for (i, (o, &c)) in outputs.iter_mut().zip(channels).enumerate() {
        assert_eq!(
            o.len(),
            n * c * hw,
            "split_channels: output {i} has {} elements, expected {n}x{c}x{hw}",
            o.len()
        );
        for b in 0..n {
            o[b * c * hw..][..c * hw].copy_from_slice(&x[b * total * hw + off..][..c * hw]);
        }
        off += c * hw;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(x: &[f64], h: usize, w: usize, oh: usize, ow: usize, ac: bool) -> Vec<f64> {
        // Direct transcription of PyTorch's upsample_bilinear2d (CPU, size given).
        let coord = |o: usize, inp: usize, out: usize| -> f64 {
            if ac {
                if out > 1 {
                    o as f64 * (inp as f64 - 1.0) / (out as f64 - 1.0)
                } else {
                    0.0
                }
            } else {
                ((o as f64 + 0.5) * inp as f64 / out as f64 - 0.5).max(0.0)
            }
        };
        let mut y = vec![0.0; oh * ow];
        for oy in 0..oh {
            let sy = coord(oy, h, oh);
            let y0 = (sy.floor() as usize).min(h - 1);
            let y1 = (y0 + 1).min(h - 1);
            let ly = sy - y0 as f64;
            for ox in 0..ow {
                let sx = coord(ox, w, ow);
                let x0 = (sx.floor() as usize).min(w - 1);
                let x1 = (x0 + 1).min(w - 1);
                let lx = sx - x0 as f64;
                y[oy * ow + ox] = (1.0 - ly) * ((1.0 - lx) * x[y0 * w + x0] + lx * x[y0 * w + x1])
                    + ly * ((1.0 - lx) * x[y1 * w + x0] + lx * x[y1 * w + x1]);
            }
        }
        y
    }

    const SHAPES: &[(usize, usize, usize, usize)] = &[
        (2, 2, 4, 4),
        (3, 5, 7, 11),
        (7, 10, 14, 20),
        (5, 4, 3, 2),
        (1, 1, 3, 4),
        (4, 3, 1, 1),
        (6, 6, 6, 6),
    ];

    #[test]
    fn forward_matches_pytorch_formula() {
        for &(h, w, oh, ow) in SHAPES {
            for ac in [false, true] {
                let planes = 2;
                let x: Vec<f64> = (0..planes * h * w)
                    .map(|i| (i as f64 * 0.7).sin())
                    .collect();
                let mut y = vec![0.0; planes * oh * ow];
                upsample_bilinear2d(&x, planes, h, w, oh, ow, ac, &mut y);
                for p in 0..planes {
                    let r = naive(&x[p * h * w..][..h * w], h, w, oh, ow, ac);
                    for (a, b) in y[p * oh * ow..][..oh * ow].iter().zip(&r) {
                        assert!((a - b).abs() < 1e-12, "{h}x{w}->{oh}x{ow} ac{ac}");
                    }
                }
            }
        }
    }

    #[test]
    fn known_values() {
        // 2x2 -> 4x4, align_corners=false, matches torch output row 0: [1, 1.25, 1.75, 2].
        let x = [1.0f64, 2.0, 3.0, 4.0];
        let mut y = [0.0; 16];
        upsample_bilinear2d(&x, 1, 2, 2, 4, 4, false, &mut y);
        assert_eq!(&y[..4], &[1.0, 1.25, 1.75, 2.0]);
        upsample_bilinear2d(&x, 1, 2, 2, 4, 4, true, &mut y);
        let t = 1.0 / 3.0;
        assert!((y[1] - (1.0 + t)).abs() < 1e-12 && y[15] == 4.0);
    }

    #[test]
    fn separable_forward_is_the_four_tap_blend_exactly() {
        for &(h, w, oh, ow) in SHAPES {
            for ac in [false, true] {
                let planes = 2;
                let x: Vec<f32> = (0..planes * h * w)
                    .map(|i| (i as f32 * 0.37).sin())
                    .collect();
                let mut y = vec![0.0f32; planes * oh * ow];
                upsample_bilinear2d(&x, planes, h, w, oh, ow, ac, &mut y);
                let (ty, tx) = (taps::<f32>(h, oh, ac), taps::<f32>(w, ow, ac));
                for p in 0..planes {
                    for (oy, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
                        let r0 = &x[(p * h + y0) * w..][..w];
                        let r1 = &x[(p * h + y1) * w..][..w];
                        for (ox, &(x0, x1, wx0, wx1)) in tx.iter().enumerate() {
                            let want = wy0 * (wx0 * r0[x0] + wx1 * r0[x1])
                                + wy1 * (wx0 * r1[x0] + wx1 * r1[x1]);
                            let got = y[(p * oh + oy) * ow + ox];
                            assert_eq!(got.to_bits(), want.to_bits(), "{h}x{w}->{oh}x{ow}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn adjoint_identity() {
        for &(h, w, oh, ow) in SHAPES {
            for ac in [false, true] {
                let planes = 3;
                let x: Vec<f64> = (0..planes * h * w)
                    .map(|i| (i as f64 * 0.31).cos())
                    .collect();
                let gy: Vec<f64> = (0..planes * oh * ow)
                    .map(|i| (i as f64 * 0.53).sin())
                    .collect();
                let mut y = vec![0.0; planes * oh * ow];
                upsample_bilinear2d(&x, planes, h, w, oh, ow, ac, &mut y);
                let mut gx = vec![1.0; planes * h * w];
                upsample_bilinear2d_adjoint(&gy, planes, h, w, oh, ow, ac, &mut gx);
                let a: f64 = y.iter().zip(&gy).map(|(a, b)| a * b).sum();
                let b: f64 = x.iter().zip(&gx).map(|(a, b)| a * b).sum();
                assert!(
                    (a - b).abs() <= 1e-10 * a.abs().max(1.0),
                    "{h}x{w}->{oh}x{ow} ac{ac}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn concat_split_roundtrip() {
        let (n, hw) = (2, 3);
        let a: Vec<f64> = (0..n * 2 * hw).map(|i| i as f64).collect();
        let b: Vec<f64> = (0..n * hw).map(|i| 100.0 + i as f64).collect();
        let mut out = vec![0.0; n * 3 * hw];
        concat_channels(&[&a, &b], &[2, 1], n, hw, &mut out);
        assert_eq!(
            &out[..9],
            &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 100.0, 101.0, 102.0]
        );
        let (mut a2, mut b2) = (vec![0.0; a.len()], vec![0.0; b.len()]);
        split_channels(&out, &[2, 1], n, hw, &mut [&mut a2, &mut b2]);
        assert_eq!((a2, b2), (a, b));
    }
}
