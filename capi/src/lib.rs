//! The C ABI of [`furrow::deploy`]: opaque handles, status codes with a message function, and
//! no panic across the boundary (every entry point runs under `catch_unwind`). The header is
//! `include/furrow.h` at the repository's root; keep the two in step.

#![allow(clippy::missing_safety_doc)]

use furrow::data::keypoints::Point;
use furrow::deploy::{
    labels, Camera, DeployError, ErrorKind, KeypointPrediction, Label, LabelledImage, Model,
    Prediction,
};
use image::RgbImage;
use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

/// Status codes (`furrow_status` in the header).
pub const FURROW_OK: i32 = 0;
/// A NULL pointer, zero images, a bad option value.
pub const FURROW_E_ARGUMENT: i32 = 1;
/// A file is missing or unreadable.
pub const FURROW_E_IO: i32 = 2;
/// The checkpoint is corrupt or incompatible.
pub const FURROW_E_CHECKPOINT: i32 = 3;
/// A weights file without the deploy recipe.
pub const FURROW_E_NO_RECIPE: i32 = 4;
/// An image cannot be decoded, is empty or its buffer is wrong.
pub const FURROW_E_IMAGE: i32 = 5;
/// A label with missing, malformed or out-of-range points.
pub const FURROW_E_LABELS: i32 = 6;
/// NaN/inf: an adaptation is refused, the base model is kept.
pub const FURROW_E_NUMERIC: i32 = 7;
/// A bug in furrow, caught at the boundary.
pub const FURROW_E_INTERNAL: i32 = 8;

/// Pixel layouts.
pub const FURROW_RGB8: i32 = 0;
/// OpenCV's and ROS's bgr8.
pub const FURROW_BGR8: i32 = 1;
/// RGBA, 8 bits.
pub const FURROW_RGBA8: i32 = 2;
/// BGRA, 8 bits.
pub const FURROW_BGRA8: i32 = 3;
/// One grey channel.
pub const FURROW_GRAY8: i32 = 4;

/// The opaque handle.
pub struct FurrowModel(Model);

/// `furrow_image`.
#[repr(C)]
pub struct FurrowImage {
    /// Pixels, rows top to bottom.
    pub data: *const u8,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from one row to the next (0: width * bytes per pixel).
    pub stride: u32,
    /// Pixel layout.
    pub format: i32,
}

/// `furrow_point`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FurrowPoint {
    /// Column.
    pub x: f32,
    /// Row.
    pub y: f32,
}

/// `furrow_label`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FurrowLabel {
    /// Vanishing point.
    pub vp: FurrowPoint,
    /// A point of the left row line.
    pub ll: FurrowPoint,
    /// A point of the right row line.
    pub lr: FurrowPoint,
    /// The image size the points refer to (0, 0: the image's own).
    pub width: u32,
    /// Height of that size.
    pub height: u32,
}

/// `furrow_keypoint`.
#[repr(C)]
#[derive(Clone, Copy, Default)]
pub struct FurrowKeypoint {
    /// Column.
    pub x: f32,
    /// Row.
    pub y: f32,
    /// 0 to 1.
    pub confidence: f32,
}

/// `furrow_prediction`.
#[repr(C)]
#[derive(Clone, Copy, Default)]
pub struct FurrowPrediction {
    /// Vanishing point.
    pub vp: FurrowKeypoint,
    /// Left intersect.
    pub ll: FurrowKeypoint,
    /// Right intersect.
    pub lr: FurrowKeypoint,
    /// Heading relative to the rows, radians.
    pub heading_rad: f32,
    /// Camera pitch, radians.
    pub pitch_rad: f32,
    /// Offset between the rows (row spacings), NaN where undefined.
    pub offset: f32,
    /// Offset in metres, NaN without a row spacing.
    pub offset_m: f32,
    /// Input image width.
    pub width: u32,
    /// Input image height.
    pub height: u32,
    /// 1 if resized.
    pub resized: i32,
    /// 1 if an adapted model made it.
    pub adapted: i32,
}

/// `furrow_adapt_report`.
#[repr(C)]
#[derive(Clone, Copy, Default)]
pub struct FurrowAdaptReport {
    /// Images adapted on.
    pub images: u32,
    /// Steps.
    pub steps: u32,
    /// Loss before.
    pub loss_before: f32,
    /// Loss after.
    pub loss_after: f32,
    /// Metric before.
    pub metric_before: f32,
    /// Metric after.
    pub metric_after: f32,
    /// Seconds.
    pub seconds: f32,
    /// Number of warnings.
    pub warnings: u32,
}

