//! furrow-kernels: the compute kernels behind furrow's tensor ops.
//!
//! Every kernel is a plain function over contiguous slices and explicit shapes, with no
//! autodiff and no allocation policy of its own beyond scratch space. Kernels are generic over
//! [`Float`] (f32 and f64): f32 is the training type, f64 is what gradient checks run in.
//! Parallelism uses the global rayon pool only (honouring `RAYON_NUM_THREADS`); the gemm
//! calls into `matrixmultiply` are single-threaded so the two never oversubscribe the cores.

pub mod conv;
pub mod float;
pub mod gemm;
mod gemm_avx512;
pub mod norm;
pub mod pool;
pub mod resize;

pub use float::{DType, Float};
