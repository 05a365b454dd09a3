//! 7x7 stride-2 convolutions over a few input channels (ResNet's stem), forward, on AVX2 with
//! FMA, with the output pixels along the vectors.
//!
//! With three input channels the stem's depth is only `3 x 7 x 7 = 147`. The channel-vector
//! product ([`crate::shift_gemm_t`]) runs it well below the FMA peak: its tiles'
//! accumulator blocks are written per depth block and transposed into NCHW afterwards, and
//! every depth step reads six scattered input pixels. Here each task (an image's block of
//! [`ROWS`] output rows) first splits the input rows it reads into their four stride phases,
//! zero padded, `P[c][a][b][i][j] = x_pad[c][2 i + a][2 j + b]`. Tap `(c, ky, kx)` of eight
//! output pixels `(oy, ox..ox + 8)` is then the contiguous stretch
//! `P[c][ky % 2][kx % 2][oy + ky / 2][ox + kx / 2..][..8]`, one unaligned vector load. A tile
//! is [`NO`] output channels times [`NV`] such vectors (the task's vectors in row order, so a
//! tile may end one row and start the next): per tap, `NV` loads, `NO` broadcast weights and
//! `NO x NV` multiply-adds into registers, over the whole depth, and then one store per
//! vector straight into the NCHW output (the bias is where the accumulators start). No
//! accumulator buffer, no transposing pass.
//!
//! Only f32 on AVX2 with FMA takes this path ([`ok`]); every other case keeps the
//! convolution's other paths.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use crate::geom::Conv2dGeom;
use crate::scratch;
use crate::shift_gemm_t::WeightSrc;
use crate::simd::Level;
use rayon::prelude::*;

/// Output channels per tile: one broadcast weight each per tap.
const NO: usize = 4;

/// Vectors of 8 output pixels per tile: with [`NO`], 12 accumulators, the tap's vectors and
/// a broadcast fill the 16 registers.
const NV: usize = 3;

/// Output rows per task: the input rows they read are split into phases once per task.
const ROWS: usize = 8;

/// The most input channels (each adds four phase planes to a task's copy).
const MAX_C_IN: usize = 4;

/// True when the f32 forward convolution `g` runs here at `level`: stride 2, a 7x7 kernel,
/// 1-[`MAX_C_IN`] input channels and at least 16 output channels, on AVX2 with FMA.
pub(crate) fn ok(g: &Conv2dGeom, level: Level) -> bool {
    level == Level::Avx2Fma
        && (g.kh, g.kw, g.stride) == (7, 7, 2)
        && (1..=MAX_C_IN).contains(&g.c_in)
        && g.c_out >= 16
        && g.n * g.out_h() * g.out_w() > 0
}

/// The layout of a task's phase planes: `4 c_in` planes (`[c][a][b]`) of `rows x pitch`
/// floats one after another.
#[derive(Clone, Copy)]
struct Planes {
    /// Rows per plane: [`ROWS`] output rows and the kernel's reach below them.
    rows: usize,
    /// Floats per plane row: the output row rounded up to whole vectors, the kernel's reach
    /// to the right, and every input column's phase entry.
    pitch: usize,
}

impl Planes {
    fn new(g: &Conv2dGeom) -> Self {
        let pitch = (g.out_w().next_multiple_of(8) + (g.kw - 1) / 2)
            .max((g.w + g.pad) / 2 + 1)
            .next_multiple_of(8);
        Planes {
            rows: ROWS + (g.kh - 1) / 2,
            pitch,
        }
    }

    /// Where plane `(c, a, b)` starts.
    fn plane(&self, c: usize, a: usize, b: usize) -> usize {
        ((c * 2 + a) * 2 + b) * self.rows * self.pitch
    }

    /// Per kernel row `q = c kh + ky` (depth order), the offsets from a tile's first pixel
    /// of its taps 0 and 1: its even and odd phase planes ([`tile`]).
    fn row_taps(&self, g: &Conv2dGeom) -> Vec<usize> {
        (0..g.c_in * g.kh)
            .flat_map(|q| {
                let (c, ky) = (q / g.kh, q % g.kh);
                let row = (ky / 2) * self.pitch;
                [
                    self.plane(c, ky % 2, 0) + row,
                    self.plane(c, ky % 2, 1) + row,
                ]
            })
            .collect()
    }
}

