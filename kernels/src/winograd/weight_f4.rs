//! Winograd F(4x4, 3x3) stride-1 weight gradients: `Mg = A dy A^T` (6x6 from each 4x4 tile
//! of `dy`), `dU[xi] += Mg[xi] V[xi]^T` on the tile kernel (the tiles split among the
//! threads, the tiles the kernel's depth), `gw = G^T dU G`: the adjoint of the F(4x4)
//! forward, 36 products per 16 outputs of a tile where F(2x2)'s gradient takes 64.

use crate::geom::Conv2dGeom;
use crate::scratch;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::weight::{adjoint_blocks_with, du_index};
use super::*;

/// `gw[o, c] = sum_b` the 3x3 weight gradient of `x[b, c]` and `gy[b, o]` at stride 1 and
/// padding 1 (`gw` is `c_out x 9 c_in`, overwritten) by F(4x4, 3x3): the tiles in equal
/// shares among the threads ([`weight_gradient_tiles_f4`]), their `dU` summed into `gw`.
///
/// # Safety
/// `plan::fits::winograd_weight_fits` holds for `g`; AVX2 and FMA are available (and
/// `level`'s features); the slices hold what `g` describes.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn weight_gradient_f4(
    x: &[f32],
    gy: &[f32],
    g: &Conv2dGeom,
    gw: &mut [f32],
    level: Level,
) {
    let (c, m) = (g.c_in, g.c_out);
    let inp = Tiling {
        x: x.as_ptr(),
        c,
        h: g.h,
        w: g.w,
        tx: g.w.div_ceil(4),
        ty: g.h.div_ceil(4),
    };
    let out = Tiling {
        x: gy.as_ptr(),
        c: m,
        ..inp
    };
    let tiles = g.n * inp.tx * inp.ty;
    let threads = rayon::current_num_threads().max(1).min(tiles.div_ceil(NT));
    let parts: Vec<scratch::Buf> = (0..threads)
        .into_par_iter()
        .map(|t| {
            let (t0, t1) = (t * tiles / threads, (t + 1) * tiles / threads);
            // SAFETY: as for the function; each thread's dU is its own.
            unsafe { weight_gradient_tiles_f4(&inp, &out, (t0, t1), level) }
        })
        .collect();
    adjoint_blocks_with::<XI4>(&parts, (c, m), gw, transform_kernel_adjoint_f4);
    for part in parts {
        scratch::give(part);
    }
}

/// `A d` for F(4x4, 3x3) over four vectors: the adjoint of [`super::forward::at6`], with
/// `A = [[1, 0, 0, 0], [1, 1, 1, 1], [1, -1, 1, -1], [1, 2, 4, 8], [1, -2, 4, -8],
/// [0, 0, 0, 1]]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn a6(d: [__m256; 4]) -> [__m256; 6] {
    let (e, o) = (_mm256_add_ps(d[0], d[2]), _mm256_add_ps(d[1], d[3]));
    let e4 = _mm256_fmadd_ps(_mm256_set1_ps(4.0), d[2], d[0]);
    let o4 = _mm256_fmadd_ps(
        _mm256_set1_ps(8.0),
        d[3],
        _mm256_mul_ps(_mm256_set1_ps(2.0), d[1]),
    );
    [
        d[0],
        _mm256_add_ps(e, o),
        _mm256_sub_ps(e, o),
        _mm256_add_ps(e4, o4),
        _mm256_sub_ps(e4, o4),
        d[3],
    ]
}

/// Loads of a 4x4 tile row of eight tiles: 32 columns.
const LOADS_DY: [isize; 4] = [0, 8, 16, 24];

/// The four columns of eight 4x4 tiles' row from its [`LOADS_DY`] loads ([`split_by4`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn split4(l: [__m256; 4]) -> [__m256; 4] {
    split_by4(l[0], l[1], l[2], l[3])
}

/// `(A dy A^T)[xi]` of output-gradient channel `o` for the 8 lanes of a group's `plans`
/// (`xi = 6 y + x`, as the forward's positions).
///
/// # Safety
/// AVX2 and FMA are available; `plans` come from [`seg_plans`] of `out` (4 rows of
/// [`LOADS_DY`]), `o` below its channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn output_gradient_tile_f4(
    out: &Tiling,
    plans: &[SegPlan<4, 4>],
    o: usize,
) -> [__m256; XI4] {
    unsafe {
        let (m, h, w) = (out.c, out.h, out.w);
        let chan = |img: usize| out.x.add((img * m + o) * h * w);
        // Per tile row, its four columns over the lanes, then A along the row (a loop, not
        // a closure: closures do not inherit the target features).
        let mut rows = [[_mm256_setzero_ps(); 6]; 4];
        for (a, row) in rows.iter_mut().enumerate() {
            let d = patch_row(chan, plans, a, &LOADS_DY, |l| split4(l));
            *row = a6(d);
        }
        let mut vals = [_mm256_setzero_ps(); XI4];
        for k in 0..6 {
            let col = a6([rows[0][k], rows[1][k], rows[2][k], rows[3][k]]);
            for (j, v) in col.into_iter().enumerate() {
                vals[6 * j + k] = v;
            }
        }
        vals
    }
}

