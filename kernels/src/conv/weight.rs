//! Weight gradients by a given plan: dot products, the shifted rows, Winograd, im2col chunks
//! and the implicit gemm.

use super::common::*;
use super::shifted::*;
use crate::algo::Algo;
use crate::float::{as_f32, as_f32_mut};
use crate::gemm::gemm;
use crate::geom::*;
use crate::im2col::*;
use crate::rows::*;
use crate::simd::Level;
use crate::Float;
use rayon::prelude::*;

/// [`super::conv2d_backward_weight`] on the shifted path (`T` is f32; `gw` is overwritten, its
/// contents never read).
pub(crate) fn backward_weight_shifted<T: Float>(
    x: &[T],
    gy: &[T],
    g: &Conv2dGeom,
    gw: &mut [T],
    level: Level,
) {
    let (x, gy, gw) = (as_f32(x), as_f32(gy), as_f32_mut(gw));
    let (oh, ow) = (g.out_h(), g.out_w());
    let (k, l, hw) = (g.k_len(), oh * ow, g.h * g.w);
    let nbmax = shifted_group(g);
    // The product runs transposed (see shift_rows_gemm): gwt is gw^T, [k, c_out], zeroed
    // and accumulated into over the image groups.
    let mut gwt = crate::scratch::take_zeroed(k * g.c_out);
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let sh = Shifted::new(&x[b0 * g.c_in * hw..], nb, g, level);
        let crate::gemm_avx512::BSrc::Shift(v) = sh.view(false) else {
            unreachable!()
        };
        use crate::gemm_avx512::rowptr::RowsA;
        let a = RowsA {
            ptr: gy[b0 * g.c_out * l..].as_ptr(),
            ow,
        };
        // SAFETY: the level is supported; the view covers its k rows over nb images (see
        // forward_shifted); gy holds the nb images from b0 and gwt is k x c_out.
        unsafe {
            crate::gemm_avx512::rowptr::shift_rows_gemm(&v, nb, a, g.c_out, gwt.as_mut_ptr(), level)
        };
        b0 += nb;
    }
    // gw[co, r] = gwt[r, co], through register transposes rather than element by element
    // with strided reads.
    match level {
        // SAFETY: AVX-512 is supported (the caller's level).
        Level::Avx512 => unsafe { transpose_into(&gwt[..k * g.c_out], (k, g.c_out), gw) },
        _ => transpose_par(level, &gwt[..k * g.c_out], (k, g.c_out), gw),
    }
    crate::scratch::give(gwt);
}

/// Output channels up to which a 1x1 weight gradient is computed as dot products (a gemm
/// with so few rows wastes most of its micro-kernel; the keypoint head has 3).
pub(crate) const FEW_OUTPUTS: usize = 8;

/// [`super::conv2d_backward_weight`] for pointwise convolutions with at most [`FEW_OUTPUTS`] output
/// channels: `gw[co, ci] = sum_{b, p} gy[b, co, p] x[b, ci, p]`, one input channel per task,
/// reading each input plane once (`gw` already zero).
pub(crate) fn backward_weight_few_outputs<T: Float>(
    x: &[T],
    gy: &[T],
    g: &Conv2dGeom,
    gw: &mut [T],
) {
    let l = g.h * g.w;
    let cols: Vec<[f64; FEW_OUTPUTS]> = (0..g.c_in)
        .into_par_iter()
        .map(|ci| {
            let mut acc = [0.0f64; FEW_OUTPUTS];
            for b in 0..g.n {
                let xp = &x[(b * g.c_in + ci) * l..][..l];
                for (co, a) in acc.iter_mut().enumerate().take(g.c_out) {
                    let gp = &gy[(b * g.c_out + co) * l..][..l];
                    *a += crate::norm::dot(xp, gp);
                }
            }
            acc
        })
        .collect();
    for (ci, acc) in cols.iter().enumerate() {
        for co in 0..g.c_out {
            gw[co * g.c_in + ci] = T::from_f64(acc[co]);
        }
    }
}

