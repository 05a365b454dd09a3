//! A procedural renderer of under-canopy crop rows with exact labels.
//!
//! World: x to the right, y up, z along the rows; rows are lines `x = (k + 1/2) * spacing` on
//! the ground plane `y = 0`; the robot drives between the rows `x = -spacing/2` and
//! `x = +spacing/2`. A pinhole camera at a low height, with per-image heading (yaw), lateral
//! offset, pitch and roll, looks along the rows. The labels come from the same camera: VP is the
//! image of the row direction, LL and LR the images of the two row lines cut at the image border
//! (the spec's edge rule), so they match the rendering exactly.
//!
//! Rendering: per-pixel ground (value-noise soil, row shadows, sun dapples) and background (sky or
//! canopy), then plants along six rows as depth-sorted stems and leaves (painter's algorithm),
//! distance fog, exposure, colour temperature, vignetting and sensor noise, supersampled and
//! area-downsampled. Every image is seeded from (seed, day, index): same seed, same bytes.

use super::error::DataError;
use super::formats::{write_manifest, write_v2_annotations, DayInfo, V2Row};
use super::image_io::resize_area;
use super::index::{Role, Season};
use super::keypoints::{edge_intersect, Point, RawLabel, Side};
use super::sampler::mix;
use image::RgbImage;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::path::Path;

/// Number of days per season for each role.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    /// Training days per season (early, late, very late).
    pub train: [usize; 3],
    /// Validation days per season.
    pub val: [usize; 3],
    /// Test days per season.
    pub test: [usize; 3],
}

impl Layout {
    /// The paper's structure: 13 early, 29 late, 1 very-late training day; 2 validation and 3
    /// test days per season (58 days).
    pub const PAPER: Layout = Layout {
        train: [13, 29, 1],
        val: [2, 2, 2],
        test: [3, 3, 3],
    };
    /// A tiny layout for tests: 2, 2, 1 training days; 1 validation and 1 test day per season.
    pub const TINY: Layout = Layout {
        train: [2, 2, 1],
        val: [1, 1, 1],
        test: [1, 1, 1],
    };
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// Master seed.
    pub seed: u64,
    /// Images per day.
    pub images_per_day: usize,
    /// Output image size (W, H).
    pub size: (u32, u32),
    /// Days per season and role.
    pub layout: Layout,
    /// Supersampling factor (1 = none).
    pub supersample: u32,
    /// JPEG quality (1-100).
    pub jpeg_quality: u8,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seed: 0,
            images_per_day: 20,
            size: (320, 224),
            layout: Layout::PAPER,
            supersample: 2,
            jpeg_quality: 90,
        }
    }
}

/// Most images per day [`SynthConfig::validate`] accepts.
pub const MAX_IMAGES_PER_DAY: usize = 100_000;
/// Most days a layout may declare.
pub const MAX_DAYS: usize = 10_000;
/// Largest supersampling factor.
pub const MAX_SUPERSAMPLE: u32 = 4;
/// Smallest and largest image side.
pub const SIDE_RANGE: (u32, u32) = (16, 8192);

impl SynthConfig {
    /// Checks every value against its range (named in the error), then the memory the
    /// request implies (the labels of every image, and each render thread's supersampled
    /// frame) against what the machine has.
    pub fn validate(&self) -> crate::Result<()> {
        use crate::error::Error;
        let bad = |m: String| Err(Error::Invalid(m));
        if !(1..=MAX_IMAGES_PER_DAY).contains(&self.images_per_day) {
            return bad(format!(
                "images per day (--images-per-day) = {}: must be 1 to {MAX_IMAGES_PER_DAY}",
                self.images_per_day
            ));
        }
        if !(1..=MAX_SUPERSAMPLE).contains(&self.supersample) {
            return bad(format!(
                "supersampling factor (--supersample) = {}: must be 1 to {MAX_SUPERSAMPLE}",
                self.supersample
            ));
        }
        let (lo, hi) = SIDE_RANGE;
        let (w, h) = self.size;
        if !(lo..=hi).contains(&w) || !(lo..=hi).contains(&h) {
            return bad(format!(
                "image size (--size) {w}x{h}: sides must be {lo} to {hi}"
            ));
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return bad(format!(
                "JPEG quality {}: must be 1 to 100",
                self.jpeg_quality
            ));
        }
        let l = &self.layout;
        let days: usize = [l.train, l.val, l.test]
            .iter()
            .flatten()
            .fold(0usize, |a, &b| a.saturating_add(b));
        if !(1..=MAX_DAYS).contains(&days) {
            return bad(format!("layout of {days} days: must be 1 to {MAX_DAYS}"));
        }
        use crate::limits::product;
        let images = product(&[days as u128, self.images_per_day as u128]);
        let ss = self.supersample as u128;
        let frame = product(&[w as u128, h as u128, ss, ss, 16]);
        let threads = rayon::current_num_threads() as u128;
        crate::limits::check_memory(
            &format!(
                "rendering {images} images of {w}x{h} (supersampling {})",
                self.supersample
            ),
            // Per image: its job, label row and marker line; per thread: one frame.
            product(&[images, 300]).saturating_add(product(&[frame, threads])),
        )
    }

