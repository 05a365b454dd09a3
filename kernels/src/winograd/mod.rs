//! 3x3 convolutions (padding 1; stride 1, and stride 2 for the forward and the input
//! gradient) by Winograd's minimal filtering F(2x2, 3x3), and F(4x4, 3x3) at stride 1.
//!
//! Each 2x2 block of output pixels (a *tile*) is `A^T [(G g G^T) . (B^T d B)] A` for the
//! tile's 4x4 input patch `d` and each 3x3 kernel `g` (Lavin and Gray, "Fast Algorithms for
//! Convolutional Neural Networks", 2016): 16 products per tile and channel pair where the
//! direct convolution does 36, 2.25x fewer. The products are 16 matrix products, one per
//! position `xi` of the 4x4 transformed tile:
//! `M[xi][o][t] = sum_c U[xi][o][c] V[xi][c][t]`, with `U = G g G^T` the transformed
//! weights and `V = B^T d B` the transformed input.
//!
//! At stride 2 each 2x2 output tile reads a 5x5 patch, and a row's two outputs split into
//! an F(2, 2) over the patch's odd columns and a product per even one
//! ([`transform_kernel_s2`]): 25 products per tile where the direct convolution does 36,
//! 1.44x fewer, with transforms of coefficients 0 and +-1 only. The input gradient of a
//! stride-2 convolution is the transpose: per 4x4 block of the input, a 3x3 patch of the
//! output gradient and the same 25 products ([`forward::conv3x3_s2_input_gradient`]).
//!
//! They run on the channel-vector product's tile kernel ([`crate::shift_gemm_t`]; AVX2's, or
//! AVX-512's where the plan names the `_avx512` form, [`tile_kernel`]) with the roles of its
//! operands swapped: the 64 lanes of a panel are 64 tiles (`V` is written by the input
//! transform straight in the panel layout, one block of 64 tiles at a time), and the
//! kernel's six "pixels" are six output channels, each
//! read through its own pointer into its row of `U`. The accumulator blocks then hold, for
//! six channels, the 64 tiles along the vectors, which is the layout the output transform
//! needs to write the NCHW rows.
//!
//! With too few tiles for a block of 64 per thread (the 4x5-8x10 maps at stride 1) the
//! operands go the other way round, as in the direct product: the output channels split
//! among the threads, `U` transformed a 64-channel panel at a time straight into the
//! kernel's panel layout, six tiles the kernel's "pixels" ([`forward::split_panels`]).
//!
//! The weight gradient is the adjoint of that: `dU[xi][o][c] = sum_t Mg[xi][o][t]
//! V[xi][c][t]` with `Mg = A dy A^T` the transformed output gradient of each tile, and
//! `gw = G^T dU G` per channel pair ([`weight::weight_gradient_by`]). Its 16 products per
//! block of tiles (the tiles their depth) run, each thread into its own `dU`, on the same tile
//! kernel up to 192 input channels (the output gradient transformed tile-major, so that its
//! 64 channels are a panel's lanes and six input channels the kernel's "pixels"), and on
//! `matrixmultiply` above. With few tiles (the 4x5-16x20 maps) all the tiles are transformed
//! first and are the products' depth, so that no thread's `dU` is summed into another's: up to
//! 224 tiles the threads split the channel groups, and each group's 16 positions go from the
//! accumulators straight to `gw` (`weight::weight_gradient_fused`); with more tiles and
//! many channel pairs the threads split the positions of one `dU`
//! ([`weight::weight_gradient_by_positions`]).
//!
//! Forwards and stride-1 input gradients also run by F(4x4, 3x3) ([`Tile::F4`]): 4x4 output
//! tiles from 6x6 patches, 36 products per tile where F(2x2) takes 64 for the same 16 outputs,
//! on the same tiles-split driver; its transforms round more (docs/kernels.md). So does the
//! weight gradient, on the tile-split driver with F(4x4)'s adjoint transforms (`weight_f4`).
//!
//! Only f32 on AVX2 with FMA takes this path (the geometries `plan::fits` allows). The
//! transforms' coefficients (0, +-1, +-1/2) are exact in binary; the adds they take round,
//! and on a 64->64 56x80 layer the largest error against an f64 direct sum is 1.5x the direct
//! f32 product's (1.4e-5 against 9.3e-6 for inputs and weights in [-1, 1); the conv tests
//! hold it under 3x). Benchmarks count a Winograd call's GFLOP/s by the direct convolution's
//! flops, as effective rates ([`crate::conv::ConvAlgorithm`]).

pub(crate) mod forward;
pub(crate) mod s2_input;
pub(crate) mod weight;
pub(crate) mod weight_f4;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::scratch;
use crate::simd::Level;

use crate::shift_gemm_t::WeightSrc;

use rayon::prelude::*;

/// Tiles per block: the width of one panel of the tile kernel (four 16-lane columns).
pub(crate) const NT: usize = 64;

/// Output channels per kernel call (the tile kernel's six "pixels").
pub(crate) const OG: usize = 6;

/// Input channels per depth block: the block's `TKC x 64` panel of `V` stays in L1 while
/// the kernel passes over all the output channels.
pub(crate) const TKC: usize = 96;

/// Positions of a transformed 4x4 tile.
pub(crate) const XI: usize = 16;

