//! 2-D convolution over NCHW tensors: forward and both backward directions, via im2col + gemm.
//!
//! Images are processed in groups: a group's im2col matrix `[c_in*kh*kw, nb*oh*ow]` is kept
//! under [`COLS_BUDGET`] elements, so scratch stays bounded at large resolutions while small
//! feature maps (deep layers) still get one wide matrix product for the whole batch.
//! 1x1 stride-1 unpadded convolutions skip im2col and multiply the input planes directly.
//!
//! Which path a call takes (f32 with AVX-512; f64 and other CPUs always take explicit im2col):
//! - forward: the im2col matrix as exact runs of a zero-padded, phase-split copy of the
//!   input (`Shifted::exact_view`), so the gemm packs its panels with plain copies; with few
//!   output channels (`IN_PLACE_MAX_ROWS`) on wide maps the product reads the copy in place
//!   instead (`crate::shift_gemm`), writing NCHW output directly;
//! - weight gradient on wide maps (phase row at most `SHIFT_MAX_WIDEN` of the output row):
//!   the shifted path (`Shifted`, wide rows read in place), any stride; on narrower maps the
//!   exact view (stride 1) or implicit im2col gathered while packing (strided);
//! - stride-1 input gradient: a forward convolution of `gy` with the flipped kernel, or
//!   gemm + col2im on tiny maps (`FLIP_MIN_PIXELS`);
//! - strided input gradient: per-phase shifted products on wide maps
//!   (`backward_input_phased`), else gemm + col2im accumulated by phase;
//! - 1x1 weight gradients with at most `FEW_OUTPUTS` outputs: dot products.
//!
//! With AVX2 and FMA but no AVX-512 (f32): 3x3 forwards, the 7x7 stride-2 stem's forward and
//! stride-1 input gradients as channel-vector products (`channel_vectors_ok`,
//! `stem_channel_vectors_ok`), of which the 3x3 stride-1 padding-1 ones with a block of 64 2x2
//! tiles per thread (or six tiles and a 64-channel panel per thread) and the stride-2 ones with
//! two blocks per thread run by Winograd's F(2x2, 3x3) (`crate::winograd`); weight gradients of
//! kernels over 1x1 on the shifted path where `shifted_weight_level` allows (wide maps, the
//! stems, 16x20 maps with at most 128 output channels); everything else portable, the wide
//! maps' other weight gradients in pixel chunks (`backward_weight_chunked`).
//!
//! The thresholds were set by measurement (`cargo run --release -p furrow-kernels --example
//! conv_bench`, A/B on the keypoint net's shapes).

use crate::gemm::gemm;
use crate::plan::Algo;
use crate::shift_gemm_t::{shift_gemm_t, JitInput, WeightSrc};
use crate::simd::Level;
use crate::Float;
use rayon::prelude::*;

/// Upper bound on the im2col scratch of one image group, in elements.
pub const COLS_BUDGET: usize = 1 << 22;

/// Shape of a 2-D convolution: input `[n, c_in, h, w]`, weight `[c_out, c_in, kh, kw]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Conv2dGeom {
    /// Batch size.
    pub n: usize,
    /// Input channels.
    pub c_in: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both directions).
    pub stride: usize,
    /// Zero padding (both sides, both directions).
    pub pad: usize,
}

