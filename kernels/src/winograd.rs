//! 3x3 convolutions (padding 1; stride 1, and stride 2 for the forward and the input
//! gradient) by Winograd's minimal filtering F(2x2, 3x3).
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
//! output gradient and the same 25 products ([`conv3x3_s2_input_gradient`]).
//!
//! They run on the channel-vector product's AVX2 tile kernel
//! ([`crate::shift_gemm_t`]) with the roles of its operands swapped: the 64 lanes of a panel
//! are 64 tiles (`V` is written by the input transform straight in the panel layout, one
//! block of 64 tiles at a time), and the kernel's six "pixels" are six output channels, each
//! read through its own pointer into its row of `U`. The accumulator blocks then hold, for
//! six channels, the 64 tiles along the vectors, which is the layout the output transform
//! needs to write the NCHW rows.
//!
//! With too few tiles for a block of 64 per thread (the 4x5-8x10 maps at stride 1) the
//! operands go the other way round, as in the direct product: the output channels split
//! among the threads, `U` transformed a 64-channel panel at a time straight into the
//! kernel's panel layout, six tiles the kernel's "pixels" ([`run_panels`]).
//!
//! The weight gradient is the adjoint of that: `dU[xi][o][c] = sum_t Mg[xi][o][t]
//! V[xi][c][t]` with `Mg = A dy A^T` the transformed output gradient of each tile, and
//! `gw = G^T dU G` per channel pair ([`conv3x3_s1_weight_gradient`]). Its 16 products per
//! block of tiles (the tiles their depth) run, each thread into its own `dU`, on the same tile
//! kernel up to 192 input channels (the output gradient transformed tile-major, so that its
//! 64 channels are a panel's lanes and six input channels the kernel's "pixels"), and on
//! `matrixmultiply` above. With few tiles (the 4x5-16x20 maps) all the tiles are transformed
//! first and are the products' depth, so that no thread's `dU` is summed into another's: up to
//! 224 tiles the threads split the channel groups, and each group's 16 positions go from the
//! accumulators straight to `gw` ([`weight_gradient_fused`]); with more tiles and many channel
//! pairs the threads split the positions of one `dU` ([`weight_gradient_by_positions`]).
//!
//! Only f32 on AVX2 with FMA takes this path ([`ok`], [`weight_gradient_ok`]). The
//! transforms' coefficients (0, +-1, +-1/2) are exact in binary; the adds they take round,
//! and on a 64->64 56x80 layer the largest error against an f64 direct sum is 1.5x the direct
//! f32 product's (1.4e-5 against 9.3e-6 for inputs and weights in [-1, 1); the conv tests
//! hold it under 3x). Benchmarks count a Winograd call's GFLOP/s by the direct convolution's
//! flops, as effective rates ([`crate::conv::ConvAlgorithm`]).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::conv::Conv2dGeom;
use crate::scratch;
use crate::shift_gemm_t::WeightSrc;
use rayon::prelude::*;

/// Tiles per block: the width of one panel of the tile kernel (four 16-lane columns).
pub(crate) const NT: usize = 64;

/// Output channels per kernel call (the tile kernel's six "pixels").
pub(crate) const OG: usize = 6;

/// Input channels per depth block: the block's `TKC x 64` panel of `V` stays in L1 while
/// the kernel passes over all the output channels. (A/B on five 14x20-56x80 layers: 64, 128
/// and 192 -3.2 to +3.1 % against 96, 48 -8.3 to +1.1 %.)
const TKC: usize = 96;

/// Positions of a transformed 4x4 tile.
const XI: usize = 16;

/// Positions of a transformed 5x5 tile at stride 2 ([`transform_kernel_s2`]).
const XI2: usize = 25;

/// Positions of a transformed tile at `stride` (1 or 2).
fn positions(stride: usize) -> usize {
    if stride == 2 {
        XI2
    } else {
        XI
    }
}