/// Positions of a transformed 5x5 tile at stride 2 ([`transform_kernel_s2`]).
pub(crate) const XI2: usize = 25;

/// The tile kernel ([`crate::shift_gemm_t::kernels::kernel_t_avx2`] or its AVX-512 form)
/// for one strip count.
#[cfg(target_arch = "x86_64")]
pub(crate) type KernelFn = unsafe fn(
    usize,
    *const f32,
    *const usize,
    *const usize,
    *const u32,
    *const f32,
    *mut f32,
    bool,
);

/// The tile kernel of `NV` 16-lane strips at `level`: AVX-512's keeps the six rows' 64 lanes
/// in 24 of its 32 registers, one pass over the depth; AVX2's makes a pass per strip.
///
/// Both read the panel and write the accumulators at 64-byte boundaries (every buffer here is
/// [`scratch`]'s, and its planes and blocks are whole lines).
#[cfg(target_arch = "x86_64")]
pub(crate) fn tile_kernel<const NV: usize>(level: Level) -> KernelFn {
    use crate::shift_gemm_t::kernels::{kernel_t, kernel_t_avx2};
    match level {
        Level::Avx512 => kernel_t::<NV, false>,
        _ => kernel_t_avx2::<NV, false>,
    }
}

/// Positions of a transformed F(4x4, 3x3) tile (6x6, [`transform_kernel_f4`]).
pub(crate) const XI4: usize = 36;

/// The Winograd tile a product runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Tile {
    /// F(2x2, 3x3) at stride 1: 16 positions.
    F2,
    /// The stride-2 tile (and its transpose, the stride-2 input gradient): 25 positions.
    S2,
    /// F(4x4, 3x3) at stride 1: 36 positions for 16 outputs, 2.25 products per output where
    /// F(2x2) takes 4 and the direct sum 9.
    F4,
}

impl Tile {
    /// The forward tile at `stride` (1 or 2) of the F(2x2) forms.
    pub(crate) fn of_stride(stride: usize) -> Tile {
        if stride == 2 {
            Tile::S2
        } else {
            Tile::F2
        }
    }

    /// Positions of a transformed tile.
    pub(crate) fn positions(self) -> usize {
        match self {
            Tile::F2 => XI,
            Tile::S2 => XI2,
            Tile::F4 => XI4,
        }
    }

    /// Output rows (and columns) per tile.
    pub(crate) fn side(self) -> usize {
        if self == Tile::F4 {
            4
        } else {
            2
        }
    }
}

/// `U[xi][o][c] = (G g G^T)[xi]` (at [`u_index`]) for every output channel `o < m` and input
/// channel `c < c_in` of the 3x3 kernels `g[ky][kx] = w[o, 9 c + 3 ky + kx]`, with
/// `G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]]`.
///
/// Eight input channels at a time where their kernels are nine contiguous floats (row-major
/// weights, and the flipped kernel of an input gradient): eight kernels through an 8x8
/// transpose, so the taps are vectors over the channels.
///
/// # Safety
/// `src` describes an `m x 9 c_in` matrix; AVX2 and FMA are present.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn filter_transform(
    src: &WeightSrc,
    m: usize,
    c_in: usize,
    tile: Tile,
) -> scratch::Buf {
    let mut u = scratch::take(tile.positions() * m * c_in);
    let up = u.as_mut_ptr() as usize;
    (0..m).into_par_iter().for_each(|o| {
        // SAFETY: as for the function; row o of each position is this task's own.
        unsafe { filter_row(src, o, m, c_in, tile, up as *mut f32) }
    });
    u
}

/// Row `o` of [`filter_transform`]'s `U` (every position `xi`).
///
/// # Safety
/// AVX2 and FMA are available; `src` describes an `m x 9 c_in` matrix and `o < m`; `u` holds
/// the transformed weights' positions.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn filter_row(
    src: &WeightSrc,
    o: usize,
    m: usize,
    c_in: usize,
    tile: Tile,
    u: *mut f32,
) {
    unsafe {
        // The taps of input channels c..c + 8 as vectors, where nine contiguous floats hold
        // each channel's kernel (`rev`: in reverse order).
        let taps8 = |c: usize| -> Option<[__m256; 9]> {
            let (base, stride, rev) = match *src {
                WeightSrc::Mat { ptr, rs, cs: 1 } => {
                    (ptr.offset(o as isize * rs).add(9 * c), 9, false)
                }
                WeightSrc::Flipped { ptr, m, kk: 9 } => (ptr.add((c * m + o) * 9), 9 * m, true),
                _ => return None,
            };
            Some(kernels8(base, stride as isize, rev))
        };
        let half = _mm256_set1_ps(0.5);
        let mut c = 0;
        while c + 8 <= c_in {
            let Some(g) = taps8(c) else { break };
            let add = |a, b| _mm256_add_ps(a, b);
            let sub = |a, b| _mm256_sub_ps(a, b);
            let put = |(xi, v)| _mm256_storeu_ps(u.add(u_index(xi, o, c, m, c_in)), v);
            match tile {
                Tile::S2 => transform_kernel_s2(&g, add)
                    .into_iter()
                    .enumerate()
                    .for_each(put),
                Tile::F2 => transform_kernel(&g, add, sub, |a| _mm256_mul_ps(a, half))
                    .into_iter()
                    .enumerate()
                    .for_each(put),
                Tile::F4 => {
                    transform_kernel_f4(&g, add, sub, |a, f| _mm256_mul_ps(a, _mm256_set1_ps(f)))
                        .into_iter()
                        .enumerate()
                        .for_each(put)
                }
            }
            c += 8;
        }
        for c in c..c_in {
            let g: [f32; 9] = std::array::from_fn(|t| src.at(o, 9 * c + t));
            let put = |(xi, v)| *u.add(u_index(xi, o, c, m, c_in)) = v;
            let (add, sub) = (|a, b| a + b, |a, b| a - b);
            match tile {
                Tile::S2 => transform_kernel_s2(&g, add)
                    .into_iter()
                    .enumerate()
                    .for_each(put),
                Tile::F2 => transform_kernel(&g, add, sub, |a| 0.5 * a)
                    .into_iter()
                    .enumerate()
                    .for_each(put),
                Tile::F4 => transform_kernel_f4(&g, add, sub, |a, f| f * a)
                    .into_iter()
                    .enumerate()
                    .for_each(put),
            }
        }
    }
}

