//! furrow: a tensor and reverse-mode autodiff engine with gradients of any order, built for
//! meta-learning, with the CropFollow++ keypoint network and MetaCropFollow learners on top.

pub mod data;
