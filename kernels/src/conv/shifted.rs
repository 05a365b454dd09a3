//! The zero-padded, phase-split copy of a group of images ([`Shifted`]) and its exact views.

use crate::geom::*;
use crate::rows::*;
use crate::simd::Level;
use rayon::prelude::*;

/// True when `g` has a shifted copy to read (not pointwise, some output) whose phase rows
/// are at most `max_widen` per mille of the output rows.
pub(crate) fn shifted_geometry_ok(g: &Conv2dGeom, max_widen: usize) -> bool {
    g.stride > 0
        && !g.is_pointwise()
        && g.k_len() > 0
        && g.out_h() > 0
        && g.out_w() > 0
        && phase_len(g.w, g.pad, g.stride) * 1000 <= g.out_w() * max_widen
}

/// A convolution over a zero-padded, phase-split copy of a group of images.
///
/// The padded input is split into `stride x stride` phases (phase `(py, px)` holds the
/// padded pixels `(s qy + py, s qx + px)`, a `hq x wq` plane), so that im2col row
/// `(ci, ki, kj)` at output `(oy, ox)` reads phase `(ki % s, kj % s)` at
/// `(oy + ki / s, ox + kj / s)`: unit stride along the output row, whatever the stride.
/// Output rows are computed at the phase width `wq` ("wide" columns `(b, oy, 0..wq)`, of
/// which those past `ow` are garbage and dropped), so every row of the im2col matrix is a
/// contiguous stretch of the copy per image, which the gemm packs with plain copies instead
/// of bounds-checked gathers (or reads in place, [`super::weight::backward_weight_shifted`]).
pub(crate) struct Shifted {
    /// `[nb, phases, c_in, hq, wq]` phase planes (the `min(s, kh) x min(s, kw)` read ones),
    /// then zeros of slack: the garbage columns of the last row read up to `(kw - 1) / s`
    /// past the last plane, and in-place tiles (`shift_gemm`) up to 47 more. From the
    /// scratch pool.
    pub(crate) buf: crate::scratch::Buf,
    /// Row offsets: phase plane of `(ci, ki % s, kj % s)` plus `(ki / s) wq + kj / s`.
    pub(crate) offs: Vec<usize>,
    /// Phase width (the wide row pitch).
    pub(crate) wq: usize,
    /// Wide columns per image, `oh wq`.
    pub(crate) img_cols: usize,
    /// Distance between images in `buf`, `phases c_in hq wq`.
    pub(crate) img_stride: usize,
}

