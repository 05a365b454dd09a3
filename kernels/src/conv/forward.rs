//! Forward convolution by a given plan: im2col + gemm, the shifted products, and the
//! channel-vector forms (the product, Winograd, the stem kernel).

use super::common::*;
use super::shifted::*;
use crate::algo::Algo;
use crate::float::{as_f32, as_f32_mut};
use crate::gemm::gemm;
use crate::geom::*;
use crate::im2col::*;
use crate::shift_gemm_t::product::shift_gemm_t;
use crate::shift_gemm_t::{JitInput, WeightSrc};
use crate::simd::Level;
use crate::Float;
use rayon::prelude::*;

/// The forward convolution `g` as one channel-vector product ([`crate::shift_gemm_t`]) over
/// the whole batch, with the weight matrix `[c_out, c_in kh kw]` read from `w`.
pub(crate) fn forward_channel_vectors(
    algo: Algo,
    x: &[f32],
    w: WeightSrc,
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    y: &mut [f32],
) {
    // The whole batch at once, not groups bounded by an im2col matrix (none is made): with
    // im2col-sized groups, the 192->64 32x40 and 384->128 28x40 layers would run image by
    // image, repacking the weights each time.
    // Padded just in time, super-block by super-block, by the thread that reads it (the
    // padding zeroed once per super-block), not as a padded copy of the whole batch.
    // The stem's few input channels: output pixels along the vectors instead (see
    // crate::stem).
    let level = match algo {
        Algo::ChannelVectors(level) => level,
        #[cfg(target_arch = "x86_64")]
        Algo::Stem => {
            // SAFETY: the planner offers Stem only where stem::ok's geometry holds and AVX2
            // with FMA is supported; x is n x c_in x h x w, w describes c_out x c_in kh kw,
            // y is n x c_out x oh x ow.
            return unsafe { crate::stem::conv(x, w, bias, g, y) };
        }
        #[cfg(target_arch = "x86_64")]
        Algo::WinogradTiles(level) | Algo::WinogradPanels(level) | Algo::WinogradF4Tiles(level) => {
            // SAFETY: the planner offers these only for 3x3 padding-1 geometries at stride 1
            // or 2 (panels, F(4x4): stride 1) with AVX2 and FMA supported, and at AVX-512 only
            // where it is; x is n x c_in x h x w, w describes c_out x 9 c_in, y is
            // n x c_out x oh x ow.
            let panels = matches!(algo, Algo::WinogradPanels(_));
            let f4 = matches!(algo, Algo::WinogradF4Tiles(_));
            return unsafe {
                crate::winograd::forward::conv3x3_split(x, w, bias, g, y, (panels, f4, level))
            };
        }
        _ => unreachable!("forward_channel_vectors: {algo:?} is not a channel-vector plan"),
    };
    let inp = JitInput {
        x: x.as_ptr(),
        c: g.c_in,
        h: g.h,
        w: g.w,
        kh: g.kh,
        kw: g.kw,
        pad: g.pad,
        stride: g.stride,
    };
    // SAFETY: callers check channel_level (the CPU supports level); x is n x c_in x h x w;
    // w describes c_out x k; y is n x c_out x oh ow.
    unsafe {
        shift_gemm_t(
            level,
            g.c_out,
            g.k_len(),
            w,
            &inp,
            g.n,
            bias,
            y.as_mut_ptr(),
            crate::gemm_avx512::STREAM_MIN_BYTES,
        )
    };
}

/// Output columns from which a block of one image's columns pays for its own packing of the
/// weights in [`forward_images`]; groups with narrower blocks go through the group buffer.
pub(crate) const IMAGE_BLOCK_MIN_COLUMNS: usize = 64;

/// Parts per image for [`forward_images`], when it takes the group `g` of `nb` images of
/// `l` output pixels: on matrixmultiply, with blocks of at least
/// [`IMAGE_BLOCK_MIN_COLUMNS`] columns. The parts deal out evenly between the threads (5
/// images on 2 threads: 10 halves).
pub(crate) fn image_parts<T: Float>(g: &Conv2dGeom, nb: usize, l: usize) -> Option<usize> {
    if !crate::gemm::is_portable::<T>() || nb == 0 {
        return None;
    }
    let threads = rayon::current_num_threads();
    let one = crate::gemm::runs_on_one_thread(g.c_out, g.k_len(), nb * l);
    let parts = if one { 1 } else { threads / gcd(nb, threads) };
    (l.div_ceil(parts) >= IMAGE_BLOCK_MIN_COLUMNS).then_some(parts)
}