    /// The `--tiny` configuration: 11 days of 3 images, no supersampling.
    pub fn tiny() -> Self {
        SynthConfig {
            images_per_day: 3,
            layout: Layout::TINY,
            supersample: 1,
            jpeg_quality: 85,
            ..SynthConfig::default()
        }
    }
}

/// The days a configuration generates, in manifest order: for each season, its train, val and
/// test days, named like `early-train-03`, `verylate-test-01`.
pub fn plan_days(cfg: &SynthConfig) -> Vec<DayInfo> {
    let mut out = Vec::new();
    for (si, season) in Season::ALL.iter().enumerate() {
        let tag = match season {
            Season::Early => "early",
            Season::Late => "late",
            Season::VeryLate => "verylate",
        };
        for (role, n) in [
            (Role::Train, cfg.layout.train[si]),
            (Role::Val, cfg.layout.val[si]),
            (Role::Test, cfg.layout.test[si]),
        ] {
            for i in 0..n {
                out.push(DayInfo {
                    name: format!("{}-{}-{:02}", tag, role.as_str(), i),
                    season: *season,
                    role,
                    size: cfg.size,
                });
            }
        }
    }
    out
}

/// One day's conditions, drawn from its season's distribution.
#[derive(Debug, Clone)]
pub struct DayConditions {
    /// Growth stage.
    pub season: Season,
    /// Row spacing in metres.
    pub row_spacing: f32,
    /// Mean camera height in metres.
    pub cam_height: f32,
    /// Mean camera pitch (down) in radians.
    pub pitch: f32,
    /// Horizontal field of view in radians.
    pub hfov: f32,
    /// Plant height range in metres.
    pub plant_height: (f32, f32),
    /// Plant spacing along a row in metres.
    pub plant_spacing: f32,
    /// Leaves per plant.
    pub leaves: (u32, u32),
    /// Leaf length range in metres.
    pub leaf_len: (f32, f32),
    /// Leaf width in metres.
    pub leaf_width: f32,
    /// Leaf droop (0 = straight out, 1 = hanging).
    pub droop: f32,
    /// Probability that a leaf is missing (senescence).
    pub leaf_loss: f32,
    /// Leaf base colour (RGB, 0-1) and its per-leaf spread.
    pub leaf_color: [f32; 3],
    /// Per-leaf colour jitter.
    pub leaf_jitter: f32,
    /// Fraction of leaves that are dry/brown.
    pub dry_fraction: f32,
    /// Stem colour.
    pub stem_color: [f32; 3],
    /// Stem width in metres.
    pub stem_width: f32,
    /// Soil colour and texture contrast.
    pub soil_color: [f32; 3],
    /// Soil texture contrast.
    pub soil_contrast: f32,
    /// Weeds/residue per square metre on the lane.
    pub ground_clutter: f32,
    /// Sun elevation and azimuth (radians).
    pub sun: (f32, f32),
    /// Ambient light under the canopy (0-1) and direct sun strength.
    pub ambient: f32,
    /// Direct sun strength.
    pub direct: f32,
    /// Canopy closure overhead (0 = open sky, 1 = closed).
    pub canopy: f32,
    /// Sky colour.
    pub sky: [f32; 3],
    /// Fog colour and distance (metres).
    pub fog_color: [f32; 3],
    /// Fog distance.
    pub fog_dist: f32,
    /// Exposure multiplier.
    pub exposure: f32,
    /// Colour temperature shift (+ warm, - cool).
    pub warmth: f32,
    /// Noise amplitude.
    pub noise: f32,
}

fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        lerp(a[0], b[0], t),
        lerp(a[1], b[1], t),
        lerp(a[2], b[2], t),
    ]
}

fn u(rng: &mut StdRng, lo: f32, hi: f32) -> f32 {
    rng.random_range(lo..=hi)
}

fn jitter3(rng: &mut StdRng, c: [f32; 3], s: f32) -> [f32; 3] {
    let k = u(rng, 1.0 - s, 1.0 + s);
    [
        (c[0] * k * u(rng, 1.0 - s / 2.0, 1.0 + s / 2.0)).clamp(0.0, 1.0),
        (c[1] * k * u(rng, 1.0 - s / 2.0, 1.0 + s / 2.0)).clamp(0.0, 1.0),
        (c[2] * k * u(rng, 1.0 - s / 2.0, 1.0 + s / 2.0)).clamp(0.0, 1.0),
    ]
}

