//! Meta-learners: MAML's inner loop, the MAML++ meta-gradient and its schedules.

pub mod inner;
pub mod maml;

pub use inner::{Adapted, BnTrack, Episode, InnerLoop};
pub use maml::{
    cosine_lr, meta_gradient, meta_gradient_tracked, msl_weights, second_order_at, MetaGrads,
};