/// `U[xi][o][c] = (G g G^T)[xi]` (at [`u_index`]) for every output channel `o < m` and input channel `c < c_in`
/// of the 3x3 kernels `g[ky][kx] = w[o, 9 c + 3 ky + kx]`, with
/// `G = [[1, 0, 0], [1/2, 1/2, 1/2], [1/2, -1/2, 1/2], [0, 0, 1]]`.
///
/// Eight input channels at a time where their kernels are nine contiguous floats (row-major
/// weights, and the flipped kernel of an input gradient): eight kernels through an 8x8
/// transpose, so the taps are vectors over the channels.
///
/// # Safety
/// `src` describes an `m x 9 c_in` matrix; AVX2 and FMA are present.
#[cfg(target_arch = "x86_64")]
unsafe fn filter_transform(src: &WeightSrc, m: usize, c_in: usize, stride: usize) -> scratch::Buf {
    let mut u = scratch::take(positions(stride) * m * c_in);
    let up = u.as_mut_ptr() as usize;
    (0..m).into_par_iter().for_each(|o| {
        // SAFETY: as for the function; row o of each position is this task's own.
        unsafe { filter_row(src, o, m, c_in, stride, up as *mut f32) }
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
unsafe fn filter_row(src: &WeightSrc, o: usize, m: usize, c_in: usize, stride: usize, u: *mut f32) {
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
            let put = |(xi, v)| _mm256_storeu_ps(u.add(u_index(xi, o, c, m, c_in)), v);
            if stride == 2 {
                transform_kernel_s2(&g, add)
                    .into_iter()
                    .enumerate()
                    .for_each(put);
            } else {
                transform_kernel(
                    &g,
                    add,
                    |a, b| _mm256_sub_ps(a, b),
                    |a| _mm256_mul_ps(a, half),
                )
                .into_iter()
                .enumerate()
                .for_each(put);
            }
            c += 8;
        }
        for c in c..c_in {
            let g: [f32; 9] = std::array::from_fn(|t| src.at(o, 9 * c + t));
            let put = |(xi, v)| *u.add(u_index(xi, o, c, m, c_in)) = v;
            if stride == 2 {
                transform_kernel_s2(&g, |a, b| a + b)
                    .into_iter()
                    .enumerate()
                    .for_each(put);
            } else {
                transform_kernel(&g, |a, b| a + b, |a, b| a - b, |a| 0.5 * a)
                    .into_iter()
                    .enumerate()
                    .for_each(put);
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
unsafe fn kernels8(base: *const f32, step: isize, rev: bool) -> [__m256; 9] {
    unsafe {
        let rows: [__m256; 8] =
            std::array::from_fn(|i| _mm256_loadu_ps(base.offset(i as isize * step)));
        let t = crate::shift_gemm_t::transpose8(rows);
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
/// channels, read 384 bytes at a time 1 KiB apart, were short streams the prefetchers did
/// not follow: against the channel-vector product, A/B pair medians of 6, the 256->256 14x20
/// forward went from 1.25-1.44x to 2.05x, the 768->256 14x20 input gradient from 1.34-1.49x
/// to 1.89x, the 256->256 8x10 forward from 1.10x to 1.36x.)
fn u_index(xi: usize, o: usize, c: usize, m: usize, c_in: usize) -> usize {
    let pc = c / TKC * TKC;
    xi * m * c_in + pc * m + o * TKC.min(c_in - pc) + c - pc
}

/// `G g G^T` of a 3x3 kernel (its taps row by row), over any values with an add, a
/// subtract and a halving.
#[inline(always)]
fn transform_kernel<V: Copy>(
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
fn transform_kernel_s2<V: Copy>(g: &[V; 9], add: impl Fn(V, V) -> V) -> [V; XI2] {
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

/// A run of `n` tiles from tile `t`, in image `b` at tile row `ty` from tile column `tx`.
#[derive(Clone, Copy, Debug)]
struct Segment {
    t: usize,
    b: usize,
    ty: usize,
    tx: usize,
    n: usize,
}

/// The input of the convolution and its tiling.
#[derive(Clone, Copy)]
struct Tiling {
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
fn in_range(lo: isize, hi: isize) -> __m256i {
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
unsafe fn input_transform(inp: &Tiling, segs: &[Segment], t0: usize, v: *mut f32, plane: usize) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        // Per group of 8 lanes, each of its segments' patch rows and four loads.
        let groups = seg_plans::<4, 4>(inp, segs, t0, (-1, 2), LOADS, 18);
        // Channel by channel, so that the reads follow each channel's rows (group by group,
        // each group's 4 rows of every channel were streams too many to prefetch). Against the
        // channel-vector product, A/B pair medians of 6, group by group and channel by channel
        // in otherwise the same code: the 64->64 56x80 input gradient 1.24x and 1.50x, the
        // 256->256 14x20 forward 1.27x and 1.44x.
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            // The rows two channels ahead, into L1 (A/B +4-6 % on four layers; 1, 4 and 8
            // channels ahead -0.6 to +1.4 % against 2).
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
/// Eight tiles at a time: for each patch row, the 33 columns from lane 0's are four loads
/// split into their columns modulo 4 ([`split_by4`]), which are the lanes' patch columns 0-3;
/// column 4 is column 0 one lane on, its last lane from a fifth load.
///
/// # Safety
/// As for [`input_transform`], with 25 planes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn input_transform_s2(inp: &Tiling, segs: &[Segment], t0: usize, v: *mut f32, plane: usize) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        let groups = seg_plans::<5, 5>(inp, segs, t0, (-1, 4), LOADS_S2, 33);
        let next_lane = _mm256_setr_epi32(1, 2, 3, 4, 5, 6, 7, 0);
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            // The rows two channels ahead, into L1 (as in input_transform).
            prefetch_rows(inp, &groups, ci, &[0, 16, 32]);
            for (gi, plans) in groups.iter().enumerate() {
                // Patch row a's d B (d0 - d2, d2, d4 - d2, d1, d3 of each lane's columns
                // d0..d4), its segments' lanes blended.
                let row = |a: usize| {
                    let [d0, d1, d2, d3, d4] = patch_row(chan, plans, a, &LOADS_S2, |l| {
                        let [d0, d1, d2, d3] = split_by4(l[0], l[1], l[2], l[3]);
                        let d4 =
                            _mm256_blend_ps::<0x80>(_mm256_permutevar8x32_ps(d0, next_lane), l[4]);
                        [d0, d1, d2, d3, d4]
                    });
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

/// Row `r` of a tile group's transformed positions, `N` of them (`vals[k]` is position
/// `N r + k`), stored at `dst` in planes `plane` floats apart.
///
/// # Safety
/// `dst` has room for the positions; AVX2 and FMA are present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn put_positions<const N: usize>(dst: *mut f32, plane: usize, r: usize, vals: [__m256; N]) {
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
fn sub_vectors<const N: usize>(a: [__m256; N], b: [__m256; N]) -> [__m256; N] {
    std::array::from_fn(|k| _mm256_sub_ps(a[k], b[k]))
}

/// Offsets (floats from patch column 0 of lane 0) of [`input_transform_s2`]'s loads of a
/// patch row: 32 columns, then the one after them in the last lane.
const LOADS_S2: [isize; 5] = [0, 8, 16, 24, 25];

/// The 32 floats `a, b, c, e` by their index modulo 4: `out[r][j] = float 4 j + r`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn split_by4(a: __m256, b: __m256, c: __m256, e: __m256) -> [__m256; 4] {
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
unsafe fn seg_plans<const L: usize, const R: usize>(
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
unsafe fn patch_row<const L: usize, const R: usize, const N: usize>(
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
const PREFETCH_CHANNELS: usize = 2;

/// The patch rows of channel `ci + PREFETCH_CHANNELS` that `groups` read, into L1 (the lines
/// at the column offsets `cols` of each): the input transforms' prefetch.
///
/// # Safety
/// AVX2 is available (prefetches never fault; the addresses are computed in bounds of the
/// tiling).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn prefetch_rows<const L: usize, const R: usize>(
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
const LOADS: [isize; 4] = [0, 8, 2, 10];

/// How a segment's lanes read a tile's rows: `R` rows by `L` vector loads each (the input
/// transform's 4 patch rows of [`LOADS`], the output gradient's 2 rows of 16 columns).
#[cfg(target_arch = "x86_64")]
struct SegPlan<const L: usize, const R: usize> {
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
fn v_plane(c: usize) -> usize {
    c * NT + 16
}

/// The even and odd elements of the 16 floats `a, b`, in order.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn split_even_odd(a: __m256, b: __m256) -> (__m256, __m256) {
    // Per 128-bit lane: a's evens then b's evens (a0 a2 b0 b2 | a4 a6 b4 b6).
    let e = _mm256_shuffle_ps::<0x88>(a, b);
    let o = _mm256_shuffle_ps::<0xDD>(a, b);
    // Lanes of 64 bits in the order 0 2 1 3: a0 a2 a4 a6 b0 b2 b4 b6.
    let fix = |v: __m256| _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(v)));
    (fix(e), fix(o))
}

/// Everything a thread needs to run its blocks.
struct Problem<'a> {
    inp: Tiling,
    /// 1 or 2.
    stride: usize,
    /// The input gradient of a stride-2 convolution ([`conv3x3_s2_input_gradient`]): `inp`
    /// is the output gradient, tiled by 4x4 blocks of the input gradient.
    transposed: bool,
    /// The transformed weights, `positions(stride) x m x c`.
    u: *const f32,
    m: usize,
    bias: Option<&'a [f32]>,
    y: *mut f32,
    /// The output's rows and columns.
    out_hw: (usize, usize),
}

// SAFETY: `u` and the input are only read; each thread writes the output pixels of its own
// tiles only.
unsafe impl Send for Problem<'_> {}
unsafe impl Sync for Problem<'_> {}

/// Tiles `t0..t1` in blocks of up to [`NT`]: input transform, the 16 (at stride 2, 25)
/// products, output transform.
///
/// # Safety
/// AVX2 and FMA are available; `pb` describes the convolution's buffers and `t0..t1` its tiles.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_tiles(pb: &Problem, (t0, t1): (usize, usize)) {
    unsafe {
        let (c, m) = (pb.inp.c, pb.m);
        let ogs = m.div_ceil(OG);
        let plane = v_plane(c);
        let xis = positions(pb.stride);
        let mut v = scratch::take(xis * plane);
        let mut acc = scratch::take(xis * ogs * OG * NT);
        // The kernel's depth offsets (input channel p of a depth block's row of U).
        let offs: Vec<usize> = (0..TKC.min(c)).collect();
        let mut segs = Vec::new();
        for b0 in (t0..t1).step_by(NT) {
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            pb.inp.segments(t0, t1, &mut segs);
            if pb.transposed {
                input_transform_s2t(&pb.inp, &segs, t0, v.as_mut_ptr(), plane);
            } else if pb.stride == 2 {
                input_transform_s2(&pb.inp, &segs, t0, v.as_mut_ptr(), plane);
            } else {
                input_transform(&pb.inp, &segs, t0, v.as_mut_ptr(), plane);
            }
            // Only the 16-lane strips that hold tiles: a thread's last block is often partial
            // (200 tiles a thread on the 16x20 and 32x40 maps: 64, 64, 64 and 8).
            let (vp, ap) = (v.as_ptr(), acc.as_mut_ptr());
            match (t1 - t0).div_ceil(16) {
                1 => products::<1>(pb, vp, &offs, ap),
                2 => products::<2>(pb, vp, &offs, ap),
                3 => products::<3>(pb, vp, &offs, ap),
                _ => products::<4>(pb, vp, &offs, ap),
            }
            if pb.transposed {
                output_transform_s2t(pb, &segs, t0, acc.as_ptr(), ogs);
            } else if pb.stride == 2 {
                output_transform::<true>(pb, &segs, t0, acc.as_ptr(), ogs);
            } else {
                output_transform::<false>(pb, &segs, t0, acc.as_ptr(), ogs);
            }
        }
        scratch::give(v);
        scratch::give(acc);
    }
}

/// A block's products `M[xi][o][t] = sum_c U[xi][o][c] V[xi][c][t]` into `acc`
/// (`M[xi][og][6][NT]`), over the first `16 NV` tiles of the block's `V` (`v`).
///
/// # Safety
/// AVX2 and FMA are available; `v` holds the block's transformed input, `offs` its rows, `acc`
/// the block's accumulators.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn products<const NV: usize>(pb: &Problem, v: *const f32, offs: &[usize], acc: *mut f32) {
    unsafe {
        let (c, m) = (pb.inp.c, pb.m);
        let (ogs, plane) = (m.div_ceil(OG), v_plane(c));
        for xi in 0..positions(pb.stride) {
            for pc in (0..c).step_by(TKC) {
                let kc = TKC.min(c - pc);
                let panel = v.add(xi * plane + pc * NT);
                for og in 0..ogs {
                    let ct = acc.add((xi * ogs + og) * OG * NT);
                    // The six output channels' rows of U (the last channel repeated past m).
                    let src: [usize; OG] =
                        std::array::from_fn(|i| u_index(xi, (og * OG + i).min(m - 1), pc, m, c));
                    crate::shift_gemm_t::kernel_t_avx2::<NV, false>(
                        kc,
                        pb.u,
                        src.as_ptr(),
                        offs.as_ptr(),
                        std::ptr::null(),
                        panel,
                        ct,
                        pc == 0,
                    );
                }
            }
        }
    }
}

/// Input channels per kernel call on the few-tile path ([`run_panels`]): a position's
/// weight panel for them (`PKC x 64` floats, 16 KiB) stays in L1 while the calls pass over
/// the tile groups.
const PKC: usize = 64;

/// Input channels ahead of the weights' transform ([`filter_panel`]) that it prefetches.
const PF_AHEAD: isize = 16;

/// Output channels `o0..o0 + 64` (a panel) of the stride-1 transformed weights, as the tile
/// kernel's panels, one per position: `u[xi v_plane(c) + 64 p + j] = U[xi][o0 + j][p]`
/// (zero past `m`). The positions' planes are a line apart from a multiple of 4 KiB, as
/// [`v_plane`]'s, so that the 16 stores of a step do not all fall into one L1 set (with the
/// planes 128 KiB apart they did, and a profile put the time after the stores; the A/B
/// difference was within the noise).
///
/// Eight output channels at a time where their kernels are nine floats a constant stride
/// apart (row-major weights, and the flipped kernel of an input gradient): eight kernels
/// through an 8x8 transpose, so that the taps are vectors over the output channels.
///
/// # Safety
/// `src` describes an `m x 9 c` matrix; `u` holds `XI x v_plane(c)` floats; AVX2 and FMA are
/// present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn filter_panel(src: &WeightSrc, (o0, m): (usize, usize), c: usize, u: *mut f32) {
    unsafe {
        let half = _mm256_set1_ps(0.5);
        // Output channels o..o + 8 of input channel p: their kernels' first float, the stride
        // from one to the next and from one input channel to the next, reversed or not.
        let run = |o: usize, p: usize| match *src {
            WeightSrc::Mat { ptr, rs, cs: 1 } if o + 8 <= m => {
                Some((ptr.offset(o as isize * rs).add(9 * p), rs, 9, false))
            }
            WeightSrc::Flipped { ptr, m: mf, kk: 9 } if o + 8 <= m => {
                Some((ptr.add((p * mf + o) * 9), 9, 9 * mf as isize, true))
            }
            _ => None,
        };
        let one = |p: usize, j: usize| {
            let o = o0 + j;
            let g: [__m256; 9] = if let Some((base, step, next, rev)) = run(o, p) {
                // The same kernels PF_AHEAD input channels on, into L1.
                for i in 0..8 {
                    let ahead = base.wrapping_offset(i as isize * step + PF_AHEAD * next);
                    _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
                }
                kernels8(base, step, rev)
            } else {
                // Channels past m (zero) or a layout without the constant stride.
                std::array::from_fn(|tap| {
                    let lane: [f32; 8] = std::array::from_fn(|i| {
                        if o + i < m {
                            src.at(o + i, 9 * p + tap)
                        } else {
                            0.0
                        }
                    });
                    _mm256_loadu_ps(lane.as_ptr())
                })
            };
            let add = |a, b| _mm256_add_ps(a, b);
            let sub = |a, b| _mm256_sub_ps(a, b);
            let vals = transform_kernel(&g, add, sub, |a| _mm256_mul_ps(a, half));
            for (xi, v) in vals.iter().enumerate() {
                _mm256_store_ps(u.add(xi * v_plane(c) + p * NT + j), *v);
            }
        };
        // The flipped kernels of one input channel (the convolution's output channel) are one
        // contiguous run over the panel's channels: input channels outside. Row-major weights
        // are read eight rows at a time along the depth: eight streams (64 at a time, one per
        // channel of the panel, the prefetchers did not follow: the loads were most of the 42 %
        // of a 4x5 layer's samples in this transform). (One loop, so that `one` is inlined
        // once: with two call sites it stayed a call, its values spilled to the stack; A/B
        // 1.02-1.05x.)
        let by_depth = matches!(src, WeightSrc::Flipped { .. });
        let (outer, inner) = if by_depth { (c, NT / 8) } else { (NT / 8, c) };
        for a in 0..outer {
            for b in 0..inner {
                let (p, j) = if by_depth { (a, 8 * b) } else { (b, 8 * a) };
                one(p, j);
            }
        }
    }
}

/// [`crate::shift_gemm_t::kernel_t_avx2`] for one strip count.
#[cfg(target_arch = "x86_64")]
type KernelFn = unsafe fn(
    usize,
    *const f32,
    *const usize,
    *const usize,
    *const u32,
    *const f32,
    *mut f32,
    bool,
);

/// [`conv3x3`] at stride 1 for the output-channel panels `jp0..jp1` (64 channels each) and
/// all `tiles`: the products with the operands the other way round from [`run_tiles`]'s,
/// the transformed weights along the vectors and six tiles the tile kernel's "pixels", as in
/// the direct channel-vector product.
///
/// With fewer tiles than two blocks per thread (the 4x5 maps' 30, the 7x10 and 8x10 maps'
/// 100), splitting the tiles left threads idle or each reading all of `U` for one block.
/// Here each thread transforms the input of every tile (few tiles: cheap) and the weights of
/// its own channels only, a panel at a time (never the whole `U` to memory and back), and
/// reads each weight panel once per six tiles.
///
/// # Safety
/// `pb` (stride 1) describes valid input and output and `src` its `m x 9 c` weights; AVX2
/// and FMA are present; no other thread writes panels `jp0..jp1`' channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_panels(pb: &Problem, src: &WeightSrc, tiles: usize, (jp0, jp1): (usize, usize)) {
    unsafe {
        debug_assert!(pb.stride == 1 && !pb.transposed);
        if tiles == 0 {
            return;
        }
        let (c, m) = (pb.inp.c, pb.m);
        let plane = v_plane(c);
        // Each block of NT tiles' V, one after another.
        let blocks = tiles.div_ceil(NT);
        let mut v = scratch::take(blocks * XI * plane);
        let mut segs = Vec::new();
        for blk in 0..blocks {
            let (t0, t1) = (blk * NT, (blk * NT + NT).min(tiles));
            pb.inp.segments(t0, t1, &mut segs);
            input_transform(
                &pb.inp,
                &segs,
                t0,
                v.as_mut_ptr().add(blk * XI * plane),
                plane,
            );
        }
        // Tile t's lane of position 0, input channel 0 in v.
        let lane = |t: usize| (t / NT) * XI * plane + t % NT;
        let groups = tiles.div_ceil(OG);
        let mut acc = scratch::take(XI * groups * OG * NT);
        let mut u = scratch::take(XI * plane);
        let offs: Vec<usize> = (0..PKC.min(c)).map(|p| p * NT).collect();
        for jp in jp0..jp1 {
            let kernel: KernelFn = match (m - jp * NT).min(NT).div_ceil(16) {
                1 => crate::shift_gemm_t::kernel_t_avx2::<1, false>,
                2 => crate::shift_gemm_t::kernel_t_avx2::<2, false>,
                3 => crate::shift_gemm_t::kernel_t_avx2::<3, false>,
                _ => crate::shift_gemm_t::kernel_t_avx2::<4, false>,
            };
            filter_panel(src, (jp * NT, m), c, u.as_mut_ptr());
            for pc in (0..c).step_by(PKC) {
                let kc = PKC.min(c - pc);
                for xi in 0..XI {
                    let panel = u.as_ptr().add(xi * plane + pc * NT);
                    for tg in 0..groups {
                        // The group's six tiles (the last one repeated past the end).
                        let at: [usize; OG] = std::array::from_fn(|i| {
                            lane((tg * OG + i).min(tiles - 1)) + xi * plane + pc * NT
                        });
                        let ct = acc.as_mut_ptr().add((xi * groups + tg) * OG * NT);
                        let (vp, ap, op) = (v.as_ptr(), at.as_ptr(), offs.as_ptr());
                        kernel(kc, vp, ap, op, std::ptr::null(), panel, ct, pc == 0);
                    }
                }
            }
            output_panel(pb, jp, acc.as_ptr(), tiles);
        }
        scratch::give(v);
        scratch::give(acc);
        scratch::give(u);
    }
}

/// [`run_panels`] over `tiles` tiles with the 64-channel output panels split evenly among
/// the threads.
///
/// # Safety
/// As for [`run_panels`], over all of `pb`'s output channels.
#[cfg(target_arch = "x86_64")]
unsafe fn split_panels(pb: &Problem, src: &WeightSrc, tiles: usize) {
    let panels = pb.m.div_ceil(NT);
    let threads = rayon::current_num_threads().max(1).min(panels);
    (0..threads).into_par_iter().for_each(|t| {
        let (j0, j1) = (t * panels / threads, (t + 1) * panels / threads);
        // SAFETY: as for the function; each thread writes its own panels' channels.
        unsafe { run_panels(pb, src, tiles, (j0, j1)) }
    });
}

/// [`run_panels`]' output transform for panel `jp`: per tile and eight channels `y = A^T M
/// A + bias`, `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]`, from the accumulator blocks `acc`
/// (`M[xi][group][6][64]`, the channels along the vectors) into the NCHW output.
///
/// # Safety
/// AVX2 and FMA are available; `acc` holds panel `jp`'s products over `tiles`, and `pb`'s
/// output what it describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_panel(pb: &Problem, jp: usize, acc: *const f32, tiles: usize) {
    unsafe {
        let ((h, w), m) = (pb.out_hw, pb.m);
        let groups = tiles.div_ceil(OG);
        let (add, sub) = (|a, b| _mm256_add_ps(a, b), |a, b| _mm256_sub_ps(a, b));
        let a_t = |v: [__m256; 4]| [add(add(v[0], v[1]), v[2]), sub(sub(v[1], v[2]), v[3])];
        let mut vals = [[0.0f32; 8]; 4];
        for t in 0..tiles {
            let (b, ty, tx) = pb.inp.at(t);
            let (oy, ox) = (2 * ty, 2 * tx);
            let (g, i) = (t / OG, t % OG);
            for o0 in (jp * NT..m.min(jp * NT + NT)).step_by(8) {
                let at = |xi: usize| {
                    _mm256_load_ps(acc.add(((xi * groups + g) * OG + i) * NT + o0 - jp * NT))
                };
                // A^T over the columns of each of M's rows, then over the rows.
                let rows: [[__m256; 2]; 4] =
                    std::array::from_fn(|r| a_t(std::array::from_fn(|k| at(4 * r + k))));
                let lanes = 8.min(m - o0);
                let bias = match pb.bias {
                    Some(bv) => {
                        let l: [f32; 8] =
                            std::array::from_fn(|k| if k < lanes { bv[o0 + k] } else { 0.0 });
                        _mm256_loadu_ps(l.as_ptr())
                    }
                    None => _mm256_setzero_ps(),
                };
                for dx in 0..2 {
                    let out = a_t(std::array::from_fn(|r| rows[r][dx]));
                    for dy in 0..2 {
                        _mm256_storeu_ps(vals[2 * dy + dx].as_mut_ptr(), add(out[dy], bias));
                    }
                }
                for (px, lane_vals) in vals.iter().enumerate() {
                    let (y0, x0) = (oy + px / 2, ox + px % 2);
                    if y0 < h && x0 < w {
                        let first = pb.y.add((b * m + o0) * h * w + y0 * w + x0);
                        for (k, &val) in lane_vals[..lanes].iter().enumerate() {
                            *first.add(k * h * w) = val;
                        }
                    }
                }
            }
        }
    }
}

/// `y = A^T M A (+ bias)` for the block's tiles (from `t0`), written into the NCHW output,
/// with `A^T = [[1, 1, 1, 0], [0, 1, -1, -1]]` (`S2`: `[[1, 1, 0, 1, 0], [0, 1, 1, 0, 1]]`,
/// [`transform_kernel_s2`]); `acc` holds `M[xi][og][6][NT]`.
///
/// # Safety
/// AVX2 and FMA are available; `acc` holds the block's products; `pb`'s output what it
/// describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_transform<const S2: bool>(
    pb: &Problem,
    segs: &[Segment],
    t0: usize,
    acc: *const f32,
    ogs: usize,
) {
    unsafe {
        let ((h, w), m) = (pb.out_hw, pb.m);
        let mut rows = [[0.0f32; 16]; 2];
        for o in 0..m {
            let (og, i) = (o / OG, o % OG);
            let bias = _mm256_set1_ps(pb.bias.map_or(0.0, |b| b[o]));
            let at = |xi: usize, t8: usize| acc.add(((xi * ogs + og) * OG + i) * NT + t8);
            let mut s = 0;
            for t8 in (0..NT).step_by(8) {
                let group_end = t0 + t8 + 8;
                if s >= segs.len() || segs[s].t >= group_end {
                    continue;
                }
                let [y00, y01, y10, y11] = if S2 {
                    // A^T over the rows (m0 + m1 + m3, m1 + m2 + m4 of each), then over the
                    // columns, one row loaded at a time.
                    let row = |r: usize| {
                        let m: [__m256; 5] =
                            std::array::from_fn(|k| _mm256_load_ps(at(5 * r + k, t8)));
                        (
                            _mm256_add_ps(_mm256_add_ps(m[0], m[1]), m[3]),
                            _mm256_add_ps(_mm256_add_ps(m[1], m[2]), m[4]),
                        )
                    };
                    let r1 = row(1);
                    let (a0, a1) = (_mm256_add_ps(r1.0, bias), _mm256_add_ps(r1.1, bias));
                    let (r0, r3) = (row(0), row(3));
                    let y0 = (
                        _mm256_add_ps(_mm256_add_ps(a0, r0.0), r3.0),
                        _mm256_add_ps(_mm256_add_ps(a1, r0.1), r3.1),
                    );
                    let (r2, r4) = (row(2), row(4));
                    let y1 = (
                        _mm256_add_ps(_mm256_add_ps(a0, r2.0), r4.0),
                        _mm256_add_ps(_mm256_add_ps(a1, r2.1), r4.1),
                    );
                    [y0.0, y0.1, y1.0, y1.1]
                } else {
                    // A^T over the rows (m0 + m1 + m2, m1 - m2 - m3 of each), then over the
                    // columns, loading one row at a time (the 16 loads at once spilled registers).
                    let row = |r: usize| {
                        let m: [__m256; 4] =
                            std::array::from_fn(|k| _mm256_load_ps(at(4 * r + k, t8)));
                        (
                            _mm256_add_ps(_mm256_add_ps(m[0], m[1]), m[2]),
                            _mm256_sub_ps(_mm256_sub_ps(m[1], m[2]), m[3]),
                        )
                    };
                    let (r1, r2) = (row(1), row(2));
                    let sum = (_mm256_add_ps(r1.0, r2.0), _mm256_add_ps(r1.1, r2.1));
                    let dif = (_mm256_sub_ps(r1.0, r2.0), _mm256_sub_ps(r1.1, r2.1));
                    let r0 = row(0);
                    let r3 = row(3);
                    [
                        _mm256_add_ps(_mm256_add_ps(r0.0, sum.0), bias),
                        _mm256_add_ps(_mm256_add_ps(r0.1, sum.1), bias),
                        _mm256_add_ps(_mm256_sub_ps(dif.0, r3.0), bias),
                        _mm256_add_ps(_mm256_sub_ps(dif.1, r3.1), bias),
                    ]
                };
                // Interleaved: each output row's 16 pixels of the eight tiles.
                let inter = |e: __m256, o: __m256| {
                    let (lo, hi) = (_mm256_unpacklo_ps(e, o), _mm256_unpackhi_ps(e, o));
                    (
                        _mm256_permute2f128_ps::<0x20>(lo, hi),
                        _mm256_permute2f128_ps::<0x31>(lo, hi),
                    )
                };
                let (a0, a1) = inter(y00, y01);
                let (b0, b1) = inter(y10, y11);
                while s < segs.len() && segs[s].t < group_end {
                    let Segment { t, b, ty, tx, n } = segs[s];
                    let lane = t - (t0 + t8);
                    let (oy, ox) = (2 * ty, 2 * tx);
                    let plane = pb.y.add((b * m + o) * h * w);
                    let width = (2 * n).min(w - ox);
                    if lane == 0 && width == 16 && oy + 1 < h {
                        let (d0, d1) = (plane.add(oy * w + ox), plane.add((oy + 1) * w + ox));
                        // (Streamed past the caches where a thread's share is 8 MiB or more, as
                        // the channel-vector product's are: A/B 1.00x on the 192->64 56x80 input
                        // gradient, so not.)
                        _mm256_storeu_ps(d0, a0);
                        _mm256_storeu_ps(d0.add(8), a1);
                        _mm256_storeu_ps(d1, b0);
                        _mm256_storeu_ps(d1.add(8), b1);
                    } else {
                        _mm256_storeu_ps(rows[0].as_mut_ptr(), a0);
                        _mm256_storeu_ps(rows[0].as_mut_ptr().add(8), a1);
                        _mm256_storeu_ps(rows[1].as_mut_ptr(), b0);
                        _mm256_storeu_ps(rows[1].as_mut_ptr().add(8), b1);
                        for (dy, r) in rows.iter().enumerate().take(h - oy) {
                            let d = plane.add((oy + dy) * w + ox);
                            std::ptr::copy_nonoverlapping(r.as_ptr().add(2 * lane), d, width);
                        }
                    }
                    s += 1;
                }
            }
        }
    }
}

/// [`conv3x3`] with the output channels split among the threads ([`run_panels`], stride 1)
/// when `panels`, else the tiles.
///
/// # Safety
/// As for [`conv3x3`] (with AVX2 and FMA the only condition of [`ok`] on the CPU), and
/// stride 1 when `panels`.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn conv3x3_split(
    x: &[f32],
    src: WeightSrc,
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    y: &mut [f32],
    panels: bool,
) {
    unsafe {
        let (c, m) = (g.c_in, g.c_out);
        let out_hw = (g.out_h(), g.out_w());
        let inp = Tiling {
            x: x.as_ptr(),
            c,
            h: g.h,
            w: g.w,
            tx: out_hw.1.div_ceil(2),
            ty: out_hw.0.div_ceil(2),
        };
        let tiles = g.n * inp.tx * inp.ty;
        let mut pb = Problem {
            inp,
            stride: g.stride,
            transposed: false,
            u: std::ptr::null(),
            m,
            bias,
            y: y.as_mut_ptr(),
            out_hw,
        };
        if panels {
            assert_eq!(g.stride, 1, "conv3x3_split: the panels are for stride 1");
            return split_panels(&pb, &src, tiles);
        }
        let u = filter_transform(&src, m, c, g.stride);
        pb.u = u.as_ptr();
        // Equal shares of tiles, each in blocks of up to NT (whole blocks per thread left the
        // 14x20 maps' 350 tiles split 192 / 158).
        let threads = rayon::current_num_threads().max(1).min(tiles.div_ceil(NT));
        (0..threads).into_par_iter().for_each(|t| {
            let (t0, t1) = (t * tiles / threads, (t + 1) * tiles / threads);
            if t0 < t1 {
                // SAFETY: ok held (AVX2 and FMA present); tiles t0..t1 own their output pixels.
                run_tiles(&pb, (t0, t1))
            }
        });
        scratch::give(u);
    }
}

/// `gx[b, c] = sum_o` the input gradient of the 3x3 stride-2 padding-1 convolution of
/// `w[o, c]` for the output gradient `gy[b, o]` (`n x c_out x oh x ow`), into the
/// `n x c_in x h x w` `gx` (overwritten): the transpose of [`transform_kernel_s2`]'s
/// F(2x2, 3x3).
///
/// Along a row, `gx[2j] = w1 gy[j]` and `gx[2j + 1] = w0 gy[j + 1] + w2 gy[j]`: per 4 input
/// pixels from 3 of `gy` (`e0..e2`), an F(2, 2) over `e` with taps `w2, w0` for the odd
/// ones (three products) and `w1` times `e0`, `e1` for the even ones (two). The products'
/// weights are [`transform_kernel_s2`] of the flipped kernel, `V = [e0 - e1, e1, e2 - e1,
/// e0, e1]` ([`input_transform_s2t`]) and `gx = [M3, M0 + M1, M4, M1 + M2]`
/// ([`output_transform_s2t`]), each along both axes: 25 products per 4x4 block where the
/// direct sums take 36.
///
/// # Safety
/// [`s2_input_gradient_ok`] holds for `g` on this CPU; the slices hold what `g` describes.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn conv3x3_s2_input_gradient(
    gy: &[f32],
    w: &[f32],
    g: &Conv2dGeom,
    gx: &mut [f32],
) {
    unsafe {
        // The product's output channels are the convolution's inputs, its depth the outputs.
        let (c, m) = (g.c_out, g.c_in);
        let src = WeightSrc::Flipped {
            ptr: w.as_ptr(),
            m,
            kk: 9,
        };
        let inp = Tiling {
            x: gy.as_ptr(),
            c,
            h: g.out_h(),
            w: g.out_w(),
            tx: g.w.div_ceil(4),
            ty: g.h.div_ceil(4),
        };
        let tiles = g.n * inp.tx * inp.ty;
        let u = filter_transform(&src, m, c, 2);
        let pb = Problem {
            inp,
            stride: 2,
            transposed: true,
            u: u.as_ptr(),
            m,
            bias: None,
            y: gx.as_mut_ptr(),
            out_hw: (g.h, g.w),
        };
        let threads = rayon::current_num_threads().max(1).min(tiles.div_ceil(NT));
        (0..threads).into_par_iter().for_each(|t| {
            let (t0, t1) = (t * tiles / threads, (t + 1) * tiles / threads);
            if t0 < t1 {
                // SAFETY: ok held (AVX2 and FMA present); tiles t0..t1 own their pixels of gx.
                run_tiles(&pb, (t0, t1))
            }
        });
        scratch::give(u);
    }
}

/// [`conv3x3_s2_input_gradient`]'s `V[xi][c][t - t0] = (B^T e B)[xi]` for each tile's 3x3
/// patch `e` of the output gradient (from row and column `2 ty`, `2 tx`), with
/// `B^T = [[1, -1, 0], [0, 1, 0], [0, -1, 1], [1, 0, 0], [0, 1, 0]]`.
///
/// # Safety
/// AVX2 and FMA are available; the tiling describes `gy`; `v` holds 25 planes of `plane`
/// floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn input_transform_s2t(
    inp: &Tiling,
    segs: &[Segment],
    t0: usize,
    v: *mut f32,
    plane: usize,
) {
    unsafe {
        let (c, h, w) = (inp.c, inp.h, inp.w);
        // Per group of 8 lanes, each of its segments' 3 patch rows and four loads (as in
        // input_transform, whose even and odd columns from 0 and 2 hold e0, e1 and e2).
        let groups = seg_plans::<4, 3>(inp, segs, t0, (0, 2), LOADS, 18);
        for ci in 0..c {
            let chan = |img: usize| inp.x.add((img * c + ci) * h * w);
            prefetch_rows(inp, &groups, ci, &[0, 17]);
            for (gi, plans) in groups.iter().enumerate() {
                // Patch row a's e B: e0 - e1, e1, e2 - e1, e0, e1.
                let row = |a: usize| {
                    let [e0, e1, e2] = patch_row(chan, plans, a, &LOADS, |l| {
                        let (e0, e1) = split_even_odd(l[0], l[1]);
                        let (e2, _) = split_even_odd(l[2], l[3]);
                        [e0, e1, e2]
                    });
                    [_mm256_sub_ps(e0, e1), e1, _mm256_sub_ps(e2, e1), e0, e1]
                };
                let dst = v.add(ci * NT + 8 * gi);
                let put = |r: usize, vals| put_positions(dst, plane, r, vals);
                // B^T over the rows: V0 = r0 - r1, V1 = r1, V2 = r2 - r1, V3 = r0, V4 = r1.
                let (r0, r1) = (row(0), row(1));
                put(0, sub_vectors(r0, r1));
                put(1, r1);
                put(2, sub_vectors(row(2), r1));
                put(3, r0);
                put(4, r1);
            }
        }
    }
}

/// [`conv3x3_s2_input_gradient`]'s `gx = A^T M A` for the block's tiles (from `t0`), each a
/// 4x4 block of the NCHW `gx`, with `A^T = [[0, 0, 0, 1, 0], [1, 1, 0, 0, 0],
/// [0, 0, 0, 0, 1], [0, 1, 1, 0, 0]]`; `acc` holds `M[xi][og][6][NT]`.
///
/// # Safety
/// AVX2 and FMA are available; `acc` holds the block's products; `gx` what the tiling
/// describes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_transform_s2t(
    pb: &Problem,
    segs: &[Segment],
    t0: usize,
    acc: *const f32,
    ogs: usize,
) {
    unsafe {
        let ((h, w), m) = (pb.out_hw, pb.m);
        let mut rows = [[0.0f32; 32]; 4];
        for o in 0..m {
            let (og, i) = (o / OG, o % OG);
            let at = |xi: usize, t8: usize| acc.add(((xi * ogs + og) * OG + i) * NT + t8);
            let mut s = 0;
            for t8 in (0..NT).step_by(8) {
                let group_end = t0 + t8 + 8;
                if s >= segs.len() || segs[s].t >= group_end {
                    continue;
                }
                // A^T over the columns of M's row r (m3, m0 + m1, m4, m1 + m2), then over the
                // rows; each gx row's four columns per lane interleaved into its 32 pixels.
                let row = |r: usize| {
                    let m: [__m256; 5] = std::array::from_fn(|k| _mm256_load_ps(at(5 * r + k, t8)));
                    [
                        m[3],
                        _mm256_add_ps(m[0], m[1]),
                        m[4],
                        _mm256_add_ps(m[1], m[2]),
                    ]
                };
                let add = |a: [__m256; 4], b: [__m256; 4]| {
                    let v: [__m256; 4] = std::array::from_fn(|k| _mm256_add_ps(a[k], b[k]));
                    join_by4(v)
                };
                let r1 = row(1);
                let out = [
                    join_by4(row(3)),
                    add(row(0), r1),
                    join_by4(row(4)),
                    add(r1, row(2)),
                ];
                while s < segs.len() && segs[s].t < group_end {
                    let Segment { t, b, ty, tx, n } = segs[s];
                    let lane = t - (t0 + t8);
                    let (oy, ox) = (4 * ty, 4 * tx);
                    let plane = pb.y.add((b * m + o) * h * w);
                    let width = (4 * n).min(w - ox);
                    if lane == 0 && width == 32 && oy + 4 <= h {
                        for (dy, r) in out.iter().enumerate() {
                            let d = plane.add((oy + dy) * w + ox);
                            for (q, v) in r.iter().enumerate() {
                                _mm256_storeu_ps(d.add(8 * q), *v);
                            }
                        }
                    } else {
                        for (buf, r) in rows.iter_mut().zip(&out) {
                            for (q, v) in r.iter().enumerate() {
                                _mm256_storeu_ps(buf.as_mut_ptr().add(8 * q), *v);
                            }
                        }
                        for (dy, r) in rows.iter().enumerate().take(h - oy) {
                            let d = plane.add((oy + dy) * w + ox);
                            std::ptr::copy_nonoverlapping(r.as_ptr().add(4 * lane), d, width);
                        }
                    }
                    s += 1;
                }
            }
        }
    }
}

/// The inverse of [`split_by4`]: the 32 floats with float `4 j + r` from `p[r][j]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn join_by4(p: [__m256; 4]) -> [__m256; 4] {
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

/// `Mg[xi][o][t - t0] = (A dy A^T)[xi]` for the tiles of `segs` (from `t0`, at most [`NT`])
/// of the output gradient `out` (its tiling's `c` output channels, `dy` each tile's 2x2
/// pixels, zero past the image), with `A^T` as in [`output_transform`]: the adjoint of the
/// output transform. Position `xi` starts at `xi * plane` of `mg`, its lanes past the last
/// tile zero.
///
/// # Safety
/// AVX2 and FMA are available; `out` describes the output gradient, `segs` its tiles from `t0`;
/// `mg` holds 16 planes of `plane` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_gradient_transform(
    out: &Tiling,
    segs: &[Segment],
    t0: usize,
    mg: *mut f32,
    plane: usize,
) {
    unsafe {
        // Per group of 8 lanes, each segment's two tile rows of two loads of 8 columns.
        let groups = seg_plans::<2, 2>(out, segs, t0, (0, 2), [0, 8], 16);
        for o in 0..out.c {
            for (gi, plans) in groups.iter().enumerate() {
                let dst = mg.add(o * NT + 8 * gi);
                for (xi, val) in output_gradient_tile(out, plans, o).into_iter().enumerate() {
                    _mm256_storeu_ps(dst.add(xi * plane), val);
                }
            }
        }
    }
}

/// `(A dy A^T)[xi]` of output-gradient channel `o` for the 8 lanes of a group's `plans`
/// ([`output_gradient_transform`]).
///
/// # Safety
/// AVX2 and FMA are available; `plans` come from [`seg_plans`] of `out`, `o` below its
/// channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn output_gradient_tile(out: &Tiling, plans: &[SegPlan<2, 2>], o: usize) -> [__m256; XI] {
    unsafe {
        let (m, h, w) = (out.c, out.h, out.w);
        // Tile row a's pixels: its even columns (d0) and odd ones (d1) per lane.
        let chan = |img: usize| out.x.add((img * m + o) * h * w);
        let row = |a: usize| {
            patch_row(chan, plans, a, &[0, 8], |l| {
                let (e, od) = split_even_odd(l[0], l[1]);
                [e, od]
            })
        };
        let ([p, q], [r, t]) = (row(0), row(1));
        // A dy: the rows dy0, dy0 + dy1, dy0 - dy1, -dy1; then each row (u, v) times A^T:
        // u, u + v, u - v, -v.
        let neg = |v: __m256| _mm256_sub_ps(_mm256_setzero_ps(), v);
        let rows4 = [
            (p, q),
            (_mm256_add_ps(p, r), _mm256_add_ps(q, t)),
            (_mm256_sub_ps(p, r), _mm256_sub_ps(q, t)),
            (neg(r), neg(t)),
        ];
        let mut vals = [_mm256_setzero_ps(); XI];
        for (i, (u, v)) in rows4.into_iter().enumerate() {
            vals[4 * i..4 * i + 4].copy_from_slice(&[
                u,
                _mm256_add_ps(u, v),
                _mm256_sub_ps(u, v),
                neg(v),
            ]);
        }
        vals
    }
}

