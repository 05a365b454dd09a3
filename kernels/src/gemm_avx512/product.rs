//! The AVX-512 products: blocked over depth and columns, threads splitting columns (or
//! depth), the group's images written straight into NCHW.

use crate::scratch;
use rayon::prelude::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::kernel::*;
use super::pack::*;
use super::*;

/// Single-threaded `c = alpha a b + beta c` with `c` row-major (row stride `rsc`); `stream`:
/// written with non-temporal stores where `beta` is 0 and `k` is one depth block.
///
/// # Safety
/// AVX-512F is available; `a`, `b` and `c` describe valid `m x k`, `k x n` and `m x n` operands
/// at their strides, `c` aliasing neither.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_st(
    m: usize,
    k: (usize, usize),
    n: (usize, usize),
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: &BSrc,
    beta: f32,
    c: *mut f32,
    rsc: usize,
    pre: Option<PackedA>,
    stream: bool,
) {
    unsafe {
        let (j_begin, j_end) = n;
        let (k_begin, k_end) = k;
        // Column blocks of (nearly) equal width, so no thin last block repeats the a packing.
        let ncols = j_end - j_begin;
        let nc_step = ncols
            .div_ceil(ncols.div_ceil(NC))
            .next_multiple_of(NR)
            .min(NC);
        // Packing buffers sized to the problem, so small products do not pay for full blocks.
        let kmax = KC.min(k_end - k_begin);
        // Pooled (dirty) buffers: the packing writes every element a kernel reads, padding
        // included, so no zero fill is needed.
        let mut pa = if pre.is_some() {
            scratch::Buf::default()
        } else {
            scratch::take(MC.min(m.next_multiple_of(MR)) * kmax)
        };
        let mut pb = scratch::take(kmax * nc_step.min(ncols.next_multiple_of(NR)));
        let mut tbuf = if matches!(b, BSrc::ColsT(_)) {
            scratch::take(NR * kmax)
        } else {
            scratch::Buf::default()
        };
        // Steps in loop order: (jc, pc, ic); the last row block's kernels prefetch the input lines
        // the next b block gathers.
        let mut pf = Prefetch::new();
        let mut b_lines = Vec::new();
        let stream = stream && beta == 0.0 && k_end - k_begin <= KC;
        let next_b = |jc: usize, pc: usize| -> Option<(usize, usize)> {
            if pc + KC < k_end {
                Some((jc, pc + KC))
            } else if jc + nc_step < j_end {
                Some((jc + nc_step, k_begin))
            } else {
                None
            }
        };
        for jc in (j_begin..j_end).step_by(nc_step) {
            let nc = nc_step.min(j_end - jc);
            for pc in (k_begin..k_end).step_by(KC) {
                let kc = KC.min(k_end - pc);
                let beta_eff = if pc == k_begin { beta } else { 1.0 };
                pack_b(b, pc, kc, jc, nc, &mut pb, &mut tbuf);
                // Input lines of the next b block (only the im2col views gather).
                b_lines.clear();
                if let Some((jn, pn)) = next_b(jc, pc) {
                    let (kn, nn) = (KC.min(k_end - pn), nc_step.min(j_end - jn));
                    match *b {
                        // Contiguous streams: the hardware prefetcher follows them.
                        BSrc::Mat { .. } | BSrc::Shift(_) | BSrc::ShiftT(_) => {}
                        BSrc::ColsT(v) => v.input_lines((jn, jn + nn), (pn, pn + kn), &mut b_lines),
                    }
                }
                for ic in (0..m).step_by(MC) {
                    let mc = MC.min(m - ic);
                    // Panels of this row block: prepacked for the whole product, or packed now.
                    let pa_blk: *const f32 = match pre {
                        Some(pk) => pk.block(pc, kc, pk.row0 + ic),
                        None => {
                            pack_a(
                                mc,
                                kc,
                                a.offset(ic as isize * rsa + pc as isize * csa),
                                rsa,
                                csa,
                                &mut pa,
                            );
                            pa.as_ptr()
                        }
                    };
                    // (No hints for the next a block: they slowed the small maps' products that
                    // pack a per block.)
                    pf.lines.clear();
                    if ic + MC >= m {
                        pf.lines.append(&mut b_lines);
                    }
                    pf.reset(mc.div_ceil(MR) * nc.div_ceil(NR));
                    for jr in (0..nc).step_by(NR) {
                        let bp = pb.as_ptr().add((jr / NR) * kc * NR);
                        for ir in (0..mc).step_by(MR) {
                            let ap = pa_blk.add((ir / MR) * kc * MR);
                            let cp = c.add((ic + ir) * rsc + jc + jr);
                            pf.issue();
                            kernel(
                                kc,
                                ap,
                                bp,
                                cp,
                                rsc,
                                MR.min(mc - ir),
                                NR.min(nc - jr),
                                alpha,
                                beta_eff,
                                stream,
                            );
                        }
                    }
                }
            }
        }
        if stream {
            _mm_sfence();
        }
        scratch::give(pa);
        scratch::give(pb);
        scratch::give(tbuf);
    }
}