/// The taps of eight 3x3 kernels of nine floats each, `step` floats apart from `base`, as
/// vectors over the eight (`rev`: each kernel's floats in reverse order, a flipped kernel):
/// eight loads through an 8x8 transpose, and the ninth taps.
///
/// # Safety
/// The eight kernels are readable; AVX2 and FMA are present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn kernels8(base: *const f32, step: isize, rev: bool) -> [__m256; 9] {
    unsafe {
        let rows: [__m256; 8] =
            std::array::from_fn(|i| _mm256_loadu_ps(base.offset(i as isize * step)));
        let t = crate::rows::transpose8(rows);
        let last: [f32; 8] = std::array::from_fn(|i| *base.offset(i as isize * step + 8));
        let mut g = [_mm256_setzero_ps(); 9];
        for (tap, v) in t
            .into_iter()
            .chain([_mm256_loadu_ps(last.as_ptr())])
            .enumerate()
        {
            g[if rev { 8 - tap } else { tap }] = v;
        }
        g
    }
}

/// Where `U[xi][o][c]` lies in [`filter_transform`]'s buffer: per position, per depth block of
/// [`TKC`] input channels, the block's `m` rows one after another, so that each kernel call
/// reads six consecutive rows and the calls of a block one stream. (Rows of all `c_in`
/// channels, read 384 bytes at a time 1 KiB apart, would be short streams the prefetchers do
/// not follow.)
pub(crate) fn u_index(xi: usize, o: usize, c: usize, m: usize, c_in: usize) -> usize {
    let pc = c / TKC * TKC;
    xi * m * c_in + pc * m + o * TKC.min(c_in - pc) + c - pc
}

/// `G g G^T` of a 3x3 kernel (its taps row by row), over any values with an add, a
/// subtract and a halving.
#[inline(always)]
pub(crate) fn transform_kernel<V: Copy>(
    g: &[V; 9],
    add: impl Fn(V, V) -> V,
    sub: impl Fn(V, V) -> V,
    half: impl Fn(V) -> V,
) -> [V; XI] {
    // G applied to three values: a, (a + b + d) / 2, (a - b + d) / 2, d.
    let g3 = |a: V, b: V, d: V| {
        let ad = add(a, d);
        [a, half(add(ad, b)), half(sub(ad, b)), d]
    };
    // G g: its four rows over the kernel's columns.
    let cols: [[V; 4]; 3] = std::array::from_fn(|kx| g3(g[kx], g[3 + kx], g[6 + kx]));
    let mut out = [g[0]; XI];
    for r in 0..4 {
        let row = g3(cols[0][r], cols[1][r], cols[2][r]);
        out[4 * r..4 * r + 4].copy_from_slice(&row);
    }
    out
}

/// `G g G^T` of a 3x3 kernel (its taps row by row) for the stride-2 tile, over any values
/// with an add, with `G = [[1, 0, 0], [1, 0, 1], [0, 0, 1], [0, 1, 0], [0, 1, 0]]`.
///
/// At stride 2 a row's two outputs `y0 = w0 d0 + w1 d1 + w2 d2` and `y1 = w0 d2 + w1 d3 +
/// w2 d4` (patch columns `d0..d4`) are an F(2, 2) over the odd columns `d0, d2, d4` with taps
/// `w0, w2` (three products) plus `w1` times each even column (two): five products where
/// the direct sum takes six, so 25 per 2x2 tile against 36. The coefficients are 0 and 1,
/// so the transforms round nothing but their adds.
#[inline(always)]
pub(crate) fn transform_kernel_s2<V: Copy>(g: &[V; 9], add: impl Fn(V, V) -> V) -> [V; XI2] {
    // G applied to three values: a, a + d, d, b, b.
    let g3 = |a: V, b: V, d: V| [a, add(a, d), d, b, b];
    let cols: [[V; 5]; 3] = std::array::from_fn(|kx| g3(g[kx], g[3 + kx], g[6 + kx]));
    let mut out = [g[0]; XI2];
    for r in 0..5 {
        let row = g3(cols[0][r], cols[1][r], cols[2][r]);
        out[5 * r..5 * r + 5].copy_from_slice(&row);
    }
    out
}