/// [`output_gradient_transform`] tile-major: `Mg[xi][o / 64][t - t0][o % 64]`, each
/// position `plane` floats from the next and each of its 64-channel panels `panel` floats from
/// the next (`64 x 64` for a block: the tile kernel's panel layout, the tiles its depth). Per 8
/// channels and 8 tiles, the channels' vectors over the tiles through an 8x8 transpose.
///
/// # Safety
/// As for [`output_gradient_transform`], `mg` in the tile-major layout.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_gradient_transform_t(
    out: &Tiling,
    segs: &[Segment],
    t0: usize,
    mg: *mut f32,
    (plane, panel): (usize, usize),
) {
    unsafe {
        let m = out.c;
        let groups = seg_plans::<2, 2>(out, segs, t0, (0, 2), [0, 8], 16);
        // Per position, the 8 channels' vectors over the group's tiles.
        let mut buf = [[_mm256_setzero_ps(); 8]; XI];
        for o8 in (0..m).step_by(8) {
            for (gi, plans) in groups.iter().enumerate() {
                if plans.is_empty() {
                    continue;
                }
                for j in 0..8 {
                    let vals = if o8 + j < m {
                        output_gradient_tile(out, plans, o8 + j)
                    } else {
                        [_mm256_setzero_ps(); XI]
                    };
                    for (b, v) in buf.iter_mut().zip(vals) {
                        b[j] = v;
                    }
                }
                let dst = mg.add((o8 / NT) * panel + 8 * gi * NT + o8 % NT);
                for (xi, b) in buf.iter().enumerate() {
                    let t = crate::shift_gemm_t::transpose8(*b);
                    for (k, v) in t.into_iter().enumerate() {
                        _mm256_storeu_ps(dst.add(xi * plane + k * NT), v);
                    }
                }
            }
        }
    }
}