/// `c += p` for each `c.len()`-long part `p` of `partials` (threads' partial sums), in
/// parallel; the pooled buffer goes back afterwards.
pub(crate) fn add_partials(c: &mut [f32], partials: scratch::Buf) {
    for part in partials.chunks_exact(c.len().max(1)) {
        c.par_chunks_mut(1 << 14)
            .zip(part.par_chunks(1 << 14))
            .for_each(|(o, p)| o.iter_mut().zip(p).for_each(|(o, v)| *o += *v));
    }
    scratch::give(partials);
}

/// Parallel `c[m,n] = alpha op(a) op(b) + beta c` (strided `a`, `b`; row-major contiguous `c`).
///
/// # Safety
/// Requires `available()`. The pointers and strides must describe valid matrices; `c` must be
/// `m * n` elements not aliasing `a` or `b`. `k` must be positive.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
) {
    unsafe {
        sgemm_src(
            m,
            k,
            n,
            alpha,
            a,
            rsa,
            csa,
            &BSrc::Mat {
                ptr: b,
                rs: rsb,
                cs: csb,
            },
            beta,
            c,
        )
    }
}

/// [`sgemm`] with the `b` operand given by a [`BSrc`] (a matrix or an implicit im2col view).
///
/// # Safety
/// As [`sgemm`]; a [`ConvView`] must point at `nb` whole images whose columns cover `0..n`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_src(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: &BSrc,
    beta: f32,
    c: *mut f32,
) {
    unsafe {
        #[cfg(target_arch = "x86_64")]
        {
            let threads = rayon::current_num_threads();
            let work = m * n * k;
            let (ap, cp) = (a as usize, c as usize);
            // Pack a once for all threads when each of them walks several column blocks (so the
            // per-block packing would repeat it).
            let pre = |cols: usize, packed: &mut scratch::Buf| -> Option<PackedA> {
                // SAFETY: a describes an m x k matrix (the caller's contract).
                if cols > NC {
                    *packed = prepack_a(m, k, a, rsa, csa);
                    Some(PackedA {
                        ptr: packed.as_ptr(),
                        m_pad: m.next_multiple_of(MR),
                        row0: 0,
                    })
                } else {
                    None
                }
            };
            let mut buf = scratch::Buf::default();
            if threads <= 1 || work < (1 << 18) {
                let pk = pre(n, &mut buf);
                sgemm_st(
                    m,
                    (0, k),
                    (0, n),
                    alpha,
                    a,
                    rsa,
                    csa,
                    b,
                    beta,
                    c,
                    n,
                    pk,
                    false,
                );
            } else if k >= 4 * m.max(n) {
                // Reduction-heavy (weight gradients): split the depth, each thread packs only its
                // share of b; partial products are summed afterwards.
                let kp = k.div_ceil(threads).next_multiple_of(KC).min(k);
                let parts = k.div_ceil(kp);
                // Overwritten by the beta-0 products below.
                let mut partial = scratch::take((parts - 1) * m * n);
                let pp = partial.as_mut_ptr() as usize;
                (0..parts).into_par_iter().for_each(|t| {
                    let k0 = t * kp;
                    let k1 = (k0 + kp).min(k);
                    let (cc, bb) = if t == 0 {
                        (cp as *mut f32, beta)
                    } else {
                        ((pp as *mut f32).add((t - 1) * m * n), 0.0)
                    };
                    // SAFETY: each part writes its own output (c or its partial buffer).
                    sgemm_st(
                        m,
                        (k0, k1),
                        (0, n),
                        alpha,
                        ap as *const f32,
                        rsa,
                        csa,
                        b,
                        bb,
                        cc,
                        n,
                        None,
                        false,
                    )
                });
                add_partials(std::slice::from_raw_parts_mut(c, m * n), partial);
            } else if n >= 2 * m || m < 2 * MR {
                let cols = n.div_ceil(threads).next_multiple_of(NR).min(n);
                let pk = pre(cols, &mut buf);
                (0..n.div_ceil(cols)).into_par_iter().for_each(|bi| {
                    let j0 = bi * cols;
                    let j1 = (j0 + cols).min(n);
                    // SAFETY: disjoint column ranges of c.
                    sgemm_st(
                        m,
                        (0, k),
                        (j0, j1),
                        alpha,
                        ap as *const f32,
                        rsa,
                        csa,
                        b,
                        beta,
                        cp as *mut f32,
                        n,
                        pk,
                        false,
                    )
                });
            } else {
                let rows = m.div_ceil(threads).next_multiple_of(MR).min(m);
                let pk = pre(n, &mut buf);
                (0..m.div_ceil(rows)).into_par_iter().for_each(|bi| {
                    let i0 = bi * rows;
                    let mr = rows.min(m - i0);
                    // SAFETY: disjoint row ranges of c; a offset by its row stride.
                    sgemm_st(
                        mr,
                        (0, k),
                        (0, n),
                        alpha,
                        (ap as *const f32).offset(i0 as isize * rsa),
                        rsa,
                        csa,
                        b,
                        beta,
                        (cp as *mut f32).add(i0 * n),
                        n,
                        pk.map(|p| PackedA { row0: i0, ..p }),
                        false,
                    )
                });
            }
            scratch::give(buf);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (m, k, n, alpha, a, rsa, csa, b, beta, c);
            unreachable!("sgemm_avx512 called without AVX-512");
        }
    }
}