impl Shifted {
    /// Pads and splits the `nb` images of `x` (every element of the copy is written: pooled
    /// buffers come back dirty).
    pub(crate) fn new(x: &[f32], nb: usize, g: &Conv2dGeom, level: Level) -> Self {
        let s = g.stride;
        let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
        let (hw, pq) = (g.h * g.w, hq * wq);
        // Only the phases some kernel tap reads (a 1x1 stride-2 kernel reads one of four).
        let (sy, sx) = (s.min(g.kh), s.min(g.kw));
        let img_stride = sy * sx * g.c_in * pq;
        // (In-place tiles read up to 47 past an image's last wide column.)
        let slack = (g.kw - 1) / s + 1 + 48;
        let mut buf = crate::scratch::take(nb * img_stride + slack);
        let (planes, tail) = buf.split_at_mut(nb * img_stride);
        tail.fill(0.0);
        if pq > 0 && s == 2 && (sy, sx) == (2, 2) {
            // Each input row split into both column phases at once, for each image, row
            // phase and channel.
            let dst = planes.as_mut_ptr() as usize;
            (0..nb * 2 * g.c_in).into_par_iter().for_each(|t| {
                let (b, py, ci) = (t / (2 * g.c_in), t / g.c_in % 2, t % g.c_in);
                let src = &x[(b * g.c_in + ci) * hw..][..hw];
                let plane = |px: usize| (((b * 4 + py * 2 + px) * g.c_in) + ci) * pq;
                let cols = [0, 1].map(|px| valid_range(wq, g.w, s, px, g.pad));
                for qy in 0..hq {
                    // SAFETY: task t alone writes row qy of its two planes, inside planes.
                    let d = [0, 1].map(|px| unsafe {
                        std::slice::from_raw_parts_mut(
                            (dst as *mut f32).add(plane(px) + qy * wq),
                            wq,
                        )
                    });
                    match (qy * s + py).checked_sub(g.pad).filter(|&iy| iy < g.h) {
                        None => d.into_iter().for_each(|r| r.fill(0.0)),
                        Some(iy) => {
                            let [d0, d1] = d;
                            d0[..cols[0].0].fill(0.0);
                            d0[cols[0].1..].fill(0.0);
                            d1[..cols[1].0].fill(0.0);
                            d1[cols[1].1..].fill(0.0);
                            let (sp, dp) =
                                (src[iy * g.w..].as_ptr(), (d0.as_mut_ptr(), d1.as_mut_ptr()));
                            // SAFETY: the caller's level is supported; the row and both
                            // phase rows exist.
                            unsafe { split_row2_at(level, sp, g.w, g.pad, dp) };
                        }
                    }
                }
            });
        } else if pq > 0 {
            planes.par_chunks_mut(pq).enumerate().for_each(|(p, d)| {
                // Plane p = ((b, phase), ci) with phase = py * s + px.
                let (ci, bp) = (p % g.c_in, p / g.c_in);
                let (b, ph) = (bp / (sy * sx), bp % (sy * sx));
                let (py, px) = (ph / sx, ph % sx);
                let src = &x[(b * g.c_in + ci) * hw..][..hw];
                let cols = valid_range(wq, g.w, s, px, g.pad);
                for (qy, dr) in d.chunks_exact_mut(wq).enumerate() {
                    let iy = (qy * s + py).checked_sub(g.pad).filter(|&iy| iy < g.h);
                    let row = iy.map(|iy| &src[iy * g.w..][..g.w]);
                    // SAFETY: the caller's level is supported.
                    unsafe { phase_row_at(level, dr, row, (s, px, g.pad), cols) };
                }
            });
        }
        let mut offs = Vec::with_capacity(g.k_len());
        for ci in 0..g.c_in {
            for ki in 0..g.kh {
                for kj in 0..g.kw {
                    let ph = (ki % s) * sx + kj % s;
                    offs.push((ph * g.c_in + ci) * pq + (ki / s) * wq + kj / s);
                }
            }
        }
        Shifted {
            buf,
            offs,
            wq,
            img_cols: g.out_h() * wq,
            img_stride,
        }
    }

    /// The view (`transposed`: its transpose) for [`super::common::gemm_view`].
    pub(crate) fn view(&self, transposed: bool) -> crate::gemm_avx512::BSrc {
        use crate::gemm_avx512::{BSrc, ShiftView};
        let v = ShiftView {
            x: self.buf.as_ptr(),
            offs: self.offs.as_ptr(),
            rows: self.offs.len(),
            img_cols: self.img_cols,
            img_stride: self.img_stride,
            row_len: self.wq,
            pitch: self.wq,
        };
        if transposed {
            BSrc::ShiftT(v)
        } else {
            BSrc::Shift(v)
        }
    }
}

impl Shifted {
    /// The exact im2col matrix (`[c_in kh kw, nb oh ow]`, `transposed`: its transpose) as a
    /// view of the copy: each output row is a stretch of `ow` of the `wq` wide columns, so
    /// the packing copies runs (no bounds, no masks) and no garbage column is computed.
    pub(crate) fn exact_view(&self, g: &Conv2dGeom, transposed: bool) -> crate::gemm_avx512::BSrc {
        use crate::gemm_avx512::BSrc;
        let BSrc::Shift(mut v) = self.view(false) else {
            unreachable!("view(false) is a Shift view")
        };
        v.img_cols = g.out_h() * g.out_w();
        v.row_len = g.out_w();
        if transposed {
            BSrc::ShiftT(v)
        } else {
            BSrc::Shift(v)
        }
    }
}

impl Drop for Shifted {
    fn drop(&mut self) {
        crate::scratch::give(std::mem::take(&mut self.buf));
    }
}

/// Images per group on the shifted path: the phase-split copy and the wide matrix stay
/// under [`COLS_BUDGET`] elements each.
pub(crate) fn shifted_group(g: &Conv2dGeom) -> usize {
    let s = g.stride;
    let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
    let phases = s.min(g.kh) * s.min(g.kw);
    let per = (phases * g.c_in * hq * wq)
        .max(g.c_out * g.out_h() * wq)
        .max(1);
    (COLS_BUDGET / per).clamp(1, g.n.max(1))
}