/// [`weight_gradient_tiles`] with the products on the tile kernel, into its accumulator
/// blocks ([`du_index`]): per block, `V` and the tile-major `Mg`
/// ([`output_gradient_transform_t`]), then per position, per 64-channel panel of `Mg` (in
/// L1 while the kernel passes over all the input channels) and per 6 input channels (the
/// kernel's six "pixels", each read through its row of `V`), the tile kernel over the
/// block's tiles as its depth.
///
/// # Safety
/// AVX2 and FMA are available; `inp` and `out` describe the input and the output gradient,
/// `t0..t1` their tiles.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weight_gradient_tiles_on_kernel(
    inp: &Tiling,
    out: &Tiling,
    (t0, t1): (usize, usize),
) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let (pc, pm) = (v_plane(c), ops * NT * NT);
        let mut du = scratch::take(XI * cgs * ops * OG * NT);
        let mut v = scratch::take(XI * pc);
        // The panels' lanes past m stay zero.
        let mut mg = scratch::take(XI * pm);
        if m % NT != 0 {
            mg.fill(0.0);
        }
        let offs: Vec<usize> = (0..NT).collect();
        let mut segs = Vec::new();
        let mut first = true;
        for b0 in (t0..t1).step_by(NT) {
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            inp.segments(t0, t1, &mut segs);
            input_transform(inp, &segs, t0, v.as_mut_ptr(), pc);
            output_gradient_transform_t(out, &segs, t0, mg.as_mut_ptr(), (pm, NT * NT));
            for xi in 0..XI {
                for op in 0..ops {
                    for cg in 0..cgs {
                        // The six input channels' rows of V (the last repeated past c).
                        let src: [usize; OG] =
                            std::array::from_fn(|i| xi * pc + (cg * OG + i).min(c - 1) * NT);
                        crate::shift_gemm_t::kernel_t_avx2::<4, false>(
                            t1 - t0,
                            v.as_ptr(),
                            src.as_ptr(),
                            offs.as_ptr(),
                            std::ptr::null(),
                            mg.as_ptr().add(xi * pm + op * NT * NT),
                            du.as_mut_ptr()
                                .add(du_index(xi, cg * OG, op * NT, cgs, ops)),
                            first,
                        );
                    }
                }
            }
            first = false;
        }
        if first {
            du.fill(0.0);
        }
        scratch::give(v);
        scratch::give(mg);
        du
    }
}