/// `y = beta y + w cols` for a group of `nb` images of `l` output pixels (`cols` is
/// `[k, nb l]`, `y` the group's NCHW output) in `parts` blocks of columns per image, on
/// matrixmultiply: each image's columns are a strided view of `cols` and its output a plain
/// `[c_out, l]` matrix, so each block is multiplied straight into `y`, not into a group
/// buffer (zero filled, for a product with beta 1) copied out image by image.
pub(crate) fn forward_images<T: Float>(
    w: &[T],
    w_trans: bool,
    cols: &[T],
    (nb, l, parts): (usize, usize, usize),
    g: &Conv2dGeom,
    beta: T,
    y: &mut [T],
) {
    let (m, k) = (g.c_out, g.k_len());
    assert!(
        w.len() >= m * k && cols.len() >= k * nb * l && y.len() >= nb * m * l,
        "forward_images: buffers too small for {nb} images of {g:?}"
    );
    let width = l.div_ceil(parts);
    let (rsa, csa) = if w_trans {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (wp, cp, yp) = (
        w.as_ptr() as usize,
        cols.as_ptr() as usize,
        y.as_mut_ptr() as usize,
    );
    let block = |blk: usize| {
        let (b, j0) = (blk / parts, (blk % parts) * width);
        let n = width.min(l.saturating_sub(j0));
        if n == 0 {
            return;
        }
        // SAFETY: columns b l + j0 .. + n of cols (row stride nb l) and of image b's output
        // (row stride l) exist (asserted above); blocks write disjoint parts of y.
        unsafe {
            T::gemm_raw(
                m,
                k,
                n,
                T::ONE,
                wp as *const T,
                rsa,
                csa,
                (cp as *const T).add(b * l + j0),
                (nb * l) as isize,
                1,
                beta,
                (yp as *mut T).add(b * m * l + j0),
                l as isize,
                1,
            )
        };
    };
    if crate::gemm::runs_on_one_thread(m, k, nb * l) {
        (0..nb * parts).for_each(block);
    } else {
        (0..nb * parts).into_par_iter().for_each(block);
    }
}

/// [`super::conv2d_forward`] by the plan `algo` (one [`crate::plan::candidates`] offers for `g`),
/// with the weight matrix `[c_out, c_in kh kw]` given either as is or transposed (`w_trans`:
/// stored as `[c_in kh kw, c_out]`). Sizes are checked by the callers.
pub(crate) fn forward_by<T: Float>(
    algo: Algo,
    x: &[T],
    w: &[T],
    w_trans: bool,
    bias: Option<&[T]>,
    g: &Conv2dGeom,
    y: &mut [T],
) {
    let l = g.out_h() * g.out_w();
    let (k, hw) = (g.k_len(), g.h * g.w);
    if y.is_empty() {
        return;
    }
    // Fills each channel's row of `row` outputs with its bias (the products then add, beta
    // 1); without a bias they overwrite (beta 0) and nothing is filled.
    let init = |m: &mut [T], row: usize| {
        if let Some(b) = bias {
            m.chunks_mut(row).zip(b).for_each(|(r, v)| r.fill(*v));
        }
    };
    let implicit = matches!(algo, Algo::ShiftedGemm | Algo::ShiftedInPlace);
    if algo.is_channel_vector_forward() {
        let src = if w_trans {
            WeightSrc::Mat {
                ptr: as_f32(w).as_ptr(),
                rs: 1,
                cs: g.c_out as isize,
            }
        } else {
            WeightSrc::Mat {
                ptr: as_f32(w).as_ptr(),
                rs: k as isize,
                cs: 1,
            }
        };
        let (x, y) = (as_f32(x), as_f32_mut(y));
        return forward_channel_vectors(algo, x, src, bias.map(as_f32), g, y);
    }
    let nbmax = g.group();
    // The in-place product writes NCHW output directly: no group buffer to take.
    let in_place = algo == Algo::ShiftedInPlace;
    // Groups of images written straight into the NCHW output (no group buffer either).
    let direct = implicit && nbmax * l >= 2 * g.c_out;
    let (mut cols, mut tmp) = if in_place || direct {
        Default::default()
    } else {
        group_scratch::<T>(g, implicit, nbmax, k, l)
    };
    let mut b0 = 0;
    while b0 < g.n {
        let nb = nbmax.min(g.n - b0);
        let xs = &x[b0 * g.c_in * hw..(b0 + nb) * g.c_in * hw];
        let ys = &mut y[b0 * g.c_out * l..(b0 + nb) * g.c_out * l];
        if implicit {
            // The im2col matrix as exact runs of a padded copy (packing is plain copies).
            let sh = Shifted::new(as_f32(xs), nb, g, Level::Avx512);
            if in_place || (nb > 1 && direct) {
                // Written straight into the NCHW output (no group buffer).
                let beta = if bias.is_some() {
                    init_nchw(ys, l, bias);
                    1.0
                } else {
                    0.0
                };
                let (rsa, csa) = if w_trans {
                    (1, g.c_out as isize)
                } else {
                    (k as isize, 1)
                };
                let (wp, yp) = (as_f32(w).as_ptr(), as_f32_mut(ys).as_mut_ptr());
                if in_place {
                    // Read in place.
                    let crate::gemm_avx512::BSrc::Shift(v) = sh.exact_view(g, false) else {
                        unreachable!("exact_view(false) is a Shift view")
                    };
                    // SAFETY: fast_f32 checked (T is f32, AVX-512 present); the view covers
                    // k rows over nb images of the copy, whose slack covers the tiles'
                    // overreach; w is c_out x k (or its transpose), ys is nb x c_out x l.
                    unsafe {
                        crate::shift_gemm::shift_gemm(
                            g.c_out,
                            k,
                            wp,
                            rsa,
                            csa,
                            &v,
                            nb,
                            beta,
                            yp,
                            (l, g.c_out * l),
                        )
                    };
                } else {
                    // Packed, each thread's columns cut at image ends, so that no group buffer
                    // is copied out.
                    // SAFETY: fast_f32 checked; the view covers k rows and the nb * l
                    // columns of the copy of xs's nb whole images; ys is nb x c_out x l.
                    unsafe {
                        crate::gemm_avx512::product::sgemm_src_images(
                            g.c_out,
                            k,
                            (nb, l),
                            wp,
                            rsa,
                            csa,
                            &sh.exact_view(g, false),
                            beta,
                            yp,
                            crate::gemm_avx512::STREAM_MIN_BYTES,
                        )
                    };
                }
                b0 += nb;
                continue;
            }
            let t = if nb == 1 {
                &mut *ys
            } else {
                &mut tmp[..g.c_out * nb * l]
            };
            // Without a bias the product overwrites (beta 0): no fill, no read of the output.
            let beta = if bias.is_some() {
                init(t, nb * l);
                1.0
            } else {
                0.0
            };
            // SAFETY: fast_f32 checked; the view covers k rows and the nb * l columns of the
            // copy of xs's nb whole images.
            unsafe {
                gemm_view(
                    (g.c_out, k, nb * l),
                    w,
                    w_trans,
                    sh.exact_view(g, false),
                    beta,
                    t,
                )
            };
            if nb > 1 {
                unpack_group(&tmp[..g.c_out * nb * l], nb, g.c_out, l, ys);
            }
            b0 += nb;
            continue;
        }
        let cols_ref: &[T] = if g.is_pointwise() {
            xs
        } else {
            im2col(xs, nb, g, &mut cols[..k * nb * l]);
            &cols[..k * nb * l]
        };
        // Without a bias the product overwrites (beta 0): no fill, no read of the output.
        let beta = if bias.is_some() { T::ONE } else { T::ZERO };
        if let Some(parts) = image_parts::<T>(g, nb, l) {
            init_nchw(ys, l, bias);
            forward_images(w, w_trans, cols_ref, (nb, l, parts), g, beta, ys);
        } else if nb == 1 {
            init_nchw(ys, l, bias);
            gemm(g.c_out, k, l, T::ONE, w, w_trans, cols_ref, false, beta, ys);
        } else {
            let t = &mut tmp[..g.c_out * nb * l];
            init(t, nb * l);
            gemm(
                g.c_out,
                k,
                nb * l,
                T::ONE,
                w,
                w_trans,
                cols_ref,
                false,
                beta,
                t,
            );
            unpack_group(t, nb, g.c_out, l, ys);
        }
        b0 += nb;
    }
    crate::scratch::give_any(cols);
    crate::scratch::give_any(tmp);
}
