//! Datasets: the paper's formats, day-as-task sampling, splits and a synthetic generator.
//!
//! - [`formats`] reads the "v2" and "bag" formats (and writes furrow's own, a v2 superset);
//! - [`index`] holds days (season, role) and labelled images;
//! - [`splits`] defines the paper's seven splits and user-defined ones;
//! - [`sampler`] draws day-as-task episodes and shuffled batches;
//! - [`image_io`], [`heatmap`] and [`cache`] turn images and labels into tensors, fast;
//! - [`synth`] renders a synthetic under-canopy dataset, [`preview`] a contact sheet.

pub mod cache;
pub mod csv;
pub mod error;
pub mod formats;
pub mod heatmap;
pub mod image_io;
pub mod index;
pub mod keypoints;
pub mod preview;
pub mod sampler;
pub mod splits;
pub mod synth;

pub use cache::{load_batch, Batch, ImageCache, LoadStats};
pub use error::DataError;
pub use heatmap::{targets, HeatmapKind};
pub use index::{
    DatasetIndex, Day, Format, ImageCheck, ImageRecord, ImageRef, ReadOptions, Role, Season,
};
pub use keypoints::{Keypoints, Point, RawLabel, INPUT_SIZE};
pub use sampler::{BatchSampler, Task, TaskSampler};
pub use splits::{builtin, builtin_splits, SplitDef};
