//! im2col and col2im (explicit column matrices, generic over [`Float`]), and the packing of
//! image groups: the portable path's leaf operations.

use crate::float::{as_f32, as_f32_mut};
use crate::geom::*;
use crate::rows::*;
use crate::simd::Level;
use crate::Float;
use rayon::prelude::*;

/// Fills `cols` `[c_in*kh*kw, nb*oh*ow]` from the `nb` images of `x` (`[nb, c_in, h, w]`).
pub(crate) fn im2col<T: Float>(x: &[T], nb: usize, g: &Conv2dGeom, cols: &mut [T]) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw) = (oh * ow, g.h * g.w);
    let row_len = nb * l;
    if row_len == 0 {
        return;
    }
    if g.stride == 2 && g.kw >= 3 && std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        return im2col_stride2(as_f32(x), nb, g, as_f32_mut(cols), Level::best());
    }
    cols.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(r, row)| {
            let ci = r / (g.kw * g.kh);
            for (b, out) in row.chunks_exact_mut(l).enumerate() {
                let plane = &x[(b * g.c_in + ci) * hw..][..hw];
                im2col_row(plane, g, r, (0, l), out);
            }
        });
}

/// [`im2col`] at stride 2 (f32): each input row is split once into its two zero-padded
/// column phases ([`split_row2`]), from which the row's `kw` im2col rows are contiguous
/// copies (padded column `2 ox + kj` is phase `kj % 2` at `ox + kj / 2`), not gathered
/// element by element. 1x1 kernels (one copy per split row, which does not pay) keep the
/// gather.
pub(crate) fn im2col_stride2(x: &[f32], nb: usize, g: &Conv2dGeom, cols: &mut [f32], level: Level) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw, kw) = (oh * ow, g.h * g.w, g.kw);
    let row_len = nb * l;
    // Long enough for every copy (up to ox + kj / 2 = ow - 1 + (kw - 1) / 2) and every
    // column the split writes (up to (w - 1 + pad) / 2).
    let plen = (ow + kw / 2).max((g.w + g.pad).div_ceil(2)) + 1;
    cols.par_chunks_mut(kw * row_len).enumerate().for_each_init(
        || vec![0f32; 2 * plen],
        |ph, (rk, rows)| {
            let (ci, ki) = (rk / g.kh, rk % g.kh);
            let (y0, y1) = valid_range(oh, g.h, 2, ki, g.pad);
            for b in 0..nb {
                let plane = &x[(b * g.c_in + ci) * hw..][..hw];
                for oy in 0..oh {
                    let at = b * l + oy * ow;
                    if oy < y0 || oy >= y1 {
                        for kj in 0..kw {
                            rows[kj * row_len + at..][..ow].fill(0.0);
                        }
                        continue;
                    }
                    let iy = oy * 2 + ki - g.pad;
                    ph.fill(0.0);
                    let (even, odd) = ph.split_at_mut(plen);
                    // SAFETY: the row has w elements; both phase rows hold every column the
                    // split writes (plen above); level is supported (the callers').
                    unsafe {
                        split_row2_at(
                            level,
                            plane[iy * g.w..][..g.w].as_ptr(),
                            g.w,
                            g.pad,
                            (even.as_mut_ptr(), odd.as_mut_ptr()),
                        )
                    };
                    for kj in 0..kw {
                        let src = if kj % 2 == 0 { &even[..] } else { &odd[..] };
                        rows[kj * row_len + at..][..ow].copy_from_slice(&src[kj / 2..][..ow]);
                    }
                }
            }
        },
    );
}

/// The `nb x c_in` planes of `gx` tagged with their index `b c_in + ci`, channel-major: the
/// products before col2im split their rows (channels) between threads, so walking the planes
/// channel by channel has each thread read the rows that its own cache holds.
pub(crate) fn planes_by_channel<T>(
    gx: &mut [T],
    nb: usize,
    c_in: usize,
    hw: usize,
) -> Vec<(usize, &mut [T])> {
    let mut planes: Vec<(usize, &mut [T])> =
        gx[..nb * c_in * hw].chunks_mut(hw).enumerate().collect();
    planes.sort_by_key(|(p, _)| (p % c_in, p / c_in));
    planes
}