/// The forward convolution `g` (see [`ok`]) of `x` (`n x c_in x h x w`) with the weights
/// `w` (`c_out x c_in kh kw`) and `bias` into `y` (`n x c_out x oh x ow`).
///
/// # Safety
/// [`ok`] holds (AVX2 and FMA are present); `w` describes a `c_out x c_in kh kw` matrix.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn conv(
    x: &[f32],
    w: WeightSrc,
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    y: &mut [f32],
) {
    unsafe {
        let k = g.k_len();
        debug_assert_eq!((x.len(), y.len()), (g.x_len(), g.y_len()));
        let groups = g.c_out.div_ceil(NO);
        // wp[(grp k + r) NO + o] = w[grp NO + o, r], zero past c_out: a tap's NO weights are
        // adjacent.
        let mut wp = vec![0.0f32; groups * k * NO];
        for (i, v) in wp.iter_mut().enumerate() {
            let (grp, r, o) = (i / (k * NO), i / NO % k, i % NO);
            if grp * NO + o < g.c_out {
                *v = w.at(grp * NO + o, r);
            }
        }
        let mut bp = vec![0.0f32; groups * NO];
        if let Some(b) = bias {
            bp[..g.c_out].copy_from_slice(b);
        }
        let pl = Planes::new(g);
        let job = Job {
            x,
            g,
            pl,
            rows: pl.row_taps(g),
            wp: &wp,
            bp: &bp,
            y: y.as_mut_ptr() as usize,
        };
        let blocks = g.out_h().div_ceil(ROWS);
        (0..g.n * blocks).into_par_iter().for_each(|t| {
            // SAFETY: ok held (AVX2 and FMA present); task t writes its own output rows.
            job.task(t / blocks, t % blocks * ROWS)
        });
    }
}

/// What every task of a [`conv`] call reads.
struct Job<'a> {
    x: &'a [f32],
    g: &'a Conv2dGeom,
    pl: Planes,
    /// Each kernel row's first two tap offsets ([`tile`]).
    rows: Vec<usize>,
    /// The packed weights (see [`conv`]) and the bias, zero past `c_out`.
    wp: &'a [f32],
    bp: &'a [f32],
    /// The output `y`'s address.
    y: usize,
}

impl Job<'_> {
    /// Output rows `oy0..oy0 + ROWS` (those that exist) of image `b`.
    ///
    /// # Safety
    /// AVX2 and FMA are present; no other task writes these rows.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn task(&self, b: usize, oy0: usize) {
        unsafe {
            let (g, pl) = (self.g, &self.pl);
            let (oh, ow, k) = (g.out_h(), g.out_w(), g.k_len());
            let rows = (oh - oy0).min(ROWS);
            let groups = g.c_out.div_ceil(NO);
            let vecs_per_row = ow.div_ceil(8);
            let mut buf = scratch::take(4 * g.c_in * pl.rows * pl.pitch);
            // The task's output vectors, row by row: (offset in the planes, offset in an output
            // channel, lanes that exist).
            let vecs: Vec<(usize, usize, usize)> = (0..rows * vecs_per_row)
                .map(|i| {
                    let (r, v) = (i / vecs_per_row, 8 * (i % vecs_per_row));
                    (r * pl.pitch + v, (oy0 + r) * ow + v, (ow - v).min(8))
                })
                .collect();
            split_phases(self.x, g, pl, (b, oy0, rows), &mut buf);
            let xp = buf.as_ptr();
            // Group by group of output channels, every tile of the task (its phase planes, 46
            // KB for the 128x160 stem, from L2; the group's 2.3 KB of weights in L1), so that
            // each channel's output rows are written in order, not every tile's stores touching
            // all the channel planes. The results go straight into the output, with no row buffer.
            for grp in 0..groups {
                let wt = self.wp.as_ptr().add(grp * k * NO);
                let bt = self.bp.as_ptr().add(grp * NO);
                for tv in vecs.chunks(NV) {
                    // A short last tile repeats its last vector (computed, not stored).
                    let xs: [*const f32; NV] =
                        std::array::from_fn(|i| xp.add(tv[i.min(tv.len() - 1)].0));
                    let acc = tile(&self.rows, xs, wt, bt);
                    let valid = (g.c_out - grp * NO).min(NO);
                    for (o, row) in acc.iter().enumerate().take(valid) {
                        let plane =
                            (self.y as *mut f32).add((b * g.c_out + grp * NO + o) * oh * ow);
                        for (&(_, at, lanes), a) in tv.iter().zip(row) {
                            store(plane.add(at), *a, lanes);
                        }
                    }
                }
            }
            scratch::give(buf);
        }
    }
}

