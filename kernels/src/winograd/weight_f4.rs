//! The transforms of the Winograd F(4x4, 3x3) stride-1 weight gradient
//! ([`super::weight::weight_gradient_by`]): `Mg = A dy A^T` (6x6 from each 4x4 tile of `dy`)
//! and `gw = G^T dU G`, the adjoints of the F(4x4) forward's; 36 products per 16 outputs of
//! a tile where F(2x2)'s gradient takes 64.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::*;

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
pub(crate) unsafe fn output_gradient_transform_f4(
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
                crate::rows::put_transposed8(&buf, dst, plane, NT);
            }
        }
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
