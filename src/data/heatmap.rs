//! Heatmap targets: a Gaussian per keypoint on the (W/4) x (H/4) output grid, softmax-normalised
//! (the reference) or sum-normalised.

use super::keypoints::Keypoints;
use ndarray::{Array3, ArrayViewMut2};

/// Gaussian sigma of the targets, in heatmap pixels.
pub const SIGMA: f32 = 10.0;
/// Downsampling factor from the input to the heatmap.
pub const STRIDE: u32 = 4;

/// How a target heatmap is normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HeatmapKind {
    /// The reference: softmax over all cells of the Gaussian's values (nearly flat).
    #[default]
    Softmax,
    /// The Gaussian divided by its sum (a peaked distribution).
    SumNormalized,
}

/// Writes the target of one keypoint at input pixel (x, y) into an [H/4, W/4] view.
pub fn heatmap_into(x: f32, y: f32, sigma: f32, kind: HeatmapKind, mut out: ArrayViewMut2<f32>) {
    let (cx, cy) = (x / STRIDE as f32, y / STRIDE as f32);
    let k = -0.5 / (sigma * sigma);
    let mut sum = 0f64;
    for ((r, c), v) in out.indexed_iter_mut() {
        let d2 = (c as f32 - cx).powi(2) + (r as f32 - cy).powi(2);
        let g = (k * d2).exp();
        *v = match kind {
            HeatmapKind::Softmax => g.exp(),
            HeatmapKind::SumNormalized => g,
        };
        sum += *v as f64;
    }
    if sum > 0.0 {
        let inv = (1.0 / sum) as f32;
        out.iter_mut().for_each(|v| *v *= inv);
    } else {
        // A keypoint so far away that every cell underflows: uniform.
        let n = out.len() as f32;
        out.iter_mut().for_each(|v| *v = 1.0 / n);
    }
}

/// The [3, H/4, W/4] targets (VP, LL, LR) of an image of input size (W, H).
pub fn targets(kp: &Keypoints, input_size: (u32, u32), kind: HeatmapKind) -> Array3<f32> {
    let (gw, gh) = grid_size(input_size);
    let mut t = Array3::zeros((3, gh, gw));
    targets_into(kp, kind, t.view_mut());
    t
}

/// Writes the targets of one image into a [3, h, w] view.
pub fn targets_into(kp: &Keypoints, kind: HeatmapKind, out: ndarray::ArrayViewMut3<f32>) {
    targets_into_sigma(kp, kind, SIGMA, out)
}

/// [`targets_into`] with another Gaussian sigma (heatmap pixels), for inputs smaller than the
/// paper's, whose grids are smaller than 80x56.
pub fn targets_into_sigma(
    kp: &Keypoints,
    kind: HeatmapKind,
    sigma: f32,
    mut out: ndarray::ArrayViewMut3<f32>,
) {
    for (c, p) in kp.as_array().iter().enumerate() {
        heatmap_into(
            p.x,
            p.y,
            sigma,
            kind,
            out.index_axis_mut(ndarray::Axis(0), c),
        );
    }
}

/// The paper's sigma (10 heatmap pixels on the 80-cell-wide grid of a 320-pixel-wide input)
/// scaled to another input width, so the target keeps its shape relative to the image.
pub fn sigma_for_width(input_width: u32) -> f32 {
    SIGMA * input_width as f32 / 320.0
}

/// The heatmap grid (W/4, H/4) for an input size (W, H).
pub fn grid_size(input_size: (u32, u32)) -> (usize, usize) {
    (
        (input_size.0 / STRIDE) as usize,
        (input_size.1 / STRIDE) as usize,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::keypoints::Point;

    #[test]
    fn reference_softmax_is_nearly_flat() {
        let kp = Keypoints {
            vp: Point::new(160.0, 112.0),
            ll: Point::new(0.0, 223.0),
            lr: Point::new(319.0, 223.0),
        };
        let t = targets(&kp, (320, 224), HeatmapKind::Softmax);
        assert_eq!(t.dim(), (3, 56, 80));
        let s: f32 = t.index_axis(ndarray::Axis(0), 0).sum();
        assert!((s - 1.0).abs() < 1e-4);
        // Spec: peak 5.1e-4 against a uniform 2.2e-4.
        let peak = t[[0, 28, 40]];
        assert!((peak - 5.1e-4).abs() < 0.3e-4, "peak {peak}");
        let t2 = targets(&kp, (320, 224), HeatmapKind::SumNormalized);
        let s2: f32 = t2.index_axis(ndarray::Axis(0), 2).sum();
        assert!((s2 - 1.0).abs() < 1e-4);
        assert!(t2[[0, 28, 40]] > 1e-3);
    }
}