/// Splits the input rows that output rows `oy0..oy0 + rows` of image `b` read into the
/// zero-padded phase planes `buf` ([`Planes`]).
///
/// # Safety
/// AVX2 and FMA are present; `buf` holds `4 c_in` planes of `pl`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn split_phases(
    x: &[f32],
    g: &Conv2dGeom,
    pl: &Planes,
    (b, oy0, rows): (usize, usize, usize),
    buf: &mut [f32],
) {
    unsafe {
        buf.fill(0.0);
        let d = buf.as_mut_ptr();
        for c in 0..g.c_in {
            let img = &x[(b * g.c_in + c) * g.h * g.w..][..g.h * g.w];
            for a in 0..2 {
                for i in 0..rows + (g.kh - 1) / 2 {
                    // Padded row 2 (oy0 + i) + a is input row 2 (oy0 + i) + a - pad.
                    let Some(iy) = (2 * (oy0 + i) + a).checked_sub(g.pad) else {
                        continue;
                    };
                    if iy >= g.h {
                        break;
                    }
                    let row = i * pl.pitch;
                    crate::rows::split_row2_avx2(
                        img[iy * g.w..].as_ptr(),
                        g.w,
                        g.pad,
                        (
                            d.add(pl.plane(c, a, 0) + row),
                            d.add(pl.plane(c, a, 1) + row),
                        ),
                    );
                }
            }
        }
    }
}

/// One tile: [`NO`] output channels (weights `w[r NO + o]` for depth `r`, starting from
/// `bias[o]`) times [`NV`] vectors of output pixels (vector `v` from `xs[v]`), summed over the
/// whole kernel, one loop step per kernel row: `rows[2 q]` and `rows[2 q + 1]` are the
/// offsets of row `q`'s taps 0 and 1 (its even and odd phase planes), and tap `kx` reads the
/// plane of its parity `kx / 2` floats further, a constant displacement.
///
/// Written in assembly for its registers: twelve accumulators, the three input vectors and
/// one broadcast weight are all sixteen. (With intrinsics, LLVM loaded the three vectors and
/// two broadcasts ahead and kept one accumulator on the stack, its store and reload in the
/// loop's dependency chain.)
///
/// # Safety
/// AVX2 and FMA are present; `rows` is not empty and holds whole pairs; the pointers cover
/// what they are read at.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tile(
    rows: &[usize],
    xs: [*const f32; NV],
    w: *const f32,
    bias: *const f32,
) -> [[__m256; NV]; NO] {
    unsafe {
        let b: [__m256; NO] = [
            _mm256_broadcast_ss(&*bias),
            _mm256_broadcast_ss(&*bias.add(1)),
            _mm256_broadcast_ss(&*bias.add(2)),
            _mm256_broadcast_ss(&*bias.add(3)),
        ];
        let [mut a0, mut a1, mut a2] = [b[0]; NV];
        let [mut a3, mut a4, mut a5] = [b[1]; NV];
        let [mut a6, mut a7, mut a8] = [b[2]; NV];
        let [mut a9, mut a10, mut a11] = [b[3]; NV];
        debug_assert!(!rows.is_empty() && rows.len().is_multiple_of(2));
        std::arch::asm!(
            "2:",
            "mov {e}, qword ptr [{rows}]",
            "mov {d}, qword ptr [{rows} + 8]",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{e}]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{e}]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{e}]",
            "vbroadcastss ymm15, dword ptr [{w}]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 4]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 8]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 12]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{d}]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{d}]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{d}]",
            "vbroadcastss ymm15, dword ptr [{w} + 16]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 20]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 24]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 28]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{e} + 4]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{e} + 4]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{e} + 4]",
            "vbroadcastss ymm15, dword ptr [{w} + 32]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 36]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 40]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 44]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{d} + 4]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{d} + 4]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{d} + 4]",
            "vbroadcastss ymm15, dword ptr [{w} + 48]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 52]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 56]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 60]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{e} + 8]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{e} + 8]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{e} + 8]",
            "vbroadcastss ymm15, dword ptr [{w} + 64]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 68]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 72]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 76]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{d} + 8]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{d} + 8]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{d} + 8]",
            "vbroadcastss ymm15, dword ptr [{w} + 80]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 84]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 88]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 92]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "vmovups ymm12, ymmword ptr [{x0} + 4*{e} + 12]",
            "vmovups ymm13, ymmword ptr [{x1} + 4*{e} + 12]",
            "vmovups ymm14, ymmword ptr [{x2} + 4*{e} + 12]",
            "vbroadcastss ymm15, dword ptr [{w} + 96]",
            "vfmadd231ps {a0}, ymm15, ymm12",
            "vfmadd231ps {a1}, ymm15, ymm13",
            "vfmadd231ps {a2}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 100]",
            "vfmadd231ps {a3}, ymm15, ymm12",
            "vfmadd231ps {a4}, ymm15, ymm13",
            "vfmadd231ps {a5}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 104]",
            "vfmadd231ps {a6}, ymm15, ymm12",
            "vfmadd231ps {a7}, ymm15, ymm13",
            "vfmadd231ps {a8}, ymm15, ymm14",
            "vbroadcastss ymm15, dword ptr [{w} + 108]",
            "vfmadd231ps {a9}, ymm15, ymm12",
            "vfmadd231ps {a10}, ymm15, ymm13",
            "vfmadd231ps {a11}, ymm15, ymm14",
            "add {rows}, 16",
            "add {w}, 112",
            "dec {k}",
            "jnz 2b",
            rows = inout(reg) rows.as_ptr() => _,
            w = inout(reg) w => _,
            k = inout(reg) rows.len() / 2 => _,
            e = out(reg) _,
            d = out(reg) _,
            x0 = in(reg) xs[0],
            x1 = in(reg) xs[1],
            x2 = in(reg) xs[2],
            a0 = inout(ymm_reg) a0,
            a1 = inout(ymm_reg) a1,
            a2 = inout(ymm_reg) a2,
            a3 = inout(ymm_reg) a3,
            a4 = inout(ymm_reg) a4,
            a5 = inout(ymm_reg) a5,
            a6 = inout(ymm_reg) a6,
            a7 = inout(ymm_reg) a7,
            a8 = inout(ymm_reg) a8,
            a9 = inout(ymm_reg) a9,
            a10 = inout(ymm_reg) a10,
            a11 = inout(ymm_reg) a11,
            out("ymm12") _,
            out("ymm13") _,
            out("ymm14") _,
            out("ymm15") _,
            options(nostack, readonly),
        );
        [[a0, a1, a2], [a3, a4, a5], [a6, a7, a8], [a9, a10, a11]]
    }
}

