//! Overlay images: the predicted keypoint triangle (VP-LL-LR) drawn over the input image, and
//! the label's where there is one, with nothing but the `image` crate.

use crate::data::keypoints::{Keypoints, Point};
use image::{Rgb, RgbImage};

/// The predicted triangle's colour (orange).
pub const PREDICTED: Rgb<u8> = Rgb([255, 140, 0]);
/// The label's triangle colour (cyan).
pub const LABELLED: Rgb<u8> = Rgb([0, 220, 255]);

/// Draws a disc of radius `r` at (x, y), clipped to the image.
fn disc(img: &mut RgbImage, x: f32, y: f32, r: f32, c: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x0, x1) = ((x - r).floor() as i64, (x + r).ceil() as i64);
    let (y0, y1) = ((y - r).floor() as i64, (y + r).ceil() as i64);
    for py in y0.max(0)..=y1.min(h - 1) {
        for px in x0.max(0)..=x1.min(w - 1) {
            let (dx, dy) = (px as f32 - x, py as f32 - y);
            if dx * dx + dy * dy <= r * r {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}

/// Draws a line of width `2 r + 1` from `a` to `b` (points outside the image are clipped).
pub fn line(img: &mut RgbImage, a: Point, b: Point, r: f32, c: Rgb<u8>) {
    if !(a.is_finite() && b.is_finite()) {
        return;
    }
    // Clip the segment to a margin around the image so a far VP does not cost millions of steps.
    let (w, h) = (img.width() as f32, img.height() as f32);
    let Some((a, b)) = clip(a, b, (-r - 1.0, -r - 1.0), (w + r + 1.0, h + r + 1.0)) else {
        return;
    };
    let n = ((b.x - a.x).abs().max((b.y - a.y).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f32 / n as f32;
        disc(img, a.x + (b.x - a.x) * t, a.y + (b.y - a.y) * t, r, c);
    }
}

/// Liang-Barsky clipping of segment `a`-`b` to the box `lo`-`hi`.
fn clip(a: Point, b: Point, lo: (f32, f32), hi: (f32, f32)) -> Option<(Point, Point)> {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let (mut t0, mut t1) = (0f32, 1f32);
    for (p, q) in [
        (-dx, a.x - lo.0),
        (dx, hi.0 - a.x),
        (-dy, a.y - lo.1),
        (dy, hi.1 - a.y),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1).then(|| {
        (
            Point::new(a.x + t0 * dx, a.y + t0 * dy),
            Point::new(a.x + t1 * dx, a.y + t1 * dy),
        )
    })
}

/// Draws a keypoint triangle: VP-LL and VP-LR (the row lines), LL-LR, and a marker at each
/// keypoint (a larger one at VP). Line width scales with the image (2 px at 320 wide).
pub fn triangle(img: &mut RgbImage, kp: &Keypoints, c: Rgb<u8>) {
    let r = (img.width().max(img.height()) as f32 / 320.0).max(0.5);
    line(img, kp.vp, kp.ll, r, c);
    line(img, kp.vp, kp.lr, r, c);
    line(img, kp.ll, kp.lr, r * 0.5, c);
    disc(img, kp.vp.x, kp.vp.y, 3.0 * r, c);
    disc(img, kp.ll.x, kp.ll.y, 2.5 * r, c);
    disc(img, kp.lr.x, kp.lr.y, 2.5 * r, c);
}

/// The image with the predicted triangle (orange) and, if given, the label's (cyan, drawn
/// first, so the prediction is on top).
pub fn draw(image: &RgbImage, predicted: &Keypoints, label: Option<&Keypoints>) -> RgbImage {
    let mut img = image.clone();
    if let Some(l) = label {
        triangle(&mut img, l, LABELLED);
    }
    triangle(&mut img, predicted, PREDICTED);
    img
}