/// `G g G^T` of a 3x3 kernel (its taps row by row) for F(4x4, 3x3), over any values with an
/// add, a subtract and a scaling, with the interpolation points 0, 1, -1, 2, -2 and infinity:
/// `G = [[1/4, 0, 0], [-1/6, -1/6, -1/6], [-1/6, 1/6, -1/6], [1/24, 1/12, 1/6],
/// [1/24, -1/12, 1/6], [0, 0, 1]]` (Lavin and Gray). Its coefficients are not all exact in
/// binary, and the input transform's reach +-5, so the sums round more than F(2x2)'s.
#[inline(always)]
pub(crate) fn transform_kernel_f4<V: Copy>(
    g: &[V; 9],
    add: impl Fn(V, V) -> V,
    sub: impl Fn(V, V) -> V,
    scale: impl Fn(V, f32) -> V,
) -> [V; XI4] {
    // G applied to three values.
    let g6 = |a: V, b: V, d: V| {
        let ad = add(a, d);
        let p = add(scale(a, 1.0 / 24.0), scale(d, 1.0 / 6.0));
        let q = scale(b, 1.0 / 12.0);
        [
            scale(a, 0.25),
            scale(add(ad, b), -1.0 / 6.0),
            scale(sub(ad, b), -1.0 / 6.0),
            add(p, q),
            sub(p, q),
            d,
        ]
    };
    let cols: [[V; 6]; 3] = std::array::from_fn(|kx| g6(g[kx], g[3 + kx], g[6 + kx]));
    let mut out = [g[0]; XI4];
    for r in 0..6 {
        let row = g6(cols[0][r], cols[1][r], cols[2][r]);
        out[6 * r..6 * r + 6].copy_from_slice(&row);
    }
    out
}

/// A run of `n` tiles from tile `t`, in image `b` at tile row `ty` from tile column `tx`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Segment {
    t: usize,
    b: usize,
    ty: usize,
    tx: usize,
    n: usize,
}

/// The input of the convolution and its tiling.
#[derive(Clone, Copy)]
pub(crate) struct Tiling {
    x: *const f32,
    c: usize,
    h: usize,
    w: usize,
    /// Tiles per row and per column of an image.
    tx: usize,
    ty: usize,
}

// SAFETY: the input is only read, and the caller keeps it alive for the call.
unsafe impl Send for Tiling {}

unsafe impl Sync for Tiling {}

impl Tiling {
    /// Image, tile row and tile column of tile `t`.
    fn at(&self, t: usize) -> (usize, usize, usize) {
        let per = self.tx * self.ty;
        let (b, r) = (t / per, t % per);
        (b, r / self.tx, r % self.tx)
    }

    /// The runs of tiles `t0..t1` that share an image's tile row and a group of 8 tiles
    /// (from `t0`).
    fn segments(&self, t0: usize, t1: usize, out: &mut Vec<Segment>) {
        out.clear();
        let mut t = t0;
        while t < t1 {
            let (b, ty, tx) = self.at(t);
            let n = (self.tx - tx).min(8 - (t - t0) % 8).min(t1 - t);
            out.push(Segment { t, b, ty, tx, n });
            t += n;
        }
    }
}

/// The mask of the lanes `j` with `lo <= j < hi`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn in_range(lo: isize, hi: isize) -> __m256i {
    let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_andnot_si256(
        _mm256_cmpgt_epi32(_mm256_set1_epi32(lo as i32), idx),
        _mm256_cmpgt_epi32(_mm256_set1_epi32(hi as i32), idx),
    )
}

/// `V[xi][c][t - t0] = (B^T d B)[xi]` for the tiles of `segs` (from `t0`, at most [`NT`]) of
/// `inp`, with `B^T = [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]]`; position
/// `xi` starts at `xi * plane` of `v` ([`v_plane`]), its lanes past the last tile zero.
///
/// Eight tiles (a group of lanes) at a time: for each patch row, the even and odd columns of
/// each segment's 18 input columns are split into vectors (masked loads at the borders) and
/// blended into the group's lanes, so each of the 16 positions is a few vector adds and one
/// store.
///
/// # Safety
/// AVX2 and FMA are available; `inp` describes the input; `segs` are tiles of it from `t0`; `v`
/// holds 16 planes of `plane` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn input_transform(
    inp: &Tiling,
    segs: &[Segment],
    t0: usize,
    v: *mut f32,
    plane: usize,
) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        // Per group of 8 lanes, each of its segments' patch rows and four loads.
        let groups = seg_plans::<4, 4>(inp, segs, t0, (-1, 2), LOADS, 18);
        // Channel by channel, so that the reads follow each channel's rows (group by group,
        // each group's 4 rows of every channel would be streams too many to prefetch).
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            // The rows PREFETCH_CHANNELS (two) channels ahead, into L1.
            prefetch_rows(inp, &groups, ci, &[0, 17]);
            for (gi, plans) in groups.iter().enumerate() {
                let t8 = 8 * gi;
                // Patch row a's d B (d0 - d2, d1 + d2, d2 - d1, d1 - d3 of each lane's columns
                // d0..d3), its segments' lanes blended.
                let row = |a: usize| {
                    let [e, o, e1, o1] = patch_row(chan, plans, a, &LOADS, |l| {
                        let (e, o) = split_even_odd(l[0], l[1]);
                        let (e1, o1) = split_even_odd(l[2], l[3]);
                        [e, o, e1, o1]
                    });
                    [
                        _mm256_sub_ps(e, e1),
                        _mm256_add_ps(o, e1),
                        _mm256_sub_ps(e1, o),
                        _mm256_sub_ps(o, o1),
                    ]
                };
                let dst = v.add(ci * NT + t8);
                let put = |r: usize, vals| put_positions(dst, plane, r, vals);
                // B^T over the patch rows, two rows live at a time: V0 = r0 - r2, V1 = r1 + r2,
                // V2 = r2 - r1, V3 = r1 - r3.
                let (r0, r2) = (row(0), row(2));
                put(0, sub_vectors(r0, r2));
                let r1 = row(1);
                put(1, std::array::from_fn(|k| _mm256_add_ps(r1[k], r2[k])));
                put(2, sub_vectors(r2, r1));
                put(3, sub_vectors(r1, row(3)));
            }
        }
    }
}