/// Draws a day's conditions for a season from (seed, day id).
pub fn day_conditions(seed: u64, day_id: u64, season: Season) -> DayConditions {
    let mut rng = StdRng::seed_from_u64(mix(mix(seed, 0xDA7), day_id));
    let r = &mut rng;
    let soil_dry = [0.55, 0.45, 0.34];
    let soil_wet = [0.30, 0.22, 0.16];
    let soil = lerp3(soil_dry, soil_wet, u(r, 0.0, 1.0));
    let common_pitch = u(r, 0.06, 0.20);
    match season {
        Season::Early => {
            let h = u(r, 0.12, 0.5);
            DayConditions {
                season,
                row_spacing: u(r, 0.70, 0.80),
                cam_height: u(r, 0.25, 0.38),
                pitch: common_pitch,
                hfov: u(r, 1.40, 1.55),
                plant_height: (h * 0.6, h),
                plant_spacing: u(r, 0.12, 0.22),
                leaves: (3, 3 + (h * 12.0) as u32),
                leaf_len: (0.4 * h, 0.9 * h),
                leaf_width: u(r, 0.02, 0.045),
                droop: u(r, 0.1, 0.35),
                leaf_loss: 0.0,
                leaf_color: jitter3(r, [0.30, 0.58, 0.16], 0.15),
                leaf_jitter: 0.12,
                dry_fraction: u(r, 0.0, 0.05),
                stem_color: [0.45, 0.55, 0.25],
                stem_width: 0.012,
                soil_color: jitter3(r, soil, 0.1),
                soil_contrast: u(r, 0.25, 0.5),
                ground_clutter: u(r, 0.0, 12.0),
                sun: (u(r, 0.5, 1.2), u(r, -3.1, 3.1)),
                ambient: u(r, 0.55, 0.75),
                direct: u(r, 0.35, 0.6),
                canopy: 0.0,
                sky: jitter3(r, [0.70, 0.80, 0.95], 0.1),
                fog_color: [0.78, 0.82, 0.88],
                fog_dist: u(r, 40.0, 90.0),
                exposure: u(r, 0.85, 1.2),
                warmth: u(r, -0.06, 0.06),
                noise: u(r, 0.01, 0.03),
            }
        }
        Season::Late => {
            let h = u(r, 1.8, 2.6);
            DayConditions {
                season,
                row_spacing: u(r, 0.70, 0.80),
                cam_height: u(r, 0.25, 0.40),
                pitch: common_pitch * 0.6,
                hfov: u(r, 1.40, 1.55),
                plant_height: (h * 0.85, h),
                plant_spacing: u(r, 0.12, 0.20),
                leaves: (10, 15),
                leaf_len: (0.45, u(r, 0.7, 0.95)),
                leaf_width: u(r, 0.06, 0.10),
                droop: u(r, 0.35, 0.6),
                leaf_loss: u(r, 0.0, 0.1),
                leaf_color: jitter3(r, [0.16, 0.40, 0.10], 0.2),
                leaf_jitter: 0.15,
                dry_fraction: u(r, 0.0, 0.08),
                stem_color: [0.35, 0.45, 0.18],
                stem_width: u(r, 0.02, 0.03),
                soil_color: jitter3(r, soil, 0.1),
                soil_contrast: u(r, 0.3, 0.55),
                ground_clutter: u(r, 0.0, 6.0),
                sun: (u(r, 0.6, 1.3), u(r, -3.1, 3.1)),
                ambient: u(r, 0.25, 0.45),
                direct: u(r, 0.2, 0.5),
                canopy: u(r, 0.75, 0.95),
                sky: jitter3(r, [0.75, 0.85, 0.95], 0.1),
                fog_color: jitter3(r, [0.04, 0.07, 0.03], 0.3),
                fog_dist: u(r, 5.0, 10.0),
                exposure: u(r, 0.9, 1.35),
                warmth: u(r, -0.05, 0.05),
                noise: u(r, 0.02, 0.045),
            }
        }
        Season::VeryLate => {
            let h = u(r, 1.7, 2.4);
            DayConditions {
                season,
                row_spacing: u(r, 0.70, 0.80),
                cam_height: u(r, 0.25, 0.40),
                pitch: common_pitch * 0.7,
                hfov: u(r, 1.40, 1.55),
                plant_height: (h * 0.85, h),
                plant_spacing: u(r, 0.13, 0.22),
                leaves: (7, 11),
                leaf_len: (0.35, u(r, 0.6, 0.8)),
                leaf_width: u(r, 0.04, 0.07),
                droop: u(r, 0.6, 0.9),
                leaf_loss: u(r, 0.2, 0.45),
                leaf_color: jitter3(r, [0.62, 0.50, 0.26], 0.15),
                leaf_jitter: 0.2,
                dry_fraction: u(r, 0.4, 0.8),
                stem_color: [0.55, 0.45, 0.28],
                stem_width: u(r, 0.02, 0.028),
                soil_color: jitter3(r, soil_dry, 0.1),
                soil_contrast: u(r, 0.2, 0.4),
                ground_clutter: u(r, 8.0, 25.0),
                sun: (u(r, 0.25, 0.6), u(r, -3.1, 3.1)),
                ambient: u(r, 0.45, 0.65),
                direct: u(r, 0.5, 0.8),
                canopy: u(r, 0.35, 0.6),
                sky: jitter3(r, [0.85, 0.82, 0.75], 0.1),
                fog_color: jitter3(r, [0.30, 0.25, 0.16], 0.2),
                fog_dist: u(r, 10.0, 20.0),
                exposure: u(r, 0.95, 1.25),
                warmth: u(r, 0.05, 0.14),
                noise: u(r, 0.015, 0.035),
            }
        }
    }
}

