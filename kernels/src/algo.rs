//! The names of the convolution algorithms ([`Algo`]): what a plan chooses, what the
//! algorithm modules run by, and what plan files and reports name.

use crate::geom::ConvDirection;
use crate::simd::Level;

/// An algorithm a convolution call can run by. In the input-gradient direction the
/// channel-vector and Winograd forms run on the flipped kernel over `gy` (a stride-1 input
/// gradient is a forward convolution).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Algo {
    /// Explicit im2col and the gemm (`matrixmultiply`, or the AVX-512 kernel for f32).
    Im2colGemm,
    /// AVX-512 gemm packing the exact view of a zero-padded, phase-split copy.
    ShiftedGemm,
    /// AVX-512 product reading the shifted copy in place (`shift_gemm`).
    ShiftedInPlace,
    /// The channel-vector product (`shift_gemm_t`) at a level: output channels along vectors.
    ChannelVectors(Level),
    /// Winograd F(2x2, 3x3), tiles split among the threads (stride 1 or 2); the level is the
    /// tile kernel's (AVX2 strips, or AVX-512's whole 64-channel tile).
    WinogradTiles(Level),
    /// Winograd F(2x2, 3x3), output channels split among the threads (stride 1).
    WinogradPanels(Level),
    /// Winograd F(4x4, 3x3), tiles split among the threads (stride 1).
    WinogradF4Tiles(Level),
    /// The 7x7 stride-2 stem kernel with output pixels along the vectors (AVX2).
    Stem,
    /// Input gradient: gemm `w^T gy`, then col2im.
    Col2im,
    /// Strided input gradient: one AVX-512 stride-1 product per phase.
    Phased,
    /// Stride-2 input gradient by the transposed stride-2 Winograd (AVX2 transforms).
    WinogradS2Input(Level),
    /// Stride-1 input gradient: a flipped weight copy, then im2col + gemm.
    FlipIm2col,
    /// Stride-1 input gradient: a flipped weight copy, then the shifted gemm.
    FlipShifted,
    /// Stride-1 input gradient: a flipped weight copy, then the in-place shifted product.
    FlipInPlace,
    /// 1x1 weight gradient with few outputs: dot products.
    FewOutputs,
    /// Weight gradient: row-pointer products over the shifted copy at a level.
    ShiftedRows(Level),
    /// Winograd weight gradient, all tiles at once, channel groups split (no `dU` in memory).
    WinogradFused(Level),
    /// Winograd weight gradient, all tiles at once, positions split among the threads.
    WinogradByPositions(Level),
    /// Winograd weight gradient, tiles split, products on the tile kernel.
    WinogradTilesKernel(Level),
    /// Winograd weight gradient, tiles split, products on `matrixmultiply`.
    WinogradTilesMatmul,
    /// Winograd F(4x4, 3x3) weight gradient, tiles split, products on the tile kernel.
    WinogradF4TilesKernel(Level),
    /// Portable weight gradient in pixel chunks per thread (im2col chunks, `matrixmultiply`).
    Chunked,
    /// AVX-512 weight gradient over the exact view (stride 1) or implicit im2col (strided).
    ImplicitGemm,
}

impl Algo {
    /// Every algorithm, in the order candidates are listed.
    pub const ALL: [Algo; 33] = [
        Algo::Im2colGemm,
        Algo::ShiftedGemm,
        Algo::ShiftedInPlace,
        Algo::ChannelVectors(Level::Avx512),
        Algo::ChannelVectors(Level::Avx2Fma),
        Algo::WinogradTiles(Level::Avx2Fma),
        Algo::WinogradTiles(Level::Avx512),
        Algo::WinogradPanels(Level::Avx2Fma),
        Algo::WinogradPanels(Level::Avx512),
        Algo::WinogradF4Tiles(Level::Avx2Fma),
        Algo::WinogradF4Tiles(Level::Avx512),
        Algo::Stem,
        Algo::Col2im,
        Algo::Phased,
        Algo::WinogradS2Input(Level::Avx2Fma),
        Algo::WinogradS2Input(Level::Avx512),
        Algo::FlipIm2col,
        Algo::FlipShifted,
        Algo::FlipInPlace,
        Algo::FewOutputs,
        Algo::ShiftedRows(Level::Avx512),
        Algo::ShiftedRows(Level::Avx2Fma),
        Algo::WinogradFused(Level::Avx2Fma),
        Algo::WinogradFused(Level::Avx512),
        Algo::WinogradByPositions(Level::Avx2Fma),
        Algo::WinogradByPositions(Level::Avx512),
        Algo::WinogradTilesKernel(Level::Avx2Fma),
        Algo::WinogradTilesKernel(Level::Avx512),
        Algo::WinogradTilesMatmul,
        Algo::WinogradF4TilesKernel(Level::Avx2Fma),
        Algo::WinogradF4TilesKernel(Level::Avx512),
        Algo::Chunked,
        Algo::ImplicitGemm,
    ];