impl Conv2dGeom {
    /// Output height `(h + 2 pad - kh) / stride + 1` (0 if the kernel does not fit).
    pub fn out_h(&self) -> usize {
        out_len(self.h, self.kh, self.stride, self.pad)
    }
    /// Output width `(w + 2 pad - kw) / stride + 1` (0 if the kernel does not fit).
    pub fn out_w(&self) -> usize {
        out_len(self.w, self.kw, self.stride, self.pad)
    }
    /// Multiply-add count times two: `2 n c_out oh ow c_in kh kw`.
    pub fn flops(&self) -> f64 {
        2.0 * (self.n * self.c_out * self.out_h() * self.out_w()) as f64
            * (self.c_in * self.kh * self.kw) as f64
    }
    /// Number of input elements `n c_in h w`.
    pub fn x_len(&self) -> usize {
        self.n * self.c_in * self.h * self.w
    }
    /// Number of weight elements `c_out c_in kh kw`.
    pub fn w_len(&self) -> usize {
        self.c_out * self.c_in * self.kh * self.kw
    }
    /// Number of output elements `n c_out oh ow`.
    pub fn y_len(&self) -> usize {
        self.n * self.c_out * self.out_h() * self.out_w()
    }
    /// Rows of the im2col matrix, `c_in kh kw`.
    pub(crate) fn k_len(&self) -> usize {
        self.c_in * self.kh * self.kw
    }
    /// True when the convolution is a plain matrix product per image.
    pub(crate) fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }
    /// Images per im2col group.
    fn group(&self) -> usize {
        if self.is_pointwise() {
            return 1;
        }
        let per = (self.k_len() * self.out_h() * self.out_w()).max(1);
        (COLS_BUDGET / per).clamp(1, self.n.max(1))
    }
    fn check(&self, kernel: &str) {
        assert!(
            self.stride > 0,
            "{kernel}: stride must be positive, got {self:?}"
        );
        assert!(
            self.h + 2 * self.pad >= self.kh && self.w + 2 * self.pad >= self.kw,
            "{kernel}: kernel {}x{} larger than padded input {}x{} (pad {})",
            self.kh,
            self.kw,
            self.h,
            self.w,
            self.pad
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

/// Output positions `o` in `0..out` whose input index `o*stride + koff - pad` lies in `0..len`.
#[inline]
pub(crate) fn valid_range(
    out: usize,
    len: usize,
    stride: usize,
    koff: usize,
    pad: usize,
) -> (usize, usize) {
    // o*stride + koff >= pad  <=>  o >= ceil((pad - koff) / stride)
    let lo = if koff >= pad {
        0
    } else {
        (pad - koff).div_ceil(stride)
    };
    // o*stride + koff - pad <= len - 1  <=>  o <= (len - 1 + pad - koff) / stride
    let hi = if len + pad > koff {
        ((len - 1 + pad - koff) / stride + 1).min(out)
    } else {
        0
    };
    (lo.min(hi), hi)
}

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
/// copies (padded column `2 ox + kj` is phase `kj % 2` at `ox + kj / 2`), where the rows
/// were gathered element by element (15 % of the 8x10 and 16x20 stride-2 weight gradients'
/// perf samples). A/B, pairs in the furrow binary, both orders: 0.91x the time on the 256->512
/// 8x10 stride-2 weight gradient, 0.93-0.95x on the 128->256 16x20 one, 0.98x on the 256->512
/// 14x20 one; on 1x1 kernels (one copy per split row) 1.03-1.46x, so those keep the gather.
fn im2col_stride2(x: &[f32], nb: usize, g: &Conv2dGeom, cols: &mut [f32], level: Level) {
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
fn planes_by_channel<T>(gx: &mut [T], nb: usize, c_in: usize, hw: usize) -> Vec<(usize, &mut [T])> {
    let mut planes: Vec<(usize, &mut [T])> =
        gx[..nb * c_in * hw].chunks_mut(hw).enumerate().collect();
    planes.sort_by_key(|(p, _)| (p % c_in, p / c_in));
    planes
}

/// Accumulates `cols` `[c_in*kh*kw, nb*oh*ow]` into `gx` (`[nb, c_in, h, w]`, overwritten).
fn col2im<T: Float>(cols: &[T], nb: usize, g: &Conv2dGeom, gx: &mut [T]) {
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
fn col2im_t<T: Float>(cols_t: &[T], nb: usize, g: &Conv2dGeom, gx: &mut [T]) {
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
type Ranges = Vec<(usize, usize)>;

/// The valid output rows per kernel row and output columns per kernel column of `g`.
fn tap_ranges(g: &Conv2dGeom) -> (Ranges, Ranges) {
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
fn col2im_t_plane<T: Float>(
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
/// `stride x stride` phases (see [`Shifted`]), where every im2col row lands on a contiguous
/// stretch per output row (vectorised adds, no bounds), then one strided pass writes `gx`.
fn col2im_strided<T: Float>(cols: &[T], nb: usize, g: &Conv2dGeom, gx: &mut [T]) {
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
fn interleave2<T: Float>(row: &mut [T], even: &[T], odd: &[T]) {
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
fn unpack_group<T: Float>(src: &[T], nb: usize, c: usize, l: usize, dst: &mut [T]) {
    if l == 0 {
        return;
    }
    dst.par_chunks_mut(l).enumerate().for_each(|(p, d)| {
        let (b, ch) = (p / c, p % c);
        d.copy_from_slice(&src[ch * nb * l + b * l..][..l]);
    });
}

/// Copies `[nb, c, l]` (batch-major) into `[c, nb*l]` (channel-major group matrix).
fn pack_group<T: Float>(src: &[T], nb: usize, c: usize, l: usize, dst: &mut [T]) {
    if l == 0 {
        return;
    }
    dst.par_chunks_mut(nb * l).enumerate().for_each(|(ch, d)| {
        for b in 0..nb {
            d[b * l..][..l].copy_from_slice(&src[(b * c + ch) * l..][..l]);
        }
    });
}

/// True when `T` is f32 and the AVX-512 implicit-im2col path can run.
pub(crate) fn fast_f32<T: Float>() -> bool {
    std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() && crate::gemm_avx512::available()
}

/// `c[m, n] (beta)= a[m, k] * b` with `b` an implicit view ([`crate::gemm_avx512::BSrc`]);
/// `a_trans`: `a` is stored as `[k, m]`; `c` is scaled by `beta` first (0: overwritten).
///
/// # Safety
/// `T` must be f32 and AVX-512 available ([`fast_f32`]); the view must cover `k x n`.
unsafe fn gemm_view<T: Float>(
    (m, k, n): (usize, usize, usize),
    a: &[T],
    a_trans: bool,
    b: crate::gemm_avx512::BSrc,
    beta: f32,
    c: &mut [T],
) {
    unsafe {
        assert!(
            a.len() == m * k && c.len() == m * n,
            "gemm_view: operand sizes for {m}x{k}x{n}"
        );
        let (ap, cp) = (a.as_ptr() as *const f32, c.as_mut_ptr() as *mut f32);
        let (rsa, csa) = if a_trans {
            (1, m as isize)
        } else {
            (k as isize, 1)
        };
        crate::gemm_avx512::sgemm_src(m, k, n, 1.0, ap, rsa, csa, &b, beta, cp);
    }
}

/// A pooled `[m, n]` buffer holding `a[m, k] * b` (`a` row-major, `b` a view): the "wide"
/// result of a shifted product, overwritten (beta 0), so its stale contents are never read.
/// Hand it back with [`crate::scratch::give`].
///
/// # Safety
/// As [`gemm_view`]: AVX-512 available and the view covering `k x n`.
unsafe fn wide_product(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    a_trans: bool,
    b: crate::gemm_avx512::BSrc,
) -> crate::scratch::Buf {
    unsafe {
        let mut wide = crate::scratch::take(m * n);
        gemm_view((m, k, n), a, a_trans, b, 0.0, &mut wide);
        wide
    }
}

/// The transposed implicit im2col matrix of the images at `x` (gathered while packing).
fn cols_t_view<T: Float>(x: &[T], g: &Conv2dGeom) -> crate::gemm_avx512::BSrc {
    crate::gemm_avx512::BSrc::ColsT(crate::gemm_avx512::ConvView {
        x: x.as_ptr() as *const f32,
        g: *g,
    })
}

/// Padded size `len + 2 pad` split into `stride` phases: the length of one phase.
pub(crate) fn phase_len(len: usize, pad: usize, stride: usize) -> usize {
    (len + 2 * pad).div_ceil(stride)
}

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
/// of bounds-checked gathers (or reads in place, [`backward_weight_shifted`]).
struct Shifted {
    /// `[nb, phases, c_in, hq, wq]` phase planes (the `min(s, kh) x min(s, kw)` read ones),
    /// then zeros of slack: the garbage columns of the last row read up to `(kw - 1) / s`
    /// past the last plane, and in-place tiles (`shift_gemm`) up to 47 more. From the
    /// scratch pool.
    buf: crate::scratch::Buf,
    /// Row offsets: phase plane of `(ci, ki % s, kj % s)` plus `(ki / s) wq + kj / s`.
    offs: Vec<usize>,
    /// Phase width (the wide row pitch).
    wq: usize,
    /// Wide columns per image, `oh wq`.
    img_cols: usize,
    /// Distance between images in `buf`, `phases c_in hq wq`.
    img_stride: usize,
}

impl Shifted {
    /// Pads and splits the `nb` images of `x` (every element of the copy is written: pooled
    /// buffers come back dirty).
    fn new(x: &[f32], nb: usize, g: &Conv2dGeom, level: Level) -> Self {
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
            // phase and channel (A/B +2-4.5 % on three stride-2 weight gradients, within
            // 0.6 % on the other three and the 7x7 stem's forward and weight gradient).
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

    /// The view (`transposed`: its transpose) for [`gemm_view`].
    fn view(&self, transposed: bool) -> crate::gemm_avx512::BSrc {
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
    fn exact_view(&self, g: &Conv2dGeom, transposed: bool) -> crate::gemm_avx512::BSrc {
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

/// Row `dr` of a stride phase plane (padded columns `s qx + px`) from the input row `row`
/// zero padded by `pad`; zeros for `None` (a padded row outside the input). `(qx0, qx1)`:
/// the phase columns inside the input, `valid_range(dr.len(), row.len(), s, px, pad)`
/// (computed once per plane by the callers: two divisions per row were noticeable on short
/// rows).
///
/// # Safety
/// AVX-512F must be available.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f"))]
pub(crate) unsafe fn phase_row(
    dr: &mut [f32],
    row: Option<&[f32]>,
    spp: (usize, usize, usize),
    cols: (usize, usize),
) {
    unsafe { phase_row_with(dr, row, spp, cols, |d, r, p| pad_row(d, r, p)) }
}

/// [`phase_row`] for CPUs with AVX2 and FMA (rows padded by [`pad_row_scalar`], which the
/// compiler vectorises for AVX2 here).
///
/// # Safety
/// AVX2 and FMA must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn phase_row_avx2(
    dr: &mut [f32],
    row: Option<&[f32]>,
    spp: (usize, usize, usize),
    cols: (usize, usize),
) {
    unsafe { phase_row_with(dr, row, spp, cols, pad_row_scalar) }
}

/// [`phase_row`] at instruction set `level`.
///
/// # Safety
/// `level` must be supported.
unsafe fn phase_row_at(
    level: Level,
    dr: &mut [f32],
    row: Option<&[f32]>,
    spp: (usize, usize, usize),
    cols: (usize, usize),
) {
    unsafe {
        match level {
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => phase_row(dr, row, spp, cols),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => phase_row_avx2(dr, row, spp, cols),
            _ => phase_row_with(dr, row, spp, cols, pad_row_scalar),
        }
    }
}

/// The body of [`phase_row`], with the stride-1 row padding `pad_row` of the caller's
/// instruction set.
///
/// # Safety
/// As for [`phase_row`]; `pad_row` is sound to call on the caller's instruction set.
#[inline(always)]
unsafe fn phase_row_with(
    dr: &mut [f32],
    row: Option<&[f32]>,
    (s, px, pad): (usize, usize, usize),
    (qx0, qx1): (usize, usize),
    pad_row: impl Fn(&mut [f32], &[f32], usize),
) {
    let Some(row) = row else {
        dr.fill(0.0);
        return;
    };
    if s == 1 {
        return pad_row(dr, row, pad);
    }
    // Phase column qx holds input column s qx + px - pad.
    if qx0 >= qx1 {
        dr.fill(0.0);
        return;
    }
    dr[..qx0].fill(0.0);
    dr[qx1..].fill(0.0);
    let ix0 = qx0 * s + px - pad;
    let out = &mut dr[qx0..qx1];
    match s {
        // The net's strided layers: a constant stride vectorises.
        2 => take_strided::<2>(out, &row[ix0..]),
        _ => out
            .iter_mut()
            .zip(row[ix0..].iter().step_by(s))
            .for_each(|(o, v)| *o = *v),
    }
}

/// Splits the input row `src` (`w` floats) into the two column phases of a stride-2 copy
/// with padding `pad`: input column `ix` goes to column `(ix + pad) / 2` of phase row
/// `(ix + pad) % 2` of `d` (the even columns to one, the odd ones to the other), through two
/// masked loads and two permutes per 32 columns. The phase rows' padding is not written.
///
/// # Safety
/// AVX-512F; `src` holds `w` floats and each phase row `(w + 2 pad).div_ceil(2)`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
    unsafe {
        use std::arch::x86_64::*;
        let mask = |k: usize| ((1u32 << k) - 1) as __mmask16;
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let (de, d_o) = if pad.is_multiple_of(2) { d } else { (d.1, d.0) };
        let (de, d_o) = (de.add(pad / 2), d_o.add(pad.div_ceil(2)));
        for x0 in (0..w).step_by(32) {
            let left = w - x0;
            // Lanes past the row are masked off: nothing outside it is read.
            let lo = _mm512_maskz_loadu_ps(mask(left.min(16)), src.add(x0));
            let hi = _mm512_maskz_loadu_ps(
                mask(left.saturating_sub(16).min(16)),
                src.wrapping_add(x0 + 16),
            );
            let q = x0 / 2;
            let (ne, no) = (left.div_ceil(2).min(16), (left / 2).min(16));
            _mm512_mask_storeu_ps(de.add(q), mask(ne), _mm512_permutex2var_ps(lo, even, hi));
            _mm512_mask_storeu_ps(d_o.add(q), mask(no), _mm512_permutex2var_ps(lo, odd, hi));
        }
    }
}

/// `dst[q] = src[q - pad]` where that is in `src`, zero elsewhere: one masked load and store
/// per 16 elements. (The padded copy's rows are short, 7-82 elements on the net's maps: two
/// zero fills and a copy per row through `memset` / `memcpy` calls were 4.7 % of the 384->128
/// 16x20 forward's samples; A/B +0.3-2.4 % on nine stride-1 layers.)
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pad_row(dst: &mut [f32], src: &[f32], pad: usize) {
    unsafe {
        use std::arch::x86_64::*;
        let n = dst.len();
        let (lo, hi) = (pad.min(n), (pad + src.len()).min(n));
        // Lanes outside lo..hi are masked off, so base never reads outside src.
        let base = src.as_ptr().wrapping_sub(pad);
        for c in (0..n).step_by(16) {
            let lane_mask = |e: usize| -> u32 { (1u32 << e.saturating_sub(c).min(16)) - 1 };
            let valid = (lane_mask(hi) & !lane_mask(lo)) as __mmask16;
            let v = _mm512_maskz_loadu_ps(valid, base.wrapping_add(c));
            _mm512_mask_storeu_ps(dst.as_mut_ptr().add(c), lane_mask(n) as __mmask16, v);
        }
    }
}

/// [`pad_row`] where AVX-512 is not compiled in (never called: the shifted path needs it).
///
/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn pad_row(dst: &mut [f32], src: &[f32], pad: usize) {
    pad_row_scalar(dst, src, pad)
}

/// [`pad_row`] in plain Rust (the AVX2 path's, and the reference in tests).
#[inline(always)]
pub(crate) fn pad_row_scalar(dst: &mut [f32], src: &[f32], pad: usize) {
    let n = dst.len();
    let (lo, hi) = (pad.min(n), (pad + src.len()).min(n));
    dst[..lo].fill(0.0);
    dst[lo..hi].copy_from_slice(&src[..hi - lo]);
    dst[hi..].fill(0.0);
}

/// `out[q] = src[q S]` (`src` holds at least `(out.len() - 1) S + 1` elements): whole
/// `S`-chunks first, which the compiler turns into vector shuffles, then the last element.
fn take_strided<const S: usize>(out: &mut [f32], src: &[f32]) {
    let whole = out.len().min(src.len() / S);
    for (o, c) in out[..whole].iter_mut().zip(src.chunks_exact(S)) {
        *o = c[0];
    }
    for (q, o) in out.iter_mut().enumerate().skip(whole) {
        *o = src[q * S];
    }
}

/// Images per group on the shifted path: the phase-split copy and the wide matrix stay
/// under [`COLS_BUDGET`] elements each.
fn shifted_group(g: &Conv2dGeom) -> usize {
    let s = g.stride;
    let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
    let phases = s.min(g.kh) * s.min(g.kw);
    let per = (phases * g.c_in * hq * wq)
        .max(g.c_out * g.out_h() * wq)
        .max(1);
    (COLS_BUDGET / per).clamp(1, g.n.max(1))
}

/// `s` as f32 (the shifted path runs only when `T` is f32, see [`shifted_ok`]).
fn as_f32<T: Float>(s: &[T]) -> &[f32] {
    assert!(std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>());
    // SAFETY: T is f32 (checked above).
    unsafe { &*(s as *const [T] as *const [f32]) }
}

/// `s` as mutable f32 (see [`as_f32`]).
fn as_f32_mut<T: Float>(s: &mut [T]) -> &mut [f32] {
    assert!(std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>());
    // SAFETY: T is f32 (checked above).
    unsafe { &mut *(s as *mut [T] as *mut [f32]) }
}

/// [`split_row2`] on AVX2: sixteen input columns at a time, their even and odd columns
/// gathered by lane permutes (the same values as [`split_row2_scalar`]). (A/B against the
/// scalar split on a 2-core EPYC, pair medians of 10: +5-6 % on three stride-2 forwards,
/// +3-4 % on both stems' forwards and the 224x320 one's weight gradient.)
///
/// # Safety
/// AVX2 and FMA must be available; the rows as for [`split_row2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn split_row2_avx2(
    src: *const f32,
    w: usize,
    pad: usize,
    d: (*mut f32, *mut f32),
) {
    unsafe {
        use std::arch::x86_64::*;
        // Input column ix goes to phase (ix + pad) % 2 at (ix + pad) / 2: the even columns to
        // `de`, the odd ones to `d_o`, each at ix / 2.
        let (de, d_o) = if pad.is_multiple_of(2) { d } else { (d.1, d.0) };
        let (de, d_o) = (de.add(pad / 2), d_o.add(pad.div_ceil(2)));
        let split = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
        let mut x0 = 0;
        while x0 + 16 <= w {
            // a = e0..e3 o0..o3, b = e4..e7 o4..o7.
            let a = _mm256_permutevar8x32_ps(_mm256_loadu_ps(src.add(x0)), split);
            let b = _mm256_permutevar8x32_ps(_mm256_loadu_ps(src.add(x0 + 8)), split);
            _mm256_storeu_ps(de.add(x0 / 2), _mm256_permute2f128_ps::<0x20>(a, b));
            _mm256_storeu_ps(d_o.add(x0 / 2), _mm256_permute2f128_ps::<0x31>(a, b));
            x0 += 16;
        }
        for ix in x0..w {
            let dst = if ix.is_multiple_of(2) { de } else { d_o };
            *dst.add(ix / 2) = *src.add(ix);
        }
    }
}

/// [`split_row2`] at instruction set `level`.
///
/// # Safety
/// `level` must be supported; the rows as for [`split_row2`].
unsafe fn split_row2_at(
    level: Level,
    src: *const f32,
    w: usize,
    pad: usize,
    d: (*mut f32, *mut f32),
) {
    unsafe {
        match level {
            Level::Avx512 => split_row2(src, w, pad, d),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => split_row2_avx2(src, w, pad, d),
            _ => split_row2_scalar(src, w, pad, d),
        }
    }
}

/// [`split_row2`] where AVX-512 is not compiled in (never called: the shifted path needs it).
///
/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) unsafe fn split_row2(src: *const f32, w: usize, pad: usize, d: (*mut f32, *mut f32)) {
    split_row2_scalar(src, w, pad, d)
}

/// [`split_row2`] in plain Rust (the scalar level's, and the reference in tests).
///
/// # Safety
/// As for [`split_row2`], without the instruction set.
#[inline(always)]
pub(crate) unsafe fn split_row2_scalar(
    src: *const f32,
    w: usize,
    pad: usize,
    d: (*mut f32, *mut f32),
) {
    unsafe {
        for ix in 0..w {
            let dst = if (ix + pad).is_multiple_of(2) {
                d.0
            } else {
                d.1
            };
            *dst.add((ix + pad) / 2) = *src.add(ix);
        }
    }
}

/// `dst[c, r] = src[r, c]` for a row-major `src` of `rows x cols`, through 16x16 register
/// transposes, in parallel over blocks of 16 rows of `dst`.
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_into(src: &[f32], (rows, cols): (usize, usize), dst: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(
        src.len() == rows * cols && dst.len() == rows * cols,
        "transpose_into: sizes"
    );
    if rows == 0 {
        return;
    }
    let mask = |n: usize| ((1u32 << n) - 1) as __mmask16;
    dst.par_chunks_mut(16 * rows)
        .enumerate()
        .for_each(|(cb, d)| {
            let (c0, cn) = (16 * cb, (cols - 16 * cb).min(16));
            for r0 in (0..rows).step_by(16) {
                let rn = (rows - r0).min(16);
                let mut v = [_mm512_setzero_ps(); 16];
                for (i, r) in v.iter_mut().enumerate().take(rn) {
                    // SAFETY: row r0 + i, columns c0..c0 + cn of src.
                    *r = unsafe {
                        _mm512_maskz_loadu_ps(mask(cn), src.as_ptr().add((r0 + i) * cols + c0))
                    };
                }
                let t = crate::gemm_avx512::transpose16(v);
                for (c, tc) in t.iter().enumerate().take(cn) {
                    // SAFETY: row c of this block of dst, columns r0..r0 + rn.
                    unsafe {
                        _mm512_mask_storeu_ps(d.as_mut_ptr().add(c * rows + r0), mask(rn), *tc)
                    };
                }
            }
        });
}

/// [`transpose_into`] element by element (where AVX-512 is not compiled in, and as the
/// tests' reference).
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn transpose_scalar(src: &[f32], (rows, cols): (usize, usize), dst: &mut [f32]) {
    assert!(
        src.len() == rows * cols && dst.len() == rows * cols,
        "transpose_scalar: sizes"
    );
    for (c, row) in dst.chunks_mut(rows.max(1)).enumerate() {
        for (r, o) in row.iter_mut().enumerate() {
            *o = src[r * cols + c];
        }
    }
}

/// [`transpose_into`] where AVX-512 is not compiled in (the shifted path never runs there).
///
/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn transpose_into(src: &[f32], shape: (usize, usize), dst: &mut [f32]) {
    transpose_scalar(src, shape, dst)
}

/// `dst[c, r] = src[r, c]` for `src` of shape `(rows, cols)`, in parallel over blocks of
/// eight rows of `dst`, through 8x8 register transposes on AVX2 (element by element, each
/// read a cache line of its own, the 512->512 4x5 weight gradient's 9 MB transpose took
/// longer than its product), at `level` (the AVX2 blocks at AVX2 and above, element by
/// element at the scalar level).
fn transpose_par(level: Level, src: &[f32], (rows, cols): (usize, usize), dst: &mut [f32]) {
    assert!(
        src.len() == rows * cols && dst.len() == rows * cols,
        "transpose_par: sizes"
    );
    if rows == 0 || cols == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    let avx2 = level != Level::Scalar && Level::Avx2Fma.supported();
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = {
        let _ = level;
        false
    };
    dst.par_chunks_mut(8 * rows)
        .enumerate()
        .for_each(|(cb, d)| {
            let c0 = cb * 8;
            let cn = (cols - c0).min(8);
            let mut r0 = 0;
            #[cfg(target_arch = "x86_64")]
            if avx2 && cn == 8 {
                // SAFETY: AVX2 detected; rows r0..r0 + 8 of src hold columns c0..c0 + 8, and
                // rows 0..8 of this block of dst columns r0..r0 + 8.
                unsafe { transpose_block8(src, cols, c0, rows, d) };
                r0 = rows / 8 * 8;
            }
            for r in r0..rows {
                for c in 0..cn {
                    d[c * rows + r] = src[r * cols + c0 + c];
                }
            }
        });
}

/// The whole-vector part of [`transpose_par`] for dst rows `c0..c0 + 8` (`d`, `8 x rows`):
/// src rows in groups of eight.
///
/// # Safety
/// AVX2 must be available; `c0 + 8 <= cols`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose_block8(src: &[f32], cols: usize, c0: usize, rows: usize, d: &mut [f32]) {
    unsafe {
        use std::arch::x86_64::*;
        assert!(c0 + 8 <= cols && d.len() >= 8 * rows && src.len() >= rows * cols);
        for r0 in (0..rows / 8 * 8).step_by(8) {
            let v: [__m256; 8] =
                std::array::from_fn(|j| _mm256_loadu_ps(src.as_ptr().add((r0 + j) * cols + c0)));
            for (c, t) in crate::shift_gemm_t::transpose8(v).iter().enumerate() {
                _mm256_storeu_ps(d.as_mut_ptr().add(c * rows + r0), *t);
            }
        }
    }
}

/// [`conv2d_backward_weight`] on the shifted path (`T` is f32; `gw` is overwritten, its
/// contents never read).
fn backward_weight_shifted<T: Float>(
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
    // and accumulated into over the image groups (unused for 1x1 kernels on AVX-512, whose
    // product writes gw directly: the first group overwrites it, later ones add).
    let gemm_1x1 = g.kh * g.kw == 1 && level == Level::Avx512;
    let mut gwt = crate::scratch::take_zeroed(if gemm_1x1 { 0 } else { k * g.c_out });
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let sh = Shifted::new(&x[b0 * g.c_in * hw..], nb, g, level);
        let (ic, wp) = (sh.img_cols, sh.wq);
        // AVX-512 packs gy from a copy at the wide columns, zero at the garbage ones (so
        // they add nothing); the other levels pack it from gy itself.
        // (A/B on a 2-core EPYC, pair medians of 10: +23.5 % on the 224x320 stem, +7 % on the
        // 128x160 one, +0.5-3 % on six 3x3 layers.)
        let wide = level == Level::Avx512;
        let mut gyw = crate::scratch::take(if wide { g.c_out * nb * ic } else { 0 });
        if wide {
            gyw.par_chunks_mut(ic).enumerate().for_each(|(p, d)| {
                let (co, b) = (p / nb, p % nb);
                let src = &gy[((b0 + b) * g.c_out + co) * l..][..l];
                for (dr, sr) in d.chunks_mut(wp).zip(src.chunks_exact(ow)) {
                    dr[..ow].copy_from_slice(sr);
                    dr[ow..].fill(0.0);
                }
            });
        }
        if gemm_1x1 {
            // On AVX-512, 1x1 kernels have too few rows (c_in) for the row-pointer product: a
            // packed product with the view transposed (gathered into the panels). (On AVX2
            // the row-pointer product, measured, see POINTWISE_S2_ROWS_MIN_PIXELS.)
            // The first group overwrites gw (beta 0: gw is not read, whatever it holds),
            // later ones add to it.
            let beta = if b0 == 0 { 0.0 } else { 1.0 };
            // SAFETY: as in forward_shifted; gw is c_out x k.
            unsafe { gemm_view((g.c_out, nb * ic, k), &gyw, false, sh.view(true), beta, gw) };
        } else {
            let crate::gemm_avx512::BSrc::Shift(v) = sh.view(false) else {
                unreachable!()
            };
            use crate::gemm_avx512::RowsA;
            let a = if wide {
                RowsA::Wide(gyw.as_ptr())
            } else {
                RowsA::Nchw {
                    ptr: gy[b0 * g.c_out * l..].as_ptr(),
                    ow,
                }
            };
            // SAFETY: the level is supported; the view covers its k rows over nb images
            // (see forward_shifted); gyw is c_out x nb*ic (or gy holds the nb images from
            // b0) and gwt k x c_out.
            unsafe {
                crate::gemm_avx512::shift_rows_gemm(&v, nb, a, g.c_out, gwt.as_mut_ptr(), level)
            };
        }
        crate::scratch::give(gyw);
        b0 += nb;
    }
    if gemm_1x1 {
        return;
    }
    // gw[co, r] = gwt[r, co], through register transposes (element by element, the strided
    // reads were 4 % of the 128->256 28x40 stride-2 layer's samples; A/B +5.7 % there, +1 %
    // on 64->128 56x80 and 128->128 28x40, within 0.3 % on five other layers).
    match level {
        // SAFETY: AVX-512 is supported (the caller's level).
        Level::Avx512 => unsafe { transpose_into(&gwt[..k * g.c_out], (k, g.c_out), gw) },
        _ => transpose_par(level, &gwt[..k * g.c_out], (k, g.c_out), gw),
    }
    crate::scratch::give(gwt);
}

/// Scratch for a group of `nbmax` images: an explicit im2col matrix (unless the product reads
/// the input directly: pointwise or implicit packing) and a group-layout output buffer.
fn group_scratch<T: Float>(
    g: &Conv2dGeom,
    implicit: bool,
    nbmax: usize,
    k: usize,
    l: usize,
) -> (crate::scratch::Buf<T>, crate::scratch::Buf<T>) {
    // Both are fully written before they are read (im2col, pack_group, beta-0 products).
    let cols = if g.is_pointwise() || implicit {
        Default::default()
    } else {
        crate::scratch::take_any(k * nbmax * l)
    };
    let tmp = if nbmax > 1 {
        crate::scratch::take_any(g.c_out * nbmax * l)
    } else {
        Default::default()
    };
    (cols, tmp)
}

/// The forward convolution `g` as one channel-vector product ([`crate::shift_gemm_t`]) over
/// the whole batch, with the weight matrix `[c_out, c_in kh kw]` read from `w`.
fn forward_channel_vectors(
    algo: Algo,
    x: &[f32],
    w: WeightSrc,
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    y: &mut [f32],
) {
    // The whole batch at once, not groups bounded by an im2col matrix (none is made): with
    // im2col-sized groups, the 192->64 32x40 and 384->128 28x40 layers ran image by image,
    // repacking the weights each time (A/B whole batches +6-14 % on the layers that had been
    // split into 2-5 groups, +2-4 % on three input gradients).
    // Padded just in time, super-block by super-block, by the thread that reads it: the
    // padded copy of the whole batch was 5-11 % of the 28x40-56x80 layers' samples (A/B
    // +1-5.5 % on 13 of 14 stride-1 forwards, +1-7 % on 13 of 14 input gradients, -0.6 % on
    // the 384->128 28x40 one; at stride 2 +4-9 % on 64->128 56x80, 128->256 28x40 and 16x20
    // and 256->512 14x20; on 256->512 8x10 first -7 %, +10 % once the rows were copied with
    // their padding zeroed once per super-block).
    // The stem's few input channels: output pixels along the vectors instead (A/B in
    // crate::stem).
    let level = match algo {
        Algo::ChannelVectors(level) => level,
        #[cfg(target_arch = "x86_64")]
        Algo::Stem => {
            // SAFETY: the planner offers Stem only where stem::ok's geometry holds and AVX2
            // with FMA is supported; x is n x c_in x h x w, w describes c_out x c_in kh kw,
            // y is n x c_out x oh x ow.
            return unsafe { crate::stem::conv(x, w, bias, g, y) };
        }
        #[cfg(target_arch = "x86_64")]
        Algo::WinogradTiles | Algo::WinogradPanels => {
            // SAFETY: the planner offers these only for 3x3 padding-1 geometries at stride 1
            // or 2 (panels: stride 1) with AVX2 and FMA supported; x is n x c_in x h x w, w
            // describes c_out x 9 c_in, y is n x c_out x oh x ow.
            let panels = algo == Algo::WinogradPanels;
            return unsafe { crate::winograd::conv3x3_split(x, w, bias, g, y, panels) };
        }
        _ => unreachable!("forward_channel_vectors: {algo:?} is not a channel-vector plan"),
    };
    let inp = JitInput {
        x: x.as_ptr(),
        c: g.c_in,
        h: g.h,
        w: g.w,
        kh: g.kh,
        kw: g.kw,
        pad: g.pad,
        stride: g.stride,
    };
    // SAFETY: callers check channel_level (the CPU supports level); x is n x c_in x h x w;
    // w describes c_out x k; y is n x c_out x oh ow.
    unsafe {
        shift_gemm_t(
            level,
            g.c_out,
            g.k_len(),
            w,
            &inp,
            g.n,
            bias,
            y.as_mut_ptr(),
            crate::gemm_avx512::STREAM_MIN_BYTES,
        )
    };
}

/// True when the input gradient of `g` is a forward convolution of `gy`
/// ([`flipped_geometry`]): stride 1, a square kernel over 1x1, padding below the kernel.
pub(crate) fn is_flippable(g: &Conv2dGeom) -> bool {
    g.stride == 1 && g.kh == g.kw && g.pad < g.kh && !g.is_pointwise()
}

/// The forward convolution whose output is the stride-1 input gradient of `g`: over `gy`
/// (`c_out` channels, the output's size) with the flipped, channel-transposed kernel and
/// padding `kh - 1 - pad`.
pub(crate) fn flipped_geometry(g: &Conv2dGeom) -> Conv2dGeom {
    Conv2dGeom {
        n: g.n,
        c_in: g.c_out,
        h: g.out_h(),
        w: g.out_w(),
        c_out: g.c_in,
        kh: g.kh,
        kw: g.kw,
        stride: 1,
        pad: g.kh.saturating_sub(1 + g.pad),
    }
}

/// How a convolution call is computed ([`conv2d_algorithm`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvAlgorithm {
    /// The direct sum over the kernel's taps (im2col, channel-vector or row-pointer products).
    Direct,
    /// Winograd's F(2x2, 3x3): 2.25x fewer multiplications than the direct sum, so GFLOP/s
    /// computed from the direct count are effective rates, not the machine's.
    WinogradF2x2,
}

impl ConvAlgorithm {
    /// A short name for reports: `direct` or `winograd_f2x2_3x3`.
    pub fn name(self) -> &'static str {
        match self {
            ConvAlgorithm::Direct => "direct",
            ConvAlgorithm::WinogradF2x2 => "winograd_f2x2_3x3",
        }
    }
}

/// A convolution call's direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ConvDirection {
    /// [`conv2d_forward`].
    Forward,
    /// [`conv2d_backward_input`].
    BackwardInput,
    /// [`conv2d_backward_weight`].
    BackwardWeight,
}

/// The algorithm by which `conv2d_*::<T>` computes `g` in direction `dir` on this CPU (the
/// same decisions the calls make).
pub fn conv2d_algorithm<T: Float>(g: &Conv2dGeom, dir: ConvDirection) -> ConvAlgorithm {
    if crate::plan::choose::<T>(g, dir).is_winograd() {
        ConvAlgorithm::WinogradF2x2
    } else {
        ConvAlgorithm::Direct
    }
}

/// Output columns from which a block of one image's columns pays for its own packing of the
/// weights in [`forward_images`]. A/B (pairs in the furrow binary, both orders, against the
/// group buffer): 0.61-0.82x the time on the 64->128 32x40 (160-column blocks) and 56x80
/// (560) 1x1 stride-2 forwards, 0.94x on the 128->256 28x40 one (140); 0.69-1.0x on the
/// 128->256 16x20 one (40); 1.26x on the 256->512 14x20 one (35), 1.5-1.9x on the 8x10 one (10).
/// (With the buffer's zero fill and beta 1 gone too, both orders: 0.63-0.89x the time on
/// the three wide layers, 0.81-0.96x on the three narrow ones, which keep the buffer.)
const IMAGE_BLOCK_MIN_COLUMNS: usize = 64;

/// Parts per image for [`forward_images`], when it takes the group `g` of `nb` images of
/// `l` output pixels: on matrixmultiply, with blocks of at least
/// [`IMAGE_BLOCK_MIN_COLUMNS`] columns. The parts deal out evenly between the threads (5
/// images on 2 threads: 10 halves).
fn image_parts<T: Float>(g: &Conv2dGeom, nb: usize, l: usize) -> Option<usize> {
    if !crate::gemm::is_portable::<T>() || nb == 0 {
        return None;
    }
    let threads = rayon::current_num_threads();
    let one = crate::gemm::runs_on_one_thread(g.c_out, g.k_len(), nb * l);
    let parts = if one { 1 } else { threads / gcd(nb, threads) };
    (l.div_ceil(parts) >= IMAGE_BLOCK_MIN_COLUMNS).then_some(parts)
}

/// `y = beta y + w cols` for a group of `nb` images of `l` output pixels (`cols` is
/// `[k, nb l]`, `y` the group's NCHW output) in `parts` blocks of columns per image, on
/// matrixmultiply: each image's columns are a strided view of `cols` and its output a plain
/// `[c_out, l]` matrix, so each block is multiplied straight into `y`, where the product
/// went to a group buffer (zero filled, for a product with beta 1) and was copied out image
/// by image.
fn forward_images<T: Float>(
    w: &[T],
    w_trans: bool,
    cols: &[T],
    (nb, l, parts): (usize, usize, usize),
    g: &Conv2dGeom,
    beta: T,
    y: &mut [T],
) {
    let (m, k) = (g.c_out, g.k_len());
    assert!(
        w.len() >= m * k && cols.len() >= k * nb * l && y.len() >= nb * m * l,
        "forward_images: buffers too small for {nb} images of {g:?}"
    );
    let width = l.div_ceil(parts);
    let (rsa, csa) = if w_trans {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (wp, cp, yp) = (
        w.as_ptr() as usize,
        cols.as_ptr() as usize,
        y.as_mut_ptr() as usize,
    );
    let block = |blk: usize| {
        let (b, j0) = (blk / parts, (blk % parts) * width);
        let n = width.min(l.saturating_sub(j0));
        if n == 0 {
            return;
        }
        // SAFETY: columns b l + j0 .. + n of cols (row stride nb l) and of image b's output
        // (row stride l) exist (asserted above); blocks write disjoint parts of y.
        unsafe {
            T::gemm_raw(
                m,
                k,
                n,
                T::ONE,
                wp as *const T,
                rsa,
                csa,
                (cp as *const T).add(b * l + j0),
                (nb * l) as isize,
                1,
                beta,
                (yp as *mut T).add(b * m * l + j0),
                l as isize,
                1,
            )
        };
    };
    if crate::gemm::runs_on_one_thread(m, k, nb * l) {
        (0..nb * parts).for_each(block);
    } else {
        (0..nb * parts).into_par_iter().for_each(block);
    }
}

/// Greatest common divisor.
fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}
/// `y[b, c, ..] = bias[c]` over the `l`-pixel planes of NCHW `y`.
fn init_nchw<T: Float>(y: &mut [T], l: usize, bias: Option<&[T]>) {
    if let Some(b) = bias {
        y.chunks_mut(l)
            .enumerate()
            .for_each(|(p, r)| r.fill(b[p % b.len()]));
    }
}

/// `y[n,c_out,oh,ow] = conv(x[n,c_in,h,w], w[c_out,c_in,kh,kw]) + bias[c_out]`; overwrites `y`.
pub fn conv2d_forward<T: Float>(x: &[T], w: &[T], bias: Option<&[T]>, g: &Conv2dGeom, y: &mut [T]) {
    g.check("conv2d_forward");
    assert_eq!(
        x.len(),
        g.x_len(),
        "conv2d_forward: x has {} elements, geometry {g:?}",
        x.len()
    );
    assert_eq!(
        w.len(),
        g.w_len(),
        "conv2d_forward: w has {} elements, geometry {g:?}",
        w.len()
    );
    assert_eq!(
        y.len(),
        g.y_len(),
        "conv2d_forward: y has {} elements, geometry {g:?}",
        y.len()
    );
    if let Some(b) = bias {
        assert_eq!(
            b.len(),
            g.c_out,
            "conv2d_forward: bias has {} elements, c_out {}",
            b.len(),
            g.c_out
        );
    }
    forward_by(
        crate::plan::choose::<T>(g, ConvDirection::Forward),
        x,
        w,
        false,
        bias,
        g,
        y,
    );
}

/// [`conv2d_forward`] by the plan `algo` (one [`crate::plan::candidates`] offers for `g`),
/// with the weight matrix `[c_out, c_in kh kw]` given either as is or transposed (`w_trans`:
/// stored as `[c_in kh kw, c_out]`). Sizes are checked by the callers.
pub(crate) fn forward_by<T: Float>(
    algo: Algo,
    x: &[T],
    w: &[T],
    w_trans: bool,
    bias: Option<&[T]>,
    g: &Conv2dGeom,
    y: &mut [T],
) {
    let l = g.out_h() * g.out_w();
    let (k, hw) = (g.k_len(), g.h * g.w);
    if y.is_empty() {
        return;
    }
    // Fills each channel's row of `row` outputs with its bias (the products then add, beta
    // 1); without a bias they overwrite (beta 0) and nothing is filled.
    let init = |m: &mut [T], row: usize| {
        if let Some(b) = bias {
            m.chunks_mut(row).zip(b).for_each(|(r, v)| r.fill(*v));
        }
    };
    let implicit = matches!(algo, Algo::ShiftedGemm | Algo::ShiftedInPlace);
    if algo.is_channel_vector_forward() {
        let src = if w_trans {
            WeightSrc::Mat {
                ptr: as_f32(w).as_ptr(),
                rs: 1,
                cs: g.c_out as isize,
            }
        } else {
            WeightSrc::Mat {
                ptr: as_f32(w).as_ptr(),
                rs: k as isize,
                cs: 1,
            }
        };
        let (x, y) = (as_f32(x), as_f32_mut(y));
        return forward_channel_vectors(algo, x, src, bias.map(as_f32), g, y);
    }
    let nbmax = g.group();
    // The in-place product writes NCHW output directly: no group buffer to take.
    let in_place = algo == Algo::ShiftedInPlace;
    // Groups of images written straight into the NCHW output (no group buffer either).
    let direct = implicit && nbmax * l >= 2 * g.c_out;
    let (mut cols, mut tmp) = if in_place || direct {
        Default::default()
    } else {
        group_scratch::<T>(g, implicit, nbmax, k, l)
    };
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let xs = &x[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw];
        let ys = &mut y[b0 * g.c_out * l..(b0 + nb) * g.c_out * l];
        if implicit {
            // The im2col matrix as exact runs of a padded copy (packing is plain copies).
            let sh = Shifted::new(as_f32(xs), nb, g, Level::Avx512);
            if in_place || (nb > 1 && direct) {
                // Written straight into the NCHW output (no group buffer).
                let beta = if bias.is_some() {
                    init_nchw(ys, l, bias);
                    1.0
                } else {
                    0.0
                };
                let (rsa, csa) = if w_trans {
                    (1, g.c_out as isize)
                } else {
                    (k as isize, 1)
                };
                let (wp, yp) = (as_f32(w).as_ptr(), as_f32_mut(ys).as_mut_ptr());
                if in_place {
                    // Read in place.
                    let crate::gemm_avx512::BSrc::Shift(v) = sh.exact_view(g, false) else {
                        unreachable!("exact_view(false) is a Shift view")
                    };
                    // SAFETY: fast_f32 checked (T is f32, AVX-512 present); the view covers
                    // k rows over nb images of the copy, whose slack covers the tiles'
                    // overreach; w is c_out x k (or its transpose), ys is nb x c_out x l.
                    unsafe {
                        crate::shift_gemm::shift_gemm(
                            g.c_out,
                            k,
                            wp,
                            rsa,
                            csa,
                            &v,
                            nb,
                            beta,
                            yp,
                            (l, g.c_out * l),
                        )
                    };
                } else {
                    // Packed, each thread's columns cut at image ends (the group buffer's
                    // copy-out was 11 % of the 128x160 stem's forward; A/B +15 % there).
                    // SAFETY: fast_f32 checked; the view covers k rows and the nb * l
                    // columns of the copy of xs's nb whole images; ys is nb x c_out x l.
                    unsafe {
                        crate::gemm_avx512::sgemm_src_images(
                            g.c_out,
                            k,
                            (nb, l),
                            wp,
                            rsa,
                            csa,
                            &sh.exact_view(g, false),
                            beta,
                            yp,
                            crate::gemm_avx512::STREAM_MIN_BYTES,
                        )
                    };
                }
                b0 += nb;
                continue;
            }
            let t = if nb == 1 {
                &mut *ys
            } else {
                &mut tmp[..g.c_out * nb * l]
            };
            // Without a bias the product overwrites (beta 0): no fill, no read of the output.
            let beta = if bias.is_some() {
                init(t, nb * l);
                1.0
            } else {
                0.0
            };
            // SAFETY: fast_f32 checked; the view covers k rows and the nb * l columns of the
            // copy of xs's nb whole images.
            unsafe {
                gemm_view(
                    (g.c_out, k, nb * l),
                    w,
                    w_trans,
                    sh.exact_view(g, false),
                    beta,
                    t,
                )
            };
            if nb > 1 {
                unpack_group(&tmp[..g.c_out * nb * l], nb, g.c_out, l, ys);
            }
            b0 += nb;
            continue;
        }
        let cols_ref: &[T] = if g.is_pointwise() {
            xs
        } else {
            im2col(xs, nb, g, &mut cols[..k * nb * l]);
            &cols[..k * nb * l]
        };
        // Without a bias the product overwrites (beta 0): no fill, no read of the output.
        let beta = if bias.is_some() { T::ONE } else { T::ZERO };
        if let Some(parts) = image_parts::<T>(g, nb, l) {
            init_nchw(ys, l, bias);
            forward_images(w, w_trans, cols_ref, (nb, l, parts), g, beta, ys);
        } else if nb == 1 {
            init_nchw(ys, l, bias);
            gemm(g.c_out, k, l, T::ONE, w, w_trans, cols_ref, false, beta, ys);
        } else {
            let t = &mut tmp[..g.c_out * nb * l];
            init(t, nb * l);
            gemm(
                g.c_out,
                k,
                nb * l,
                T::ONE,
                w,
                w_trans,
                cols_ref,
                false,
                beta,
                t,
            );
            unpack_group(t, nb, g.c_out, l, ys);
        }
        b0 += nb;
    }
    crate::scratch::give_any(cols);
    crate::scratch::give_any(tmp);
}

/// Rows `ci0..ci0 + rows` of the flipped, channel-transposed weights:
/// `dst[(ci - ci0) * c_out kk + co * kk + t] = w[(co * c_in + ci) * kk + kk - 1 - t]`, one
/// masked load, lane reversal and store per `(co, ci)` block (kernels up to 4x4; larger ones
/// are copied element by element).
///
/// For each `co` the rows' blocks are one contiguous stretch of `w`: reading one row at a
/// time would stride by `c_in kk` floats, which for 768 channels maps every read to four L1
/// sets (15 % of a small-map input gradient's time in conflict misses).
///
/// # Safety
/// AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn flip_rows_f32(
    w: &[f32],
    (c_out, c_in, kk): (usize, usize, usize),
    (ci0, rows): (usize, usize),
    dst: &mut [std::mem::MaybeUninit<f32>],
) {
    unsafe {
        use std::arch::x86_64::*;
        let row = c_out * kk;
        assert!(
            w.len() >= c_out * c_in * kk && dst.len() >= rows * row && ci0 + rows <= c_in,
            "flip_rows_f32: buffers too small"
        );
        let d = dst.as_mut_ptr() as *mut f32;
        if kk > 16 {
            for co in 0..c_out {
                for r in 0..rows {
                    let src = &w[(co * c_in + ci0 + r) * kk..][..kk];
                    for (t, v) in src.iter().rev().enumerate() {
                        *d.add(r * row + co * kk + t) = *v;
                    }
                }
            }
            return;
        }
        // Lane j takes source lane kk - 1 - j.
        let rev: [i32; 16] = std::array::from_fn(|j| (kk as i32 - 1 - j as i32).max(0));
        let rev = _mm512_loadu_si512(rev.as_ptr() as *const _);
        let m = ((1u32 << kk) - 1) as __mmask16;
        for co in 0..c_out {
            let src = w.as_ptr().add((co * c_in + ci0) * kk);
            for r in 0..rows {
                let v = _mm512_maskz_loadu_ps(m, src.add(r * kk));
                _mm512_mask_storeu_ps(d.add(r * row + co * kk), m, _mm512_permutexvar_ps(rev, v));
            }
        }
    }
}

/// # Safety
/// Never sound to call: it exists only so that the callers compile off x86-64.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn flip_rows_f32(
    _: &[f32],
    _: (usize, usize, usize),
    _: (usize, usize),
    _: &mut [std::mem::MaybeUninit<f32>],
) {
    unreachable!("flip_rows_f32 without AVX-512")
}

/// Input-gradient geometry of one phase `(py, px)` of the padded input (see
/// [`backward_input_phased`]): tap counts and the valid phase rows and columns.
pub(crate) struct Phase {
    py: usize,
    px: usize,
    /// Taps `ki = py + s t` (`t < taps_y`) and `kj = px + s u` (`u < taps_x`).
    pub(crate) taps_y: usize,
    pub(crate) taps_x: usize,
    /// Phase rows `qy0..qy1` and columns `qx0..qx1` that land inside the input.
    qy: (usize, usize),
    pub(crate) qx: (usize, usize),
}

impl Phase {
    pub(crate) fn all(g: &Conv2dGeom) -> Vec<Phase> {
        let s = g.stride;
        let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
        let mut v = Vec::with_capacity(s * s);
        for py in 0..s {
            for px in 0..s {
                v.push(Phase {
                    py,
                    px,
                    taps_y: g.kh.saturating_sub(py).div_ceil(s),
                    taps_x: g.kw.saturating_sub(px).div_ceil(s),
                    // Padded row s qy + py is input row s qy + py - pad.
                    qy: valid_range(hq, g.h, s, py, g.pad),
                    qx: valid_range(wq, g.w, s, px, g.pad),
                });
            }
        }
        v
    }
}

/// Left/top padding and pitch of the padded gradient of [`backward_input_phased`].
pub(crate) fn phased_dims(g: &Conv2dGeom) -> (usize, usize, usize, usize) {
    let s = g.stride;
    let (ty, tx) = (g.kh.div_ceil(s), g.kw.div_ceil(s));
    let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
    let hg = ty - 1 + g.out_h().max(hq);
    let wg = tx - 1 + g.out_w().max(wq);
    (ty - 1, tx - 1, hg, wg)
}

/// [`conv2d_backward_input`] for strided convolutions, as `stride^2` stride-1 products.
///
/// Input pixel `(iy, ix)` with `iy + pad = s qy + py`, `ix + pad = s qx + px` collects
/// `gy[co, qy - t, qx - u] w[co, ci, py + s t, px + s u]`: for each phase `(py, px)` a
/// correlation of `gy` with that phase's taps, i.e. a product of the phase's weights
/// `[c_in, c_out taps]` with a shifted view of a zero-padded `gy` (as in [`Shifted`]; the
/// rows of the view are `(co, t, u)`). Each input pixel is in exactly one phase, so the
/// phases' results are scattered into `gx` with no accumulation (no col2im).
fn backward_input_phased<T: Float>(gy: &[T], w: &[T], g: &Conv2dGeom, gx: &mut [T]) {
    let (gy, w, gx) = (as_f32(gy), as_f32(w), as_f32_mut(gx));
    let s = g.stride;
    let (oh, ow) = (g.out_h(), g.out_w());
    let (ly, lx, hg, wg) = phased_dims(g);
    let (l, hw, pg) = (oh * ow, g.h * g.w, hg * wg);
    let kk = g.kh * g.kw;
    // gy zero padded: [n, c_out, hg, wg], gy[oy, ox] at (ly + oy, lx + ox), then slack.
    let slack = wg + 16;
    let mut gyp = crate::scratch::take(g.n * g.c_out * pg + slack);
    {
        let (planes, tail) = gyp.split_at_mut(g.n * g.c_out * pg);
        tail.fill(0.0);
        planes
            .par_chunks_mut(pg)
            .zip(gy.par_chunks(l))
            .for_each(|(d, src)| {
                d[..ly * wg].fill(0.0);
                d[(ly + oh) * wg..].fill(0.0);
                for (dr, sr) in d[ly * wg..(ly + oh) * wg]
                    .chunks_exact_mut(wg)
                    .zip(src.chunks_exact(ow))
                {
                    dr[..lx].fill(0.0);
                    dr[lx..lx + ow].copy_from_slice(sr);
                    dr[lx + ow..].fill(0.0);
                }
            });
    }
    // Per phase with taps: its weights [c_in, (co, t, u)], view row offsets and valid
    // columns (phases no tap reaches get zeros).
    struct Prod {
        ph: Phase,
        wp: Vec<f32>,
        offs: Vec<usize>,
        valid: usize,
        img_cols: usize,
    }
    let mut prods = Vec::new();
    for ph in Phase::all(g) {
        let (qy0, qy1) = ph.qy;
        let (qx0, qx1) = ph.qx;
        if qy0 >= qy1 || qx0 >= qx1 {
            continue;
        }
        let taps = ph.taps_y * ph.taps_x;
        if taps == 0 {
            // No tap reaches this phase: its pixels get no gradient.
            gx.par_chunks_mut(hw).for_each(|plane| {
                for qy in qy0..qy1 {
                    let iy = s * qy + ph.py - g.pad;
                    for qx in qx0..qx1 {
                        plane[iy * g.w + s * qx + ph.px - g.pad] = 0.0;
                    }
                }
            });
            continue;
        }
        // Phase weights [c_in, (co, t, u)].
        let k = g.c_out * taps;
        let mut wp = vec![0.0f32; g.c_in * k];
        wp.par_chunks_mut(k).enumerate().for_each(|(ci, row)| {
            for co in 0..g.c_out {
                for t in 0..ph.taps_y {
                    for u in 0..ph.taps_x {
                        let (ki, kj) = (ph.py + s * t, ph.px + s * u);
                        row[(co * ph.taps_y + t) * ph.taps_x + u] =
                            w[(co * g.c_in + ci) * kk + ki * g.kw + kj];
                    }
                }
            }
        });
        // Row (co, t, u) reads padded gy at (qy - t + ly, qx - u + lx), from qy0, qx0 on.
        let mut offs = Vec::with_capacity(k);
        for co in 0..g.c_out {
            for t in 0..ph.taps_y {
                for u in 0..ph.taps_x {
                    offs.push(co * pg + (qy0 + ly - t) * wg + qx0 + lx - u);
                }
            }
        }
        // Exact columns: each phase row's valid qx0..qx1 of the wg-wide padded row.
        let valid = qx1 - qx0;
        prods.push(Prod {
            img_cols: (qy1 - qy0) * valid,
            ph,
            wp,
            offs,
            valid,
        });
    }
    // Stride 2 with all four phases computed: every input row interleaves two phase rows,
    // written in one pass of paired stores (the element-wise strided scatter below was
    // 14 % of the 56x80 layer's time).
    let paired = s == 2 && prods.len() == 4;
    let most_cols = prods.iter().map(|p| p.img_cols).max().unwrap_or(1);
    let nbmax = (COLS_BUDGET / (g.c_in * most_cols).max(1)).clamp(1, g.n);
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let mut wides = Vec::with_capacity(prods.len());
        for pr in &prods {
            let v = crate::gemm_avx512::ShiftView {
                // SAFETY (pointer arithmetic): image b0 lies inside gyp.
                x: unsafe { gyp.as_ptr().add(b0 * g.c_out * pg) },
                offs: pr.offs.as_ptr(),
                rows: pr.offs.len(),
                img_cols: pr.img_cols,
                img_stride: g.c_out * pg,
                row_len: pr.valid,
                pitch: wg,
            };
            // SAFETY: fast_f32 holds (phased_ok); every row of the view over nb images stays
            // inside gyp (rows below qy1 + ly < hg, the slack covers the last row's spill).
            let wide = unsafe {
                wide_product(
                    (g.c_in, pr.offs.len(), nb * pr.img_cols),
                    &pr.wp,
                    false,
                    crate::gemm_avx512::BSrc::Shift(v),
                )
            };
            if !paired {
                let (ph, valid, img_cols) = (&pr.ph, pr.valid, pr.img_cols);
                let wref = &wide;
                gx[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw]
                    .par_chunks_mut(hw)
                    .enumerate()
                    .for_each(|(p, plane)| {
                        let (b, ci) = (p / g.c_in, p % g.c_in);
                        let src = &wref[(ci * nb + b) * img_cols..][..img_cols];
                        for (r, sr) in src.chunks_exact(valid).enumerate() {
                            let iy = s * (ph.qy.0 + r) + ph.py - g.pad;
                            let ix0 = s * ph.qx.0 + ph.px - g.pad;
                            let dst = &mut plane[iy * g.w..][..g.w];
                            for (q, v) in sr.iter().enumerate() {
                                dst[ix0 + s * q] = *v;
                            }
                        }
                    });
                crate::scratch::give(wide);
            } else {
                wides.push(wide);
            }
        }
        if paired {
            // Phase (py, px) is prods[2 py + px] (Phase::all's order, none skipped).
            let (prods, wides) = (&prods, &wides);
            gx[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw]
                .par_chunks_mut(hw)
                .enumerate()
                .for_each(|(p, plane)| {
                    let (b, ci) = (p / g.c_in, p % g.c_in);
                    for (iy, row) in plane.chunks_exact_mut(g.w).enumerate() {
                        let (py, qy) = ((iy + g.pad) % 2, (iy + g.pad) / 2);
                        // Column 2i is phase pad % 2's first valid column plus i, column
                        // 2i + 1 the other phase's (see col2im_strided).
                        let part = |px: usize| {
                            let pr = &prods[2 * py + px];
                            let start = (ci * nb + b) * pr.img_cols + (qy - pr.ph.qy.0) * pr.valid;
                            &wides[2 * py + px][start..start + pr.valid]
                        };
                        interleave2(row, part(g.pad % 2), part((g.pad + 1) % 2));
                    }
                });
        }
        for wide in wides {
            crate::scratch::give(wide);
        }
        b0 += nb;
    }
    crate::scratch::give(gyp);
}

