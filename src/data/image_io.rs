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

/// The most pixels an image may have (about 400 MB as RGB): larger headers are refused before
/// anything is allocated, so a corrupt size field cannot exhaust memory.
pub const MAX_PIXELS: u64 = 1 << 27;

/// Decodes a JPEG or PNG file to 8-bit RGB; a truncated or damaged file is an error naming it
/// (see [`decode_bytes`] for the checks).
pub fn decode(path: &Path) -> Result<RgbImage, DataError> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_bytes(&bytes, path)
}

/// Decodes JPEG or PNG bytes to 8-bit RGB; `path` names the file in errors.
///
/// A truncated or partly corrupt file is refused, not decoded with a grey lower half: the
/// file must end with its end marker (JPEG `FFD9`, PNG `IEND`), a JPEG is decoded in
/// zune-jpeg's strict mode (a scan that ends before all its MCUs, a marker inside the
/// entropy-coded data and bad Huffman codes are errors there, warnings otherwise), and a PNG's
/// chunk CRCs and zlib stream are checked by the png decoder. What cannot be detected is in
/// docs/data.md.
pub fn decode_bytes(bytes: &[u8], path: &Path) -> Result<RgbImage, DataError> {
    let corrupt = |msg: String| DataError::CorruptImage {
        image: path.to_path_buf(),
        origin: None,
        msg,
    };
    match check_structure(bytes) {
        Ok(ImageKind::Jpeg) => decode_jpeg(bytes).map_err(corrupt),
        Ok(ImageKind::Png) => {
            let mut r = image::ImageReader::with_format(
                std::io::Cursor::new(bytes),
                image::ImageFormat::Png,
            );
            let mut limits = image::Limits::default();
            limits.max_alloc = Some(MAX_PIXELS * 8);
            r.limits(limits);
            let img = r.decode().map_err(|e| corrupt(e.to_string()))?;
            Ok(img.to_rgb8())
        }
        Err(msg) => Err(corrupt(msg)),
    }
}

/// The two formats furrow reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    /// JPEG (`FFD8` ... `FFD9`).
    Jpeg,
    /// PNG (signature ... `IEND` chunk).
    Png,
}

/// Zero bytes tolerated after a JPEG's `FFD9` (some writers pad files).
const MAX_JPEG_PADDING: usize = 4000;

/// The 12 bytes of a PNG's closing `IEND` chunk (length 0, type, CRC).
const PNG_IEND: [u8; 12] = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];

/// The format of `bytes` from its signature, and whether the file is whole: a JPEG must end
/// with the end-of-image marker `FFD9` (up to 4,000 zero bytes of padding after it allowed), a PNG with its `IEND`
/// chunk. Cheap enough for the header check of every image; the message says what is wrong.
pub fn check_structure(bytes: &[u8]) -> Result<ImageKind, String> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        let pad = bytes
            .iter()
            .rev()
            .take(MAX_JPEG_PADDING)
            .take_while(|&&b| b == 0)
            .count();
        let end = bytes.len() - pad;
        if !bytes[..end].ends_with(&[0xFF, 0xD9]) {
            return Err(format!(
                "truncated JPEG: the file ({} bytes) does not end with the end-of-image marker FFD9",
                bytes.len()
            ));
        }
        Ok(ImageKind::Jpeg)
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        if !bytes.ends_with(&PNG_IEND) {
            return Err(format!(
                "truncated PNG: the file ({} bytes) does not end with an IEND chunk",
                bytes.len()
            ));
        }
        Ok(ImageKind::Png)
    } else if bytes.is_empty() {
        Err("empty file".into())
    } else {
        Err("unknown image format (furrow reads JPEG and PNG)".into())
    }
}

/// Reads the first and last bytes of an image file and runs [`check_structure`] on them
/// (without reading the middle): the fast check behind `ImageCheck::Header`.
pub fn check_file_ends(path: &Path) -> Result<ImageKind, DataError> {
    use std::io::{Read, Seek, SeekFrom};
    let io = |e| DataError::io(path, e);
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut head = [0u8; 8];
    let n = f.read(&mut head).map_err(io)?;
    // Enough of the tail to skip a little zero padding after a JPEG's FFD9.
    let tail_len = len.min(MAX_JPEG_PADDING as u64 + 96);
    let mut tail = vec![0u8; tail_len as usize];
    f.seek(SeekFrom::Start(len - tail_len)).map_err(io)?;
    f.read_exact(&mut tail).map_err(io)?;
    let mut probe = head[..n].to_vec();
    if len > n as u64 {
        // Whole head + tail stand for the file: only its two ends are looked at.
        probe.extend_from_slice(&tail[tail_len.saturating_sub(len - n as u64) as usize..]);
    }
    check_structure(&probe).map_err(|msg| DataError::CorruptImage {
        image: path.to_path_buf(),
        origin: None,
        msg,
    })
}

fn decode_jpeg(bytes: &[u8]) -> Result<RgbImage, String> {
    use zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions};
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_strict_mode(true);
    let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    d.decode_headers().map_err(|e| e.to_string())?;
    let info = d.info().ok_or("no JPEG header")?;
    let (w, h) = (u32::from(info.width), u32::from(info.height));
    if u64::from(w) * u64::from(h) > MAX_PIXELS {
        return Err(format!(
            "{w}x{h} pixels is more than furrow decodes ({MAX_PIXELS})"
        ));
    }
    let px = d.decode().map_err(|e| e.to_string())?;
    let n = w as usize * h as usize;
    match d.output_colorspace() {
        Some(ColorSpace::RGB) if px.len() == n * 3 => {}
        other => {
            return Err(format!(
                "decoded {} bytes in {other:?} for {w}x{h} pixels, expected RGB",
                px.len()
            ))
        }
    }
    RgbImage::from_raw(w, h, px).ok_or_else(|| "decoded buffer has the wrong size".into())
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
