//! The CropFollow++ keypoint network, its parameters, loss and metric.

pub mod keypoint_net;
pub mod loss;
pub mod params;

pub use keypoint_net::{KeypointNet, ParamKind, ParamSpec, MAX_WIDTH};
pub use loss::{keypoint_l1, keypoint_l1_per_image, kl_div_batchmean};
pub use params::{BnMode, BnState, ParamMap, RunningStats};