/// As [`sgemm_src`] with `alpha` 1 for `n = nb l` columns that are `nb` images of `l`
/// pixels, written straight into the NCHW output `y` (`[nb, m, l]`: column `b l + q` of row
/// `i` at `y[(b m + i) l + q]`), so no group buffer is copied out afterwards. The columns
/// split evenly between the threads, each share cut at image ends.
///
/// With `beta` 0 and `k` within one depth block, a thread whose share of `y` is at least
/// `stream_min_bytes` writes it with non-temporal stores ([`STREAM_MIN_BYTES`] is the
/// convolutions' choice); the results are the same either way.
///
/// # Safety
/// As [`sgemm_src`]; `y` holds `nb m l` elements.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_src_images(
    m: usize,
    k: usize,
    (nb, l): (usize, usize),
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: &BSrc,
    beta: f32,
    y: *mut f32,
    stream_min_bytes: usize,
) {
    unsafe {
        #[cfg(target_arch = "x86_64")]
        {
            let n = nb * l;
            if n == 0 || m == 0 {
                return;
            }
            let threads = rayon::current_num_threads().max(1);
            let cols = n.div_ceil(threads).next_multiple_of(NR).min(n);
            let mut buf = scratch::Buf::default();
            let pk = (cols > NC).then(|| {
                buf = prepack_a(m, k, a, rsa, csa);
                PackedA {
                    ptr: buf.as_ptr(),
                    m_pad: m.next_multiple_of(MR),
                    row0: 0,
                }
            });
            let (ap, yp) = (a as usize, y as usize);
            let stream = m * cols * size_of::<f32>() >= stream_min_bytes;
            (0..n.div_ceil(cols)).into_par_iter().for_each(|bi| {
                let (mut j, j1) = (bi * cols, ((bi + 1) * cols).min(n));
                while j < j1 {
                    let img = j / l;
                    let e = j1.min((img + 1) * l);
                    // Column j of image img lands at y[img m l + (j - img l)] of row 0: c is
                    // placed so that c + j is there, with rows l apart.
                    let c = (yp as *mut f32).add(img * (m - 1) * l);
                    // SAFETY: disjoint column ranges of disjoint images' planes.
                    sgemm_st(
                        m,
                        (0, k),
                        (j, e),
                        1.0,
                        ap as *const f32,
                        rsa,
                        csa,
                        b,
                        beta,
                        c,
                        l,
                        pk,
                        stream,
                    );
                    j = e;
                }
            });
            scratch::give(buf);
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (m, k, nb, l, a, rsa, csa, b, beta, y);
            unreachable!("sgemm_src_images called without AVX-512");
        }
    }
}
