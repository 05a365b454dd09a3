//! Steering from the keypoints: the robot's heading error and lateral offset between the rows.
//!
//! # Assumptions
//!
//! - A pinhole camera (undistorted images) with a known horizontal field of view and principal
//!   point, mounted on the robot's centre line, looking forward along the robot's heading, with
//!   no roll (pitch is allowed and is read from the image, see below).
//! - Flat ground; the two rows bounding the lane are straight and parallel on it.
//! - VP is the image of the rows' direction; LL and LR are points of the left and right row
//!   lines (the spec's edge-rule points, or any other point of each line).
//!
//! # Geometry
//!
//! Camera axes: x right, y down, z forward; focal length `f = (W / 2) / tan(hfov / 2)` pixels;
//! principal point `(cx, cy)`. The camera is pitched down by `theta` and yawed by `psi` (the
//! robot's heading relative to the rows, positive when the robot points to the right of them).
//! The rows' direction projects to
//!
//! ```text
//! vp.y = cy - f tan(theta)                 so theta = atan((cy - vp.y) / f)
//! vp.x = cx - f tan(psi) / cos(theta)      so psi   = atan((cx - vp.x) cos(theta) / f)
//! ```
//!
//! For the offset, three parallel ground lines matter: the left row, the right row, and the
//! robot's track (the line through the point under the camera, parallel to the rows). All three
//! pass through VP in the image. Any horizontal image row is the image of a ground line
//! parallel to the camera's x axis, on which the image column is an affine function of the
//! ground position (all its points have the same depth), and parallel lines cut a transversal
//! in the ratio of their perpendicular distances; so the robot's position between the rows is
//! the ratio in which the three image lines cut any image row. With `a = dx / dy` the slope of
//! an image line through VP (`a_L` through LL, `a_R` through LR), the point under the camera
//! projects to `(cx, cy + f / tan(theta))`, so the track's slope is
//! `a_C = (cx - vp.x) sin(theta) cos(theta) / f` (no division by `tan(theta)`: at zero pitch the
//! track is the vertical line through VP), and
//!
//! ```text
//! offset = (a_C - a_L) / (a_R - a_L) - 1/2
//! ```
//!
//! in units of the row spacing: 0 midway, -0.5 on the left row, +0.5 on the right row,
//! positive when the robot is right of the middle. It needs neither the camera's height nor
//! the row spacing; `offset_m = offset * row_spacing_m` where a spacing is given.
//!
//! Steering: a positive heading error calls for a left turn, a positive offset for a move to
//! the left.

use crate::data::keypoints::Keypoints;

/// The camera model of [`steering`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Horizontal field of view, radians.
    pub hfov: f32,
    /// Principal point in the image's pixels (the centre of pixel (0, 0) is (0, 0)); `None`:
    /// the image centre `((W - 1) / 2, (H - 1) / 2)`.
    pub principal: Option<(f32, f32)>,
    /// Distance between the two rows in metres, for `offset_m` (`None`: not computed).
    pub row_spacing_m: Option<f32>,
}

/// The default horizontal field of view: 85 degrees, the middle of the synthetic dataset's
/// cameras (1.40 to 1.55 rad). Set your camera's.
pub const DEFAULT_HFOV_DEG: f32 = 85.0;

/// The default row spacing: 0.76 m (30-inch corn rows).
pub const DEFAULT_ROW_SPACING_M: f32 = 0.76;

impl Default for Camera {
    fn default() -> Self {
        Camera {
            hfov: DEFAULT_HFOV_DEG.to_radians(),
            principal: None,
            row_spacing_m: Some(DEFAULT_ROW_SPACING_M),
        }
    }
}

impl Camera {
    /// Focal length in pixels for an image `width` pixels wide.
    pub fn focal(&self, width: u32) -> f32 {
        width as f32 / 2.0 / (self.hfov / 2.0).tan()
    }

    /// The principal point for an image of `size` (W, H).
    pub fn principal_for(&self, size: (u32, u32)) -> (f32, f32) {
        self.principal
            .unwrap_or(((size.0 as f32 - 1.0) / 2.0, (size.1 as f32 - 1.0) / 2.0))
    }

    /// Checks the values (field of view in (0, 180) degrees, finite principal point, positive
    /// row spacing).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.hfov.is_finite() && self.hfov > 0.0 && self.hfov < std::f32::consts::PI) {
            return Err(format!(
                "camera field of view {} degrees: must be between 0 and 180",
                self.hfov.to_degrees()
            ));
        }
        if let Some((x, y)) = self.principal {
            if !(x.is_finite() && y.is_finite()) {
                return Err("camera principal point must be finite".into());
            }
        }
        if let Some(s) = self.row_spacing_m {
            if !(s.is_finite() && s > 0.0) {
                return Err(format!("row spacing {s} m: must be positive"));
            }
        }
        Ok(())
    }
}

/// What the robot steers from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Steering {
    /// The robot's heading relative to the rows, radians: positive when it points to the right
    /// of the rows (turn left to correct).
    pub heading_rad: f32,
    /// The camera's pitch (down positive), radians, read from the height of VP.
    pub pitch_rad: f32,
    /// The robot's lateral position between the rows in units of the row spacing: 0 midway,
    /// -0.5 on the left row, +0.5 on the right row. `None` where the two row lines coincide or
    /// are horizontal in the image.
    pub offset: Option<f32>,
    /// `offset` in metres (with the camera's row spacing).
    pub offset_m: Option<f32>,
}

/// Heading error and lateral offset from keypoints in the pixels of an image of `size`
/// (W, H) taken by `camera` (see the module documentation for the geometry).
pub fn steering(kp: &Keypoints, size: (u32, u32), camera: &Camera) -> Steering {
    let f = camera.focal(size.0) as f64;
    let (cx, cy) = camera.principal_for(size);
    let (cx, cy) = (cx as f64, cy as f64);
    let (vx, vy) = (kp.vp.x as f64, kp.vp.y as f64);
    let theta = ((cy - vy) / f).atan();
    let psi = ((cx - vx) * theta.cos() / f).atan();
    let slope = |x: f32, y: f32| {
        let dy = y as f64 - vy;
        (dy.abs() > 1e-6).then(|| (x as f64 - vx) / dy)
    };
    let a_c = (cx - vx) * theta.sin() * theta.cos() / f;
    let offset = match (slope(kp.ll.x, kp.ll.y), slope(kp.lr.x, kp.lr.y)) {
        (Some(a_l), Some(a_r)) if (a_r - a_l).abs() > 1e-9 => {
            let o = (a_c - a_l) / (a_r - a_l) - 0.5;
            o.is_finite().then_some(o as f32)
        }
        _ => None,
    };
    Steering {
        heading_rad: psi as f32,
        pitch_rad: theta as f32,
        offset,
        offset_m: offset.zip(camera.row_spacing_m).map(|(o, s)| o * s),
    }
}
