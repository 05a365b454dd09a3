//! The built-in rule (`FURROW_TUNE=0`, and every f64 call): the choice the kernels made by
//! hand-tuned thresholds before the planner measured, kept so that a run without timing is
//! deterministic and computes what earlier versions computed. The A/B measurements behind each
//! threshold are in docs/kernels.md ("Tuning history in brief") and in git history.

use super::fits;
use crate::algo::Algo;
use crate::geom::{Conv2dGeom, ConvDirection};
use crate::simd::Level;
use crate::Float;

/// The built-in plan of `conv2d_*::<T>` for `g` in direction `dir`.
pub(crate) fn builtin<T: Float>(g: &Conv2dGeom, dir: ConvDirection) -> Algo {
    match dir {
        ConvDirection::Forward => forward::<T>(g),
        ConvDirection::BackwardInput => input::<T>(g),
        ConvDirection::BackwardWeight => weight::<T>(g),
    }
}

/// True when `T` is f32.
pub(crate) fn is_f32<T: Float>() -> bool {
    std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()
}

/// The level of the channel-vector product for `T`: f32 with AVX-512F, or AVX2 and FMA.
fn channel_level<T: Float>() -> Option<Level> {
    if is_f32::<T>() {
        crate::shift_gemm_t::level()
    } else {
        None
    }
}

fn forward<T: Float>(g: &Conv2dGeom) -> Algo {
    match channel_level::<T>().filter(|&l| forward_channel_vectors_ok(g, l)) {
        Some(level) => channel_forward(g, level),
        None => gemm_forward::<T>(g),
    }
}

/// A channel-vector forward `g` at `level`: the stem kernel, Winograd, or the product itself.
fn channel_forward(g: &Conv2dGeom, level: Level) -> Algo {
    #[cfg(target_arch = "x86_64")]
    if crate::stem::ok(g, level) {
        return Algo::Stem;
    }
    if winograd_ok(g, level) {
        let tiles = g.n * g.out_h().div_ceil(2) * g.out_w().div_ceil(2);
        return if panel_split(tiles, g.c_out, g.stride) {
            Algo::WinogradPanels(level)
        } else {
            Algo::WinogradTiles(level)
        };
    }
    Algo::ChannelVectors(level)
}

/// A forward `g` on a gemm: AVX-512 over the shifted copy (in place with few rows), else
/// im2col.
fn gemm_forward<T: Float>(g: &Conv2dGeom) -> Algo {
    if crate::conv::common::fast_f32::<T>() && !g.is_pointwise() && g.k_len() > 0 {
        if in_place_ok(g) {
            Algo::ShiftedInPlace
        } else {
            Algo::ShiftedGemm
        }
    } else {
        Algo::Im2colGemm
    }
}

fn input<T: Float>(g: &Conv2dGeom) -> Algo {
    if g.stride > 1 && phased_ok::<T>(g) {
        return Algo::Phased;
    }
    if channel_level::<T>().is_some_and(|l| winograd_s2_input_gradient_ok(g, l)) {
        return Algo::WinogradS2Input(Level::Avx2Fma);
    }
    let gt = crate::geom::flipped_geometry(g);
    if let Some(level) = channel_level::<T>()
        .filter(|_| crate::geom::is_flippable(g) && channel_vectors_ok(&gt, true))
    {
        return channel_forward(&gt, level);
    }
    if crate::geom::is_flippable(g) && g.h * g.w >= FLIP_MIN_PIXELS {
        return match gemm_forward::<T>(&gt) {
            Algo::ShiftedInPlace => Algo::FlipInPlace,
            Algo::ShiftedGemm => Algo::FlipShifted,
            _ => Algo::FlipIm2col,
        };
    }
    Algo::Col2im
}