/// Every block's `V` and tile-major `Mg` over all the tiles of a weight gradient, for the
/// products that take all the tiles as their depth ([`weight_gradient_by_positions`],
/// [`weight_gradient_fused`]).
#[cfg(target_arch = "x86_64")]
struct AllTiles {
    /// Per block of [`NT`] tiles, its 16 positions' planes of `pc` floats.
    v: scratch::Buf,
    /// Per position (`pm` floats), per 64-channel panel (`panel` floats), all the tiles.
    mg: scratch::Buf,
    /// Tile `t`'s offset in `v` from its position's and channel's row in block 0.
    offs: Vec<usize>,
    pc: usize,
    pm: usize,
    panel: usize,
    tiles: usize,
    c: usize,
}

#[cfg(target_arch = "x86_64")]
impl AllTiles {
    /// The transforms of `inp`'s and `out`'s `tiles` tiles, the blocks split among the threads.
    ///
    /// # Safety
    /// AVX2 and FMA are present; the tilings describe live buffers.
    unsafe fn new(inp: &Tiling, out: &Tiling, tiles: usize) -> Self {
        let (c, m) = (inp.c, out.c);
        let blocks = tiles.div_ceil(NT);
        let pc = v_plane(c);
        let (vb, panel) = (XI * pc, blocks * NT * NT);
        let pm = m.div_ceil(NT) * panel;
        let mut v = scratch::take(blocks * vb);
        let mut mg = scratch::take(XI * pm);
        if m % NT != 0 {
            // The last panel's lanes past m.
            mg.fill(0.0);
        }
        let (vp, mp) = (v.as_mut_ptr() as usize, mg.as_mut_ptr() as usize);
        (0..blocks)
            .into_par_iter()
            .for_each_init(Vec::new, |segs, b| {
                let (t0, t1) = (b * NT, (b * NT + NT).min(tiles));
                inp.segments(t0, t1, segs);
                // SAFETY: as for the function; block b's planes and columns are its own.
                unsafe {
                    input_transform(inp, segs, t0, (vp as *mut f32).add(b * vb), pc);
                    output_gradient_transform_t(
                        out,
                        segs,
                        t0,
                        (mp as *mut f32).add(b * NT * NT),
                        (pm, panel),
                    );
                }
            });
        // Tile t of channel c at position xi: xi pc + c NT (the kernel's "pixel" rows) plus
        // offs[t], the tile's block and lane.
        let offs = (0..tiles).map(|t| t / NT * vb + t % NT).collect();
        AllTiles {
            v,
            mg,
            offs,
            pc,
            pm,
            panel,
            tiles,
            c,
        }
    }