/// Accumulates `cols` `[c_in*kh*kw, nb*oh*ow]` into `gx` (`[nb, c_in, h, w]`, overwritten).
pub(crate) fn col2im<T: Float>(cols: &[T], nb: usize, g: &Conv2dGeom, gx: &mut [T]) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw) = (oh * ow, g.h * g.w);
    let row_len = nb * l;
    let kk = g.kh * g.kw;
    if hw == 0 {
        return;
    }
    // Kernels at least as large as the stride overlap their strided writes: accumulate by
    // phase. (Smaller ones, 1x1 stride 2, write each pixel at most once: the loop below.)
    if g.stride > 1 && g.kh >= g.stride && g.kw >= g.stride {
        return col2im_strided(cols, nb, g, gx);
    }
    let mut planes = planes_by_channel(gx, nb, g.c_in, hw);
    planes.par_iter_mut().for_each(|(p, plane)| {
        let (b, ci) = (*p / g.c_in, *p % g.c_in);
        plane.fill(T::ZERO);
        for ki in 0..g.kh {
            let (y0, y1) = valid_range(oh, g.h, g.stride, ki, g.pad);
            for kj in 0..g.kw {
                let (x0, x1) = valid_range(ow, g.w, g.stride, kj, g.pad);
                if x0 >= x1 {
                    continue;
                }
                let r = ci * kk + ki * g.kw + kj;
                let src = &cols[r * row_len + b * l..][..l];
                let ix0 = x0 * g.stride + kj - g.pad;
                for oy in y0..y1 {
                    let iy = oy * g.stride + ki - g.pad;
                    let dst = &mut plane[iy * g.w..][..g.w];
                    let s = &src[oy * ow + x0..oy * ow + x1];
                    if g.stride == 1 {
                        for (d, v) in dst[ix0..ix0 + s.len()].iter_mut().zip(s) {
                            *d += *v;
                        }
                    } else {
                        for (d, v) in dst[ix0..].iter_mut().step_by(g.stride).zip(s) {
                            *d += *v;
                        }
                    }
                }
            }
        }
    });
}

/// [`col2im`] from the transposed matrix `cols_t` (`[nb oh ow, c_in kh kw]`): each input
/// plane sums, per output pixel, its run of `kh kw` taps.
pub(crate) fn col2im_t<T: Float>(cols_t: &[T], nb: usize, g: &Conv2dGeom, gx: &mut [T]) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw, kk, k) = (oh * ow, g.h * g.w, g.kh * g.kw, g.k_len());
    if hw == 0 {
        return;
    }
    assert!(
        cols_t.len() >= nb * l * k && gx.len() >= nb * g.c_in * hw,
        "col2im_t: buffers too small for {nb} images of {g:?}"
    );
    let (ys, xs) = tap_ranges(g);
    let mut planes = planes_by_channel(gx, nb, g.c_in, hw);
    planes.par_iter_mut().for_each(|(p, plane)| {
        let (b, ci) = (*p / g.c_in, *p % g.c_in);
        col2im_t_plane(cols_t, (k, ci * kk), b * l, g, (&ys, &xs), plane);
    });
}

/// Valid output indices `lo..hi` per kernel row or column ([`valid_range`]).
pub(crate) type Ranges = Vec<(usize, usize)>;

/// The valid output rows per kernel row and output columns per kernel column of `g`.
pub(crate) fn tap_ranges(g: &Conv2dGeom) -> (Ranges, Ranges) {
    let (oh, ow) = (g.out_h(), g.out_w());
    (
        (0..g.kh)
            .map(|ki| valid_range(oh, g.h, g.stride, ki, g.pad))
            .collect(),
        (0..g.kw)
            .map(|kj| valid_range(ow, g.w, g.stride, kj, g.pad))
            .collect(),
    )
}