/// `Mg[xi][o / 64][t - t0][o % 64]` for the tiles of `segs` (from `t0`, at most [`NT`]):
/// each position `plane` floats from the next, each 64-channel panel `NT x NT` floats (the
/// tile kernel's panel layout, the tiles its depth). Per 8 channels and 8 tiles, the
/// channels' vectors over the tiles through an 8x8 transpose.
///
/// # Safety
/// AVX2 and FMA are available; `out` describes the output gradient (4x4 tiles), `segs` its
/// tiles from `t0`; `mg` holds 36 planes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_gradient_transform_f4(
    out: &Tiling,
    segs: &[Segment],
    t0: usize,
    mg: *mut f32,
    plane: usize,
) {
    unsafe {
        let m = out.c;
        let groups = seg_plans::<4, 4>(out, segs, t0, (0, 4), LOADS_DY, 32);
        let mut buf = [[_mm256_setzero_ps(); 8]; XI4];
        for o8 in (0..m).step_by(8) {
            for (gi, plans) in groups.iter().enumerate() {
                if plans.is_empty() {
                    continue;
                }
                for j in 0..8 {
                    let vals = if o8 + j < m {
                        output_gradient_tile_f4(out, plans, o8 + j)
                    } else {
                        [_mm256_setzero_ps(); XI4]
                    };
                    for (b, v) in buf.iter_mut().zip(vals) {
                        b[j] = v;
                    }
                }
                let dst = mg.add((o8 / NT) * NT * NT + 8 * gi * NT + o8 % NT);
                for (xi, b) in buf.iter().enumerate() {
                    let t = crate::rows::transpose8(*b);
                    for (k, v) in t.into_iter().enumerate() {
                        _mm256_storeu_ps(dst.add(xi * plane + k * NT), v);
                    }
                }
            }
        }
    }
}

/// One thread's `dU` over tiles `t0..t1` ([`du_index`]'s layout, 36 positions): per block,
/// `V` ([`input_transform_f4`]) and the tile-major `Mg`, then per position, per 64-channel
/// panel of `Mg` and per 6 input channels, the tile kernel over the block's tiles.
///
/// # Safety
/// AVX2 and FMA are available (and `level`'s features); `inp` and `out` describe the input
/// and the output gradient in 4x4 tiles, `t0..t1` their tiles.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn weight_gradient_tiles_f4(
    inp: &Tiling,
    out: &Tiling,
    (t0, t1): (usize, usize),
    level: Level,
) -> scratch::Buf {
    unsafe {
        let (c, m) = (inp.c, out.c);
        let (cgs, ops) = (c.div_ceil(OG), m.div_ceil(NT));
        let (pc, pm) = (v_plane(c), ops * NT * NT);
        let mut du = scratch::take(XI4 * cgs * ops * OG * NT);
        let mut v = scratch::take(XI4 * pc);
        // The panels' lanes past m stay zero.
        let mut mg = scratch::take(XI4 * pm);
        if m % NT != 0 {
            mg.fill(0.0);
        }
        let offs: Vec<usize> = (0..NT).collect();
        let kernel = tile_kernel::<4>(level);
        let mut segs = Vec::new();
        let mut first = true;
        for b0 in (t0..t1).step_by(NT) {
            let (t0, t1) = (b0, (b0 + NT).min(t1));
            inp.segments(t0, t1, &mut segs);
            input_transform_f4(inp, &segs, t0, v.as_mut_ptr(), pc);
            output_gradient_transform_f4(out, &segs, t0, mg.as_mut_ptr(), pm);
            for xi in 0..XI4 {
                for op in 0..ops {
                    for cg in 0..cgs {
                        // The six input channels' rows of V (the last repeated past c).
                        let src: [usize; OG] =
                            std::array::from_fn(|i| xi * pc + (cg * OG + i).min(c - 1) * NT);
                        kernel(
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

/// `G^T d G` of a transformed 6x6 tile `d` (row by row): the 3x3 kernel whose F(4x4)
/// transform [`transform_kernel_f4`] is adjoint to.
pub(crate) fn transform_kernel_adjoint_f4(d: &[f32; XI4]) -> [f32; 9] {
    // G^T applied to six values (G's columns, see transform_kernel_f4).
    let gt = |u: [f32; 6]| {
        let (s12, d21) = (u[1] + u[2], u[2] - u[1]);
        let (s34, d34) = (u[3] + u[4], u[3] - u[4]);
        [
            0.25 * u[0] - s12 / 6.0 + s34 / 24.0,
            d21 / 6.0 + d34 / 12.0,
            (s34 - s12) / 6.0 + u[5],
        ]
    };
    let cols: [[f32; 3]; 6] = std::array::from_fn(|k| gt(std::array::from_fn(|j| d[6 * j + k])));
    let mut out = [0.0f32; 9];
    for r in 0..3 {
        out[3 * r..3 * r + 3].copy_from_slice(&gt(std::array::from_fn(|k| cols[k][r])));
    }
    out
}