/// Rows of the flipped weights built per task (see [`flip_rows_f32`]).
const FLIP_ROWS: usize = 16;

/// `gx = d<gy, conv(x,w)>/dx` (a transposed convolution); overwrites `gx` `[n,c_in,h,w]`.
pub fn conv2d_backward_input<T: Float>(gy: &[T], w: &[T], g: &Conv2dGeom, gx: &mut [T]) {
    g.check("conv2d_backward_input");
    assert_eq!(
        gy.len(),
        g.y_len(),
        "conv2d_backward_input: gy has {} elements, geometry {g:?}",
        gy.len()
    );
    assert_eq!(
        w.len(),
        g.w_len(),
        "conv2d_backward_input: w has {} elements, geometry {g:?}",
        w.len()
    );
    assert_eq!(
        gx.len(),
        g.x_len(),
        "conv2d_backward_input: gx has {} elements, geometry {g:?}",
        gx.len()
    );
    if gx.is_empty() {
        return;
    }
    if g.out_h() * g.out_w() == 0 || g.c_out == 0 {
        gx.fill(T::ZERO);
        return;
    }
    let algo = crate::plan::choose::<T>(g, ConvDirection::BackwardInput);
    backward_input_by(algo, gy, w, g, gx)
}

/// [`conv2d_backward_input`] by the plan `algo` (one [`crate::plan::candidates`] offers for
/// `g`); sizes checked by the caller, `gx` not empty, some output.
pub(crate) fn backward_input_by<T: Float>(
    algo: Algo,
    gy: &[T],
    w: &[T],
    g: &Conv2dGeom,
    gx: &mut [T],
) {
    let l = g.out_h() * g.out_w();
    let (k, hw) = (g.k_len(), g.h * g.w);
    if algo == Algo::Phased {
        return backward_input_phased(gy, w, g, gx);
    }
    #[cfg(target_arch = "x86_64")]
    if algo == Algo::WinogradS2Input {
        // SAFETY: the planner offers it only for f32 3x3 stride-2 padding-1 geometries with
        // AVX2 and FMA supported; the sizes were checked by the caller.
        unsafe {
            crate::winograd::conv3x3_s2_input_gradient(as_f32(gy), as_f32(w), g, as_f32_mut(gx))
        };
        return;
    }
    // Stride 1: the transposed convolution is a forward convolution of gy with the spatially
    // flipped, channel-transposed kernel and padding kh - 1 - pad (no col2im).
    let gt = flipped_geometry(g);
    let kk = g.kh * g.kw;
    if algo.is_channel_vector_forward() {
        debug_assert_eq!((gt.out_h(), gt.out_w()), (g.h, g.w));
        // The channel-vector product packs its panels straight from w, flipping and
        // transposing on the way: no flipped copy of the weights, which is why the tiny
        // maps take this path too. A/B (pair medians of the time) against the flipped copy
        // on the channel-vector product: 0.90-0.97 at 8x10-16x20, 0.98-1.01 elsewhere;
        // against col2im on the 4x5 map 0.71-0.75, on the 7x10 one 0.92-0.98.
        let src = WeightSrc::Flipped {
            ptr: as_f32(w).as_ptr(),
            m: g.c_in,
            kk,
        };
        return forward_channel_vectors(algo, as_f32(gy), src, None, &gt, as_f32_mut(gx));
    }
    if let Some(inner) = algo.flipped_forward() {
        // The forward convolution's weight matrix is wt[ci, (co, t)] = w[co, ci, kk-1-t]
        // (channels transposed, both spatial flips at once). On the f32 path it is built as
        // is (row-major: each (co, ci) block of kk taps reversed in registers; the gemm packs
        // it with register transposes); elsewhere as its transpose wtt[(co, t), ci] (each
        // co block a local [c_in, kk] -> [kk, c_in] transpose of contiguous memory), which
        // the product reads as a transposed left operand.
        let fast = fast_f32::<T>();
        // Every element is written below, so the buffer skips the zero fill.
        let mut wtt: Vec<T> = Vec::with_capacity(w.len());
        if fast {
            wtt.spare_capacity_mut()
                .par_chunks_mut(FLIP_ROWS * kk * g.c_out)
                .enumerate()
                .for_each(|(blk, dst)| {
                    let ci0 = blk * FLIP_ROWS;
                    let rows = FLIP_ROWS.min(g.c_in - ci0);
                    // SAFETY: T is f32 (fast_f32), AVX-512 detected; w holds c_out c_in kk
                    // elements and dst rows c_out kk.
                    unsafe {
                        flip_rows_f32(
                            as_f32(w),
                            (g.c_out, g.c_in, kk),
                            (ci0, rows),
                            &mut *(dst as *mut [std::mem::MaybeUninit<T>]
                                as *mut [std::mem::MaybeUninit<f32>]),
                        )
                    }
                });
        } else {
            wtt.spare_capacity_mut()
                .par_chunks_mut(kk * g.c_in)
                .enumerate()
                .for_each(|(co, dst)| {
                    let src = &w[co * g.c_in * kk..][..g.c_in * kk];
                    // Contiguous reads, kk contiguous write streams.
                    for (ci, blk) in src.chunks_exact(kk).enumerate() {
                        for (t, v) in blk.iter().rev().enumerate() {
                            dst[t * g.c_in + ci].write(*v);
                        }
                    }
                });
        }
        // SAFETY: the chunks cover all w.len() elements (c_in rows of c_out kk, or c_out
        // blocks of kk c_in), and each writes every one of its positions exactly once.
        unsafe { wtt.set_len(w.len()) };
        forward_by(inner, gy, &wtt, !fast, None, &gt, gx);
        return;
    }
    let nbmax = g.group();
    // Few output pixels, many (ci, tap) rows: the product runs transposed (below); on
    // matrixmultiply by blocks of input channels with their own buffers, so no column
    // matrix is taken (every group, at most nbmax images, is then transposed too).
    let transposed = |nb: usize| 16 * nb * l <= k;
    let by_channels = crate::gemm::is_portable::<T>() && transposed(nbmax);
    let (mut cols, mut tmp) = group_scratch::<T>(g, by_channels, nbmax, k, l);
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let gys = &gy[b0 * g.c_out * l..(b0 + nb) * g.c_out * l];
        let gxs = &mut gx[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw];
        let a: &[T] = if nb == 1 {
            gys
        } else {
            pack_group(gys, nb, g.c_out, l, &mut tmp[..g.c_out * nb * l]);
            &tmp[..g.c_out * nb * l]
        };
        if g.is_pointwise() {
            gemm(k, g.c_out, l, T::ONE, w, true, a, false, T::ZERO, gxs);
        } else if transposed(nb) {
            // Few output pixels, many (ci, tap) rows (the 4x5 maps): the product
            // transposed, so that its short side is the row count (whole register
            // panels of columns, the small gy operand packed once) and col2im reads
            // rows of taps. A/B: +10-15 % at 4x5; at a ratio of 3-13 (16x20 stride 2,
            // 7x10) it lost 5-7 %.
            if crate::gemm::is_portable::<T>() {
                transposed_input_gradient_by_channels(a, w, nb, g, gxs);
            } else {
                let c = &mut cols[..k * nb * l];
                gemm(nb * l, g.c_out, k, T::ONE, a, true, w, false, T::ZERO, c);
                col2im_t(c, nb, g, gxs);
            }
        } else {
            let c = &mut cols[..k * nb * l];
            gemm(k, g.c_out, nb * l, T::ONE, w, true, a, false, T::ZERO, c);
            col2im(c, nb, g, gxs);
        }
        b0 += nb;
    }
    crate::scratch::give_any(cols);
    crate::scratch::give_any(tmp);
}

