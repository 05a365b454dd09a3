//! furrow-kernels: the compute kernels behind furrow's tensor ops.
//!
//! Every kernel is a plain function over contiguous slices and explicit shapes, with no
//! autodiff and no allocation policy of its own beyond scratch space. Kernels are generic over
//! [`Float`] (f32 and f64): f32 is the training type, f64 is what gradient checks run in.
//! Parallelism uses the global rayon pool only (honouring `RAYON_NUM_THREADS`); the gemm
//! calls into `matrixmultiply` are single-threaded so the two never oversubscribe the cores.
//!
//! f32 products on CPUs with AVX-512 (detected at run time) use this crate's own packed 8x48
//! micro-kernel gemm, and f32 convolutions then pack the im2col operand straight from the
//! input ("implicit im2col") instead of materialising it. Everything else (f64, other CPUs)
//! takes the portable path: explicit im2col plus `matrixmultiply`. Both are tested against
//! naive scalar references.

#![warn(missing_docs)]

pub mod conv;
pub mod float;
pub mod gemm;
mod gemm_avx512;
pub mod norm;
pub mod pool;
pub mod resize;
mod scratch;
mod simd;

pub use float::{DType, Float};
