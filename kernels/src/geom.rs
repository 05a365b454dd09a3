//! Convolution geometry: the shape of a call ([`Conv2dGeom`]), its direction, and the index
//! arithmetic every algorithm shares (output sizes, valid ranges, stride phases).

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
    pub(crate) fn group(&self) -> usize {
        if self.is_pointwise() {
            return 1;
        }
        let per = (self.k_len() * self.out_h() * self.out_w()).max(1);
        (COLS_BUDGET / per).clamp(1, self.n.max(1))
    }
    pub(crate) fn check(&self, kernel: &str) {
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

pub(crate) fn out_len(len: usize, k: usize, stride: usize, pad: usize) -> usize {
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

/// Padded size `len + 2 pad` split into `stride` phases: the length of one phase.
pub(crate) fn phase_len(len: usize, pad: usize, stride: usize) -> usize {
    (len + 2 * pad).div_ceil(stride)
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

/// A convolution call's direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ConvDirection {
    /// [`crate::conv::conv2d_forward`].
    Forward,
    /// [`crate::conv::conv2d_backward_input`].
    BackwardInput,
    /// [`crate::conv::conv2d_backward_weight`].
    BackwardWeight,
}

/// Input-gradient geometry of one phase `(py, px)` of the padded input (see
/// [`crate::conv::input::backward_input_phased`]): tap counts and the valid phase rows and columns.
pub(crate) struct Phase {
    pub(crate) py: usize,
    pub(crate) px: usize,
    /// Taps `ki = py + s t` (`t < taps_y`) and `kj = px + s u` (`u < taps_x`).
    pub(crate) taps_y: usize,
    pub(crate) taps_x: usize,
    /// Phase rows `qy0..qy1` and columns `qx0..qx1` that land inside the input.
    pub(crate) qy: (usize, usize),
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

/// Left/top padding and pitch of the padded gradient of
/// [`crate::conv::input::backward_input_phased`].
pub(crate) fn phased_dims(g: &Conv2dGeom) -> (usize, usize, usize, usize) {
    let s = g.stride;
    let (ty, tx) = (g.kh.div_ceil(s), g.kw.div_ceil(s));
    let (hq, wq) = (phase_len(g.h, g.pad, s), phase_len(g.w, g.pad, s));
    let hg = ty - 1 + g.out_h().max(hq);
    let wg = tx - 1 + g.out_w().max(wq);
    (ty - 1, tx - 1, hg, wg)
}
