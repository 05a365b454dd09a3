//! Where each candidate algorithm can run: the geometric conditions of [`super::candidates`]
//! and of the built-in rule.

use crate::geom::Conv2dGeom;

/// True when `g` has work: some input, output, weights and channels (degenerate calls return
/// before any plan is needed).
pub(crate) fn has_work(g: &Conv2dGeom) -> bool {
    g.stride > 0
        && g.n > 0
        && g.c_in > 0
        && g.c_out > 0
        && g.h + 2 * g.pad >= g.kh
        && g.w + 2 * g.pad >= g.kw
        && g.out_h() * g.out_w() > 0
        && g.k_len() > 0
}

/// True when Winograd F(2x2, 3x3) forwards can run on `g`: 3x3, padding 1, stride 1 or 2,
/// at least 16 output channels.
pub(crate) fn winograd_fits(g: &Conv2dGeom) -> bool {
    (g.kh, g.kw, g.pad) == (3, 3, 1)
        && (g.stride == 1 || g.stride == 2)
        && g.c_out >= 16
        && g.c_in > 0
        && g.n * g.out_h() * g.out_w() > 0
}

/// True when F(4x4, 3x3) forwards can run on `g`: [`winograd_fits`] at stride 1, with a whole
/// block of 64 tiles for each thread. (With fewer, its blocks' lanes are part empty: the
/// 100-tile 16x20 layers, timed alone at 0.96-1.09x F(2x2)'s time, took 1.1-1.4x F(2x2)'s
/// share of a MAML++ iteration.)
pub(crate) fn winograd_f4_fits(g: &Conv2dGeom) -> bool {
    let tiles = g.n * g.out_h().div_ceil(4) * g.out_w().div_ceil(4);
    winograd_fits(g)
        && g.stride == 1
        && tiles >= WINOGRAD_BLOCK_TILES * rayon::current_num_threads().max(1)
}

/// Tiles per block of the Winograd products: the tile kernel's 64 lanes.
const WINOGRAD_BLOCK_TILES: usize = 64;

/// True when the stride-2 Winograd input gradient can run on `g` (16 input channels).
pub(crate) fn winograd_s2_input_fits(g: &Conv2dGeom) -> bool {
    (g.kh, g.kw, g.stride, g.pad) == (3, 3, 2, 1)
        && g.c_in >= 16
        && g.c_out > 0
        && g.n * g.h * g.w > 0
}

/// True when the Winograd weight gradients can run on `g` (stride 1, 16 channels each way).
pub(crate) fn winograd_weight_fits(g: &Conv2dGeom) -> bool {
    winograd_fits(g) && g.stride == 1 && g.c_in >= 16
}