    /// The name in plan files and reports, e.g. `winograd_f2x2_tiles`.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Im2colGemm => "im2col_gemm",
            Algo::ShiftedGemm => "shifted_gemm",
            Algo::ShiftedInPlace => "shifted_in_place",
            Algo::ChannelVectors(Level::Avx512) => "channel_vectors_avx512",
            Algo::ChannelVectors(_) => "channel_vectors_avx2",
            Algo::WinogradTiles(Level::Avx512) => "winograd_f2x2_tiles_avx512",
            Algo::WinogradTiles(_) => "winograd_f2x2_tiles",
            Algo::WinogradPanels(Level::Avx512) => "winograd_f2x2_panels_avx512",
            Algo::WinogradPanels(_) => "winograd_f2x2_panels",
            Algo::WinogradF4Tiles(Level::Avx512) => "winograd_f4x4_tiles_avx512",
            Algo::WinogradF4Tiles(_) => "winograd_f4x4_tiles",
            Algo::Stem => "stem_avx2",
            Algo::Col2im => "gemm_col2im",
            Algo::Phased => "phased_shifted",
            Algo::WinogradS2Input(Level::Avx512) => "winograd_f2x2_s2_input_avx512",
            Algo::WinogradS2Input(_) => "winograd_f2x2_s2_input",
            Algo::FlipIm2col => "flip_im2col_gemm",
            Algo::FlipShifted => "flip_shifted_gemm",
            Algo::FlipInPlace => "flip_shifted_in_place",
            Algo::FewOutputs => "dot_products",
            Algo::ShiftedRows(Level::Avx512) => "shifted_rows_avx512",
            Algo::ShiftedRows(_) => "shifted_rows_avx2",
            Algo::WinogradFused(Level::Avx512) => "winograd_f2x2_fused_avx512",
            Algo::WinogradFused(_) => "winograd_f2x2_fused",
            Algo::WinogradByPositions(Level::Avx512) => "winograd_f2x2_by_positions_avx512",
            Algo::WinogradByPositions(_) => "winograd_f2x2_by_positions",
            Algo::WinogradTilesKernel(Level::Avx512) => "winograd_f2x2_tiles_kernel_avx512",
            Algo::WinogradTilesKernel(_) => "winograd_f2x2_tiles_kernel",
            Algo::WinogradTilesMatmul => "winograd_f2x2_tiles_matmul",
            Algo::WinogradF4TilesKernel(Level::Avx512) => "winograd_f4x4_tiles_kernel_avx512",
            Algo::WinogradF4TilesKernel(_) => "winograd_f4x4_tiles_kernel",
            Algo::Chunked => "chunked_im2col",
            Algo::ImplicitGemm => "implicit_gemm",
        }
    }

    /// The algorithm named `name` ([`Algo::name`]).
    pub fn from_name(name: &str) -> Option<Algo> {
        Algo::ALL.into_iter().find(|a| a.name() == name)
    }

    /// True for the Winograd forms (fewer multiplications than the direct sum, so GFLOP/s
    /// counted from the direct sum are effective rates, and a larger rounding error).
    pub fn is_winograd(self) -> bool {
        self.name().starts_with("winograd")
    }

    /// True for the plans a channel-vector forward runs (the product, Winograd, the stem).
    pub(crate) fn is_channel_vector_forward(self) -> bool {
        matches!(
            self,
            Algo::ChannelVectors(_)
                | Algo::WinogradTiles(_)
                | Algo::WinogradPanels(_)
                | Algo::WinogradF4Tiles(_)
                | Algo::Stem
        )
    }

    /// The forward plan of the flipped-copy input gradients.
    pub(crate) fn flipped_forward(self) -> Option<Algo> {
        match self {
            Algo::FlipIm2col => Some(Algo::Im2colGemm),
            Algo::FlipShifted => Some(Algo::ShiftedGemm),
            Algo::FlipInPlace => Some(Algo::ShiftedInPlace),
            _ => None,
        }
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The short name of a direction in plan files and reports: `fwd`, `bwd_input`, `bwd_weight`.
pub fn direction_name(dir: ConvDirection) -> &'static str {
    match dir {
        ConvDirection::Forward => "fwd",
        ConvDirection::BackwardInput => "bwd_input",
        ConvDirection::BackwardWeight => "bwd_weight",
    }
}