    /// The `6 x 64` block of `dU[xi]` for input channels from `6 cg` and output channels from
    /// `64 op`, over all the tiles, written to `acc` (32-byte aligned): one tile kernel call.
    ///
    /// # Safety
    /// AVX2 and FMA are present; `acc` has room for the block.
    #[inline]
    unsafe fn products(&self, (xi, op, cg): (usize, usize, usize), acc: *mut f32) {
        unsafe {
            let c = self.c;
            let src: [usize; OG] =
                std::array::from_fn(|i| xi * self.pc + (cg * OG + i).min(c - 1) * NT);
            crate::shift_gemm_t::kernel_t_avx2::<4, false>(
                self.tiles,
                self.v.as_ptr(),
                src.as_ptr(),
                self.offs.as_ptr(),
                std::ptr::null(),
                self.mg.as_ptr().add(xi * self.pm + op * self.panel),
                acc,
                true,
            )
        }
    }

    /// Hands the buffers back.
    fn give(self) {
        scratch::give(self.v);
        scratch::give(self.mg);
    }
}

/// The whole `dU` ([`du_index`]'s layout) over all `tiles`, its positions split among the
/// threads: first every block's `V` and tile-major `Mg` ([`AllTiles`]), then per position, per
/// 64-channel panel of `Mg` and per 6 input channels, the tile kernel over all the tiles as its
/// depth, each accumulator block written once. With few tiles the tile split's per-thread
/// `dU`, passed through once per block and then summed across the threads, cost more than its
/// products.
///
/// # Safety
/// AVX2 and FMA are available; `inp` and `out` describe the input and the output gradient over
/// `tiles` tiles.
#[cfg(target_arch = "x86_64")]
unsafe fn weight_gradient_by_positions(inp: &Tiling, out: &Tiling, tiles: usize) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let all = AllTiles::new(inp, out, tiles);
        let mut du = scratch::take(XI * cgs * ops * OG * NT);
        let dp = du.as_mut_ptr() as usize;
        (0..XI).into_par_iter().for_each(|xi| {
            for op in 0..ops {
                for cg in 0..cgs {
                    let acc =
                        (dp as *mut f32).wrapping_add(du_index(xi, cg * OG, op * NT, cgs, ops));
                    // SAFETY: as for the function; each position's accumulator blocks are its own.
                    all.products((xi, op, cg), acc);
                }
            }
        });
        all.give();
        du
    }
}

/// The 16 positions' accumulator blocks of one pair of channel groups ([`weight_gradient_fused`]).
#[repr(C, align(64))]
struct PairBlocks([f32; XI * OG * NT]);

/// `gw` straight from the products, with no `dU` in memory: per 64 output channels and 6 input
/// channels (the blocks split among the threads, in order, so that a thread's consecutive
/// blocks share their panels of `Mg`), the 16 positions' products over all the tiles
/// ([`AllTiles`]) into 24 KiB of accumulators, then `G^T dU G` of each channel pair.
///
/// # Safety
/// As for [`weight_gradient_by_positions`]; `gw` holds `c_out x 9 c_in` floats.
#[cfg(target_arch = "x86_64")]
unsafe fn weight_gradient_fused(inp: &Tiling, out: &Tiling, tiles: usize, gw: &mut [f32]) {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let all = AllTiles::new(inp, out, tiles);
        let gwp = gw.as_mut_ptr() as usize;
        (0..ops * cgs).into_par_iter().for_each_init(
            || Box::new(PairBlocks([0.0; XI * OG * NT])),
            |acc, blk| {
                let (op, cg) = (blk / cgs, blk % cgs);
                for xi in 0..XI {
                    // SAFETY: as for the function; the accumulators are this task's own.
                    all.products((xi, op, cg), acc.0.as_mut_ptr().add(xi * OG * NT));
                }
                // SAFETY: gw is m x 9c (the caller's geometry); the block is this task's own.
                put_block_kernels(gwp as *mut f32, (c, m), (op, cg), |i, j| {
                    std::array::from_fn(|xi| acc.0[(xi * OG + i) * NT + j])
                });
            },
        );
        all.give();
    }
}

/// Where `dU[xi][o][c]` lies in [`weight_gradient_tiles_on_kernel`]'s buffer: per position,
/// per 6 input channels and per 64 output channels, a `6 x 64` accumulator block.
fn du_index(xi: usize, c: usize, o: usize, cgs: usize, ops: usize) -> usize {
    (((xi * cgs + c / OG) * ops + o / NT) * OG + c % OG) * NT + o % NT
}

/// How [`weight_gradient_by`] computes the products `dU`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Products {
    /// All the tiles at once, the positions split among the threads
    /// ([`weight_gradient_by_positions`]).
    ByPositions,
    /// All the tiles at once, the channel groups split among the threads, no `dU` in memory
    /// ([`weight_gradient_fused`]).
    Fused,
    /// The tiles split among the threads, on the tile kernel
    /// ([`weight_gradient_tiles_on_kernel`]).
    TilesOnKernel,
    /// The tiles split among the threads, on `matrixmultiply` ([`weight_gradient_tiles`]).
    TilesOnMatmul,
}