/// Input-channel blocks per thread of [`transposed_input_gradient_by_channels`]: two, so
/// that each block's tap matrix (460 KB for the 256->512 8x10 stride-2 layer with one) stays
/// in L2, and both threads get equal shares (three blocks on two threads ran 1.3x slower).
const TRANSPOSED_BLOCKS_PER_THREAD: usize = 2;

/// The transposed product of [`conv2d_backward_input`] (`a` is `gy` as `[c_out, nb oh ow]`)
/// and its col2im, one block of input channels per task: each task multiplies out the taps
/// of its channels (`[nb oh ow, block kh kw]`) and sums them into their planes while they
/// are still in its cache, where the whole product first went to memory, and after a
/// barrier came back for col2im (A/B, pairs in the furrow binary, both orders: 0.92-0.97x
/// the time on the 256->512 8x10 stride-2 layer, the only net layer on this path).
fn transposed_input_gradient_by_channels<T: Float>(
    a: &[T],
    w: &[T],
    nb: usize,
    g: &Conv2dGeom,
    gx: &mut [T],
) {
    let ch = g
        .c_in
        .div_ceil(TRANSPOSED_BLOCKS_PER_THREAD * rayon::current_num_threads());
    let (oh, ow) = (g.out_h(), g.out_w());
    let (l, hw, kk, k) = (oh * ow, g.h * g.w, g.kh * g.kw, g.k_len());
    let rows = nb * l;
    assert!(a.len() >= rows * g.c_out && w.len() >= g.c_out * k && gx.len() >= nb * g.c_in * hw);
    let (ys, xs) = tap_ranges(g);
    let gxp = gx.as_mut_ptr() as usize;
    (0..g.c_in.div_ceil(ch)).into_par_iter().for_each(|c| {
        let ci0 = c * ch;
        let nc = ch.min(g.c_in - ci0);
        let cols = nc * kk;
        let mut buf = crate::scratch::take_any::<T>(rows * cols);
        // SAFETY: a is [c_out, rows], w [c_out, k] with columns ci0 kk.. ci0 kk + cols, buf
        // rows x cols; lengths asserted above.
        unsafe {
            T::gemm_raw(
                rows,
                g.c_out,
                cols,
                T::ONE,
                a.as_ptr(),
                1,
                rows as isize,
                w.as_ptr().add(ci0 * kk),
                k as isize,
                1,
                T::ZERO,
                buf.as_mut_ptr(),
                cols as isize,
                1,
            )
        };
        for b in 0..nb {
            for ci in ci0..ci0 + nc {
                // SAFETY: plane (b, ci) of gx, written by this task only (its channels).
                let plane = unsafe {
                    std::slice::from_raw_parts_mut((gxp as *mut T).add((b * g.c_in + ci) * hw), hw)
                };
                col2im_t_plane(&buf, (cols, (ci - ci0) * kk), b * l, g, (&ys, &xs), plane);
            }
        }
        crate::scratch::give_any(buf);
    });
}