fn weight<T: Float>(g: &Conv2dGeom) -> Algo {
    let k = g.k_len();
    if g.is_pointwise() && g.c_out <= crate::conv::weight::FEW_OUTPUTS {
        return Algo::FewOutputs;
    }
    if shifted_ok::<T>(g) && (g.kh * g.kw > 1 || g.c_in >= SHIFTED_POINTWISE_MIN_C_IN) {
        return Algo::ShiftedRows(Level::Avx512);
    }
    if let Some(p) = channel_level::<T>().and_then(|l| winograd_weight_products(g, l)) {
        return p;
    }
    if let Some(level) = shifted_weight_level::<T>(g) {
        return Algo::ShiftedRows(level);
    }
    let implicit = crate::conv::common::fast_f32::<T>() && !g.is_pointwise() && k > 0;
    if !implicit && chunked_weight_gradient_ok(g) {
        return Algo::Chunked;
    }
    if implicit {
        Algo::ImplicitGemm
    } else {
        Algo::Im2colGemm
    }
}

/// Phase rows at most this many thousandths of the output rows take the AVX-512 shifted
/// weight gradient (wider ones waste more columns than the packing saves).
const SHIFT_MAX_WIDEN: usize = 1060;

/// True when the AVX-512 weight gradient of `g` may take the shifted rows (f32, wide maps).
pub(crate) fn shifted_ok<T: Float>(g: &Conv2dGeom) -> bool {
    crate::conv::common::fast_f32::<T>()
        && crate::conv::shifted::shifted_geometry_ok(g, SHIFT_MAX_WIDEN)
}

/// Input channels from which a 1x1 AVX-512 weight gradient takes the shifted rows.
const SHIFTED_POINTWISE_MIN_C_IN: usize = 128;

/// Output channels up to which an AVX-512 forward reads its shifted copy in place.
const IN_PLACE_MAX_ROWS: usize = 64;

/// (rows, depth): larger row counts still read in place up to this depth.
const IN_PLACE_WIDE_ROWS: (usize, usize) = (128, 1152);

/// Phase rows at most this many thousandths of the output rows read in place.
const IN_PLACE_MAX_WIDEN: usize = 1100;

/// True when the AVX-512 forward `g` reads its shifted copy in place (kernels up to 3x3).
pub(crate) fn in_place_ok(g: &Conv2dGeom) -> bool {
    let (m, k) = (g.c_out, g.k_len());
    (m <= IN_PLACE_MAX_ROWS || (m <= IN_PLACE_WIDE_ROWS.0 && k <= IN_PLACE_WIDE_ROWS.1))
        && g.kh <= 3
        && g.kw <= 3
        && crate::geom::phase_len(g.w, g.pad, g.stride) * 1000 <= g.out_w() * IN_PLACE_MAX_WIDEN
}

/// True when `g` (3x3, 16-512 output channels; `flipped`: a stride-1 input gradient, any
/// count) runs as a channel-vector product.
pub(crate) fn channel_vectors_ok(g: &Conv2dGeom, flipped: bool) -> bool {
    let m = g.c_out;
    (g.stride == 1 || (g.stride == 2 && !flipped))
        && (g.kh, g.kw) == (3, 3)
        && m >= 16
        && (flipped || m <= 512)
}

/// The AVX2 level where the weight gradient of `g` takes the shifted rows (kernels over
/// 1x1, or 1x1 stride 2 with enough pixels; wide maps).
pub(crate) fn shifted_weight_level<T: Float>(g: &Conv2dGeom) -> Option<Level> {
    channel_level::<T>().filter(|&level| {
        level == Level::Avx2Fma
            && (g.kh * g.kw > 1 || strided_pointwise_weight_gradient_ok(g))
            && crate::conv::shifted::shifted_geometry_ok(g, avx2_weight_max_widen(g))
    })
}

/// Output pixels from which an AVX2 1x1 stride-2 weight gradient takes the shifted rows.
const POINTWISE_S2_ROWS_MIN_PIXELS: usize = 1024;

/// True when `g` is a 1x1 stride-2 weight gradient with enough pixels for the shifted rows.
fn strided_pointwise_weight_gradient_ok(g: &Conv2dGeom) -> bool {
    (g.kh, g.kw, g.stride, g.pad) == (1, 1, 2, 0)
        && g.n * g.out_h() * g.out_w() >= POINTWISE_S2_ROWS_MIN_PIXELS
}

