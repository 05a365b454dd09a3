//! Tests of the parent module.

use super::pack::*;
use super::product::*;
use super::rowptr::*;
use super::*;
use crate::geom::Conv2dGeom;
use crate::simd::{testing, Level};

#[test]
fn shift_view_segments_split_at_rows_and_images() {
    let offs = [0usize];
    let v = |row_len, pitch, img_cols| ShiftView {
        x: std::ptr::null(),
        offs: offs.as_ptr(),
        rows: 1,
        img_cols,
        img_stride: 100,
        row_len,
        pitch,
    };
    let mut out = Vec::new();
    // Exact view: 2 rows of 3 columns at pitch 5 per image.
    v(3, 5, 6).segments(2, 7, &mut out);
    assert_eq!(out, [(0, 2, 1), (1, 5, 3), (4, 100, 3)]);
    // Wide view: an image's columns are one stretch.
    v(5, 5, 10).segments(3, 12, &mut out);
    assert_eq!(out, [(0, 3, 7), (7, 100, 5)]);
}

/// A square-kernel geometry with one output channel (the im2col views ignore `c_out`).
fn square(
    n: usize,
    c_in: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out: 1,
        kh: k,
        kw: k,
        stride,
        pad,
    }
}

#[test]
fn image_blocked_products_match_a_naive_product() {
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    // Images whose pixels are not whole 48-column tiles, shares cut inside an image,
    // one image, enough columns per share for the prepacked a (over NC), and images of
    // whole vectors (streamed stores where aligned; not at depth 300, two depth blocks).
    for (m, k, nb, l, beta) in [
        (20, 30, 3, 101, 0.0),
        (64, 147, 5, 700, 1.0),
        (9, 5, 1, 50, 1.0),
        (16, 40, 2, 2 * NC + 7, 0.0),
        (64, 147, 3, 1280, 0.0),
        (24, 300, 2, 2 * NC, 0.0),
    ] {
        let n = nb * l;
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
        let bm: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 * 0.25).collect();
        let y0: Vec<f32> = (0..nb * m * l).map(|i| (i % 3) as f32).collect();
        let b = BSrc::Mat {
            ptr: bm.as_ptr(),
            rs: n as isize,
            cs: 1,
        };
        let run = |stream_min_bytes: usize, off: usize| {
            let mut yb = crate::Aligned::filled(nb * m * l + 16, 0.0f32, 1 << 14);
            yb[off..off + nb * m * l].copy_from_slice(&y0);
            // SAFETY: AVX-512 checked above; a is m x k, b k x n, yb[off..] nb x m x l.
            unsafe {
                sgemm_src_images(
                    m,
                    k,
                    (nb, l),
                    a.as_ptr(),
                    k as isize,
                    1,
                    &b,
                    beta,
                    yb.as_mut_ptr().add(off),
                    stream_min_bytes,
                )
            };
            yb[off..off + nb * m * l].to_vec()
        };
        let y = run(usize::MAX, 0);
        // Streamed stores (aligned, and misaligned where they fall back to plain ones)
        // write the same values.
        for off in [0, 1] {
            assert!(
                run(0, off) == y,
                "{m}x{k}x{nb}x{l}: streamed at offset {off} differs"
            );
        }
        for img in 0..nb {
            for i in 0..m {
                for q in 0..l {
                    let j = img * l + q;
                    let at = (img * m + i) * l + q;
                    let want =
                        (0..k).map(|p| a[i * k + p] * bm[p * n + j]).sum::<f32>() + beta * y0[at];
                    assert!(
                        (y[at] - want).abs() <= 1e-3 * (1.0 + want.abs()),
                        "{m}x{k}x{nb}x{l}: y[{img}, {i}, {q}] = {}, want {want}",
                        y[at]
                    );
                }
            }
        }
    }
}

#[test]
fn depth_shares_are_even_and_cover_every_column_once() {
    for (nimg, ic, threads) in [
        (5, 294, 2),
        (5, 4592, 2),
        (1, 100, 2),
        (3, 129, 3),
        (2, 7, 1),
    ] {
        for rkc in [RKC, RKC_AVX2] {
            let shares = depth_shares(nimg, ic, threads, rkc);
            let mut seen = vec![0u32; nimg * ic];
            for share in &shares {
                let cols: usize = share.iter().map(|b| b.2).sum();
                assert!(
                    cols.abs_diff(nimg * ic / threads) <= 1,
                    "{nimg}x{ic}/{threads}: {cols}"
                );
                for &(img, pc, kc) in share {
                    assert!(
                        kc > 0 && kc <= rkc && pc + kc <= ic,
                        "{nimg}x{ic}: block {pc}+{kc}"
                    );
                    for c in pc..pc + kc {
                        seen[img * ic + c] += 1;
                    }
                }
            }
            assert!(
                seen.iter().all(|&n| n == 1),
                "{nimg}x{ic}/{threads}: columns not covered once"
            );
        }
    }
}

