//! 2-D max pooling over NCHW tensors, with argmax indices for the backward pass.

use crate::simd::Level;
use crate::Float;
use rayon::prelude::*;

/// Shape of a square max pooling: input `[n, c, h, w]`, window `k x k`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pool2dGeom {
    /// Batch size.
    pub n: usize,
    /// Channels.
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Window size (both directions).
    pub k: usize,
    /// Stride (both directions).
    pub stride: usize,
    /// Implicit `-inf` padding (both sides, both directions).
    pub pad: usize,
}

impl Pool2dGeom {
    /// Output height, PyTorch floor mode: `(h + 2 pad - k) / stride + 1` (0 if it does not fit).
    pub fn out_h(&self) -> usize {
        out_len(self.h, self.k, self.stride, self.pad)
    }
    /// Output width, PyTorch floor mode: `(w + 2 pad - k) / stride + 1` (0 if it does not fit).
    pub fn out_w(&self) -> usize {
        out_len(self.w, self.k, self.stride, self.pad)
    }
    /// Number of input elements `n c h w`.
    pub fn x_len(&self) -> usize {
        self.n * self.c * self.h * self.w
    }
    /// Number of output elements `n c oh ow`.
    pub fn y_len(&self) -> usize {
        self.n * self.c * self.out_h() * self.out_w()
    }
    fn check(&self, kernel: &str) {
        assert!(
            self.stride > 0 && self.k > 0,
            "{kernel}: window and stride must be positive, got {self:?}"
        );
        assert!(
            2 * self.pad <= self.k,
            "{kernel}: pad must be at most half the window, got {self:?}"
        );
        assert!(
            self.h + 2 * self.pad >= self.k && self.w + 2 * self.pad >= self.k,
            "{kernel}: window {} larger than padded input {}x{} (pad {})",
            self.k,
            self.h,
            self.w,
            self.pad
        );
        assert!(
            self.h * self.w <= u32::MAX as usize,
            "{kernel}: plane too large for u32 indices, {self:?}"
        );
    }
}

fn out_len(len: usize, k: usize, stride: usize, pad: usize) -> usize {
    if len + 2 * pad < k || stride == 0 {
        0
    } else {
        (len + 2 * pad - k) / stride + 1
    }
}

/// Clamped input window `[start, end)` of output position `o`.
#[inline]
fn window(o: usize, len: usize, k: usize, stride: usize, pad: usize) -> (usize, usize) {
    let s = (o * stride) as isize - pad as isize;
    let e = (s + k as isize).min(len as isize);
    (s.max(0) as usize, e.max(0) as usize)
}