/// `furrow_info`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FurrowInfo {
    /// The method, NUL-terminated.
    pub method: [c_char; 16],
    /// Recipe k.
    pub k: u32,
    /// Recipe steps.
    pub steps: u32,
    /// Model input width.
    pub input_width: u32,
    /// Model input height.
    pub input_height: u32,
    /// Encoder width.
    pub width: u32,
    /// 1 if adapted.
    pub adapted: i32,
}

/// `furrow_camera`.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct FurrowCamera {
    /// Horizontal field of view, degrees.
    pub hfov_deg: f32,
    /// Principal point (negative: the image centre).
    pub cx: f32,
    /// Principal point row.
    pub cy: f32,
    /// Row spacing in metres (0: none).
    pub row_spacing_m: f32,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
    static LAST_WARNINGS: RefCell<CString> = RefCell::new(CString::default());
}

fn cstring(s: &str) -> CString {
    CString::new(s.replace('\0', " ")).unwrap_or_default()
}

fn set_error(s: &str) {
    LAST_ERROR.with(|e| *e.borrow_mut() = cstring(s));
}

fn set_warnings(w: &[String]) {
    LAST_WARNINGS.with(|e| *e.borrow_mut() = cstring(&w.join("\n")));
}

fn code(kind: ErrorKind) -> i32 {
    match kind {
        ErrorKind::Invalid => FURROW_E_ARGUMENT,
        ErrorKind::Io => FURROW_E_IO,
        ErrorKind::Corrupt => FURROW_E_CHECKPOINT,
        ErrorKind::NoRecipe => FURROW_E_NO_RECIPE,
        ErrorKind::Image => FURROW_E_IMAGE,
        ErrorKind::Labels => FURROW_E_LABELS,
        ErrorKind::Numeric => FURROW_E_NUMERIC,
    }
}

fn arg(msg: impl Into<String>) -> DeployError {
    DeployError::new(ErrorKind::Invalid, msg)
}

/// Runs an entry point: clears the thread's messages, catches panics, turns errors into codes.
fn guard(f: impl FnOnce() -> Result<Vec<String>, DeployError>) -> i32 {
    set_error("");
    set_warnings(&[]);
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(warnings)) => {
            set_warnings(&warnings);
            FURROW_OK
        }
        Ok(Err(e)) => {
            set_error(&e.message);
            code(e.kind)
        }
        Err(p) => {
            let what = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_error(&format!(
                "internal error (a bug in furrow, please report it): {what}"
            ));
            FURROW_E_INTERNAL
        }
    }
}

unsafe fn path_arg(p: *const c_char, what: &str) -> Result<PathBuf, DeployError> {
    if p.is_null() {
        return Err(arg(format!("{what} is NULL")));
    }
    let s = CStr::from_ptr(p)
        .to_str()
        .map_err(|_| arg(format!("{what} is not UTF-8")))?;
    Ok(PathBuf::from(s))
}

unsafe fn model_ref<'a>(m: *const FurrowModel) -> Result<&'a Model, DeployError> {
    m.as_ref().map(|m| &m.0).ok_or_else(|| arg("model is NULL"))
}

unsafe fn model_mut<'a>(m: *mut FurrowModel) -> Result<&'a mut Model, DeployError> {
    m.as_mut()
        .map(|m| &mut m.0)
        .ok_or_else(|| arg("model is NULL"))
}

