//! 2-D convolution over NCHW tensors: forward and both backward directions.
//!
//! The public calls here check their operands, ask the planner ([`crate::plan::choose`]) which
//! algorithm computes the geometry, and run it: `forward`, `input` and `weight` compute each
//! direction by a given plan ([`crate::algo::Algo`]), over the helpers of `common` and the
//! zero-padded, phase-split copies of `shifted`. The candidates, the built-in rule
//! (`FURROW_TUNE=0`) and the measurements behind it: docs/kernels.md.
//!
//! The portable path (f64, and every CPU) is explicit im2col + gemm: images in groups whose
//! im2col matrix `[c_in*kh*kw, nb*oh*ow]` stays under [`COLS_BUDGET`] elements, so scratch
//! stays bounded at large resolutions while small feature maps (deep layers) still get one
//! wide product for the whole batch; 1x1 stride-1 unpadded convolutions multiply the input
//! planes directly.

pub(crate) mod common;
pub(crate) mod forward;
pub(crate) mod input;
pub(crate) mod shifted;
pub(crate) mod weight;

pub use crate::geom::{Conv2dGeom, ConvDirection, COLS_BUDGET};

use crate::Float;
use forward::forward_by;
use input::backward_input_by;
use weight::backward_weight_by;

/// How a convolution call is computed ([`conv2d_algorithm`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvAlgorithm {
    /// The direct sum over the kernel's taps (im2col, channel-vector or row-pointer products).
    Direct,
    /// Winograd's F(2x2, 3x3): 2.25x fewer multiplications than the direct sum, so GFLOP/s
    /// computed from the direct count are effective rates, not the machine's.
    WinogradF2x2,
    /// Winograd's F(4x4, 3x3): 4x fewer multiplications than the direct sum (effective rates,
    /// as for F(2x2)), and a larger rounding error.
    WinogradF4x4,
}

impl ConvAlgorithm {
    /// A short name for reports: `direct` or `winograd_f2x2_3x3`.
    pub fn name(self) -> &'static str {
        match self {
            ConvAlgorithm::Direct => "direct",
            ConvAlgorithm::WinogradF2x2 => "winograd_f2x2_3x3",
            ConvAlgorithm::WinogradF4x4 => "winograd_f4x4_3x3",
        }
    }
}

/// The algorithm by which `conv2d_*::<T>` computes `g` in direction `dir` on this CPU (the
/// same decisions the calls make).
pub fn conv2d_algorithm<T: Float>(g: &Conv2dGeom, dir: ConvDirection) -> ConvAlgorithm {
    let algo = crate::plan::choose::<T>(g, dir);
    if matches!(
        algo,
        crate::algo::Algo::WinogradF4Tiles(_) | crate::algo::Algo::WinogradF4TilesKernel(_)
    ) {
        ConvAlgorithm::WinogradF4x4
    } else if algo.is_winograd() {
        ConvAlgorithm::WinogradF2x2
    } else {
        ConvAlgorithm::Direct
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
mod tests;
