//! Loading: decoded, resized images cached in memory (8-bit RGB at the model input size), an
//! optional on-disk tensor cache (safetensors), parallel decoding, and batch assembly.

use super::error::DataError;
use super::heatmap::{grid_size, targets_into_sigma, HeatmapKind, SIGMA};
use super::image_io::{load_resized, normalize_into};
use super::index::{DatasetIndex, ImageRef};
use super::keypoints::Keypoints;
use ndarray::{Array4, ArrayViewMut3};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// A batch ready for the network.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Normalised images [B, 3, H, W].
    pub images: Array4<f32>,
    /// Target heatmaps [B, 3, H/4, W/4] (VP, LL, LR).
    pub targets: Array4<f32>,
    /// Keypoints in input pixels, one per image.
    pub keypoints: Vec<Keypoints>,
    /// Which images these are.
    pub refs: Vec<ImageRef>,
}

/// How long loading took.
#[derive(Debug, Clone, Copy)]
pub struct LoadStats {
    /// Images loaded.
    pub images: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

impl LoadStats {
    /// Throughput in images per second.
    pub fn images_per_sec(&self) -> f64 {
        self.images as f64 / self.seconds.max(1e-9)
    }
}

/// Images decoded and resized to the model input, held in memory as 8-bit RGB (HWC), with
/// their keypoints. Normalisation and targets are computed when a batch is assembled.
#[derive(Debug, Clone)]
pub struct ImageCache {
    input_size: (u32, u32),
    refs: Vec<ImageRef>,
    pos: HashMap<ImageRef, usize>,
    keypoints: Vec<Keypoints>,
    data: Vec<u8>,
}

/// Decodes and resizes images in parallel (rayon), calling `progress` with the number done.
fn decode_all(
    index: &DatasetIndex,
    refs: &[ImageRef],
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<u8>, DataError> {
    let (w, h) = index.input_size;
    let per = (w * h * 3) as usize;
    let mut data = vec![0u8; per * refs.len()];
    let done = AtomicUsize::new(0);
    data.par_chunks_mut(per).zip(refs.par_iter()).try_for_each(
        |(out, r)| -> Result<(), DataError> {
            let rec = index.image(*r);
            let img = load_resized(&rec.path, index.input_size).map_err(|e| match e {
                DataError::CorruptImage { image, msg, .. } => DataError::CorruptImage {
                    image,
                    origin: Some(rec.origin.clone()),
                    msg,
                },
                e => e,
            })?;
            out.copy_from_slice(img.as_raw());
            progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            Ok(())
        },
    )?;
    Ok(data)
}

/// A fingerprint of the images (paths, sizes, modification times) and the input size.
fn fingerprint(index: &DatasetIndex, refs: &[ImageRef]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut feed = |b: &[u8]| {
        for &x in b {
            h ^= x as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    feed(format!("{}x{}", index.input_size.0, index.input_size.1).as_bytes());
    for r in refs {
        let p = &index.image(*r).path;
        feed(p.to_string_lossy().as_bytes());
        if let Ok(m) = std::fs::metadata(p) {
            feed(&m.len().to_le_bytes());
            if let Ok(t) = m.modified() {
                if let Ok(d) = t.duration_since(std::time::UNIX_EPOCH) {
                    feed(&d.as_nanos().to_le_bytes());
                }
            }
        }
    }
    format!("{:016x}", h)
}

impl ImageCache {
    /// Decodes and resizes `refs` of `index` in parallel.
    pub fn build(index: &DatasetIndex, refs: &[ImageRef]) -> Result<(Self, LoadStats), DataError> {
        Self::build_with_progress(index, refs, &|_| {})
    }

    /// As [`ImageCache::build`], calling `progress(done)` as images finish (from any thread).
    pub fn build_with_progress(
        index: &DatasetIndex,
        refs: &[ImageRef],
        progress: &(dyn Fn(usize) + Sync),
    ) -> Result<(Self, LoadStats), DataError> {
        let t = Instant::now();
        let data = decode_all(index, refs, progress)?;
        let stats = LoadStats {
            images: refs.len(),
            seconds: t.elapsed().as_secs_f64(),
        };
        Ok((Self::from_parts(index, refs, data), stats))
    }

    fn from_parts(index: &DatasetIndex, refs: &[ImageRef], data: Vec<u8>) -> Self {
        ImageCache {
            input_size: index.input_size,
            refs: refs.to_vec(),
            pos: refs.iter().enumerate().map(|(i, r)| (*r, i)).collect(),
            keypoints: refs.iter().map(|r| index.image(*r).keypoints).collect(),
            data,
        }
    }

    /// Writes the cache to a safetensors file (tensor `images`, u8 [N, H, W, 3]) atomically;
    /// an existing file is replaced only if it is a furrow cache (a regular, writable file).
    pub fn save(&self, path: &Path, index: &DatasetIndex) -> Result<(), DataError> {
        let (w, h) = self.input_size;
        let view = safetensors::tensor::TensorView::new(
            safetensors::Dtype::U8,
            vec![self.refs.len(), h as usize, w as usize, 3],
            &self.data,
        )
        .map_err(|e| DataError::Cache {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
        let meta = HashMap::from([
            ("furrow_cache".to_string(), "1".to_string()),
            ("fingerprint".to_string(), fingerprint(index, &self.refs)),
        ]);
        let bytes = safetensors::serialize([("images", view)], Some(meta)).map_err(|e| {
            DataError::Cache {
                path: path.to_path_buf(),
                msg: e.to_string(),
            }
        })?;
        // Replaces only a cache furrow wrote, atomically, keeping its permissions.
        crate::io::output::write_file(path, &bytes, true, crate::io::output::is_furrow_cache)
            .map_err(|e| DataError::io(path, e))
    }

    /// Reads a cache written by [`ImageCache::save`] for the same images; a `Cache` error if it
    /// is stale (images changed, other input size) or malformed.
    pub fn load(
        path: &Path,
        index: &DatasetIndex,
        refs: &[ImageRef],
    ) -> Result<(Self, LoadStats), DataError> {
        let t = Instant::now();
        let err = |msg: String| DataError::Cache {
            path: path.to_path_buf(),
            msg,
        };
        let buf = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&buf).map_err(|e| err(e.to_string()))?;
        let fp = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("fingerprint").cloned())
            .ok_or_else(|| err("no fingerprint: not a furrow cache".into()))?;
        if fp != fingerprint(index, refs) {
            return Err(err("stale: the images or the input size changed".into()));
        }
        let st = safetensors::SafeTensors::deserialize(&buf).map_err(|e| err(e.to_string()))?;
        let v = st.tensor("images").map_err(|e| err(e.to_string()))?;
        let (w, h) = index.input_size;
        if v.dtype() != safetensors::Dtype::U8
            || v.shape() != [refs.len(), h as usize, w as usize, 3]
        {
            return Err(err(format!(
                "unexpected tensor {:?} {:?}",
                v.dtype(),
                v.shape()
            )));
        }
        let data = v.data().to_vec();
        let stats = LoadStats {
            images: refs.len(),
            seconds: t.elapsed().as_secs_f64(),
        };
        Ok((Self::from_parts(index, refs, data), stats))
    }

    /// Loads the on-disk cache if it is fresh, else decodes and writes it. The flag says whether
    /// the cache file was used.
    pub fn load_or_build(
        path: &Path,
        index: &DatasetIndex,
        refs: &[ImageRef],
    ) -> Result<(Self, LoadStats, bool), DataError> {
        if path.is_file() {
            if let Ok((c, s)) = Self::load(path, index, refs) {
                return Ok((c, s, true));
            }
        }
        let (c, s) = Self::build(index, refs)?;
        c.save(path, index)?;
        Ok((c, s, false))
    }

    /// The model input size (W, H) the images were resized to.
    pub fn input_size(&self) -> (u32, u32) {
        self.input_size
    }

    /// Number of cached images.
    pub fn len(&self) -> usize {
        self.refs.len()
    }

    /// Whether the cache is empty.
    pub fn is_empty(&self) -> bool {
        self.refs.is_empty()
    }

    /// Bytes of pixel data held.
    pub fn bytes(&self) -> usize {
        self.data.len()
    }

    /// The cached 8-bit RGB (HWC) pixels of an image.
    pub fn pixels(&self, r: ImageRef) -> Option<&[u8]> {
        let (w, h) = self.input_size;
        let per = (w * h * 3) as usize;
        self.pos
            .get(&r)
            .map(|&i| &self.data[i * per..(i + 1) * per])
    }

    /// Assembles a batch of cached images (normalised) with their targets.
    pub fn batch(&self, refs: &[ImageRef], kind: HeatmapKind) -> Result<Batch, DataError> {
        self.batch_sigma(refs, kind, SIGMA)
    }

    /// [`ImageCache::batch`] with targets of another Gaussian sigma (heatmap pixels).
    pub fn batch_sigma(
        &self,
        refs: &[ImageRef],
        kind: HeatmapKind,
        sigma: f32,
    ) -> Result<Batch, DataError> {
        let idx: Vec<usize> = refs
            .iter()
            .map(|r| {
                self.pos.get(r).copied().ok_or_else(|| DataError::Sampler {
                    msg: format!("image {:?} is not in the cache", r),
                })
            })
            .collect::<Result<_, _>>()?;
        let (w, h) = self.input_size;
        let per = (w * h * 3) as usize;
        let (gw, gh) = grid_size(self.input_size);
        let b = refs.len();
        let mut images = Array4::<f32>::zeros((b, 3, h as usize, w as usize));
        let mut targets = Array4::<f32>::zeros((b, 3, gh, gw));
        let (hu, wu) = (h as usize, w as usize);
        images
            .as_slice_mut()
            .expect("fresh array is contiguous")
            .par_chunks_mut(3 * hu * wu)
            .zip(
                targets
                    .as_slice_mut()
                    .expect("fresh array is contiguous")
                    .par_chunks_mut(3 * gh * gw),
            )
            .zip(idx.par_iter())
            .for_each(|((img, tgt), &i)| {
                let img = ArrayViewMut3::from_shape((3, hu, wu), img).expect("chunk shape");
                let tgt = ArrayViewMut3::from_shape((3, gh, gw), tgt).expect("chunk shape");
                normalize_into(&self.data[i * per..(i + 1) * per], img);
                targets_into_sigma(&self.keypoints[i], kind, sigma, tgt);
            });
        Ok(Batch {
            images,
            targets,
            keypoints: idx.iter().map(|&i| self.keypoints[i]).collect(),
            refs: refs.to_vec(),
        })
    }
}

/// Loads a batch straight from the files (decoding in parallel), without a cache.
pub fn load_batch(
    index: &DatasetIndex,
    refs: &[ImageRef],
    kind: HeatmapKind,
) -> Result<Batch, DataError> {
    let data = decode_all(index, refs, &|_| {})?;
    ImageCache::from_parts(index, refs, data).batch(refs, kind)
}