/// [`input_transform`] at stride 2: `V[xi][c][t - t0] = (B^T d B)[xi]` for each tile's 5x5
/// input patch `d` (from row and column `4 ty - 1`, `4 tx - 1`), with
/// `B^T = [[1, 0, -1, 0, 0], [0, 0, 1, 0, 0], [0, 0, -1, 0, 1], [0, 1, 0, 0, 0],
/// [0, 0, 0, 1, 0]]` ([`transform_kernel_s2`]).
///
/// Eight tiles at a time: for each patch row, the 33 columns from lane 0's are five loads
/// taken apart into the lanes' patch columns 0-4 ([`columns_by4`]).
///
/// # Safety
/// As for [`input_transform`], with 25 planes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn input_transform_s2(
    inp: &Tiling,
    segs: &[Segment],
    t0: usize,
    v: *mut f32,
    plane: usize,
) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        let groups = seg_plans::<5, 5>(inp, segs, t0, (-1, 4), LOADS_S2, 33);
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            // The rows two channels ahead, into L1 (as in input_transform).
            prefetch_rows(inp, &groups, ci, &[0, 16, 32]);
            for (gi, plans) in groups.iter().enumerate() {
                // Patch row a's d B (d0 - d2, d2, d4 - d2, d1, d3 of each lane's columns
                // d0..d4), its segments' lanes blended.
                let row = |a: usize| {
                    let [d0, d1, d2, d3, d4] =
                        patch_row(chan, plans, a, &LOADS_S2, |l| columns_by4(l));
                    [_mm256_sub_ps(d0, d2), d2, _mm256_sub_ps(d4, d2), d1, d3]
                };
                let dst = v.add(ci * NT + 8 * gi);
                let put = |r: usize, vals| put_positions(dst, plane, r, vals);
                // B^T over the patch rows: V0 = r0 - r2, V1 = r2, V2 = r4 - r2, V3 = r1, V4 = r3.
                let r2 = row(2);
                put(0, sub_vectors(row(0), r2));
                put(1, r2);
                put(2, sub_vectors(row(4), r2));
                put(3, row(1));
                put(4, row(3));
            }
        }
    }
}

/// [`input_transform`] for F(4x4, 3x3): `V[xi][c][t - t0] = (B^T d B)[xi]` for each tile's
/// 6x6 input patch `d` (from row and column `4 ty - 1`, `4 tx - 1`), with
/// `B^T = [[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
/// [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]]` ([`bt6`]).
///
/// Eight tiles at a time, as at stride 2: a patch row's 34 columns from lane 0's are six loads
/// taken apart into the lanes' patch columns 0-5 ([`columns_by4`]).
///
/// # Safety
/// As for [`input_transform`], with 36 planes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn input_transform_f4(
    inp: &Tiling,
    segs: &[Segment],
    t0: usize,
    v: *mut f32,
    plane: usize,
) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        let groups = seg_plans::<6, 6>(inp, segs, t0, (-1, 4), LOADS_F4, 34);
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            prefetch_rows(inp, &groups, ci, &[0, 16, 32]);
            for (gi, plans) in groups.iter().enumerate() {
                // Patch row a's d B, its segments' lanes blended.
                let mut rows = [[_mm256_setzero_ps(); 6]; 6];
                for (a, r) in rows.iter_mut().enumerate() {
                    let d = patch_row(chan, plans, a, &LOADS_F4, |l| columns_by4(l));
                    *r = bt6(d);
                }
                let dst = v.add(ci * NT + 8 * gi);
                // B^T over the patch rows, column by column: position (j, k) is 6 j + k.
                let [r0, r1, r2, r3, r4, r5] = rows;
                for k in 0..6 {
                    let col = bt6([r0[k], r1[k], r2[k], r3[k], r4[k], r5[k]]);
                    for (j, val) in col.into_iter().enumerate() {
                        _mm256_storeu_ps(dst.add((6 * j + k) * plane), val);
                    }
                }
            }
        }
    }
}

