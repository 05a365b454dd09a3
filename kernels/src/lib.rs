//! furrow-kernels: the compute kernels behind furrow's tensor ops.
//!
//! Every kernel is a plain function over contiguous slices and explicit shapes, with no
//! autodiff and no allocation policy of its own beyond scratch space. Kernels are generic over
//! [`Float`] (f32 and f64): f32 is the training type, f64 is what gradient checks run in.
//! Parallelism uses the global rayon pool only (honouring `RAYON_NUM_THREADS`); the gemm
//! calls into `matrixmultiply` are single-threaded so the two never oversubscribe the cores.
//!
//! Which algorithm computes a convolution is decided in one place, [`plan`]: it lists the
//! candidates valid for a geometry and the CPU, times them on first use and keeps the fastest
//! in a plan file (`FURROW_TUNE=0`: a built-in rule, no timing). The paths below are the
//! candidates; the rule's choices are in docs/kernels.md.
//!
//! f32 products on CPUs with AVX-512 (detected at run time) use this crate's own packed 8x48
//! micro-kernel gemm. f32 convolutions on wide maps copy the input once, zero padded and split
//! into stride phases, so every im2col row is a contiguous stretch (the "shifted" path of
//! [`conv`]): the gemm packs it with plain copies (or, for products with few rows, its
//! kernel reads the copy in place, or, for most 3x3 layers, the product runs with its output
//! channels along the vectors and one pointer per output pixel, `shift_gemm_t`), and the
//! weight gradient reads it in place through row pointers; strided input gradients run as
//! one such product per phase. Narrow maps pack the im2col operand straight from the input
//! ("implicit im2col"). On CPUs with AVX2 and FMA but no AVX-512, the channel-vector product
//! (3x3 forwards, 7x7 stride-2 forwards and stride-1 input gradients) runs with its own AVX2
//! micro-kernel on the same panels and tiles (the stem's forward over three input channels with
//! the output pixels along the vectors instead, `stem`; 3x3 stride-1 ones with at least a block
//! of 64 2x2 tiles per thread by Winograd's F(2x2, 3x3), `winograd`, whose 16 products run on
//! that micro-kernel, with fewer tiles (the 4x5-8x10 maps) and a 64-channel panel per thread
//! the output channels split among the threads instead, and stride-2 forwards and input
//! gradients with two blocks per thread by its stride-2 form, 25 products; the stride-1 weight
//! gradients too, with two blocks per thread, the products on the same micro-kernel up to 192
//! input channels and on `matrixmultiply` above), and the other weight gradients of the wide
//! maps (and the stems) run as the same row-pointer products as on AVX-512, with an AVX2 kernel
//! and `gy` packed straight from NCHW. Everything else (f64, other CPUs, and on AVX2 the small
//! maps' weight gradients, the small maps' strided input gradients and 1x1 products) takes the
//! portable path: explicit im2col plus `matrixmultiply` (which has its own AVX2/FMA kernels,
//! picked at run time).
//! Plain loops (batch norm) are built for AVX-512, AVX2+FMA and the baseline and dispatched at
//! run time ([`simd`]). Every path is tested against naive scalar references or the f64 generic
//! path, at every level the CPU has (a level it lacks is reported as skipped: a `SKIPPED:`
//! line on stderr naming the test and the level).
//!
//! `FURROW_ISA=scalar|avx2|avx512` caps the instruction-set level at run time (read once per
//! process; a level above the CPU's runs at the CPU's best; any other value is an error, which
//! [`check_isa_env`] returns and a kernel call that picks its level panics with), so one machine runs the
//! lower levels' paths too: `.ci/run` runs this crate's tests once per level the machine has.
//! See [`simd`].

#![warn(missing_docs)]
#![deny(unsafe_op_in_unsafe_fn)]

pub mod algo;
pub mod aligned;
pub mod conv;
pub mod cpu;
pub mod float;
pub mod gemm;
mod gemm_avx512;
pub mod geom;
mod im2col;
pub mod norm;
pub mod norm_grad;
pub mod plan;
pub mod pool;
pub mod resize;
mod rows;
mod scratch;
mod shift_gemm;
mod shift_gemm_t;
pub mod simd;
#[cfg(target_arch = "x86_64")]
mod stem;
#[cfg(target_arch = "x86_64")]
mod winograd;

pub use aligned::Aligned;
pub use float::{DType, Float};
pub use simd::check_isa_env;