/// [`conv3x3_s1_weight_gradient`] with its products computed as `products` says.
///
/// # Safety
/// As for [`conv3x3_s1_weight_gradient`].
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn weight_gradient_by(
    x: &[f32],
    gy: &[f32],
    g: &Conv2dGeom,
    gw: &mut [f32],
    products: Products,
) {
    unsafe {
        let (c, m) = (g.c_in, g.c_out);
        let (tx, ty) = (g.w.div_ceil(2), g.h.div_ceil(2));
        let inp = Tiling {
            x: x.as_ptr(),
            c,
            h: g.h,
            w: g.w,
            tx,
            ty,
        };
        let out = Tiling {
            x: gy.as_ptr(),
            c: m,
            ..inp
        };
        let tiles = g.n * tx * ty;
        if products == Products::Fused {
            return weight_gradient_fused(&inp, &out, tiles, gw);
        }
        if products == Products::ByPositions {
            let du = weight_gradient_by_positions(&inp, &out, tiles);
            adjoint_blocks(std::slice::from_ref(&du), (c, m), gw);
            scratch::give(du);
            return;
        }
        let on_kernel = products == Products::TilesOnKernel;
        let threads = rayon::current_num_threads().max(1).min(tiles.div_ceil(NT));
        let parts: Vec<scratch::Buf> = (0..threads)
            .into_par_iter()
            .map(|t| {
                let (t0, t1) = (t * tiles / threads, (t + 1) * tiles / threads);
                // SAFETY: as for the function; each thread's dU is its own.
                {
                    if on_kernel {
                        weight_gradient_tiles_on_kernel(&inp, &out, (t0, t1))
                    } else {
                        weight_gradient_tiles(&inp, &out, (t0, t1), XI * m * c)
                    }
                }
            })
            .collect();
        if on_kernel {
            adjoint_blocks(&parts, (c, m), gw);
        } else {
            adjoint_rows(&parts, (c, m), gw);
        }
        for part in parts {
            scratch::give(part);
        }
    }
}

/// `gw = G^T dU G` per channel pair, `dU` the sum of the threads' `parts` in
/// [`weight_gradient_tiles_on_kernel`]'s layout ([`du_index`]): per block of 6 input channels
/// and 64 output channels, whose 16 positions are 16 contiguous runs of every part, the sum
/// gathered position by position, then each pair's kernel written into its row of `gw`.
/// (The threads' separate sum, then a gather pair by pair with each of its 16 reads on a line
/// of its own, took 15 % of the 128->128 16x20 layer's samples; in runs, as here, still 15 %,
/// and the layer 0.89-1.04x the time in four A/B runs, the other tile-split layers of 128
/// channels and more 0.92-0.98x.)
fn adjoint_blocks(parts: &[scratch::Buf], (c, m): (usize, usize), gw: &mut [f32]) {
    let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
    let gwp = gw.as_mut_ptr() as usize;
    (0..ops * cgs).into_par_iter().for_each(|blk| {
        let (op, cg) = (blk / cgs, blk % cgs);
        let mut d = [[0.0f32; XI]; OG * NT];
        for xi in 0..XI {
            let base = du_index(xi, cg * OG, op * NT, cgs, ops);
            for part in parts {
                let run = &part[base..base + OG * NT];
                for (dj, v) in d.iter_mut().zip(run) {
                    dj[xi] += v;
                }
            }
        }
        // SAFETY: gw is m x 9c (the caller's geometry); the block is this task's own.
        unsafe { put_block_kernels(gwp as *mut f32, (c, m), (op, cg), |i, j| d[i * NT + j]) };
    });
}

/// `gw[o, 9 ci..9 ci + 9] = G^T dU G` for the channel pairs of one block (input channels from
/// `6 cg`, output channels from `64 op`, cut at `c` and `m`), `du(i, j)` the 16 positions of
/// input channel `6 cg + i` and output channel `64 op + j`.
///
/// # Safety
/// `gw` holds `m x 9 c` floats, and no other thread writes this block's pairs.
unsafe fn put_block_kernels(
    gw: *mut f32,
    (c, m): (usize, usize),
    (op, cg): (usize, usize),
    du: impl Fn(usize, usize) -> [f32; XI],
) {
    unsafe {
        for i in 0..OG.min(c - cg * OG) {
            let ci = cg * OG + i;
            for j in 0..NT.min(m - op * NT) {
                let o = op * NT + j;
                let k = transform_kernel_adjoint(&du(i, j));
                std::ptr::copy_nonoverlapping(k.as_ptr(), gw.add(o * 9 * c + 9 * ci), 9);
            }
        }
    }
}

/// [`adjoint_blocks`] for [`weight_gradient_tiles`]' layout (`dU[xi][o][c]`): per output
/// channel, its 16 rows of every part summed as they are read.
fn adjoint_rows(parts: &[scratch::Buf], (c, m): (usize, usize), gw: &mut [f32]) {
    let rows = gw.par_chunks_mut(9 * c).enumerate();
    rows.for_each_init(Vec::new, |d, (o, row)| {
        d.clear();
        d.resize(c, [0.0f32; XI]);
        for xi in 0..XI {
            for part in parts {
                let run = &part[(xi * m + o) * c..][..c];
                for (dj, v) in d.iter_mut().zip(run) {
                    dj[xi] += v;
                }
            }
        }
        for (k, dc) in row.chunks_mut(9).zip(d.iter()) {
            k.copy_from_slice(&transform_kernel_adjoint(dc));
        }
    });
}

/// One thread's `dU` (`16 x m x c`, see [`conv3x3_s1_weight_gradient`]) over tiles `t0..t1`.
///
/// # Safety
/// As for [`weight_gradient_tiles_on_kernel`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weight_gradient_tiles(
    inp: &Tiling,
    out: &Tiling,
    (t0, t1): (usize, usize),
    du_len: usize,
) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (pc, pm) = (v_plane(c), v_plane(m));
        let mut du = scratch::take(du_len);
        if t0 == t1 {
            du.fill(0.0);
        }
        let mut v = scratch::take(XI * pc);
        let mut mg = scratch::take(XI * pm);
        let mut segs = Vec::new();
        for b0 in (t0..t1).step_by(NT) {
            // The first block's products overwrite dU (beta 0: matrixmultiply reads no c).
            let beta = if b0 == t0 { 0.0 } else { 1.0 };
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            inp.segments(t0, t1, &mut segs);
            input_transform(inp, &segs, t0, v.as_mut_ptr(), pc);
            output_gradient_transform(out, &segs, t0, mg.as_mut_ptr(), pm);
            for xi in 0..XI {
                // dU[xi] (m x c) += Mg[xi] (m x NT) V[xi]^T (NT x c).
                matrixmultiply::sgemm(
                    m,
                    NT,
                    c,
                    1.0,
                    mg.as_ptr().add(xi * pm),
                    NT as isize,
                    1,
                    v.as_ptr().add(xi * pc),
                    1,
                    NT as isize,
                    beta,
                    du.as_mut_ptr().add(xi * m * c),
                    c as isize,
                    1,
                );
            }
        }
        scratch::give(v);
        scratch::give(mg);
        du
    }
}