/// One input plane of [`col2im_t`]: `plane` (overwritten) sums, for each output pixel `q`
/// from `p0`, its taps `taps[q * pitch + r0 + (ki kw + kj)]`; `ranges` are the valid output
/// rows per kernel row and columns per kernel column.
pub(crate) fn col2im_t_plane<T: Float>(
    taps: &[T],
    (pitch, r0): (usize, usize),
    p0: usize,
    g: &Conv2dGeom,
    (ys, xs): (&Ranges, &Ranges),
    plane: &mut [T],
) {
    let ow = g.out_w();
    plane.fill(T::ZERO);
    for (ki, &(y0, y1)) in ys.iter().enumerate() {
        for oy in y0..y1 {
            let iy = oy * g.stride + ki - g.pad;
            let dst = &mut plane[iy * g.w..][..g.w];
            for (kj, &(x0, x1)) in xs.iter().enumerate() {
                let r = r0 + ki * g.kw + kj;
                for ox in x0..x1 {
                    dst[ox * g.stride + kj - g.pad] += taps[(p0 + oy * ow + ox) * pitch + r];
                }
            }
        }
    }
}

/// [`col2im`] for strides above 1: each plane accumulates into its padded input split into
/// `stride x stride` phases (see [`crate::conv::shifted::Shifted`]), where every im2col row
/// lands on a contiguous stretch per output row (vectorised adds, no bounds), then one strided
/// pass writes `gx`.
pub(crate) fn col2im_strided<T: Float>(cols: &[T], nb: usize, g: &Conv2dGeom, gx: &mut [T]) {
    let s = g.stride;
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw) = (oh * ow, g.h * g.w);
    let row_len = nb * l;
    let kk = g.kh * g.kw;
    let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
    let pq = hq * wq;
    let mut planes = planes_by_channel(gx, nb, g.c_in, hw);
    planes.par_iter_mut().for_each_init(
        || vec![T::ZERO; s * s * pq],
        |buf, (p, plane)| {
            let (b, ci) = (*p / g.c_in, *p % g.c_in);
            buf.fill(T::ZERO);
            for ki in 0..g.kh {
                for kj in 0..g.kw {
                    let r = ci * kk + ki * g.kw + kj;
                    let src = &cols[r * row_len + b * l..][..l];
                    // Padded (s oy + ki, s ox + kj) = phase (ki % s, kj % s) at
                    // (oy + ki / s, ox + kj / s).
                    let ph = &mut buf[((ki % s) * s + kj % s) * pq..][..pq];
                    let at = (ki / s) * wq + kj / s;
                    for (oy, sr) in src.chunks_exact(ow).enumerate() {
                        let d = &mut ph[at + oy * wq..][..ow];
                        for (o, v) in d.iter_mut().zip(sr) {
                            *o += *v;
                        }
                    }
                }
            }
            if s == 2 {
                // Each input row interleaves two phase rows: one pass of paired stores
                // (the element-wise strided writes below were most of col2im's time).
                // Column 2i reads phase column i + pad / 2 of phase pad % 2, column 2i + 1
                // column i + ceil(pad / 2) of the other phase.
                let (pe, po) = (g.pad % 2, (g.pad + 1) % 2);
                for (iy, row) in plane.chunks_exact_mut(g.w).enumerate() {
                    let (py, qy) = ((iy + g.pad) % 2, (iy + g.pad) / 2);
                    let even = &buf[(py * 2 + pe) * pq + qy * wq + g.pad / 2..];
                    let odd = &buf[(py * 2 + po) * pq + qy * wq + g.pad.div_ceil(2)..];
                    interleave2(row, even, odd);
                }
                return;
            }
            for py in 0..s {
                for px in 0..s {
                    let ph = &buf[(py * s + px) * pq..][..pq];
                    let (qy0, qy1) = valid_range(hq, g.h, s, py, g.pad);
                    let (qx0, qx1) = valid_range(wq, g.w, s, px, g.pad);
                    for qy in qy0..qy1 {
                        let iy = s * qy + py - g.pad;
                        let row = &mut plane[iy * g.w..][..g.w];
                        for qx in qx0..qx1 {
                            row[s * qx + px - g.pad] = ph[qy * wq + qx];
                        }
                    }
                }
            }
        },
    );
}