/// Copies a `furrow_image` into an RGB image, checking its buffer description.
unsafe fn to_rgb(img: &FurrowImage, i: usize) -> Result<RgbImage, DeployError> {
    let bad = |m: String| DeployError::new(ErrorKind::Image, format!("image {i}: {m}"));
    let bpp: usize = match img.format {
        FURROW_RGB8 | FURROW_BGR8 => 3,
        FURROW_RGBA8 | FURROW_BGRA8 => 4,
        FURROW_GRAY8 => 1,
        f => return Err(bad(format!("unknown pixel format {f}"))),
    };
    if img.data.is_null() {
        return Err(bad("data is NULL".into()));
    }
    let (w, h) = (img.width as usize, img.height as usize);
    if w == 0 || h == 0 || w > 1 << 15 || h > 1 << 15 {
        return Err(bad(format!(
            "size {w}x{h}: each side must be 1 to 32768 pixels"
        )));
    }
    let stride = if img.stride == 0 {
        w * bpp
    } else {
        img.stride as usize
    };
    if stride < w * bpp {
        return Err(bad(format!(
            "stride {stride} is less than width {w} x {bpp} bytes per pixel"
        )));
    }
    let bytes = std::slice::from_raw_parts(img.data, stride * (h - 1) + w * bpp);
    let mut out = RgbImage::new(w as u32, h as u32);
    for (y, row) in out.as_mut().chunks_exact_mut(w * 3).enumerate() {
        let src = &bytes[y * stride..y * stride + w * bpp];
        for (o, s) in row.chunks_exact_mut(3).zip(src.chunks_exact(bpp)) {
            match img.format {
                FURROW_RGB8 | FURROW_RGBA8 => o.copy_from_slice(&s[..3]),
                FURROW_BGR8 | FURROW_BGRA8 => o.copy_from_slice(&[s[2], s[1], s[0]]),
                _ => o.copy_from_slice(&[s[0], s[0], s[0]]),
            }
        }
    }
    Ok(out)
}

fn keypoint(k: &KeypointPrediction) -> FurrowKeypoint {
    FurrowKeypoint {
        x: k.x,
        y: k.y,
        confidence: k.confidence,
    }
}

fn prediction(p: &Prediction) -> FurrowPrediction {
    FurrowPrediction {
        vp: keypoint(&p.vp),
        ll: keypoint(&p.ll),
        lr: keypoint(&p.lr),
        heading_rad: p.steering.heading_rad,
        pitch_rad: p.steering.pitch_rad,
        offset: p.steering.offset.unwrap_or(f32::NAN),
        offset_m: p.steering.offset_m.unwrap_or(f32::NAN),
        width: p.image_size.0,
        height: p.image_size.1,
        resized: p.resized as i32,
        adapted: p.adapted as i32,
    }
}

fn report(r: &furrow::deploy::AdaptReport) -> FurrowAdaptReport {
    FurrowAdaptReport {
        images: r.images as u32,
        steps: r.steps as u32,
        loss_before: r.loss_before as f32,
        loss_after: r.loss_after as f32,
        metric_before: r.metric_before as f32,
        metric_after: r.metric_after as f32,
        seconds: r.seconds as f32,
        warnings: r.warnings.len() as u32,
    }
}

/// The library's version.
#[no_mangle]
pub extern "C" fn furrow_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr() as *const c_char
}

/// The last error of this thread.
#[no_mangle]
pub extern "C" fn furrow_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The last warnings of this thread.
#[no_mangle]
pub extern "C" fn furrow_last_warnings() -> *const c_char {
    LAST_WARNINGS.with(|e| e.borrow().as_ptr())
}

/// Loads a checkpoint.
#[no_mangle]
pub unsafe extern "C" fn furrow_load(path: *const c_char, out: *mut *mut FurrowModel) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(arg("out is NULL"));
        }
        let p = path_arg(path, "checkpoint path")?;
        let m = Model::load(&p)?;
        *out = Box::into_raw(Box::new(FurrowModel(m)));
        Ok(Vec::new())
    })
}

/// Frees a handle (NULL is fine).
#[no_mangle]
pub unsafe extern "C" fn furrow_free(model: *mut FurrowModel) {
    if !model.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(Box::from_raw(model))));
    }
}

/// The recipe and state of a model.
#[no_mangle]
pub unsafe extern "C" fn furrow_info_get(model: *const FurrowModel, out: *mut FurrowInfo) -> i32 {
    guard(|| {
        let m = model_ref(model)?;
        let out = out.as_mut().ok_or_else(|| arg("out is NULL"))?;
        let r = m.recipe();
        let mut method = [0 as c_char; 16];
        for (d, s) in method.iter_mut().zip(r.method.as_str().bytes().take(15)) {
            *d = s as c_char;
        }
        *out = FurrowInfo {
            method,
            k: r.k as u32,
            steps: r.steps as u32,
            input_width: r.input_size.0,
            input_height: r.input_size.1,
            width: r.width as u32,
            adapted: m.is_adapted() as i32,
        };
        Ok(Vec::new())
    })
}

