//! Image decoding and preprocessing: area resize (like OpenCV `INTER_AREA`), [0, 1] scaling,
//! ImageNet normalisation, CHW layout.

use super::error::DataError;
use image::RgbImage;
use ndarray::{Array3, ArrayViewMut3};
use std::path::Path;

/// ImageNet channel means (RGB).
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Decodes a JPEG or PNG file to 8-bit RGB.
pub fn decode(path: &Path) -> Result<RgbImage, DataError> {
    let corrupt = |msg: String| DataError::CorruptImage {
        image: path.to_path_buf(),
        origin: None,
        msg,
    };
    let r = image::ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?;
    if r.format().is_none() {
        return Err(corrupt("unknown image format".into()));
    }
    r.decode()
        .map(|img| img.to_rgb8())
        .map_err(|e| corrupt(e.to_string()))
}

/// Per-output-pixel source spans and weights of an area filter along one axis.
fn area_weights(src: usize, dst: usize) -> Vec<(usize, Vec<f32>)> {
    let s = src as f64 / dst as f64;
    (0..dst)
        .map(|i| {
            let a = i as f64 * s;
            let b = ((i + 1) as f64 * s).min(src as f64);
            let j0 = a.floor() as usize;
            let j1 = (b.ceil() as usize).clamp(j0 + 1, src);
            let w: Vec<f32> = (j0..j1)
                .map(|j| {
                    let lo = a.max(j as f64);
                    let hi = b.min((j + 1) as f64);
                    ((hi - lo).max(0.0) / (b - a)) as f32
                })
                .collect();
            (j0, w)
        })
        .collect()
}

/// Resizes an RGB image to (W, H) by area averaging: each output pixel is the mean of the
/// source area it covers, with fractional coverage weights at its borders (OpenCV `INTER_AREA`
/// for downscaling; for upscaling this is a box filter, where OpenCV switches to bilinear).
/// The result is rounded back to 8 bits, as OpenCV does for 8-bit images.
pub fn resize_area(img: &RgbImage, size: (u32, u32)) -> RgbImage {
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    let (dw, dh) = (size.0 as usize, size.1 as usize);
    if (sw, sh) == (dw, dh) {
        return img.clone();
    }
    let src = img.as_raw();
    let wx = area_weights(sw, dw);
    let wy = area_weights(sh, dh);
    // Horizontal pass: sh rows of dw pixels.
    let mut tmp = vec![0f32; sh * dw * 3];
    for y in 0..sh {
        let row = &src[y * sw * 3..(y + 1) * sw * 3];
        let out = &mut tmp[y * dw * 3..(y + 1) * dw * 3];
        for (x, (j0, w)) in wx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (k, &wk) in w.iter().enumerate() {
                let p = &row[(j0 + k) * 3..(j0 + k) * 3 + 3];
                acc[0] += wk * p[0] as f32;
                acc[1] += wk * p[1] as f32;
                acc[2] += wk * p[2] as f32;
            }
            out[x * 3..x * 3 + 3].copy_from_slice(&acc);
        }
    }
    let mut dst = vec![0u8; dh * dw * 3];
    let mut acc = vec![0f32; dw * 3];
    for (y, (i0, w)) in wy.iter().enumerate() {
        acc.iter_mut().for_each(|a| *a = 0.0);
        for (k, &wk) in w.iter().enumerate() {
            let row = &tmp[(i0 + k) * dw * 3..(i0 + k + 1) * dw * 3];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += wk * v;
            }
        }
        for (d, &a) in dst[y * dw * 3..(y + 1) * dw * 3].iter_mut().zip(&acc) {
            *d = a.round().clamp(0.0, 255.0) as u8;
        }
    }
    RgbImage::from_raw(dw as u32, dh as u32, dst).expect("buffer has the right size")
}

/// Writes an 8-bit RGB image (HWC, `w * h * 3` bytes) into a [3, H, W] view, scaled to [0, 1]
/// and normalised with the ImageNet mean and std.
pub fn normalize_into(rgb: &[u8], mut out: ArrayViewMut3<f32>) {
    let (_, h, w) = out.dim();
    assert_eq!(rgb.len(), w * h * 3, "image buffer size");
    for c in 0..3 {
        let scale = 1.0 / (255.0 * STD[c]);
        let off = MEAN[c] / STD[c];
        let mut plane = out.index_axis_mut(ndarray::Axis(0), c);
        for (o, px) in plane.iter_mut().zip(rgb.chunks_exact(3)) {
            *o = px[c] as f32 * scale - off;
        }
    }
}

/// An 8-bit RGB image (HWC bytes) as a normalised [3, H, W] tensor.
pub fn to_chw(img: &RgbImage) -> Array3<f32> {
    let mut a = Array3::zeros((3, img.height() as usize, img.width() as usize));
    normalize_into(img.as_raw(), a.view_mut());
    a
}

/// Loads an image file resized to the model input (W, H) as an 8-bit RGB image.
pub fn load_resized(path: &Path, size: (u32, u32)) -> Result<RgbImage, DataError> {
    Ok(resize_area(&decode(path)?, size))
}

/// Loads an image file as a normalised [3, H, W] tensor of the model input size (W, H).
pub fn load_tensor(path: &Path, size: (u32, u32)) -> Result<Array3<f32>, DataError> {
    Ok(to_chw(&load_resized(path, size)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_integer_and_fractional() {
        // 4x1 -> 2x1 averages pairs; 3x1 -> 2x1 uses 2/3, 1/3 weights.
        let img = RgbImage::from_fn(4, 1, |x, _| image::Rgb([(x * 60) as u8, 0, 255]));
        let r = resize_area(&img, (2, 1));
        assert_eq!(r.get_pixel(0, 0).0, [30, 0, 255]);
        assert_eq!(r.get_pixel(1, 0).0, [150, 0, 255]);
        let img = RgbImage::from_fn(3, 1, |x, _| image::Rgb([(x * 90) as u8, 0, 0]));
        let r = resize_area(&img, (2, 1));
        // out0 = (0*1 + 90*0.5)/1.5 = 30; out1 = (90*0.5 + 180)/1.5 = 150.
        assert_eq!(r.get_pixel(0, 0).0[0], 30);
        assert_eq!(r.get_pixel(1, 0).0[0], 150);
    }

    #[test]
    fn normalisation() {
        let img = RgbImage::from_pixel(2, 2, image::Rgb([255, 0, 128]));
        let t = to_chw(&img);
        assert!((t[[0, 0, 0]] - (1.0 - 0.485) / 0.229).abs() < 1e-5);
        assert!((t[[1, 1, 1]] - (-0.456 / 0.224)).abs() < 1e-5);
    }
}