/// Max pooling; writes y and, per output cell, the flat index (within its own h*w input plane) of the max (first max on ties, like PyTorch).
///
/// A NaN in the window wins (the last one, as in PyTorch); an all-`-inf` window reports its
/// first cell.
pub fn max_pool2d_forward<T: Float>(x: &[T], g: &Pool2dGeom, y: &mut [T], indices: &mut [u32]) {
    g.check("max_pool2d_forward");
    assert_eq!(
        x.len(),
        g.x_len(),
        "max_pool2d_forward: x has {} elements, geometry {g:?}",
        x.len()
    );
    assert_eq!(
        y.len(),
        g.y_len(),
        "max_pool2d_forward: y has {} elements, geometry {g:?}",
        y.len()
    );
    assert_eq!(
        indices.len(),
        g.y_len(),
        "max_pool2d_forward: indices has {} elements, geometry {g:?}",
        indices.len()
    );
    let (oh, ow, hw) = (g.out_h(), g.out_w(), g.h * g.w);
    let ohw = oh * ow;
    if ohw == 0 {
        return;
    }
    let xw: Vec<(usize, usize)> = (0..ow)
        .map(|ox| window(ox, g.w, g.k, g.stride, g.pad))
        .collect();
    // Per window column dx, the outputs whose input column `ox*stride + dx - pad` is inside.
    let xr: Vec<(usize, usize)> = (0..g.k)
        .map(|dx| crate::geom::valid_range(ow, g.w, g.stride, dx, g.pad))
        .collect();
    // Stride-2 f32 windows (the network's 3x3/2 pool) sweep 16 outputs per AVX-512 step, or
    // 8 per AVX2 one.
    let simd_s2 = (g.stride == 2 && std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        .then(sweep_level)
        .flatten();
    y.par_chunks_mut(ohw)
        .zip(indices.par_chunks_mut(ohw))
        .enumerate()
        .for_each(|(p, (yp, ip))| {
            let xp = &x[p * hw..][..hw];
            for oy in 0..oh {
                let (y0, _) = window(oy, g.h, g.k, g.stride, g.pad);
                let best = &mut yp[oy * ow..][..ow];
                let bi = &mut ip[oy * ow..][..ow];
                best.fill(T::neg_infinity());
                for (b, &(x0, _)) in bi.iter_mut().zip(&xw) {
                    *b = (y0 * g.w + x0) as u32;
                }
                // Window cells in row-major order, each swept across the whole output row:
                // independent updates per output instead of one long dependency chain.
                for dy in 0..g.k {
                    let iy = (oy * g.stride + dy) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let base = iy as usize * g.w;
                    let row = &xp[base..base + g.w];
                    for (dx, &(lo, hi)) in xr.iter().enumerate() {
                        if lo >= hi {
                            continue;
                        }
                        let ix0 = lo * g.stride + dx - g.pad;
                        if let Some(level) = simd_s2 {
                            // SAFETY: T is f32 (checked with simd_s2), the CPU supports level;
                            // cells ix0 + 2q for q < hi - lo lie in the row (valid_range), the
                            // output slices hold hi - lo cells.
                            unsafe {
                                sweep_s2(
                                    level,
                                    &mut *(&mut best[lo..hi] as *mut [T] as *mut [f32]),
                                    &mut bi[lo..hi],
                                    (row.as_ptr() as *const f32).add(ix0),
                                    (base + ix0) as u32,
                                )
                            };
                            continue;
                        }
                        let cells = row[ix0..].iter().step_by(g.stride);
                        let it = best[lo..hi]
                            .iter_mut()
                            .zip(bi[lo..hi].iter_mut())
                            .zip(cells);
                        for (q, ((bv, bx), &v)) in it.enumerate() {
                            #[allow(clippy::eq_op)]
                            let take = (v > *bv) | (v != v);
                            // Unconditional selects, not a branch: the comparisons are
                            // unpredictable on real data.
                            *bv = if take { v } else { *bv };
                            let idx = (base + ix0 + q * g.stride) as u32;
                            *bx = if take { idx } else { *bx };
                        }
                    }
                }
            }
        });
}

/// One window cell swept over a stretch of outputs at stride 2: for each `q`, the cell
/// `row[2q]` (flat index `idx0 + 2q`) replaces `best[q]` when larger or NaN, as in the
/// scalar sweep of [`max_pool2d_forward`].
///
/// # Safety
/// AVX-512F must be available; `row` must be readable at `0, 2, .., 2 (best.len() - 1)`, and
/// `bi` at least as long as `best`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sweep_s2_f32(best: &mut [f32], bi: &mut [u32], row: *const f32, idx0: u32) {
    unsafe {
        use std::arch::x86_64::*;
        let n = best.len();
        assert!(bi.len() >= n, "sweep_s2_f32: index slice too short");
        let even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
        let (bp, ip) = (best.as_mut_ptr(), bi.as_mut_ptr());
        for c in (0..n).step_by(16) {
            let cnt = (n - c).min(16);
            let lm = ((1u32 << cnt) - 1) & 0xffff;
            // Spread the lane bits to the even positions of 32 inputs.
            let mut m = lm;
            m = (m | (m << 8)) & 0x00ff_00ff;
            m = (m | (m << 4)) & 0x0f0f_0f0f;
            m = (m | (m << 2)) & 0x3333_3333;
            m = (m | (m << 1)) & 0x5555_5555;
            let src = row.add(2 * c);
            let lo = _mm512_maskz_loadu_ps(m as __mmask16, src);
            let hi = _mm512_maskz_loadu_ps((m >> 16) as __mmask16, src.wrapping_add(16));
            let v = _mm512_permutex2var_ps(lo, even, hi);
            let k = lm as __mmask16;
            let b = _mm512_maskz_loadu_ps(k, bp.add(c));
            let take = _mm512_mask_cmp_ps_mask::<_CMP_GT_OQ>(k, v, b)
                | _mm512_mask_cmp_ps_mask::<_CMP_UNORD_Q>(k, v, v);
            _mm512_mask_storeu_ps(bp.add(c), take, v);
            let idx = _mm512_add_epi32(_mm512_set1_epi32((idx0 + 2 * c as u32) as i32), even);
            _mm512_mask_storeu_epi32(ip.add(c) as *mut i32, take, idx);
        }
    }
}