/// Output channels up to which a 1x1 weight gradient is computed as dot products (a gemm
/// with so few rows wastes most of its micro-kernel; the keypoint head has 3).
pub(crate) const FEW_OUTPUTS: usize = 8;

/// [`conv2d_backward_weight`] for pointwise convolutions with at most [`FEW_OUTPUTS`] output
/// channels: `gw[co, ci] = sum_{b, p} gy[b, co, p] x[b, ci, p]`, one input channel per task,
/// reading each input plane once (`gw` already zero).
fn backward_weight_few_outputs<T: Float>(x: &[T], gy: &[T], g: &Conv2dGeom, gw: &mut [T]) {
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

/// `gw = d<gy, conv(x,w)>/dw`; overwrites `gw` `[c_out,c_in,kh,kw]` (summed over the batch).
pub fn conv2d_backward_weight<T: Float>(x: &[T], gy: &[T], g: &Conv2dGeom, gw: &mut [T]) {
    g.check("conv2d_backward_weight");
    assert_eq!(
        x.len(),
        g.x_len(),
        "conv2d_backward_weight: x has {} elements, geometry {g:?}",
        x.len()
    );
    assert_eq!(
        gy.len(),
        g.y_len(),
        "conv2d_backward_weight: gy has {} elements, geometry {g:?}",
        gy.len()
    );
    assert_eq!(
        gw.len(),
        g.w_len(),
        "conv2d_backward_weight: gw has {} elements, geometry {g:?}",
        gw.len()
    );
    if gw.is_empty() || g.out_h() * g.out_w() == 0 || g.n == 0 {
        gw.fill(T::ZERO);
        return;
    }
    let algo = crate::plan::choose::<T>(g, ConvDirection::BackwardWeight);
    backward_weight_by(algo, x, gy, g, gw)
}

/// [`conv2d_backward_weight`] by the plan `algo` (one [`crate::plan::candidates`] offers for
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
        Algo::WinogradFused
        | Algo::WinogradByPositions
        | Algo::WinogradTilesKernel
        | Algo::WinogradTilesMatmul => {
            use crate::winograd::Products;
            let products = match algo {
                Algo::WinogradFused => Products::Fused,
                Algo::WinogradByPositions => Products::ByPositions,
                Algo::WinogradTilesKernel => Products::TilesOnKernel,
                _ => Products::TilesOnMatmul,
            };
            // SAFETY: the planner offers it only for f32 3x3 stride-1 padding-1 geometries
            // with AVX2 and FMA supported; the slices hold what g describes (checked by the
            // caller).
            return unsafe {
                crate::winograd::weight_gradient_by(
                    as_f32(x),
                    as_f32(gy),
                    g,
                    as_f32_mut(gw),
                    products,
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
            // few columns) that gathering the packed panels from xs directly costs less
            // (ab-tested on the 8x10 and 16x20 stride-2 layers).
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

/// Output pixels per im2col chunk of [`backward_weight_chunked`]. (A/B against whole-group
/// im2col on a 2-core EPYC: with chunks of 14-113 pixels, 65536 floats, the deep layers ran
/// 1.2-3x slower; 256 and 1024 pixels gave the same gains on the wide maps.)
const WGRAD_CHUNK: usize = 256;

/// The weight gradient on the portable path: each thread takes an equal share of the batch's
/// output pixels, and per chunk of them (within one image) fills an im2col chunk `[k, chunk]`
/// and adds its product with the matching columns of `gy` to its own partial gradient; the
/// partials are summed at the end. (The whole-group im2col matrix went to memory and back:
/// 51 MB for the 64->64 56x80 layer.)
fn backward_weight_chunked<T: Float>(x: &[T], gy: &[T], g: &Conv2dGeom, gw: &mut [T]) {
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

/// Fills `cols` `[c_in kh kw, p1 - p0]` with the im2col columns of output pixels `p0..p1` of
/// the one image `x` (`[c_in, h, w]`).
fn im2col_range<T: Float>(x: &[T], g: &Conv2dGeom, (p0, p1): (usize, usize), cols: &mut [T]) {
    let hw = g.h * g.w;
    for (r, row) in cols.chunks_exact_mut(p1 - p0).enumerate() {
        let ci = r / (g.kw * g.kh);
        im2col_row(&x[ci * hw..][..hw], g, r, (p0, p1), row);
    }
}

/// Fills `dst` with im2col row `r` (`(ci, ki, kj)`) at output pixels `p0..p1` of one image,
/// read from its input plane `plane` (`[h, w]`, channel `ci`): zero where the tap reads the
/// padding.
fn im2col_row<T: Float>(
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

/// Direct (7-loop) reference convolution, for tests and checks only.
pub fn conv2d_forward_naive<T: Float>(
    x: &[T],
    w: &[T],
    bias: Option<&[T]>,
    g: &Conv2dGeom,
    y: &mut [T],
) {
    let (oh, ow) = (g.out_h(), g.out_w());
    for b in 0..g.n {
        for co in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = bias.map_or(T::ZERO, |b| b[co]);
                    for ci in 0..g.c_in {
                        for ki in 0..g.kh {
                            for kj in 0..g.kw {
                                let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                                let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                let xv =
                                    x[((b * g.c_in + ci) * g.h + iy as usize) * g.w + ix as usize];
                                let wv = w[((co * g.c_in + ci) * g.kh + ki) * g.kw + kj];
                                acc += xv * wv;
                            }
                        }
                    }
                    y[((b * g.c_out + co) * oh + oy) * ow + ox] = acc;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::builtin::{
        channel_vectors_ok, forward_channel_vectors_ok, in_place_ok, phased_ok, shifted_ok,
        shifted_weight_level, stem_channel_vectors_ok, winograd_ok,
    };
    use crate::simd::testing;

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
                            unsafe {
                                phase_row_at(level, &mut got[1..=n], row, (s, px, pad), cols)
                            };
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
            unsafe { crate::winograd::conv3x3_split(&x32, src, None, &g, &mut wino, false) };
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
        let dispatch_checks =
            testing::part_runs_at_best(Level::Avx2Fma, "the AVX2 dispatch checks");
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
                    && (geom.stride == 1
                        || s2_tiles.div_ceil(64) >= 2 * rayon::current_num_threads())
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
}
