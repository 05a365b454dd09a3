//! furrow: a tensor and reverse-mode autodiff engine with gradients of any order, built for
//! meta-learning, with the CropFollow++ keypoint network and MetaCropFollow learners on top.
//!
//! ```
//! use furrow::{grad, GradOptions, Tensor};
//! let x = Tensor::<f64>::from_vec(vec![1.0, 2.0], &[2]).unwrap().requires_grad_();
//! let y = x.powf(3.0).unwrap().sum_all().unwrap();
//! // dy/dx = 3x^2, and the gradient is itself differentiable: d2y/dx2 = 6x.
//! let g = grad(&[y], &[x.clone()], GradOptions::create_graph()).unwrap()[0].clone().unwrap();
//! let h = grad(&[g.sum_all().unwrap()], &[x], GradOptions::default()).unwrap()[0].clone().unwrap();
//! assert_eq!(g.to_vec(), vec![3.0, 12.0]);
//! assert_eq!(h.to_vec(), vec![6.0, 12.0]);
//! ```

#![warn(missing_docs)]

pub mod autograd;
pub mod bench;
pub mod check;
pub mod data;
pub mod deploy;
pub mod error;
pub mod io;
pub mod learn;
pub mod limits;
pub mod model;
pub mod ops;
pub mod optim;
pub mod profile;
pub mod tensor;
pub mod train;
pub mod verify;

pub use autograd::{
    grad, grad_or_zeros, graph_census, is_grad_enabled, no_grad, set_grad_enabled, CensusRow,
    GradOptions,
};
pub use error::{Error, Result};
pub use furrow_kernels::{DType, Float};
pub use tensor::{live_buffers, peak_live_bytes, reset_peak_live_bytes, Tensor};