/// The widest phase row (per mille) of an AVX2 shifted weight gradient: 1100 (the 16x20 maps)
/// at stride 1 with at most 128 output channels, else [`SHIFT_MAX_WIDEN`].
fn avx2_weight_max_widen(g: &Conv2dGeom) -> usize {
    if g.stride == 1 && g.c_out <= 128 {
        1100
    } else {
        SHIFT_MAX_WIDEN
    }
}

/// True when the AVX2 forward `g` is a 7x7 stride-2 stem with 16-512 output channels (a
/// channel-vector product, or the stem kernel).
pub(crate) fn stem_channel_vectors_ok(g: &Conv2dGeom, level: Level) -> bool {
    level == Level::Avx2Fma && (g.kh, g.kw, g.stride) == (7, 7, 2) && (16..=512).contains(&g.c_out)
}

/// True when the forward `g` at `level` runs as a channel-vector product.
pub(crate) fn forward_channel_vectors_ok(g: &Conv2dGeom, level: Level) -> bool {
    !g.is_pointwise()
        && g.k_len() > 0
        && (channel_vectors_ok(g, false) || stem_channel_vectors_ok(g, level))
}

/// Strided input gradients whose wide rows are at most this many thousandths of the valid
/// ones take the phased path.
const PHASED_MAX_WIDEN: usize = 1100;

/// Fewest input channels of a phased input gradient (the stem's 3 make thin products).
const PHASED_MIN_C_IN: usize = 32;

/// Fewest valid phase columns of a phased input gradient.
const PHASED_MIN_COLUMNS: usize = 32;

/// True when `g`'s input gradient takes the AVX-512 phased path.
pub(crate) fn phased_ok<T: Float>(g: &Conv2dGeom) -> bool {
    if !crate::conv::common::fast_f32::<T>() || g.c_in < PHASED_MIN_C_IN || !phased_fits(g) {
        return false;
    }
    let (_, _, _, wg) = crate::geom::phased_dims(g);
    let valid = narrowest_phase(g);
    valid >= PHASED_MIN_COLUMNS && wg * 1000 <= valid * PHASED_MAX_WIDEN
}

/// True when the phased input gradient can run on `g`: strided, every phase with taps
/// (kernel at least the stride), some output.
pub(crate) fn phased_fits(g: &Conv2dGeom) -> bool {
    g.stride > 1
        && g.kh >= g.stride
        && g.kw >= g.stride
        && g.out_h() > 0
        && g.out_w() > 0
        && narrowest_phase(g) > 0
}

/// The narrowest valid row (columns) of a phase with taps.
fn narrowest_phase(g: &Conv2dGeom) -> usize {
    crate::geom::Phase::all(g)
        .iter()
        .filter(|p| p.taps_y * p.taps_x > 0)
        .map(|p| p.qx.1 - p.qx.0)
        .min()
        .unwrap_or(0)
}

/// Smallest input map (pixels) whose stride-1 input gradient runs as a flipped forward conv.
const FLIP_MIN_PIXELS: usize = 80;

/// Fewest output pixels (over the batch) of a chunked portable weight gradient.
const CHUNKED_MIN_PIXELS: usize = 5000;

/// Most gradient elements of a chunked portable weight gradient (each thread keeps one).
const CHUNKED_MAX_GRADIENT: usize = 150_000;

/// True when the portable weight gradient of `g` runs in pixel chunks per thread.
fn chunked_weight_gradient_ok(g: &Conv2dGeom) -> bool {
    let k = g.k_len();
    !g.is_pointwise()
        && k > 0
        && g.n * g.out_h() * g.out_w() >= CHUNKED_MIN_PIXELS
        && g.c_out * k <= CHUNKED_MAX_GRADIENT
}

/// Blocks of 64 tiles (`winograd::NT`).
#[cfg(target_arch = "x86_64")]
const NT: usize = crate::winograd::NT;
#[cfg(not(target_arch = "x86_64"))]
const NT: usize = 64;