/// `B^T d` for F(4x4, 3x3) over six vectors ([`input_transform_f4`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn bt6(d: [__m256; 6]) -> [__m256; 6] {
    let (two, four, five) = (
        _mm256_set1_ps(2.0),
        _mm256_set1_ps(4.0),
        _mm256_set1_ps(5.0),
    );
    // d4 - 4 d2 and d3 - 4 d1; d4 - d2 and 2 (d3 - d1).
    let t1 = _mm256_fnmadd_ps(four, d[2], d[4]);
    let t2 = _mm256_fnmadd_ps(four, d[1], d[3]);
    let t3 = _mm256_sub_ps(d[4], d[2]);
    let t4 = _mm256_mul_ps(two, _mm256_sub_ps(d[3], d[1]));
    [
        _mm256_fmadd_ps(four, d[0], _mm256_fnmadd_ps(five, d[2], d[4])),
        _mm256_add_ps(t1, t2),
        _mm256_sub_ps(t1, t2),
        _mm256_add_ps(t3, t4),
        _mm256_sub_ps(t3, t4),
        _mm256_fmadd_ps(four, d[1], _mm256_fnmadd_ps(five, d[3], d[5])),
    ]
}

/// Offsets (floats from patch column 0 of lane 0) of [`input_transform_f4`]'s loads of a
/// patch row: 32 columns, then the two after them in the last lane.
pub(crate) const LOADS_F4: [isize; 6] = [0, 8, 16, 24, 25, 26];

/// Row `r` of a tile group's transformed positions, `N` of them (`vals[k]` is position
/// `N r + k`), stored at `dst` in planes `plane` floats apart.
///
/// # Safety
/// `dst` has room for the positions; AVX2 and FMA are present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn put_positions<const N: usize>(
    dst: *mut f32,
    plane: usize,
    r: usize,
    vals: [__m256; N],
) {
    unsafe {
        for (k, val) in vals.into_iter().enumerate() {
            _mm256_storeu_ps(dst.add((N * r + k) * plane), val);
        }
    }
}

/// `a - b`, vector by vector.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn sub_vectors<const N: usize>(a: [__m256; N], b: [__m256; N]) -> [__m256; N] {
    std::array::from_fn(|k| _mm256_sub_ps(a[k], b[k]))
}

/// The patch columns of eight tiles 4 columns apart from the loads of a patch row at
/// [`LOADS_S2`] or [`LOADS_F4`]: columns 0-3 are the first 32 floats by their index modulo 4
/// ([`split_by4`]); column `4 + j` is column `j` one lane on, its last lane from load `4 + j`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn columns_by4<const N: usize>(l: [__m256; N]) -> [__m256; N] {
    let next_lane = _mm256_setr_epi32(1, 2, 3, 4, 5, 6, 7, 0);
    let mut d = [_mm256_setzero_ps(); N];
    d[..4].copy_from_slice(&split_by4(l[0], l[1], l[2], l[3]));
    for j in 4..N {
        d[j] = _mm256_blend_ps::<0x80>(_mm256_permutevar8x32_ps(d[j - 4], next_lane), l[j]);
    }
    d
}

/// Offsets (floats from patch column 0 of lane 0) of [`input_transform_s2`]'s loads of a
/// patch row: 32 columns, then the one after them in the last lane.
pub(crate) const LOADS_S2: [isize; 5] = [0, 8, 16, 24, 25];

/// The 32 floats `a, b, c, e` by their index modulo 4: `out[r][j] = float 4 j + r`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn split_by4(a: __m256, b: __m256, c: __m256, e: __m256) -> [__m256; 4] {
    // Groups of four floats 0 | 4, 1 | 5, 2 | 6, 3 | 7 in the two 128-bit lanes, then a 4x4
    // transpose per lane.
    let t0 = _mm256_permute2f128_ps::<0x20>(a, c);
    let t1 = _mm256_permute2f128_ps::<0x31>(a, c);
    let t2 = _mm256_permute2f128_ps::<0x20>(b, e);
    let t3 = _mm256_permute2f128_ps::<0x31>(b, e);
    let (u0, u1) = (_mm256_unpacklo_ps(t0, t1), _mm256_unpacklo_ps(t2, t3));
    let (u2, u3) = (_mm256_unpackhi_ps(t0, t1), _mm256_unpackhi_ps(t2, t3));
    [
        _mm256_shuffle_ps::<0x44>(u0, u1),
        _mm256_shuffle_ps::<0xEE>(u0, u1),
        _mm256_shuffle_ps::<0x44>(u2, u3),
        _mm256_shuffle_ps::<0xEE>(u2, u3),
    ]
}

/// Per group of 8 lanes of the block from tile `t0`, how each segment of `segs` reads its
/// tiles' `R` rows (from row and column `step ty + first`, `step tx + first` of tile
/// `(ty, tx)`), each with loads at the column offsets `loads` covering `span` columns.
///
/// # Safety
/// AVX2 and FMA are available; `segs` are tiles of `inp` from `t0`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn seg_plans<const L: usize, const R: usize>(
    t: &Tiling,
    segs: &[Segment],
    t0: usize,
    (first, step): (isize, isize),
    loads: [isize; L],
    span: isize,
) -> Vec<Vec<SegPlan<L, R>>> {
    let (h, w) = (t.h as isize, t.w as isize);
    let mut groups = Vec::with_capacity(NT / 8);
    let mut s = 0;
    for t8 in (0..NT).step_by(8) {
        let g1 = t0 + t8 + 8;
        let mut plans = Vec::new();
        while s < segs.len() && segs[s].t < g1 {
            let sg = segs[s];
            let lane = (sg.t - (t0 + t8)) as isize;
            // Column 0 of lane j is column x0 + step j.
            let x0 = step * (sg.tx as isize - lane) + first;
            plans.push(SegPlan {
                img: sg.b,
                whole: lane == 0 && sg.n == 8,
                lanes: _mm256_castsi256_ps(in_range(lane, lane + sg.n as isize)),
                interior: x0 >= 0 && x0 + span <= w,
                masks: std::array::from_fn(|q| in_range(-(x0 + loads[q]), w - (x0 + loads[q]))),
                rows: std::array::from_fn(|a| {
                    let iy = step * sg.ty as isize + first + a as isize;
                    (0..h).contains(&iy).then_some(iy * w + x0)
                }),
            });
            s += 1;
        }
        groups.push(plans);
    }
    groups
}

