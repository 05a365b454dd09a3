//! Reading and writing tensors: safetensors files, keypoint-net weights and checkpoints.

pub mod output;
pub mod safetensors_file;
pub mod weights;

pub use safetensors_file::{write_atomic, RawData, RawTensor, TensorFile};
pub use weights::{load_checkpoint, load_torchvision_encoder, save_checkpoint, Checkpoint};
