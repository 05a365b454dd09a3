//! Helpers of the convolution algorithms: f32 views, the AVX-512 products over implicit
//! views, group scratch, bias fills.

use crate::geom::*;
use crate::Float;

/// True when `T` is f32 and the AVX-512 implicit-im2col path can run.
pub(crate) fn fast_f32<T: Float>() -> bool {
    std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() && crate::gemm_avx512::available()
}

/// `c[m, n] (beta)= a[m, k] * b` with `b` an implicit view ([`crate::gemm_avx512::BSrc`]);
/// `a_trans`: `a` is stored as `[k, m]`; `c` is scaled by `beta` first (0: overwritten).
///
/// # Safety
/// `T` must be f32 and AVX-512 available ([`fast_f32`]); the view must cover `k x n`.
pub(crate) unsafe fn gemm_view<T: Float>(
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
        crate::gemm_avx512::product::sgemm_src(m, k, n, 1.0, ap, rsa, csa, &b, beta, cp);
    }
}

/// A pooled `[m, n]` buffer holding `a[m, k] * b` (`a` row-major, `b` a view): the "wide"
/// result of a shifted product, overwritten (beta 0), so its stale contents are never read.
/// Hand it back with [`crate::scratch::give`].
///
/// # Safety
/// As [`gemm_view`]: AVX-512 available and the view covering `k x n`.
pub(crate) unsafe fn wide_product(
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
pub(crate) fn cols_t_view<T: Float>(x: &[T], g: &Conv2dGeom) -> crate::gemm_avx512::BSrc {
    crate::gemm_avx512::BSrc::ColsT(crate::gemm_avx512::ConvView {
        x: x.as_ptr() as *const f32,
        g: *g,
    })
}

/// Scratch for a group of `nbmax` images: an explicit im2col matrix (unless the product reads
/// the input directly: pointwise or implicit packing) and a group-layout output buffer.
pub(crate) fn group_scratch<T: Float>(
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

/// Greatest common divisor.
pub(crate) fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// `y[b, c, ..] = bias[c]` over the `l`-pixel planes of NCHW `y`.
pub(crate) fn init_nchw<T: Float>(y: &mut [T], l: usize, bias: Option<&[T]>) {
    if let Some(b) = bias {
        y.chunks_mut(l)
            .enumerate()
            .for_each(|(p, r)| r.fill(b[p % b.len()]));
    }
}