/// Sets the model's thread count.
#[no_mangle]
pub unsafe extern "C" fn furrow_set_threads(model: *mut FurrowModel, threads: u32) -> i32 {
    guard(|| {
        model_mut(model)?.set_threads(threads as usize)?;
        Ok(Vec::new())
    })
}

/// Sets the camera for steering.
#[no_mangle]
pub unsafe extern "C" fn furrow_set_camera(
    model: *mut FurrowModel,
    camera: *const FurrowCamera,
) -> i32 {
    guard(|| {
        let m = model_mut(model)?;
        let c = camera.as_ref().ok_or_else(|| arg("camera is NULL"))?;
        let principal = (c.cx >= 0.0 && c.cy >= 0.0).then_some((c.cx, c.cy));
        if c.row_spacing_m.is_nan() || c.row_spacing_m < 0.0 {
            return Err(arg(format!(
                "row spacing {} m: must be positive (or 0 for none)",
                c.row_spacing_m
            )));
        }
        m.set_camera(Camera {
            hfov: c.hfov_deg.to_radians(),
            principal,
            row_spacing_m: (c.row_spacing_m > 0.0).then_some(c.row_spacing_m),
        })?;
        Ok(Vec::new())
    })
}

unsafe fn finish_adapt(
    m: &mut Model,
    images: &[LabelledImage],
    out: *mut FurrowAdaptReport,
) -> Result<Vec<String>, DeployError> {
    let r = m.adapt(images)?;
    if let Some(o) = out.as_mut() {
        *o = report(&r);
    }
    Ok(r.warnings)
}

/// Adapts on labelled images in memory.
#[no_mangle]
pub unsafe extern "C" fn furrow_adapt(
    model: *mut FurrowModel,
    images: *const FurrowImage,
    labels: *const FurrowLabel,
    n: usize,
    out: *mut FurrowAdaptReport,
) -> i32 {
    guard(|| {
        let m = model_mut(model)?;
        if n == 0 {
            return Err(arg(format!(
                "no labelled images to adapt on (the recipe adapts on k = {})",
                m.recipe().k
            )));
        }
        if images.is_null() || labels.is_null() {
            return Err(arg("images or labels is NULL"));
        }
        if n > 100_000 {
            return Err(arg(format!("{n} images: at most 100000")));
        }
        let imgs = std::slice::from_raw_parts(images, n);
        let labs = std::slice::from_raw_parts(labels, n);
        let mut set = Vec::with_capacity(n);
        for (i, (img, l)) in imgs.iter().zip(labs).enumerate() {
            let image = to_rgb(img, i)?;
            let size = if l.width == 0 && l.height == 0 {
                image.dimensions()
            } else {
                (l.width, l.height)
            };
            let p = |q: FurrowPoint| Point::new(q.x, q.y);
            let label = Label::new(p(l.vp), p(l.ll), p(l.lr), size).map_err(|e| {
                DeployError::new(ErrorKind::Labels, format!("label {i}: {}", e.message))
            })?;
            set.push(LabelledImage {
                name: format!("image {i}"),
                image,
                label,
            });
        }
        finish_adapt(m, &set, out)
    })
}

/// Adapts on a labels folder.
#[no_mangle]
pub unsafe extern "C" fn furrow_adapt_dir(
    model: *mut FurrowModel,
    dir: *const c_char,
    out: *mut FurrowAdaptReport,
) -> i32 {
    guard(|| {
        let m = model_mut(model)?;
        let d = path_arg(dir, "labels folder")?;
        let set = labels::read_dir(&d)?;
        finish_adapt(m, &set, out)
    })
}

/// Back to the base model.
#[no_mangle]
pub unsafe extern "C" fn furrow_reset(model: *mut FurrowModel) -> i32 {
    guard(|| {
        model_mut(model)?.reset();
        Ok(Vec::new())
    })
}

fn resized_note(p: &[Prediction], input: (u32, u32)) -> Vec<String> {
    let n = p.iter().filter(|p| p.resized).count();
    if n == 0 {
        return Vec::new();
    }
    vec![format!(
        "{n} of {} images resized to the model's input {}x{}",
        p.len(),
        input.0,
        input.1
    )]
}

/// Predicts one image.
#[no_mangle]
pub unsafe extern "C" fn furrow_predict(
    model: *const FurrowModel,
    image: *const FurrowImage,
    out: *mut FurrowPrediction,
) -> i32 {
    furrow_predict_batch(model, image, 1, out)
}