/// `row[2 i] = even[i]`, `row[2 i + 1] = odd[i]` over the whole row (odd lengths end on an
/// even element).
pub(crate) fn interleave2<T: Float>(row: &mut [T], even: &[T], odd: &[T]) {
    let pairs = row.len() / 2;
    for ((d, e), o) in row
        .chunks_exact_mut(2)
        .zip(&even[..pairs])
        .zip(&odd[..pairs])
    {
        d[0] = *e;
        d[1] = *o;
    }
    if row.len() % 2 == 1 {
        row[2 * pairs] = even[pairs];
    }
}

/// Copies `[c, nb*l]` (channel-major group matrix) into `[nb, c, l]` (batch-major).
pub(crate) fn unpack_group<T: Float>(src: &[T], nb: usize, c: usize, l: usize, dst: &mut [T]) {
    if l == 0 {
        return;
    }
    dst.par_chunks_mut(l).enumerate().for_each(|(p, d)| {
        let (b, ch) = (p / c, p % c);
        d.copy_from_slice(&src[ch * nb * l + b * l..][..l]);
    });
}

/// Copies `[nb, c, l]` (batch-major) into `[c, nb*l]` (channel-major group matrix).
pub(crate) fn pack_group<T: Float>(src: &[T], nb: usize, c: usize, l: usize, dst: &mut [T]) {
    if l == 0 {
        return;
    }
    dst.par_chunks_mut(nb * l).enumerate().for_each(|(ch, d)| {
        for b in 0..nb {
            d[b * l..][..l].copy_from_slice(&src[(b * c + ch) * l..][..l]);
        }
    });
}

/// Fills `cols` `[c_in kh kw, p1 - p0]` with the im2col columns of output pixels `p0..p1` of
/// the one image `x` (`[c_in, h, w]`).
pub(crate) fn im2col_range<T: Float>(
    x: &[T],
    g: &Conv2dGeom,
    (p0, p1): (usize, usize),
    cols: &mut [T],
) {
    let hw = g.h * g.w;
    for (r, row) in cols.chunks_exact_mut(p1 - p0).enumerate() {
        let ci = r / (g.kw * g.kh);
        im2col_row(&x[ci * hw..][..hw], g, r, (p0, p1), row);
    }
}

/// Fills `dst` with im2col row `r` (`(ci, ki, kj)`) at output pixels `p0..p1` of one image,
/// read from its input plane `plane` (`[h, w]`, channel `ci`): zero where the tap reads the
/// padding.
pub(crate) fn im2col_row<T: Float>(
    plane: &[T],
    g: &Conv2dGeom,
    r: usize,
    (p0, p1): (usize, usize),
    dst: &mut [T],
) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let (kj, ki) = (r % g.kw, (r / g.kw) % g.kh);
    let (x0, x1) = valid_range(ow, g.w, g.stride, kj, g.pad);
    let (y0, y1) = valid_range(oh, g.h, g.stride, ki, g.pad);
    let mut q = p0;
    while q < p1 {
        let (oy, ox) = (q / ow, q % ow);
        let e = (p1 - q).min(ow - ox);
        let dst = &mut dst[q - p0..][..e];
        if oy < y0 || oy >= y1 {
            dst.fill(T::ZERO);
        } else {
            let src = &plane[(oy * g.stride + ki - g.pad) * g.w..][..g.w];
            // Output columns a..b of ox..ox + e read the input.
            let a = x0.clamp(ox, ox + e);
            let b = x1.clamp(a, ox + e);
            dst[..a - ox].fill(T::ZERO);
            dst[b - ox..].fill(T::ZERO);
            if a < b {
                let ix0 = a * g.stride + kj - g.pad;
                let out = &mut dst[a - ox..b - ox];
                if g.stride == 1 {
                    out.copy_from_slice(&src[ix0..ix0 + (b - a)]);
                } else {
                    out.iter_mut()
                        .zip(src[ix0..].iter().step_by(g.stride))
                        .for_each(|(d, s)| *d = *s);
                }
            }
        }
        q += e;
    }
}