/// Output channels per Winograd panel tile (`winograd::OG`).
#[cfg(target_arch = "x86_64")]
const OG: usize = crate::winograd::OG;
#[cfg(not(target_arch = "x86_64"))]
const OG: usize = 6;

/// True when the channel-vector product of `g` at `level` runs by Winograd's F(2x2, 3x3):
/// AVX2, 3x3 padding 1 at stride 1 or 2, 16 output channels, and a block of tiles per thread
/// (at stride 2, two) or, at stride 1, a 64-channel panel per thread.
pub(crate) fn winograd_ok(g: &Conv2dGeom, level: Level) -> bool {
    let tiles = g.n * g.out_h().div_ceil(2) * g.out_w().div_ceil(2);
    cfg!(target_arch = "x86_64")
        && level == Level::Avx2Fma
        && fits::winograd_fits(g)
        && (tile_split(tiles, g.stride) || panel_split(tiles, g.c_out, g.stride))
}

/// True when Winograd splits its `tiles` among the threads: a block of `NT` tiles per thread
/// (at stride 2, two).
fn tile_split(tiles: usize, stride: usize) -> bool {
    tiles >= NT && tiles.div_ceil(NT) >= rayon::current_num_threads().max(1) * stride
}

/// True when Winograd splits the output channels `m` among the threads instead: stride 1,
/// fewer than two blocks of tiles per thread, a 64-channel panel per thread.
pub(crate) fn panel_split(tiles: usize, m: usize, stride: usize) -> bool {
    let threads = rayon::current_num_threads().max(1);
    stride == 1 && tiles >= OG && tiles.div_ceil(NT) < 2 * threads && m.div_ceil(NT) >= threads
}

/// True when the stride-2 input gradient of `g` runs by Winograd at `level`: two blocks of
/// tiles (4x4 input blocks) per thread.
fn winograd_s2_input_gradient_ok(g: &Conv2dGeom, level: Level) -> bool {
    let tiles = g.n * g.h.div_ceil(4) * g.w.div_ceil(4);
    cfg!(target_arch = "x86_64")
        && level == Level::Avx2Fma
        && fits::winograd_s2_input_fits(g)
        && tile_split(tiles, 2)
}

/// Input channels up to which the tile split's weight-gradient products run on the tile
/// kernel (above: `matrixmultiply`).
const KERNEL_PRODUCTS_MAX_C: usize = 192;

/// Fewest and most tiles of the fused Winograd weight gradient.
const FUSED_TILES: std::ops::RangeInclusive<usize> = 24..=224;

/// Most tiles at which the Winograd weight gradient splits its positions among the threads.
const POSITIONS_MAX_TILES: usize = 512;

/// Channel pairs (`c_in c_out`) of the by-positions Winograd weight gradient.
const POSITIONS_PAIRS: std::ops::RangeInclusive<usize> = 32 * 1024..=768 * 256;

/// The Winograd weight-gradient plan of `g` at `level`, if the rule takes one.
fn winograd_weight_products(g: &Conv2dGeom, level: Level) -> Option<Algo> {
    if !winograd_ok(g, level) || !fits::winograd_weight_fits(g) {
        return None;
    }
    let tiles = g.n * g.out_h().div_ceil(2) * g.out_w().div_ceil(2);
    let (c, m) = (g.c_in, g.c_out);
    if FUSED_TILES.contains(&tiles) {
        Some(Algo::WinogradFused(level))
    } else if tiles <= POSITIONS_MAX_TILES && POSITIONS_PAIRS.contains(&(c * m)) {
        Some(Algo::WinogradByPositions(level))
    } else if tiles >= 2 * NT * rayon::current_num_threads().max(1) {
        Some(if c <= KERNEL_PRODUCTS_MAX_C {
            Algo::WinogradTilesKernel(level)
        } else {
            Algo::WinogradTilesMatmul
        })
    } else {
        None
    }
}