/// [`super::conv2d_backward_weight`] by the plan `algo` (one [`crate::plan::candidates`] offers for
/// `g`); sizes checked by the caller, `gw` not empty, some output.
pub(crate) fn backward_weight_by<T: Float>(
    algo: Algo,
    x: &[T],
    gy: &[T],
    g: &Conv2dGeom,
    gw: &mut [T],
) {
    let l = g.out_h() * g.out_w();
    let (k, hw) = (g.k_len(), g.h * g.w);
    match algo {
        Algo::FewOutputs => {
            gw.fill(T::ZERO);
            return backward_weight_few_outputs(x, gy, g, gw);
        }
        Algo::ShiftedRows(level) => return backward_weight_shifted(x, gy, g, gw, level),
        #[cfg(target_arch = "x86_64")]
        Algo::WinogradFused(_)
        | Algo::WinogradByPositions(_)
        | Algo::WinogradTilesKernel(_)
        | Algo::WinogradF4TilesKernel(_)
        | Algo::WinogradTilesMatmul => {
            use crate::winograd::weight::Products;
            // The tile kernel's level (the matmul form runs none).
            let (products, level) = match algo {
                Algo::WinogradFused(l) => (Products::Fused, l),
                Algo::WinogradByPositions(l) => (Products::ByPositions, l),
                Algo::WinogradTilesKernel(l) => (Products::TilesOnKernel, l),
                Algo::WinogradF4TilesKernel(l) => (Products::F4TilesOnKernel, l),
                _ => (Products::TilesOnMatmul, Level::Avx2Fma),
            };
            // SAFETY: the planner offers it only for f32 3x3 stride-1 padding-1 geometries
            // with AVX2 and FMA supported (and AVX-512 at that level); the slices hold what g
            // describes (checked by the caller).
            return unsafe {
                crate::winograd::weight::weight_gradient_by(
                    as_f32(x),
                    as_f32(gy),
                    g,
                    as_f32_mut(gw),
                    (products, level),
                )
            };
        }
        Algo::Chunked => return backward_weight_chunked(x, gy, g, gw),
        _ => {}
    }
    let implicit = algo == Algo::ImplicitGemm;
    // The implicit path accumulates image by image when images are large enough for a
    // product each: the gradient rows then come straight from gy, with no group copy.
    let nbmax = if implicit && l >= 1024 { 1 } else { g.group() };
    let (mut cols, mut tmp) = group_scratch::<T>(g, implicit, nbmax, k, l);
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        // The first group overwrites gw (no zero fill, no read of it), later ones add.
        let beta = if b0 == 0 { 0.0 } else { 1.0 };
        let xs = &x[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw];
        let gys = &gy[b0 * g.c_out * l..(b0 + nb) * g.c_out * l];
        let a: &[T] = if nb == 1 {
            gys
        } else {
            pack_group(gys, nb, g.c_out, l, &mut tmp[..g.c_out * nb * l]);
            &tmp[..g.c_out * nb * l]
        };
        if implicit {
            // Stride 1: exact runs of a padded copy; strided maps are narrow enough (runs of a
            // few columns) that gathering the packed panels from xs directly costs less.
            let sh = (g.stride == 1).then(|| Shifted::new(as_f32(xs), nb, g, Level::Avx512));
            let view = sh
                .as_ref()
                .map_or_else(|| cols_t_view(xs, g), |s| s.exact_view(g, true));
            // SAFETY: fast_f32 checked; xs holds nb whole images (and sh their copy).
            unsafe { gemm_view((g.c_out, nb * l, k), a, false, view, beta, gw) };
            b0 += nb;
            continue;
        }
        let cols_ref: &[T] = if g.is_pointwise() {
            xs
        } else {
            im2col(xs, nb, g, &mut cols[..k * nb * l]);
            &cols[..k * nb * l]
        };
        gemm(
            g.c_out,
            nb * l,
            k,
            T::ONE,
            a,
            false,
            cols_ref,
            true,
            T::from_f64(beta as f64),
            gw,
        );
        b0 += nb;
    }
    crate::scratch::give_any(cols);
    crate::scratch::give_any(tmp);
}

/// Output pixels per im2col chunk of [`backward_weight_chunked`]: a count of pixels, not of
/// floats, so that the deep layers' chunks are not a few pixels wide.
pub(crate) const WGRAD_CHUNK: usize = 256;

/// The weight gradient on the portable path: each thread takes an equal share of the batch's
/// output pixels, and per chunk of them (within one image) fills an im2col chunk `[k, chunk]`
/// and adds its product with the matching columns of `gy` to its own partial gradient; the
/// partials are summed at the end. (A whole-group im2col matrix would go to memory and back:
/// 51 MB for the 64->64 56x80 layer.)
pub(crate) fn backward_weight_chunked<T: Float>(x: &[T], gy: &[T], g: &Conv2dGeom, gw: &mut [T]) {
    let l = g.out_h() * g.out_w();
    let (k, hw) = (g.k_len(), g.h * g.w);
    let total = g.n * l;
    let chunk = WGRAD_CHUNK;
    let threads = rayon::current_num_threads().clamp(1, total.div_ceil(chunk));
    let per = total.div_ceil(threads);
    let gwp = gw.as_mut_ptr() as usize;
    let partials: Vec<crate::scratch::Buf<T>> = (0..threads)
        .into_par_iter()
        .map(|t| {
            let (c0, c1) = (t * per, ((t + 1) * per).min(total));
            // Thread 0 accumulates in gw itself; the others in scratch. Every element is
            // written by the first chunk's product (beta 0).
            let mut part = if t == 0 {
                Default::default()
            } else {
                crate::scratch::take_any::<T>(g.c_out * k)
            };
            let dst = if t == 0 {
                gwp as *mut T
            } else {
                part.as_mut_ptr()
            };
            let mut cols = crate::scratch::take_any::<T>(k * chunk);
            let mut q = c0;
            while q < c1 {
                let b = q / l;
                let q1 = (q + chunk).min(c1).min((b + 1) * l);
                let n = q1 - q;
                let img = &x[b * g.c_in * hw..][..g.c_in * hw];
                im2col_range(img, g, (q - b * l, q1 - b * l), &mut cols[..k * n]);
                let beta = if q == c0 { T::ZERO } else { T::ONE };
                // SAFETY: gy holds image b's c_out rows of l pixels (columns q - b l .. + n);
                // cols is k x n; dst is this thread's c_out x k partial (gw's own for t 0).
                unsafe {
                    T::gemm_raw(
                        g.c_out,
                        n,
                        k,
                        T::ONE,
                        gy.as_ptr().add(b * g.c_out * l + q - b * l),
                        l as isize,
                        1,
                        cols.as_ptr(),
                        1,
                        n as isize,
                        beta,
                        dst,
                        k as isize,
                        1,
                    )
                };
                q = q1;
            }
            crate::scratch::give_any(cols);
            part
        })
        .collect();
    for part in partials.into_iter().skip(1) {
        gw.par_chunks_mut(4096)
            .zip(part.par_chunks(4096))
            .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, s)| *d += *s));
        crate::scratch::give_any(part);
    }
}