#[test]
fn transpose_matches_scalar() {
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    for kc in [1, 5, 16, 17, 40, 256] {
        let rows: Vec<f32> = (0..NR * kc).map(|i| i as f32).collect();
        let mut panel = vec![-1.0f32; NR * kc];
        // SAFETY: AVX-512 checked above.
        unsafe { transpose_rows_into_panel(&rows, kc, &mut panel) };
        for p in 0..kc {
            for j in 0..NR {
                assert_eq!(panel[p * NR + j], rows[j * kc + p], "kc{kc} p{p} j{j}");
            }
        }
    }
}

#[test]
fn pack_a_matches_scalar() {
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    let (m, k) = (37, 70);
    let a: Vec<f32> = (0..4 * m * k).map(|i| i as f32 + 0.5).collect();
    for (mc, kc) in [
        (37usize, 70usize),
        (8, 16),
        (5, 3),
        (16, 33),
        (13, 48),
        (1, 1),
        (24, 128),
    ] {
        for (rsa, csa) in [(k as isize, 1), (1, m as isize), (2, 2 * m as isize)] {
            let panels = mc.div_ceil(MR) * MR * kc;
            let (mut p1, mut p2) = (vec![-1.0f32; panels], vec![-2.0f32; panels]);
            // SAFETY: AVX-512 checked; rows < mc and depth < kc lie inside a.
            unsafe {
                pack_a(mc, kc, a.as_ptr(), rsa, csa, &mut p1);
                pack_a_scalar(mc, kc, a.as_ptr(), rsa, csa, &mut p2);
            }
            assert_eq!(p1, p2, "mc{mc} kc{kc} rsa{rsa} csa{csa}");
        }
    }
}

/// The vectorised im2col fill equals explicit im2col, at offsets that cut rows and
/// images, for strides 1..3 (3 is the scalar fallback), paddings 0..3 and widths on both
/// sides of the 16-lane vector.
#[test]
fn conv_view_fill_avx512_matches_im2col() {
    if !testing::runs_at(Level::Avx512) {
        return;
    }
    let g = square;
    for g in [
        g(2, 3, 7, 9, 3, 1, 1),
        g(3, 2, 9, 6, 3, 2, 1),
        g(1, 2, 11, 8, 7, 2, 3),
        g(2, 1, 5, 5, 3, 3, 0),
        g(2, 2, 5, 37, 3, 1, 1),
        g(1, 2, 6, 70, 3, 2, 1),
        g(2, 1, 9, 41, 7, 2, 3),
        g(1, 2, 4, 33, 1, 2, 0),
        g(1, 1, 3, 17, 3, 1, 0),
        g(2, 1, 6, 50, 3, 1, 2),
        g(1, 1, 7, 35, 3, 2, 0),
    ] {
        let x: Vec<f32> = (0..g.x_len()).map(|i| i as f32 + 1.0).collect();
        let (k, cols_n) = (g.c_in * g.kh * g.kw, g.n * g.out_h() * g.out_w());
        let mut cols = vec![0.0f32; k * cols_n];
        crate::im2col::im2col(&x, g.n, &g, &mut cols);
        let v = ConvView { x: x.as_ptr(), g };
        for r in 0..k {
            for col0 in [0, 1, 5, cols_n / 3, cols_n - 17.min(cols_n), cols_n - 1] {
                if col0 >= cols_n {
                    continue;
                }
                for len in [cols_n - col0, 48.min(cols_n - col0), 1] {
                    let mut d = vec![-1.0f32; len + 1];
                    // SAFETY: d holds len elements; x holds g.n whole images.
                    unsafe { v.fill_avx512(r, col0, len, d.as_mut_ptr()) };
                    for t in 0..len {
                        assert_eq!(
                            d[t],
                            cols[r * cols_n + col0 + t],
                            "{g:?} r{r} col0{col0} len{len} t{t}"
                        );
                    }
                    assert_eq!(d[len], -1.0, "{g:?}: wrote past the end");
                }
            }
        }
    }
}

/// The implicit im2col view, read at arbitrary offsets and strides, equals explicit im2col.
#[test]
fn conv_view_fill_matches_im2col() {
    let g = square;
    for g in [
        g(2, 3, 7, 9, 3, 1, 1),
        g(3, 2, 9, 6, 3, 2, 1),
        g(1, 2, 11, 8, 7, 2, 3),
        g(2, 1, 5, 5, 3, 3, 0),
    ] {
        let x: Vec<f32> = (0..g.x_len()).map(|i| i as f32 + 1.0).collect();
        let (k, cols_n) = (g.c_in * g.kh * g.kw, g.n * g.out_h() * g.out_w());
        let mut cols = vec![0.0f32; k * cols_n];
        crate::im2col::im2col(&x, g.n, &g, &mut cols);
        let v = ConvView { x: x.as_ptr(), g };
        for r in 0..k {
            for col0 in [0, 1, cols_n / 3, cols_n - 1] {
                for ds in [1, 3] {
                    let len = cols_n - col0;
                    let mut d = vec![-1.0f32; len * ds];
                    // SAFETY: d holds len*ds elements; x holds g.n whole images.
                    unsafe { v.fill(r, col0, len, d.as_mut_ptr(), ds) };
                    for t in 0..len {
                        assert_eq!(
                            d[t * ds],
                            cols[r * cols_n + col0 + t],
                            "{g:?} r{r} col0{col0} t{t}"
                        );
                    }
                }
            }
        }
    }
}