/// `G^T d G` of a transformed 4x4 tile `d` (row by row): the 3x3 kernel whose transform
/// [`transform_kernel`] is adjoint to, with `G^T = [[1, 1/2, 1/2, 0], [0, 1/2, -1/2, 0],
/// [0, 1/2, 1/2, 1]]`.
fn transform_kernel_adjoint(d: &[f32; XI]) -> [f32; 9] {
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
mod tests {
    use super::*;
    use crate::conv::conv2d_forward_naive;
    use crate::shift_gemm_t::tests::uniform;
    use crate::simd::testing;
    use crate::simd::Level;

    /// The 3x3 stride-1 padding-1 geometry.
    fn geom(n: usize, c_in: usize, h: usize, w: usize, c_out: usize) -> Conv2dGeom {
        Conv2dGeom {
            n,
            c_in,
            h,
            w,
            c_out,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
        }
    }

    /// The F(2x2, 3x3) convolution at `stride` against the direct one in f64, forward (with
    /// and without bias, row-major and transposed weights) and as a flipped input-gradient
    /// kernel.
    fn check(stride: usize, n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
        assert!(
            Level::Avx2Fma.supported(),
            "the tests check the level first"
        );
        let g = Conv2dGeom {
            stride,
            ..geom(n, c_in, h, w, c_out)
        };
        let mut r = uniform((stride * 7 + n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64);
        let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
        let wt: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
        let bias: Vec<f32> = (0..c_out).map(|_| r()).collect();
        let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let k = 9 * c_in;
        let compare = |got: &[f32], want: &[f64], what: &str| {
            let scale = (k as f64).sqrt() * 0.25;
            for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
                assert!(
                    (a as f64 - b).abs() <= 1e-5 * scale.max(1.0) + 1e-5 * b.abs(),
                    "{what} {g:?}: element {i}: {a} against {b}"
                );
            }
        };
        // Forward, row-major weights, with bias.
        let w64: Vec<f64> = wt.iter().map(|&v| v as f64).collect();
        let b64: Vec<f64> = bias.iter().map(|&v| v as f64).collect();
        let mut want = vec![0.0f64; g.y_len()];
        // Both splits at stride 1 (the tiles', the output channels'), whichever the gates
        // would pick for this shape on this machine.
        let splits: &[bool] = if stride == 1 {
            &[false, true]
        } else {
            &[false]
        };
        for &panels in splits {
            let what = |s: &str| format!("{s} (panels {panels})");
            // SAFETY: AVX2 and FMA checked above; the slices hold what g describes.
            let run = |x: &[f32], src, bias, g: &Conv2dGeom, y: &mut [f32]| unsafe {
                conv3x3_split(x, src, bias, g, y, panels)
            };
            let mut y = vec![f32::NAN; g.y_len()];
            let src = WeightSrc::Mat {
                ptr: wt.as_ptr(),
                rs: k as isize,
                cs: 1,
            };
            conv2d_forward_naive(&x64, &w64, Some(&b64), &g, &mut want);
            run(&x, src, Some(&bias), &g, &mut y);
            compare(&y, &want, &what("forward"));
            // Transposed weights (stored [9 c_in, c_out]), no bias.
            let wtr: Vec<f32> = (0..k * c_out)
                .map(|i| wt[(i % c_out) * k + i / c_out])
                .collect();
            conv2d_forward_naive(&x64, &w64, None, &g, &mut want);
            let src = WeightSrc::Mat {
                ptr: wtr.as_ptr(),
                rs: 1,
                cs: c_out as isize,
            };
            y.fill(f32::NAN);
            run(&x, src, None, &g, &mut y);
            compare(&y, &want, &what("transposed weights"));
            // The flipped kernel of an input gradient: weights [c_in (its outputs), c_out, 3, 3]
            // read as w[o, 9 c + t] = wf[c, o, 8 - t].
            let wf: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
            let flipped: Vec<f64> = (0..c_out * k)
                .map(|i| {
                    let (o, p) = (i / k, i % k);
                    wf[((p / 9) * c_out + o) * 9 + 8 - p % 9] as f64
                })
                .collect();
            conv2d_forward_naive(&x64, &flipped, None, &g, &mut want);
            let src = WeightSrc::Flipped {
                ptr: wf.as_ptr(),
                m: c_out,
                kk: 9,
            };
            y.fill(f32::NAN);
            run(&x, src, None, &g, &mut y);
            compare(&y, &want, &what("flipped"));
        }
    }

    /// `(n, c_in, h, w, c_out)` of the forward tests: odd and even sizes, one image and
    /// several, channel counts off the 6-channel groups and the 96-deep blocks, tile rows of
    /// 1-11 tiles, blocks that end mid-row.
    const FORWARD_SHAPES: [(usize, usize, usize, usize, usize); 6] = [
        (1, 1, 1, 1, 16),
        (1, 3, 5, 7, 17),
        (2, 8, 6, 9, 20),
        (1, 100, 7, 10, 64),
        (3, 16, 13, 22, 23),
        (2, 5, 17, 3, 16),
    ];

    #[test]
    fn matches_the_direct_convolution() {
        // Winograd's kernels are AVX2 code only.
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        for (n, c_in, h, w, c_out) in FORWARD_SHAPES {
            check(1, n, c_in, h, w, c_out);
        }
        check(1, 1, 200, 4, 5, 40);
        // Three output panels (the last of 22 channels), two depth blocks of the panels'
        // products.
        check(1, 2, 70, 4, 5, 150);
    }

    #[test]
    fn stride_2_matches_the_direct_convolution() {
        // Winograd's kernels are AVX2 code only.
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        // The same shapes at stride 2 (an odd input size has a last output row and column
        // whose patches end in the padding), and rows of 33 columns and more (unmasked
        // loads).
        for (n, c_in, h, w, c_out) in FORWARD_SHAPES {
            check(2, n, c_in, h, w, c_out);
        }
        check(2, 1, 24, 12, 70, 30);
        check(2, 2, 9, 36, 37, 18);
    }

    /// The stride-2 input gradient against the generic path's in f64.
    fn check_s2_input_gradient(n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
        assert!(
            Level::Avx2Fma.supported(),
            "the tests check the level first"
        );
        let g = Conv2dGeom {
            stride: 2,
            ..geom(n, c_in, h, w, c_out)
        };
        let mut r = uniform((n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64 + 11);
        let gy: Vec<f32> = (0..g.y_len()).map(|_| r()).collect();
        let wt: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
        let mut want = vec![0.0f64; g.x_len()];
        crate::conv::conv2d_backward_input(&widen(&gy), &widen(&wt), &g, &mut want);
        let mut gx = vec![f32::NAN; g.x_len()];
        unsafe { conv3x3_s2_input_gradient(&gy, &wt, &g, &mut gx) };
        assert_near(
            &gx,
            &want,
            1e-5 * ((4 * c_out) as f64).sqrt(),
            &format!("{g:?}"),
        );
    }

    /// `(n, c_in, h, w, c_out)` of the gradient tests: odd and even sizes, one image and
    /// several, tile rows of 1-11 tiles, blocks that end mid-row, channel counts off the
    /// 6-channel groups (at least the 16 input channels both gradients need).
    const GRADIENT_SHAPES: [(usize, usize, usize, usize, usize); 6] = [
        (1, 16, 1, 1, 16),
        (1, 17, 5, 7, 19),
        (2, 24, 6, 9, 20),
        (3, 16, 13, 22, 23),
        (2, 40, 17, 3, 16),
        (1, 100, 16, 21, 64),
    ];

    /// `v` in f64.
    fn widen(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&a| a as f64).collect()
    }

    /// Each `got[i]` within `tol (1 + |want[i]|)` of `want[i]`.
    fn assert_near(got: &[f32], want: &[f64], tol: f64, what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
            assert!(
                (a as f64 - b).abs() <= tol * (1.0 + b.abs()),
                "{what}: element {i}: {a} against {b}"
            );
        }
    }

    #[test]
    fn s2_input_gradient_matches_the_direct_one() {
        // Winograd's kernels are AVX2 code only.
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        // Odd and even sizes (an odd one's last input row and column get one tap only),
        // one image and several, tile rows of 1-10 tiles, blocks that end mid-row, rows of
        // 32 pixels and more (whole stores), channel counts off the 6-channel groups.
        for (n, c_in, h, w, c_out) in GRADIENT_SHAPES {
            check_s2_input_gradient(n, c_in, h, w, c_out);
        }
        check_s2_input_gradient(2, 20, 36, 40, 18);
        check_s2_input_gradient(1, 30, 9, 70, 110);
    }

    #[test]
    fn join_by4_inverts_split_by4() {
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        let v: Vec<f32> = (0..32).map(|i| i as f32).collect();
        let mut out = [0.0f32; 32];
        unsafe {
            let l = |q: usize| _mm256_loadu_ps(v.as_ptr().add(8 * q));
            let back = join_by4(split_by4(l(0), l(1), l(2), l(3)));
            for (q, b) in back.into_iter().enumerate() {
                _mm256_storeu_ps(out.as_mut_ptr().add(8 * q), b);
            }
        }
        assert_eq!(out.to_vec(), v);
    }

    #[test]
    fn split_by4_matches_the_scalar_rule() {
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        let v: Vec<f32> = (0..32).map(|i| i as f32).collect();
        let mut out = [[0.0f32; 8]; 4];
        unsafe {
            let p = split_by4(
                _mm256_loadu_ps(v.as_ptr()),
                _mm256_loadu_ps(v.as_ptr().add(8)),
                _mm256_loadu_ps(v.as_ptr().add(16)),
                _mm256_loadu_ps(v.as_ptr().add(24)),
            );
            for (o, p) in out.iter_mut().zip(p) {
                _mm256_storeu_ps(o.as_mut_ptr(), p);
            }
        }
        for (r, o) in out.iter().enumerate() {
            assert_eq!(*o, std::array::from_fn(|j| (4 * j + r) as f32));
        }
    }

    /// The F(2x2, 3x3) weight gradient against the generic path's in f64.
    fn check_weight_gradient(n: usize, c_in: usize, h: usize, w: usize, c_out: usize) {
        assert!(
            Level::Avx2Fma.supported(),
            "the tests check the level first"
        );
        let g = geom(n, c_in, h, w, c_out);
        let mut r = uniform((n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64 + 7);
        let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
        let gy: Vec<f32> = (0..g.y_len()).map(|_| r()).collect();
        let mut want = vec![0.0f64; g.w_len()];
        crate::conv::conv2d_backward_weight(&widen(&x), &widen(&gy), &g, &mut want);
        // Sums of n h w products of values in [-1, 1).
        let tol = 2e-5 * ((n * h * w) as f64).sqrt();
        // The products split by positions, and by tiles on the tile kernel and on
        // matrixmultiply.
        for products in [
            Products::Fused,
            Products::ByPositions,
            Products::TilesOnKernel,
            Products::TilesOnMatmul,
        ] {
            let mut gw = vec![f32::NAN; g.w_len()];
            unsafe { weight_gradient_by(&x, &gy, &g, &mut gw, products) };
            assert_near(&gw, &want, tol, &format!("{g:?} ({products:?})"));
        }
    }

    #[test]
    fn weight_gradient_matches_the_direct_one() {
        // Winograd's kernels are AVX2 code only.
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        // Odd and even sizes, one image and several, tile rows of 1-11 tiles, blocks that end
        // mid-row, channel counts off the 6-channel groups and the 8- and 64-channel panels.
        for (n, c_in, h, w, c_out) in GRADIENT_SHAPES {
            check_weight_gradient(n, c_in, h, w, c_out);
        }
        check_weight_gradient(1, 33, 40, 44, 130);
    }

    #[test]
    fn split_even_odd_matches_the_scalar_rule() {
        if !testing::runs_at(Level::Avx2Fma) {
            return;
        }
        let v: Vec<f32> = (0..16).map(|i| i as f32).collect();
        let (mut e, mut o) = ([0.0f32; 8], [0.0f32; 8]);
        unsafe {
            let (a, b) = split_even_odd(
                _mm256_loadu_ps(v.as_ptr()),
                _mm256_loadu_ps(v.as_ptr().add(8)),
            );
            _mm256_storeu_ps(e.as_mut_ptr(), a);
            _mm256_storeu_ps(o.as_mut_ptr(), b);
        }
        assert_eq!(e, std::array::from_fn(|i| (2 * i) as f32));
        assert_eq!(o, std::array::from_fn(|i| (2 * i + 1) as f32));
    }
}