/// Patch row `a` of the tiles of a group's `plans`, each segment's `L` loads at the column
/// offsets `loads` from its row in `chan(image)` (masked at the borders, zero in the padding)
/// taken apart by `split` into `N` vectors over its tiles, and the segments' lanes blended:
/// what every transform reads of a row.
///
/// # Safety
/// AVX2 and FMA are available; `plans` come from [`seg_plans`] of the tiling `chan` reads.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn patch_row<const L: usize, const R: usize, const N: usize>(
    chan: impl Fn(usize) -> *const f32,
    plans: &[SegPlan<L, R>],
    a: usize,
    loads: &[isize; L],
    split: impl Fn([__m256; L]) -> [__m256; N],
) -> [__m256; N] {
    unsafe {
        let mut d = [_mm256_setzero_ps(); N];
        for pl in plans {
            let Some(off) = pl.rows[a] else { continue };
            let r = chan(pl.img).wrapping_offset(off);
            let l: [__m256; L] = std::array::from_fn(|q| {
                let p = r.wrapping_offset(loads[q]);
                if pl.interior {
                    _mm256_loadu_ps(p)
                } else {
                    _mm256_maskload_ps(p, pl.masks[q])
                }
            });
            let new = split(l);
            if pl.whole {
                d = new;
            } else {
                for (acc, new) in d.iter_mut().zip(new) {
                    *acc = _mm256_blendv_ps(*acc, new, pl.lanes);
                }
            }
        }
        d
    }
}

/// Channels ahead whose patch rows [`input_transform`] prefetches.
pub(crate) const PREFETCH_CHANNELS: usize = 2;

/// The patch rows of channel `ci + PREFETCH_CHANNELS` that `groups` read, into L1 (the lines
/// at the column offsets `cols` of each): the input transforms' prefetch.
///
/// # Safety
/// AVX2 is available (prefetches never fault; the addresses are computed in bounds of the
/// tiling).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn prefetch_rows<const L: usize, const R: usize>(
    inp: &Tiling,
    groups: &[Vec<SegPlan<L, R>>],
    ci: usize,
    cols: &[usize],
) {
    if ci + PREFETCH_CHANNELS >= inp.c {
        return;
    }
    for pl in groups.iter().flatten() {
        let chan = inp
            .x
            .wrapping_add((pl.img * inp.c + ci + PREFETCH_CHANNELS) * inp.h * inp.w);
        for off in pl.rows.into_iter().flatten() {
            let r = chan.wrapping_offset(off);
            for &q in cols {
                _mm_prefetch::<_MM_HINT_T0>(r.wrapping_add(q) as *const i8);
            }
        }
    }
}

/// Offsets (floats from patch column 0 of lane 0) of the four loads of a patch row: the
/// even and odd columns from 0, then from 2.
pub(crate) const LOADS: [isize; 4] = [0, 8, 2, 10];

/// How a segment's lanes read a tile's rows: `R` rows by `L` vector loads each (the input
/// transform's 4 patch rows of [`LOADS`], the output gradient's 2 rows of 16 columns).
#[cfg(target_arch = "x86_64")]
pub(crate) struct SegPlan<const L: usize, const R: usize> {
    img: usize,
    /// The segment fills the group (no blend).
    whole: bool,
    /// Its lanes.
    lanes: __m256,
    /// Its columns lie inside the rows (no masks).
    interior: bool,
    /// Per load, its lanes inside the row.
    masks: [__m256i; L],
    /// Per row, its offset in the channel plane (from column 0 of lane 0), or `None` in the
    /// padding (or past the image).
    rows: [Option<isize>; R],
}

/// Floats from one position's `V` to the next: `c x NT`, plus one cache line so that the 16
/// stores of a tile group's channel do not all fall into one L1 set (the planes were
/// multiples of 4 KiB apart).
pub(crate) fn v_plane(c: usize) -> usize {
    c * NT + 16
}

/// The even and odd elements of the 16 floats `a, b`, in order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn split_even_odd(a: __m256, b: __m256) -> (__m256, __m256) {
    // Per 128-bit lane: a's evens then b's evens (a0 a2 b0 b2 | a4 a6 b4 b6).
    let e = _mm256_shuffle_ps::<0x88>(a, b);
    let o = _mm256_shuffle_ps::<0xDD>(a, b);
    // Lanes of 64 bits in the order 0 2 1 3: a0 a2 a4 a6 b0 b2 b4 b6.
    let fix = |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(v)));
    (fix(e), fix(o))
}