/// Predicts n images.
#[no_mangle]
pub unsafe extern "C" fn furrow_predict_batch(
    model: *const FurrowModel,
    images: *const FurrowImage,
    n: usize,
    out: *mut FurrowPrediction,
) -> i32 {
    guard(|| {
        let m = model_ref(model)?;
        if n == 0 {
            return Err(arg("no images to predict"));
        }
        if images.is_null() || out.is_null() {
            return Err(arg("images or out is NULL"));
        }
        if n > 100_000 {
            return Err(arg(format!("{n} images: at most 100000")));
        }
        let imgs = std::slice::from_raw_parts(images, n)
            .iter()
            .enumerate()
            .map(|(i, img)| to_rgb(img, i))
            .collect::<Result<Vec<_>, _>>()?;
        let p = m.predict_batch(&imgs)?;
        let outs = std::slice::from_raw_parts_mut(out, n);
        for (o, p) in outs.iter_mut().zip(&p) {
            *o = prediction(p);
        }
        Ok(resized_note(&p, m.input_size()))
    })
}

/// Predicts an image file.
#[no_mangle]
pub unsafe extern "C" fn furrow_predict_file(
    model: *const FurrowModel,
    path: *const c_char,
    out: *mut FurrowPrediction,
) -> i32 {
    guard(|| {
        let m = model_ref(model)?;
        let out = out.as_mut().ok_or_else(|| arg("out is NULL"))?;
        let p = m.predict_file(&path_arg(path, "image path")?)?;
        *out = prediction(&p);
        Ok(resized_note(&[p], m.input_size()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last_error() -> String {
        unsafe { CStr::from_ptr(furrow_last_error()) }
            .to_string_lossy()
            .into_owned()
    }

    #[test]
    fn a_panic_stops_at_the_boundary_as_an_internal_error() {
        let s = guard(|| panic!("boom {}", 42));
        assert_eq!(s, FURROW_E_INTERNAL);
        assert!(last_error().contains("internal error") && last_error().contains("boom 42"));
        // The next call clears the message.
        assert_eq!(guard(|| Ok(vec!["w".into()])), FURROW_OK);
        assert_eq!(last_error(), "");
        let w = unsafe { CStr::from_ptr(furrow_last_warnings()) };
        assert_eq!(w.to_str().unwrap(), "w");
    }

    #[test]
    fn null_pointers_and_bad_buffers_are_argument_and_image_errors() {
        unsafe {
            let mut m: *mut FurrowModel = std::ptr::null_mut();
            assert_eq!(furrow_load(std::ptr::null(), &mut m), FURROW_E_ARGUMENT);
            assert!(m.is_null());
            assert_eq!(
                furrow_load(c"x".as_ptr(), std::ptr::null_mut()),
                FURROW_E_ARGUMENT
            );
            let mut p = FurrowPrediction::default();
            assert_eq!(
                furrow_predict(std::ptr::null(), std::ptr::null(), &mut p),
                FURROW_E_ARGUMENT
            );
            assert!(last_error().contains("model is NULL"));
            furrow_free(std::ptr::null_mut());
            assert_eq!(furrow_reset(std::ptr::null_mut()), FURROW_E_ARGUMENT);
            let px = [0u8; 12];
            let mk = |w, h, stride, format| FurrowImage {
                data: px.as_ptr(),
                width: w,
                height: h,
                stride,
                format,
            };
            assert!(to_rgb(&mk(2, 2, 0, FURROW_RGB8), 0).is_ok());
            assert!(to_rgb(&mk(2, 2, 4, FURROW_RGB8), 0).is_err());
            assert!(to_rgb(&mk(0, 2, 0, FURROW_RGB8), 0).is_err());
            assert!(to_rgb(&mk(2, 2, 0, 99), 0).is_err());
            // BGR is swapped to RGB; grey is spread to three channels.
            let bgr = [1u8, 2, 3];
            let img = FurrowImage {
                data: bgr.as_ptr(),
                width: 1,
                height: 1,
                stride: 0,
                format: FURROW_BGR8,
            };
            assert_eq!(to_rgb(&img, 0).unwrap().get_pixel(0, 0).0, [3, 2, 1]);
            let img = FurrowImage {
                format: FURROW_GRAY8,
                ..img
            };
            assert_eq!(to_rgb(&img, 0).unwrap().get_pixel(0, 0).0, [1, 1, 1]);
        }
    }
}
