//! Keypoints (VP, LL, LR), scaling from source pixels to the model input, and the edge rule.
//!
//! The rule (spec section 2): LL and LR are where the line from VP through the annotated row
//! point meets the bottom edge `y = H - 1`; where that falls outside `[0, W - 1]`, the left or
//! right edge (`x = 0` or `x = W - 1`) is used instead.

/// The model's input size (width, height) in pixels.
pub const INPUT_SIZE: (u32, u32) = (320, 224);

/// A point in pixel coordinates (x to the right, y down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Column.
    pub x: f32,
    /// Row.
    pub y: f32,
}

impl Point {
    /// Makes a point.
    pub const fn new(x: f32, y: f32) -> Self {
        Point { x, y }
    }

    /// Scales a point from an image of size `from` to one of size `to` (both (W, H)).
    pub fn scale(self, from: (u32, u32), to: (u32, u32)) -> Self {
        Point {
            x: self.x * to.0 as f32 / from.0 as f32,
            y: self.y * to.1 as f32 / from.1 as f32,
        }
    }

    /// Whether both coordinates are finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite()
    }
}

/// The three labelled keypoints of an image: vanishing point, left and right row intersects.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoints {
    /// Vanishing point of the row direction.
    pub vp: Point,
    /// Left row line's intersection with the image border (bottom edge, else left edge).
    pub ll: Point,
    /// Right row line's intersection with the image border (bottom edge, else right edge).
    pub lr: Point,
}

impl Keypoints {
    /// The keypoints as an array in channel order [VP, LL, LR].
    pub fn as_array(&self) -> [Point; 3] {
        [self.vp, self.ll, self.lr]
    }
}

/// A raw label as annotated: VP and one point on each row line, in source pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawLabel {
    /// Vanishing point.
    pub vp: Point,
    /// A point on the left row line (or its bottom intercept).
    pub left: Point,
    /// A point on the right row line (or its bottom intercept).
    pub right: Point,
}

impl RawLabel {
    /// Scales the label from a `src` image to a `dst` image (both (W, H)) and applies the edge
    /// rule there, giving the training keypoints.
    pub fn to_keypoints(&self, src: (u32, u32), dst: (u32, u32)) -> Keypoints {
        let vp = self.vp.scale(src, dst);
        let l = self.left.scale(src, dst);
        let r = self.right.scale(src, dst);
        Keypoints {
            vp,
            ll: edge_intersect(vp, l, dst, Side::Left),
            lr: edge_intersect(vp, r, dst, Side::Right),
        }
    }
}

/// Which row line an intersect belongs to (decides the fallback edge for a horizontal line).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The left row: falls back to `x = 0`.
    Left,
    /// The right row: falls back to `x = W - 1`.
    Right,
}

/// Where the line from `vp` through `p` meets the bottom edge `y = H - 1` of a (W, H) image,
/// or, if that is outside `[0, W - 1]`, the left edge (`x = 0`) or right edge (`x = W - 1`)
/// on the side it leaves through. A line parallel to the bottom edge (or `p == vp`) uses
/// `side` to pick the edge, keeping `p`'s height.
pub fn edge_intersect(vp: Point, p: Point, size: (u32, u32), side: Side) -> Point {
    let w1 = size.0 as f32 - 1.0;
    let h1 = size.1 as f32 - 1.0;
    let dx = p.x - vp.x;
    let dy = p.y - vp.y;
    if dy.abs() > 1e-9 {
        let t = (h1 - vp.y) / dy;
        let x = vp.x + t * dx;
        if (0.0..=w1).contains(&x) {
            return Point::new(x, h1);
        }
        let ex = if x < 0.0 { 0.0 } else { w1 };
        // dx cannot be 0 here: x == vp.x would have to be outside [0, W-1] while the side
        // edge is vertical too; fall back to the clamped bottom point then.
        if dx.abs() > 1e-9 {
            let y = vp.y + (ex - vp.x) * dy / dx;
            return Point::new(ex, y);
        }
        return Point::new(ex, h1);
    }
    let ex = match side {
        Side::Left => 0.0,
        Side::Right => w1,
    };
    Point::new(ex, p.y)
}

/// Whether a source-pixel point is "far" outside a (W, H) image: beyond one image size past
/// any edge (a vanishing point may legitimately sit a little outside the frame).
pub fn far_outside(p: Point, size: (u32, u32)) -> bool {
    let (w, h) = (size.0 as f32, size.1 as f32);
    !p.is_finite() || p.x < -w || p.x > 2.0 * w || p.y < -h || p.y > 2.0 * h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bottom_edge_then_side_edge() {
        let s = (320, 224);
        let vp = Point::new(160.0, 50.0);
        // Line through (140, 100) hits y=223 at x = 160 - 20*(173/50) = 90.8.
        let ll = edge_intersect(vp, Point::new(140.0, 100.0), s, Side::Left);
        assert!((ll.x - 90.8).abs() < 1e-4 && ll.y == 223.0);
        // A shallow line leaves through the left edge.
        let ll = edge_intersect(vp, Point::new(60.0, 60.0), s, Side::Left);
        assert_eq!(ll.x, 0.0);
        assert!((ll.y - 66.0).abs() < 1e-4);
        let lr = edge_intersect(vp, Point::new(260.0, 60.0), s, Side::Right);
        assert_eq!(lr.x, 319.0);
        assert!((lr.y - 65.9).abs() < 1e-4);
    }

    #[test]
    fn scaling() {
        let p = Point::new(640.0, 360.0).scale((1280, 720), (320, 224));
        assert_eq!(p, Point::new(160.0, 112.0));
    }
}