/// The instruction set of the stride-2 sweep on this CPU: AVX-512F, or AVX2 with FMA.
fn sweep_level() -> Option<Level> {
    [Level::Avx512, Level::Avx2Fma]
        .into_iter()
        .find(|l| l.supported())
}

/// The stride-2 sweep ([`sweep_s2_f32`]) at `level`.
///
/// # Safety
/// The CPU supports `level` (AVX-512F or AVX2); the rest as for [`sweep_s2_f32`].
unsafe fn sweep_s2(level: Level, best: &mut [f32], bi: &mut [u32], row: *const f32, idx0: u32) {
    unsafe {
        match level {
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => sweep_s2_f32(best, bi, row, idx0),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => sweep_s2_f32_avx2(best, bi, row, idx0),
            _ => unreachable!("sweep_s2 at {level:?}"),
        }
    }
}

/// [`sweep_s2_f32`] with AVX2: eight outputs per step (the even cells of two loads), the
/// last outputs, whose odd neighbour may lie past the row, one by one.
///
/// # Safety
/// AVX2 must be available; the rest as for [`sweep_s2_f32`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sweep_s2_f32_avx2(best: &mut [f32], bi: &mut [u32], row: *const f32, idx0: u32) {
    unsafe {
        use std::arch::x86_64::*;
        let n = best.len();
        assert!(bi.len() >= n, "sweep_s2_f32_avx2: index slice too short");
        let (bp, ip) = (best.as_mut_ptr(), bi.as_mut_ptr());
        let even = _mm256_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14);
        let mut c = 0;
        // Cells up to 2 (n - 1) are readable: a step reads 16 from 2c.
        while c + 9 <= n {
            let src = row.add(2 * c);
            let (lo, hi) = (_mm256_loadu_ps(src), _mm256_loadu_ps(src.add(8)));
            // Even cells: lo0 lo2 hi0 hi2 | lo4 lo6 hi4 hi6, then the 64-bit pairs in order.
            let v = _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(
                _mm256_shuffle_ps::<0x88>(lo, hi),
            )));
            let b = _mm256_loadu_ps(bp.add(c));
            let take = _mm256_or_ps(
                _mm256_cmp_ps::<_CMP_GT_OQ>(v, b),
                _mm256_cmp_ps::<_CMP_UNORD_Q>(v, v),
            );
            _mm256_storeu_ps(bp.add(c), _mm256_blendv_ps(b, v, take));
            let idx = _mm256_add_epi32(_mm256_set1_epi32((idx0 + 2 * c as u32) as i32), even);
            let old = _mm256_loadu_si256(ip.add(c) as *const __m256i);
            let new = _mm256_blendv_epi8(old, idx, _mm256_castps_si256(take));
            _mm256_storeu_si256(ip.add(c) as *mut __m256i, new);
            c += 8;
        }
        for q in c..n {
            let v = *row.add(2 * q);
            #[allow(clippy::eq_op)]
            if v > best[q] || v != v {
                best[q] = v;
                bi[q] = idx0 + 2 * q as u32;
            }
        }
    }
}

/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn sweep_s2_f32(_: &mut [f32], _: &mut [u32], _: *const f32, _: u32) {
    unreachable!("sweep_s2_f32 without AVX-512")
}

/// Adjoint of gathering by indices: `gx` (zeroed first, `[n,c,h,w]`) += `gy` at `indices`. Linear in `gy`.
pub fn max_pool2d_scatter<T: Float>(gy: &[T], indices: &[u32], g: &Pool2dGeom, gx: &mut [T]) {
    g.check("max_pool2d_scatter");
    assert_eq!(
        gy.len(),
        g.y_len(),
        "max_pool2d_scatter: gy has {} elements, geometry {g:?}",
        gy.len()
    );
    assert_eq!(
        indices.len(),
        g.y_len(),
        "max_pool2d_scatter: indices has {} elements, geometry {g:?}",
        indices.len()
    );
    assert_eq!(
        gx.len(),
        g.x_len(),
        "max_pool2d_scatter: gx has {} elements, geometry {g:?}",
        gx.len()
    );
    let (ohw, hw) = (g.out_h() * g.out_w(), g.h * g.w);
    if hw == 0 {
        return;
    }
    gx.par_chunks_mut(hw).enumerate().for_each(|(p, gp)| {
        gp.fill(T::ZERO);
        let (gyp, ip) = (&gy[p * ohw..][..ohw], &indices[p * ohw..][..ohw]);
        for (&v, &i) in gyp.iter().zip(ip) {
            assert!(
                (i as usize) < hw,
                "max_pool2d_scatter: index {i} outside plane of {hw}"
            );
            gp[i as usize] += v;
        }
    });
}