fn hash2(x: i32, y: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0xFF_FFFF) as f32 / 16_777_215.0
}

/// Smooth value noise in [0, 1].
fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (xi, yi) = (xi as i32, yi as i32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = hash2(xi, yi, seed);
    let b = hash2(xi + 1, yi, seed);
    let c = hash2(xi, yi + 1, seed);
    let d = hash2(xi + 1, yi + 1, seed);
    lerp(lerp(a, b, sx), lerp(c, d, sx), sy)
}

/// Fractal value noise in [0, 1].
fn fbm(x: f32, y: f32, octaves: u32, seed: u32) -> f32 {
    let (mut f, mut a, mut sum, mut norm) = (1.0, 1.0, 0.0, 0.0);
    for o in 0..octaves {
        sum += a * value_noise(x * f, y * f, seed.wrapping_add(o * 7919));
        norm += a;
        f *= 2.03;
        a *= 0.5;
    }
    sum / norm
}

/// A pinhole camera.
#[derive(Debug, Clone, Copy)]
pub struct Camera {
    /// Position (x, y, z) in metres.
    pub pos: [f32; 3],
    /// Right, up and forward unit vectors.
    pub basis: [[f32; 3]; 3],
    /// Focal length in output pixels.
    pub focal: f32,
    /// Image size (W, H) in output pixels.
    pub size: (u32, u32),
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl Camera {
    /// A camera at lateral offset `x`, height `h`, with yaw (right positive), pitch (down
    /// positive) and roll, horizontal field of view `hfov`.
    pub fn new(
        x: f32,
        h: f32,
        yaw: f32,
        pitch: f32,
        roll: f32,
        hfov: f32,
        size: (u32, u32),
    ) -> Self {
        let f = [
            yaw.sin() * pitch.cos(),
            -pitch.sin(),
            yaw.cos() * pitch.cos(),
        ];
        let r0 = [yaw.cos(), 0.0, -yaw.sin()];
        // u0 = f x r0
        let u0 = [
            f[1] * r0[2] - f[2] * r0[1],
            f[2] * r0[0] - f[0] * r0[2],
            f[0] * r0[1] - f[1] * r0[0],
        ];
        let (c, s) = (roll.cos(), roll.sin());
        let r = [0, 1, 2].map(|i| r0[i] * c + u0[i] * s);
        let up = [0, 1, 2].map(|i| u0[i] * c - r0[i] * s);
        Camera {
            pos: [x, h, 0.0],
            basis: [r, up, f],
            focal: size.0 as f32 / 2.0 / (hfov / 2.0).tan(),
            size,
        }
    }

    /// Camera-space coordinates (right, up, depth) of a world point.
    pub fn to_cam(&self, p: [f32; 3]) -> [f32; 3] {
        let v = [p[0] - self.pos[0], p[1] - self.pos[1], p[2] - self.pos[2]];
        [
            dot(v, self.basis[0]),
            dot(v, self.basis[1]),
            dot(v, self.basis[2]),
        ]
    }

    /// Projects camera-space coordinates to continuous image coordinates (pixel i spans [i, i+1]).
    fn project_cam(&self, c: [f32; 3]) -> (f32, f32) {
        (
            self.size.0 as f32 / 2.0 + self.focal * c[0] / c[2],
            self.size.1 as f32 / 2.0 - self.focal * c[1] / c[2],
        )
    }

    /// The image (in pixel-index coordinates, pixel centres at integers) of a world point in
    /// front of the camera.
    pub fn project(&self, p: [f32; 3]) -> Option<Point> {
        let c = self.to_cam(p);
        (c[2] > 1e-4).then(|| {
            let (x, y) = self.project_cam(c);
            Point::new(x - 0.5, y - 0.5)
        })
    }

    /// The vanishing point of a world direction, in pixel-index coordinates.
    pub fn vanishing_point(&self, d: [f32; 3]) -> Point {
        let c = [
            dot(d, self.basis[0]),
            dot(d, self.basis[1]),
            dot(d, self.basis[2]),
        ];
        let (x, y) = self.project_cam(c);
        Point::new(x - 0.5, y - 0.5)
    }
}

/// Exact labels of an image from its camera: VP, a point on each bounding row line (3 m ahead),
/// and LL/LR by the edge rule, all in output pixels.
pub fn labels(cam: &Camera, row_spacing: f32) -> (RawLabel, (Point, Point)) {
    let vp = cam.vanishing_point([0.0, 0.0, 1.0]);
    let z = 3.0;
    let left = cam
        .project([-row_spacing / 2.0, 0.0, z])
        .expect("ground point ahead of the camera");
    let right = cam
        .project([row_spacing / 2.0, 0.0, z])
        .expect("ground point ahead of the camera");
    let ll = edge_intersect(vp, left, cam.size, Side::Left);
    let lr = edge_intersect(vp, right, cam.size, Side::Right);
    (RawLabel { vp, left, right }, (ll, lr))
}

/// A depth-sorted drawable: a tapered (leaf) or straight (stem) segment in supersampled pixels.
struct Elem {
    depth: f32,
    a: (f32, f32),
    b: (f32, f32),
    width: f32,
    taper: bool,
    c0: [f32; 3],
    c1: [f32; 3],
}

/// A rendered image with its labels in output pixels.
#[derive(Debug, Clone)]
pub struct SynthImage {
    /// The image.
    pub image: RgbImage,
    /// VP and a point on each row line.
    pub raw: RawLabel,
    /// LL and LR by the edge rule.
    pub bottom: (Point, Point),
}

/// Renders one image of a day; `image_seed` decides the pose and the plants.
pub fn render(cond: &DayConditions, image_seed: u64, size: (u32, u32), ss: u32) -> SynthImage {
    let mut rng = StdRng::seed_from_u64(image_seed);
    let r = &mut rng;
    let s = cond.row_spacing;
    let yaw = (u(r, -1.0, 1.0) + u(r, -1.0, 1.0)) * 0.12;
    let lateral = u(r, -0.22, 0.22) * s;
    let h = cond.cam_height * u(r, 0.92, 1.08);
    let pitch = cond.pitch + u(r, -0.04, 0.04);
    let roll = u(r, -0.04, 0.04);
    let cam = Camera::new(lateral, h, yaw, pitch, roll, cond.hfov, size);
    let (raw, bottom) = labels(&cam, s);

    let ss = ss.max(1);
    let (w, hgt) = (size.0 * ss, size.1 * ss);
    let camss = Camera {
        focal: cam.focal * ss as f32,
        size: (w, hgt),
        ..cam
    };
    let nseed = r.random::<u32>();
    let sun_dir = [
        cond.sun.0.cos() * cond.sun.1.sin(),
        cond.sun.0.sin(),
        cond.sun.0.cos() * cond.sun.1.cos(),
    ];
    let mut fb = vec![[0f32; 3]; (w * hgt) as usize];
    let [cr, cu, cf] = camss.basis;
    let fog = |c: [f32; 3], d: f32| lerp3(c, cond.fog_color, 1.0 - (-d / cond.fog_dist).exp());

    // Ground and background, per pixel.
    fb.par_chunks_mut(w as usize)
        .enumerate()
        .for_each(|(py, row)| {
            for (px, out) in row.iter_mut().enumerate() {
                let a = (px as f32 + 0.5 - w as f32 / 2.0) / camss.focal;
                let b = -(py as f32 + 0.5 - hgt as f32 / 2.0) / camss.focal;
                let d = [0, 1, 2].map(|i| cf[i] + a * cr[i] + b * cu[i]);
                if d[1] < -1e-4 {
                    let t = h / -d[1];
                    let (gx, gz) = (camss.pos[0] + t * d[0], t * d[2]);
                    let n = fbm(gx * 3.0, gz * 3.0, 4, nseed);
                    let fine = value_noise(gx * 40.0, gz * 40.0, nseed ^ 0x55);
                    let k = 1.0 + cond.soil_contrast * (n - 0.5) * 2.0 + 0.15 * (fine - 0.5);
                    let mut c = cond.soil_color.map(|v| v * k);
                    // Shadow of the rows: darker near the row lines and under the canopy.
                    let dx = ((gx / s - 0.5).rem_euclid(1.0) - 0.5).abs() * s;
                    let near = (1.0 - dx / (0.5 * s)).clamp(0.0, 1.0);
                    let mut light = cond.ambient * (1.0 - 0.35 * near * (0.3 + cond.canopy));
                    let dapple = fbm(gx * 6.0 + 17.0, gz * 3.0, 3, nseed ^ 0x99);
                    let open = 1.0 - cond.canopy;
                    let thr = 0.62 - 0.4 * open;
                    let spot = ((dapple - thr + 0.04) / 0.08).clamp(0.0, 1.0);
                    let sun = 0.65 * spot * spot * (3.0 - 2.0 * spot) + open * 0.6;
                    light += cond.direct * sun * cond.sun.0.sin().max(0.1);
                    c = c.map(|v| v * light);
                    *out = fog(c, t);
                } else {
                    // Background: sky, or canopy overhead with gaps.
                    let len = (d[0] * d[0] + d[2] * d[2]).sqrt();
                    let el = (d[1] / len).atan();
                    let sky = lerp3(
                        cond.sky,
                        [0.95, 0.96, 1.0],
                        (1.0 - el * 2.0).clamp(0.0, 1.0),
                    );
                    let az = d[0].atan2(d[2]);
                    let holes = fbm(az * 6.0, el * 6.0, 4, nseed ^ 0x1234);
                    let cov = (cond.canopy * (0.6 + el)).clamp(0.0, 1.0);
                    let leafy = lerp3(cond.fog_color, cond.leaf_color, 0.3 + 0.4 * holes);
                    let c = if holes > cov {
                        sky
                    } else {
                        leafy.map(|v| v * (0.5 + cond.ambient))
                    };
                    *out = lerp3(cond.fog_color, c, (el * 8.0 + 0.2).clamp(0.0, 1.0));
                }
            }
        });

    // Plants: six rows, along z.
    let mut elems: Vec<Elem> = Vec::new();
    let zmax = 30.0;
    let leaf_scale = |r: &mut StdRng| u(r, 1.0 - cond.leaf_jitter, 1.0 + cond.leaf_jitter);
    let shade = |n: [f32; 3], y: f32, ph: f32, depth_in_row: f32| -> f32 {
        let diff = dot(n, sun_dir).max(0.0);
        let occl = 1.0 - cond.canopy * 0.55 * (1.0 - (y / ph).clamp(0.0, 1.0)) - depth_in_row;
        (cond.ambient * 1.25 + cond.direct * diff) * occl.clamp(0.15, 1.0)
    };
    let push_seg = |elems: &mut Vec<Elem>,
                    p0: [f32; 3],
                    p1: [f32; 3],
                    width: f32,
                    taper: bool,
                    c0: [f32; 3],
                    c1: [f32; 3]| {
        let (q0, q1) = (camss.to_cam(p0), camss.to_cam(p1));
        if q0[2] < 0.05 || q1[2] < 0.05 {
            return;
        }
        let (a, b) = (camss.project_cam(q0), camss.project_cam(q1));
        let depth = 0.5 * (q0[2] + q1[2]);
        let wpx = camss.focal * width / depth;
        let (minx, maxx) = (a.0.min(b.0) - wpx, a.0.max(b.0) + wpx);
        let (miny, maxy) = (a.1.min(b.1) - wpx, a.1.max(b.1) + wpx);
        if maxx < 0.0 || maxy < 0.0 || minx > w as f32 || miny > hgt as f32 {
            return;
        }
        elems.push(Elem {
            depth,
            a,
            b,
            width: wpx.max(0.6),
            taper,
            c0: fog(c0, depth),
            c1: fog(c1, depth),
        });
    };
    for k in -3..=2 {
        let rx = (k as f32 + 0.5) * s;
        let mut z = u(r, -0.5, 0.0);
        while z < zmax {
            z += cond.plant_spacing * u(r, 0.6, 1.4);
            let base = [rx + u(r, -0.03, 0.03), 0.0, z];
            let ph = u(r, cond.plant_height.0, cond.plant_height.1);
            let stem_top = [base[0] + u(r, -0.05, 0.05), ph, base[2] + u(r, -0.05, 0.05)];
            let sc = cond.stem_color.map(|v| v * (cond.ambient + 0.3));
            push_seg(
                &mut elems,
                base,
                stem_top,
                cond.stem_width,
                false,
                sc.map(|v| v * 0.7),
                sc,
            );
            let nl = r.random_range(cond.leaves.0..=cond.leaves.1.max(cond.leaves.0));
            for li in 0..nl {
                if r.random::<f32>() < cond.leaf_loss {
                    continue;
                }
                let t = (li as f32 + u(r, 0.2, 0.8)) / nl as f32;
                let y0 = ph * (0.08 + 0.85 * t);
                let p0 = [
                    lerp(base[0], stem_top[0], y0 / ph),
                    y0,
                    lerp(base[2], stem_top[2], y0 / ph),
                ];
                let len = u(r, cond.leaf_len.0, cond.leaf_len.1) * (1.1 - 0.4 * t);
                let az = u(r, 0.0, std::f32::consts::TAU);
                let up = u(r, 0.2, 0.9) * (1.0 - cond.droop);
                let dir = [
                    az.cos() * (1.0 - up * up).sqrt(),
                    up,
                    az.sin() * (1.0 - up * up).sqrt(),
                ];
                let mid = [
                    p0[0] + dir[0] * len * 0.5,
                    p0[1] + dir[1] * len * 0.5,
                    p0[2] + dir[2] * len * 0.5,
                ];
                let drop = cond.droop * len * 0.6;
                let tip = [
                    p0[0] + dir[0] * len,
                    p0[1] + dir[1] * len - drop,
                    p0[2] + dir[2] * len,
                ];
                let dry = r.random::<f32>() < cond.dry_fraction;
                let mut c = if dry {
                    jitter3(r, [0.55, 0.42, 0.24], 0.2)
                } else {
                    let k = leaf_scale(r);
                    cond.leaf_color.map(|v| (v * k).min(1.0))
                };
                if cond.season == Season::Early {
                    c = jitter3(r, c, 0.05);
                }
                let nrm = [dir[0] * -0.3, 1.0, dir[2] * -0.3];
                let l = shade(nrm, y0, ph, 0.15 * (k != -1 && k != 0) as i32 as f32);
                let l2 = l * u(r, 0.75, 1.05);
                let c0 = c.map(|v| v * l * 0.85);
                let c1 = c.map(|v| v * l2 * 1.1);
                push_seg(
                    &mut elems,
                    p0,
                    mid,
                    cond.leaf_width * 0.9,
                    true,
                    c0,
                    lerp3(c0, c1, 0.5),
                );
                push_seg(
                    &mut elems,
                    mid,
                    tip,
                    cond.leaf_width,
                    true,
                    lerp3(c0, c1, 0.5),
                    c1,
                );
            }
        }
    }
    // Ground clutter in the lane: weeds (early/late) or residue (very late).
    let area = 2.0 * s * 12.0;
    let n_clutter = (cond.ground_clutter * area) as usize;
    for _ in 0..n_clutter {
        let p = [u(r, -s, s), 0.0, u(r, 0.3, 12.0)];
        let a = u(r, 0.0, std::f32::consts::TAU);
        let l = u(r, 0.03, 0.10);
        let q = [p[0] + a.cos() * l, u(r, 0.0, 0.03), p[2] + a.sin() * l];
        let c = if cond.season == Season::VeryLate {
            jitter3(r, [0.62, 0.55, 0.40], 0.15)
        } else {
            jitter3(r, [0.28, 0.50, 0.14], 0.2)
        };
        let c = c.map(|v| v * (cond.ambient + 0.3 * cond.direct));
        push_seg(&mut elems, p, q, l * 0.35, true, c, c);
    }
    elems.sort_by(|a, b| b.depth.total_cmp(&a.depth));
    for e in &elems {
        draw_elem(&mut fb, w, hgt, e);
    }

    // Camera response: exposure, white balance, vignetting, noise.
    let wb = [1.0 + cond.warmth, 1.0, 1.0 - cond.warmth];
    let nseed2 = r.random::<u32>();
    let mut buf = vec![0u8; (w * hgt * 3) as usize];
    let (cx, cy) = (w as f32 / 2.0, hgt as f32 / 2.0);
    buf.par_chunks_mut(w as usize * 3)
        .zip(fb.par_chunks(w as usize))
        .enumerate()
        .for_each(|(yi, (row, frow))| {
            let y = yi as f32;
            for (xi, (px, c)) in row.chunks_exact_mut(3).zip(frow).enumerate() {
                let x = xi as f32;
                let rr = ((x - cx) / cx).powi(2) * 0.5 + ((y - cy) / cy).powi(2) * 0.5;
                let vig = 1.0 - 0.35 * rr;
                let nz = (hash2(x as i32, y as i32, nseed2) - 0.5) * 2.0 * cond.noise;
                for ch in 0..3 {
                    let v = c[ch] * cond.exposure * wb[ch] * vig;
                    // A gentle filmic curve.
                    let v = v / (1.0 + 0.25 * v) * 1.2 + nz;
                    px[ch] = (v.clamp(0.0, 1.0).powf(1.0 / 1.15) * 255.0).round() as u8;
                }
            }
        });
    let img = RgbImage::from_raw(w, hgt, buf).expect("buffer has the right size");
    let image = if ss > 1 { resize_area(&img, size) } else { img };
    SynthImage { image, raw, bottom }
}

fn draw_elem(fb: &mut [[f32; 3]], w: u32, h: u32, e: &Elem) {
    let (ax, ay) = e.a;
    let (bx, by) = e.b;
    let (dx, dy) = (bx - ax, by - ay);
    let l2 = (dx * dx + dy * dy).max(1e-6);
    let hw = e.width / 2.0;
    let x0 = (ax.min(bx) - hw).floor().max(0.0) as i32;
    let x1 = (ax.max(bx) + hw).ceil().min(w as f32 - 1.0) as i32;
    let y0 = (ay.min(by) - hw).floor().max(0.0) as i32;
    let y1 = (ay.max(by) + hw).ceil().min(h as f32 - 1.0) as i32;
    let len = l2.sqrt();
    let (tlo, thi) = if e.taper {
        (0.0, 1.0)
    } else {
        (-hw / len, 1.0 + hw / len)
    };
    for y in y0..=y1 {
        // The span of this row where both the width and the length tests can pass (one pixel
        // of slack each side; the per-pixel tests below stay exact).
        let py = y as f32 + 0.5 - ay;
        let (mut lo, mut hi) = (f32::NEG_INFINITY, f32::INFINITY);
        let mut narrow = |k: f32, c: f32, a: f32, b: f32| -> bool {
            // Keeps px with a <= px * k + c <= b.
            if k.abs() < 1e-6 {
                return (a..=b).contains(&c);
            }
            let (u, v) = ((a - c) / k, (b - c) / k);
            lo = lo.max(u.min(v));
            hi = hi.min(u.max(v));
            true
        };
        if !narrow(dy / len, -py * dx / len, -hw, hw) || !narrow(dx / l2, py * dy / l2, tlo, thi) {
            continue;
        }
        let xs = ((lo + ax - 0.5).floor() as i32 - 1).max(x0);
        let xe = ((hi + ax - 0.5).ceil() as i32 + 1).min(x1);
        for x in xs..=xe {
            let (px, py) = (x as f32 + 0.5 - ax, y as f32 + 0.5 - ay);
            let t = (px * dx + py * dy) / l2;
            let tt = t.clamp(0.0, 1.0);
            let perp = (px * dy - py * dx).abs() / len;
            let along_out = if t < 0.0 {
                -t * len
            } else if t > 1.0 {
                (t - 1.0) * len
            } else {
                0.0
            };
            let prof = if e.taper {
                if !(0.0..=1.0).contains(&t) {
                    continue;
                }
                (std::f32::consts::PI * (0.15 + 0.85 * tt)).sin().max(0.25)
            } else {
                if along_out > hw {
                    continue;
                }
                1.0
            };
            let lim = hw * prof;
            if perp > lim {
                continue;
            }
            let q = perp / lim.max(1e-6);
            let mut c = lerp3(e.c0, e.c1, tt);
            let k = if e.taper && q < 0.12 && e.width > 3.0 {
                1.12
            } else {
                1.0 - 0.22 * q * q
            };
            c = c.map(|v| v * k);
            fb[(y as u32 * w + x as u32) as usize] = c;
        }
    }
}

/// What [`generate`] wrote.
#[derive(Debug, Clone)]
pub struct SynthSummary {
    /// Days written.
    pub days: usize,
    /// Images written.
    pub images: usize,
    /// Entries a replaced `out` kept because furrow did not write them.
    pub kept: Vec<String>,
}

/// Renders a whole dataset into `out` in furrow's format, in parallel (the bytes do not depend on
/// thread order), calling `progress(done)` after each image.
///
/// `out` must be missing or empty; [`generate_with`] can replace a dataset furrow wrote.
pub fn generate(
    cfg: &SynthConfig,
    out: &Path,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<SynthSummary, DataError> {
    generate_with(cfg, out, false, progress)
}

/// [`generate`]; with `replace`, a non-empty `out` that holds a dataset furrow wrote (its
/// `.furrow-dataset` marker) is replaced: the files furrow listed there are removed first
/// (nothing else). A folder furrow did not write is refused either way.
pub fn generate_with(
    cfg: &SynthConfig,
    out: &Path,
    replace: bool,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<SynthSummary, DataError> {
    cfg.validate().map_err(|e| {
        DataError::io(
            out,
            std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()),
        )
    })?;
    let days = plan_days(cfg);
    let mut dir = crate::io::output::OutDir::claim(out, "dataset", replace)
        .map_err(|e| DataError::io(out, e))?;
    let jobs: Vec<(usize, usize)> = (0..days.len())
        .flat_map(|d| (0..cfg.images_per_day).map(move |i| (d, i)))
        .collect();
    let image_rel =
        |d: usize, i: usize| format!("{}/{}/{:05}.jpg", days[d].role.as_str(), days[d].name, i);
    let mut listed: Vec<String> = vec![super::formats::MANIFEST.to_string()];
    for role in Role::ALL {
        if days.iter().any(|d| d.role == role) {
            listed.push(format!("{}/", role.as_str()));
            listed.push(
                super::formats::v2_annotation_path(role)
                    .to_string_lossy()
                    .replace('\\', "/"),
            );
        }
    }
    for d in &days {
        listed.push(format!("{}/{}/", d.role.as_str(), d.name));
    }
    listed.extend(jobs.iter().map(|&(d, i)| image_rel(d, i)));
    dir.add(&listed).map_err(|e| DataError::io(out, e))?;
    for d in &days {
        let dir = out.join(d.role.as_str()).join(&d.name);
        std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
    }
    let conds: Vec<DayConditions> = days
        .iter()
        .enumerate()
        .map(|(i, d)| day_conditions(cfg.seed, i as u64, d.season))
        .collect();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let rows: Vec<V2Row> = jobs
        .par_iter()
        .map(|&(d, i)| -> Result<V2Row, DataError> {
            let seed = mix(mix(cfg.seed, d as u64 + 1), i as u64);
            let img = render(&conds[d], seed, cfg.size, cfg.supersample);
            let name = format!("{:05}.jpg", i);
            let path = out
                .join(days[d].role.as_str())
                .join(&days[d].name)
                .join(&name);
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, cfg.jpeg_quality)
                .encode_image(&img.image)
                .map_err(|e| DataError::io(&path, std::io::Error::other(e.to_string())))?;
            crate::io::output::write_new(&path, &bytes).map_err(|e| DataError::io(&path, e))?;
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            Ok(V2Row {
                collection: days[d].name.clone(),
                image_name: name,
                raw: img.raw,
                bottom: img.bottom,
            })
        })
        .collect::<Result<_, _>>()?;
    write_manifest(out, &days)?;
    for role in Role::ALL {
        let rr: Vec<V2Row> = rows
            .iter()
            .zip(&jobs)
            .filter(|(_, &(d, _))| days[d].role == role)
            .map(|(r, _)| r.clone())
            .collect();
        if days.iter().any(|d| d.role == role) {
            write_v2_annotations(out, role, &rr)?;
        }
    }
    Ok(SynthSummary {
        days: days.len(),
        images: rows.len(),
        kept: dir.kept().to_vec(),
    })
}