/// Stores the first `lanes` lanes of `a` at `p`.
///
/// # Safety
/// AVX2 is present; `p` holds `lanes` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn store(p: *mut f32, a: __m256, lanes: usize) {
    unsafe {
        if lanes == 8 {
            _mm256_storeu_ps(p, a);
        } else {
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(lanes as i32), lane);
            _mm256_maskstore_ps(p, mask, a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::conv2d_forward_naive;
    use crate::shift_gemm_t::tests::uniform;

    /// The stem path against the direct convolution in f64, with and without bias (AVX2 and
    /// FMA supported: the caller checks).
    fn check(
        n: usize,
        c_in: usize,
        (h, w): (usize, usize),
        c_out: usize,
        (k, pad): (usize, usize),
    ) {
        let g = Conv2dGeom {
            n,
            c_in,
            h,
            w,
            c_out,
            kh: k,
            kw: k,
            stride: 2,
            pad,
        };
        assert!(Level::Avx2Fma.supported(), "the caller checks the level");
        assert!(ok(&g, Level::Avx2Fma), "{g:?} should take the stem path");
        let mut r = uniform((n * 1000 + c_in * 100 + h * 10 + w + c_out) as u64);
        let x: Vec<f32> = (0..g.x_len()).map(|_| r()).collect();
        let wt: Vec<f32> = (0..g.w_len()).map(|_| r()).collect();
        let bias: Vec<f32> = (0..c_out).map(|_| r()).collect();
        let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        let w64: Vec<f64> = wt.iter().map(|&v| v as f64).collect();
        let b64: Vec<f64> = bias.iter().map(|&v| v as f64).collect();
        let kl = g.k_len();
        let src = WeightSrc::Mat {
            ptr: wt.as_ptr(),
            rs: kl as isize,
            cs: 1,
        };
        for with_bias in [true, false] {
            let mut want = vec![0.0f64; g.y_len()];
            conv2d_forward_naive(&x64, &w64, with_bias.then_some(&b64[..]), &g, &mut want);
            // NaN first: every output element must be written.
            let mut y = vec![f32::NAN; g.y_len()];
            unsafe { conv(&x, src, with_bias.then_some(&bias[..]), &g, &mut y) };
            let tol = 1e-5 * (kl as f64).sqrt();
            for (i, (&a, &b)) in y.iter().zip(&want).enumerate() {
                assert!(
                    (a as f64 - b).abs() <= tol * (1.0 + b.abs()),
                    "{g:?} bias {with_bias}: element {i}: {a} against {b}"
                );
            }
        }
    }

    #[test]
    fn matches_the_direct_convolution() {
        // The stem is AVX2 code only.
        if !crate::simd::testing::runs_at(Level::Avx2Fma) {
            return;
        }
        // The stem's own geometry, odd sizes, batch 1, one input channel, output rows off the
        // tiles' widths (1-3 vectors and a partial one) and the tasks' row blocks, channel
        // counts off the tiles' groups of 4, other paddings.
        check(2, 3, (32, 40), 64, (7, 3));
        check(1, 3, (17, 23), 16, (7, 3));
        check(1, 1, (9, 50), 18, (7, 3));
        check(3, 4, (30, 13), 21, (7, 2));
        check(1, 2, (11, 65), 17, (7, 1));
        check(1, 3, (8, 8), 16, (7, 0));
        check(2, 3, (40, 97), 35, (7, 4));
    }
}
