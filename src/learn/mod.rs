//! Meta-learners: MAML's inner loop and what is built on it.

pub mod inner;

pub use inner::{Adapted, Episode, InnerLoop};