/// Everything a thread needs to run its blocks.
pub(crate) struct Problem<'a> {
    inp: Tiling,
    /// The tile (stride 1: F(2x2) or F(4x4); stride 2).
    tile: Tile,
    /// The input gradient of a stride-2 convolution ([`forward::conv3x3_s2_input_gradient`]): `inp`
    /// is the output gradient, tiled by 4x4 blocks of the input gradient.
    transposed: bool,
    /// The transformed weights, `tile.positions() x m x c`.
    u: *const f32,
    m: usize,
    bias: Option<&'a [f32]>,
    y: *mut f32,
    /// The output's rows and columns.
    out_hw: (usize, usize),
    /// The tile kernel's level ([`tile_kernel`]).
    level: Level,
}

// SAFETY: `u` and the input are only read; each thread writes the output pixels of its own
// tiles only.
unsafe impl Send for Problem<'_> {}

unsafe impl Sync for Problem<'_> {}

/// The 4x4 output blocks of the group of eight tiles from `t0 + t8` into output channel `o`
/// of `pb`'s output: `out[dy]` is row `dy` of the eight blocks, 32 pixels, written for each
/// segment of `segs` from `*s` that starts in the group (`*s` moves past them). A whole group
/// in one segment is stored straight; other segments, and rows cut by the map's edges, go
/// through a row buffer.
///
/// # Safety
/// AVX2 and FMA are available; `segs` are the block's tiles from `t0`; `pb`'s output is what
/// it describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn store_blocks4(
    pb: &Problem,
    o: usize,
    (segs, s): (&[Segment], &mut usize),
    (t0, t8): (usize, usize),
    out: &[[__m256; 4]; 4],
) {
    unsafe {
        let ((h, w), m) = (pb.out_hw, pb.m);
        let mut row = [0.0f32; 32];
        while *s < segs.len() && segs[*s].t < t0 + t8 + 8 {
            let Segment { t, b, ty, tx, n } = segs[*s];
            let lane = t - (t0 + t8);
            let (oy, ox) = (4 * ty, 4 * tx);
            let plane = pb.y.add((b * m + o) * h * w);
            let width = (4 * n).min(w - ox);
            for (dy, vals) in out.iter().enumerate().take(h - oy) {
                let d = plane.add((oy + dy) * w + ox);
                if lane == 0 && width == 32 {
                    for (q, v) in vals.iter().enumerate() {
                        _mm256_storeu_ps(d.add(8 * q), *v);
                    }
                } else {
                    for (q, v) in vals.iter().enumerate() {
                        _mm256_storeu_ps(row.as_mut_ptr().add(8 * q), *v);
                    }
                    std::ptr::copy_nonoverlapping(row.as_ptr().add(4 * lane), d, width);
                }
            }
            *s += 1;
        }
    }
}

/// The inverse of [`split_by4`]: the 32 floats with float `4 j + r` from `p[r][j]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn join_by4(p: [__m256; 4]) -> [__m256; 4] {
    // A 4x4 transpose per 128-bit lane (floats 0-15 in the low lanes, 16-31 in the high),
    // then the lanes in order.
    let (u0, u1) = (
        _mm256_unpacklo_ps(p[0], p[1]),
        _mm256_unpacklo_ps(p[2], p[3]),
    );
    let (u2, u3) = (
        _mm256_unpackhi_ps(p[0], p[1]),
        _mm256_unpackhi_ps(p[2], p[3]),
    );
    let q0 = _mm256_shuffle_ps::<0x44>(u0, u1);
    let q1 = _mm256_shuffle_ps::<0xEE>(u0, u1);
    let q2 = _mm256_shuffle_ps::<0x44>(u2, u3);
    let q3 = _mm256_shuffle_ps::<0xEE>(u2, u3);
    [
        _mm256_permute2f128_ps::<0x20>(q0, q1),
        _mm256_permute2f128_ps::<0x20>(q2, q3),
        _mm256_permute2f128_ps::<0x31>(q0, q1),
        _mm256_permute2f128_ps::<0x31>(q2, q3),
    ]
}

/// `G^T d G` of a transformed 4x4 tile `d` (row by row): the 3x3 kernel whose transform
/// [`transform_kernel`] is adjoint to, with `G^T = [[1, 1/2, 1/2, 0], [0, 1/2, -1/2, 0],
/// [0, 1/2, 1/2, 1]]`.
pub(crate) fn transform_kernel_adjoint(d: &[f32; XI]) -> [f32; 9] {
    // G^T applied to four values: a + (b + e) / 2, (b - e) / 2, (b + e) / 2 + f.
    let gt = |a: f32, b: f32, e: f32, f: f32| {
        let s = 0.5 * (b + e);
        [a + s, 0.5 * (b - e), s + f]
    };
    // G^T d: three rows over the tile's four columns.
    let cols: [[f32; 3]; 4] = std::array::from_fn(|j| gt(d[j], d[4 + j], d[8 + j], d[12 + j]));
    let mut k = [0.0f32; 9];
    for r in 0..3 {
        let row = gt(cols[0][r], cols[1][r], cols[2][r], cols[3][r]);
        k[3 * r..3 * r + 3].copy_from_slice(&row);
    }
    k
}

#[cfg(test)]
mod tests;