/// `out[n,c,i] = src[n,c,indices[n,c,i]]` (`src` is input-shaped, `out` output-shaped): the scatter's adjoint.
pub fn max_pool2d_gather<T: Float>(src: &[T], indices: &[u32], g: &Pool2dGeom, out: &mut [T]) {
    g.check("max_pool2d_gather");
    assert_eq!(
        src.len(),
        g.x_len(),
        "max_pool2d_gather: src has {} elements, geometry {g:?}",
        src.len()
    );
    assert_eq!(
        indices.len(),
        g.y_len(),
        "max_pool2d_gather: indices has {} elements, geometry {g:?}",
        indices.len()
    );
    assert_eq!(
        out.len(),
        g.y_len(),
        "max_pool2d_gather: out has {} elements, geometry {g:?}",
        out.len()
    );
    let (ohw, hw) = (g.out_h() * g.out_w(), g.h * g.w);
    if ohw == 0 {
        return;
    }
    out.par_chunks_mut(ohw)
        .zip(indices.par_chunks(ohw))
        .enumerate()
        .for_each(|(p, (op, ip))| {
            let sp = &src[p * hw..][..hw];
            for (o, &i) in op.iter_mut().zip(ip) {
                *o = sp[i as usize];
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(x: &[f64], g: &Pool2dGeom) -> (Vec<f64>, Vec<u32>) {
        let (oh, ow) = (g.out_h(), g.out_w());
        let mut y = vec![0.0; g.y_len()];
        let mut id = vec![0; g.y_len()];
        for p in 0..g.n * g.c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut best = f64::NEG_INFINITY;
                    let mut bi = usize::MAX;
                    for dy in 0..g.k {
                        for dx in 0..g.k {
                            let iy = (oy * g.stride + dy) as isize - g.pad as isize;
                            let ix = (ox * g.stride + dx) as isize - g.pad as isize;
                            if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                continue;
                            }
                            let i = iy as usize * g.w + ix as usize;
                            let v = x[p * g.h * g.w + i];
                            if bi == usize::MAX || v > best {
                                best = v;
                                bi = i;
                            }
                        }
                    }
                    y[(p * oh + oy) * ow + ox] = best;
                    id[(p * oh + oy) * ow + ox] = bi as u32;
                }
            }
        }
        (y, id)
    }

    fn geoms() -> Vec<Pool2dGeom> {
        let g = |n, c, h, w, k, stride, pad| Pool2dGeom {
            n,
            c,
            h,
            w,
            k,
            stride,
            pad,
        };
        vec![
            g(1, 1, 4, 4, 2, 2, 0),
            g(2, 3, 7, 9, 3, 2, 1),
            g(1, 2, 8, 5, 3, 1, 1),
            g(2, 1, 5, 5, 2, 1, 0),
            g(1, 2, 10, 11, 5, 3, 2),
            g(1, 1, 1, 1, 1, 1, 0),
        ]
    }

    #[test]
    fn forward_matches_naive_with_ties() {
        for g in geoms() {
            // Few distinct values: lots of ties.
            let x: Vec<f64> = (0..g.x_len()).map(|i| ((i * 7 + 3) % 5) as f64).collect();
            let mut y = vec![0.0; g.y_len()];
            let mut id = vec![0; g.y_len()];
            max_pool2d_forward(&x, &g, &mut y, &mut id);
            let (yr, idr) = naive(&x, &g);
            assert_eq!(y, yr, "{g:?}");
            assert_eq!(id, idr, "{g:?}");
            // All equal: first cell of each clamped window.
            let ones = vec![1.0; g.x_len()];
            max_pool2d_forward(&ones, &g, &mut y, &mut id);
            assert_eq!(id, naive(&ones, &g).1, "{g:?}");
        }
    }

    /// The f32 stride-2 vector sweep against the f64 scalar path: ties, NaNs, -inf, paddings,
    /// widths around the 16-lane vector.
    #[test]
    fn f32_stride2_matches_scalar() {
        let g = |n, c, h, w, k, pad| Pool2dGeom {
            n,
            c,
            h,
            w,
            k,
            stride: 2,
            pad,
        };
        for g in [
            g(2, 3, 7, 9, 3, 1),
            g(1, 2, 12, 70, 3, 1),
            g(1, 1, 9, 33, 3, 0),
            g(2, 2, 8, 64, 2, 0),
            g(1, 1, 11, 37, 5, 2),
            g(1, 1, 6, 34, 4, 1),
        ] {
            for variant in 0..3 {
                let x: Vec<f64> = (0..g.x_len())
                    .map(|i| match (variant, i % 29) {
                        (1, 0) => f64::NAN,
                        (2, _) if i % 7 == 0 => f64::NEG_INFINITY,
                        _ => ((i * 7 + 3) % 5) as f64,
                    })
                    .collect();
                let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
                let (mut y, mut iy) = (vec![0.0; g.y_len()], vec![0u32; g.y_len()]);
                let (mut y32, mut i32_) = (vec![0.0f32; g.y_len()], vec![0u32; g.y_len()]);
                max_pool2d_forward(&x, &g, &mut y, &mut iy);
                max_pool2d_forward(&x32, &g, &mut y32, &mut i32_);
                assert_eq!(iy, i32_, "{g:?} variant {variant}");
                for (a, b) in y.iter().zip(&y32) {
                    assert!(
                        (a.is_nan() && b.is_nan()) || *a == *b as f64,
                        "{g:?} variant {variant}: {a} vs {b}"
                    );
                }
            }
        }
    }

    /// Every instruction set's stride-2 sweep against the scalar rule: the same bests and
    /// indices, NaNs and ties included, at lengths around the vector widths.
    #[test]
    fn stride2_sweeps_match_the_scalar_rule() {
        for level in crate::simd::testing::levels(&[Level::Avx512, Level::Avx2Fma]) {
            for n in [1, 7, 8, 9, 15, 16, 17, 25, 40] {
                let row: Vec<f32> = (0..2 * n - 1)
                    .map(|i| match i % 13 {
                        0 => f32::NAN,
                        5 => f32::NEG_INFINITY,
                        _ => ((i * 7 + 3) % 5) as f32,
                    })
                    .collect();
                let start: Vec<f32> = (0..n).map(|q| ((q * 3) % 4) as f32).collect();
                let (mut best, mut bi) = (start.clone(), (0..n as u32).collect::<Vec<_>>());
                // SAFETY: the level is supported; row holds 2n - 1 cells.
                unsafe { sweep_s2(level, &mut best, &mut bi, row.as_ptr(), 100) };
                for q in 0..n {
                    let v = row[2 * q];
                    let take = v > start[q] || v.is_nan();
                    let (want, wi) = if take {
                        (v, 100 + 2 * q as u32)
                    } else {
                        (start[q], q as u32)
                    };
                    assert!(
                        (want.is_nan() && best[q].is_nan()) || want == best[q],
                        "{level:?} n {n}: best[{q}] = {}, want {want}",
                        best[q]
                    );
                    assert_eq!(bi[q], wi, "{level:?} n {n}: index {q}");
                }
            }
        }
    }

    #[test]
    fn nan_wins() {
        let g = Pool2dGeom {
            n: 1,
            c: 1,
            h: 2,
            w: 2,
            k: 2,
            stride: 2,
            pad: 0,
        };
        let x = [1.0f32, f32::NAN, 5.0, 2.0];
        let (mut y, mut id) = ([0.0f32], [0u32]);
        max_pool2d_forward(&x, &g, &mut y, &mut id);
        assert!(y[0].is_nan() && id[0] == 1);
    }

    #[test]
    fn scatter_gather_adjoint() {
        for g in geoms() {
            let x: Vec<f64> = (0..g.x_len()).map(|i| ((i * 13 + 1) % 17) as f64).collect();
            let mut y = vec![0.0; g.y_len()];
            let mut id = vec![0; g.y_len()];
            max_pool2d_forward(&x, &g, &mut y, &mut id);
            let gy: Vec<f64> = (0..g.y_len()).map(|i| (i as f64 * 0.37).sin()).collect();
            let src: Vec<f64> = (0..g.x_len()).map(|i| (i as f64 * 0.11).cos()).collect();
            let mut gx = vec![5.0; g.x_len()];
            max_pool2d_scatter(&gy, &id, &g, &mut gx);
            let mut out = vec![0.0; g.y_len()];
            max_pool2d_gather(&src, &id, &g, &mut out);
            let a: f64 = gx.iter().zip(&src).map(|(a, b)| a * b).sum();
            let b: f64 = gy.iter().zip(&out).map(|(a, b)| a * b).sum();
            assert!(
                (a - b).abs() <= 1e-10 * a.abs().max(1.0),
                "{g:?}: {a} vs {b}"
            );
            // gather of x itself reproduces y
            max_pool2d_gather(&x, &id, &g, &mut out);
            assert_eq!(out, y);
        }
    }
}
