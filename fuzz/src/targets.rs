//! The fuzz targets: each takes bytes, runs one of furrow's readers on them, and returns its
//! outcome as text (which steers the corpus); a panic is a finding.

use furrow::data::csv::{parse_point, Table};
use furrow::data::image_io::{check_structure, decode_bytes, resize_area};
use furrow::data::splits::parse_split_file;
use furrow::data::{DatasetIndex, ImageCheck, ReadOptions};
use furrow::io::TensorFile;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One target.
pub struct Target {
    /// Its name on the command line.
    pub name: &'static str,
    /// What it runs.
    pub about: &'static str,
    /// Longest input tried.
    pub max_len: usize,
    /// The target itself.
    pub run: fn(&[u8]) -> String,
    /// Seed inputs.
    pub seeds: fn() -> Vec<Vec<u8>>,
    /// Tokens inserted by the mutator.
    pub dict: &'static [&'static [u8]],
}

/// Every target.
pub fn all() -> Vec<Target> {
    vec![
        Target {
            name: "safetensors",
            about: "TensorFile::from_bytes, then every tensor as f32 and f64 and the metadata",
            max_len: 1 << 20,
            run: safetensors,
            seeds: safetensors_seeds,
            dict: &[
                b"\"dtype\":\"F32\"",
                b"\"dtype\":\"F64\"",
                b"\"dtype\":\"I64\"",
                b"\"dtype\":\"BF16\"",
                b"\"shape\":[]",
                b"\"shape\":[0]",
                b"\"shape\":[4294967296,4294967296]",
                b"\"data_offsets\":[0,0]",
                b"\"data_offsets\":[0,18446744073709551615]",
                b"\"__metadata__\":{\"width\":\"4\"}",
                b"\\u0000",
                b"{}",
            ],
        },
        Target {
            name: "csv",
            about: "Table::parse, each field as a number and a point, and the split-file parser",
            max_len: 1 << 16,
            run: csv,
            seeds: csv_seeds,
            dict: &[
                b"\"(1, 2)\"",
                b"\"\"",
                b"\r\n",
                b"\xef\xbb\xbf",
                b"\"a\nb\"",
                b",,,",
                b"[split]",
                b"train = ",
                b"early:first 2",
                b"nan",
            ],
        },
        Target {
            name: "index",
            about: "DatasetIndex::open on v2 and bag folders (manifest and annotation files from the input) and deploy::labels::read_table",
            max_len: 1 << 16,
            run: index,
            seeds: index_seeds,
            dict: &[
                b"\x00\x01",
                b"collection_name",
                b"growth_stage",
                b"very late",
                b"X_line_Left",
                b"Xlbottom_intercept",
                b"image_width,image_height",
                b"\"(1e39, 0)\"",
                b"../",
                b"/",
                b"e1/",
                b"a_l0.jpg",
            ],
        },
        Target {
            name: "image",
            about: "image_io::decode_bytes (JPEG, PNG) and the resize to a model input",
            max_len: 1 << 18,
            run: image,
            seeds: image_seeds,
            dict: &[
                b"\xff\xd9",
                b"\xff\xd8\xff",
                b"\xff\xc0",
                b"\xff\xc2",
                b"\xff\xc4",
                b"\xff\xda",
                b"\xff\xdd\x00\x04\x00\x01",
                b"IEND\xaeB`\x82",
                b"IDAT",
                b"IHDR",
                b"\x00\x00\xff\xff\xff\xff",
            ],
        },
    ]
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data-fixtures")
}

/// Every file under `dir` whose name ends with `ext`.
fn files(dir: &Path, ext: &str, out: &mut Vec<PathBuf>) {
    if let Ok(rd) = std::fs::read_dir(dir) {
        let mut v: Vec<_> = rd.flatten().map(|e| e.path()).collect();
        v.sort();
        for p in v {
            if p.is_dir() {
                files(&p, ext, out);
            } else if p.to_string_lossy().ends_with(ext) {
                out.push(p);
            }
        }
    }
}

fn read_all(paths: &[PathBuf]) -> Vec<Vec<u8>> {
    paths.iter().filter_map(|p| std::fs::read(p).ok()).collect()
}

fn kind(r: Result<String, String>) -> String {
    match r {
        Ok(s) => format!("ok {s}"),
        Err(e) => format!("err {e}"),
    }
}

fn safetensors(b: &[u8]) -> String {
    kind((|| {
        let f = TensorFile::from_bytes(b, PathBuf::from("fuzz.safetensors"))
            .map_err(|e| e.to_string())?;
        let mut s = String::new();
        for (name, t) in &f.tensors {
            s.push_str(t.dtype_name());
            for r in [
                f.tensor::<f32>(name, None, true).map(|_| ()),
                f.tensor::<f64>(name, Some(&t.shape), false).map(|_| ()),
            ] {
                if let Err(e) = r {
                    s.push_str(&e.to_string());
                }
            }
        }
        let _ = f.meta_usize("width");
        Ok(s)
    })())
}

fn safetensors_seeds() -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    if let Ok(big) = std::fs::read(fixtures().join("oracle_w4_64x64_k2_s2.safetensors")) {
        // The fixture's header with its data cut short: the real names and offsets.
        let n = u64::from_le_bytes(big[..8].try_into().unwrap()) as usize;
        out.push(big[..(8 + n + 4096).min(big.len())].to_vec());
        out.push(big[..8 + n].to_vec());
    }
    // Small whole files written by furrow itself.
    let dir = std::env::temp_dir().join(format!("furrow-fuzz-seeds-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    for (i, n) in [1usize, 3, 12].into_iter().enumerate() {
        let mut f = TensorFile::default();
        f.tensors.insert(
            "a.weight".into(),
            furrow::io::RawTensor::from_slice(&vec![0.5f32; n * 2], &[n, 2]),
        );
        f.tensors.insert(
            "b".into(),
            furrow::io::RawTensor::from_slice(&vec![1.5f64; n], &[n]),
        );
        f.tensors.insert(
            "c.num_batches_tracked".into(),
            furrow::io::RawTensor {
                shape: vec![1],
                data: furrow::io::RawData::I64(vec![7]),
            },
        );
        f.metadata.insert("width".into(), "4".into());
        let p = dir.join(format!("{i}.safetensors"));
        if f.write(&p).is_ok() {
            if let Ok(b) = std::fs::read(&p) {
                out.push(b);
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    out
}

fn csv(b: &[u8]) -> String {
    let Ok(text) = std::str::from_utf8(b) else {
        return "not utf-8".into();
    };
    let p = Path::new("fuzz.csv");
    let mut s = match Table::parse(text, p) {
        Ok(t) => {
            // Which kinds of result the rows gave (a set, not a sequence).
            let mut seen = std::collections::BTreeSet::new();
            for rec in &t.rows {
                seen.insert(match t.check_width(rec) {
                    Ok(()) => "width ok".to_string(),
                    Err(e) => e.kind().to_string(),
                });
                for c in 0..t.header.len() {
                    if let Err(e) = t.number(rec, c) {
                        seen.insert(e.kind().to_string());
                    }
                    if let Ok(f) = t.field(rec, c) {
                        seen.insert(format!("point {}", parse_point(f).is_some()));
                    }
                }
            }
            format!("ok {} cols {seen:?}", t.header.len().min(4))
        }
        Err(e) => format!("err {e}"),
    };
    match parse_split_file(text, Path::new("fuzz.splits")) {
        Ok(v) => s.push_str(&format!(" splits {}", v.len())),
        Err(e) => s.push_str(&format!(" splits err {e}")),
    }
    s
}

fn csv_seeds() -> Vec<Vec<u8>> {
    let mut p = Vec::new();
    files(&fixtures().join("data"), ".csv", &mut p);
    let mut v = read_all(&p);
    v.push(b"[mine]\ntrain = early:first 2, late\nval = early\ntest = very late\n".to_vec());
    v.push(b"a,b\n\"x, y\",\"say \"\"hi\"\"\"\r\n\"multi\nline\",2\n".to_vec());
    v
}

/// The scratch copies of the fixture datasets that the index target rewrites.
struct Scratch {
    v2: PathBuf,
    bag: PathBuf,
}

fn copy_dir(from: &Path, to: &Path) {
    let _ = std::fs::create_dir_all(to);
    if let Ok(rd) = std::fs::read_dir(from) {
        for e in rd.flatten() {
            let (s, d) = (e.path(), to.join(e.file_name()));
            if s.is_dir() {
                copy_dir(&s, &d);
            } else {
                let _ = std::fs::copy(&s, &d);
            }
        }
    }
}

fn scratch() -> &'static Scratch {
    static S: OnceLock<Scratch> = OnceLock::new();
    S.get_or_init(|| {
        let root = std::env::temp_dir().join(format!("furrow-fuzz-index-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let s = Scratch {
            v2: root.join("v2"),
            bag: root.join("bag"),
        };
        copy_dir(&fixtures().join("data/v2"), &s.v2);
        copy_dir(&fixtures().join("data/bag"), &s.bag);
        s
    })
}

/// The files an index input fills, per layout (relative to the scratch dataset).
const V2_FILES: [&str; 3] = [
    "dataset_info.csv",
    "train/v2_annotations_train.csv",
    "val/v2_annotations_val.csv",
];
const BAG_FILES: [&str; 3] = [
    "dataset_info.csv",
    "dayA/left_cam/labels.csv",
    "dayB/left_cam/labels.csv",
];

/// Input: one byte of options (layout, skip_bad_rows, image check), then up to three files
/// separated by `\0\1`; a file not given keeps the fixture's content, an empty one is removed.
fn index(b: &[u8]) -> String {
    let Some((&opt, rest)) = b.split_first() else {
        return "empty".into();
    };
    let s = scratch();
    let (root, names, orig) = if opt % 3 == 1 {
        (&s.bag, BAG_FILES, fixtures().join("data/bag"))
    } else {
        (&s.v2, V2_FILES, fixtures().join("data/v2"))
    };
    let parts: Vec<&[u8]> = split(rest, b"\x00\x01");
    for (i, name) in names.iter().enumerate() {
        let p = root.join(name);
        match parts.get(i) {
            Some([]) => {
                let _ = std::fs::remove_file(&p);
            }
            Some(c) => {
                let _ = std::fs::write(&p, c);
            }
            None => {
                let _ = std::fs::copy(orig.join(name), &p);
            }
        }
    }
    if opt % 3 == 2 {
        // The deploy side's labels reader, on the bag's first labels file.
        let f = root.join(BAG_FILES[1]);
        return match furrow::deploy::labels::read_table(&f) {
            Ok(rows) => format!("labels ok {}", rows.len()),
            Err(e) => format!("labels err {e}"),
        };
    }
    let opts = ReadOptions {
        skip_bad_rows: opt & 4 != 0,
        check: if opt & 8 != 0 {
            ImageCheck::Header
        } else {
            ImageCheck::Exists
        },
        ..ReadOptions::default()
    };
    match DatasetIndex::open(root, &opts) {
        Ok(ix) => {
            let mut k: Vec<&str> = ix.problems.iter().map(|p| p.kind()).collect();
            k.sort();
            k.dedup();
            format!("ok {} days {} {:?}", ix.days.len(), ix.format, k)
        }
        Err(e) => format!("err {} {e}", e.kind()),
    }
}

fn split<'a>(b: &'a [u8], sep: &[u8]) -> Vec<&'a [u8]> {
    let mut out = Vec::new();
    let mut start = 0;
    let mut i = 0;
    while i + sep.len() <= b.len() {
        if &b[i..i + sep.len()] == sep {
            out.push(&b[start..i]);
            i += sep.len();
            start = i;
        } else {
            i += 1;
        }
    }
    out.push(&b[start..]);
    out
}

fn index_seeds() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    let f = fixtures().join("data");
    for (opt, base, names) in [(0u8, "v2", V2_FILES), (1, "bag", BAG_FILES)] {
        let parts: Vec<Vec<u8>> = names
            .iter()
            .map(|n| std::fs::read(f.join(base).join(n)).unwrap_or_default())
            .collect();
        for o in [opt, opt + 12] {
            let mut s = vec![o];
            s.extend_from_slice(&parts.join(&b"\x00\x01"[..]));
            v.push(s);
        }
    }
    let mut l = vec![2u8, 0, 1];
    l.extend(std::fs::read(f.join("bag").join(BAG_FILES[1])).unwrap_or_default());
    v.push(l);
    v
}

fn image(b: &[u8]) -> String {
    let st = match check_structure(b) {
        Ok(k) => format!("{k:?}"),
        Err(e) => e,
    };
    match decode_bytes(b, Path::new("fuzz.img")) {
        Ok(img) => {
            let r = resize_area(&img, (32, 24));
            format!("ok {st} {}", r.width())
        }
        Err(e) => format!("err {st} {e}"),
    }
}

fn image_seeds() -> Vec<Vec<u8>> {
    let mut p = Vec::new();
    files(&fixtures().join("data"), ".jpg", &mut p);
    files(&fixtures().join("data"), ".png", &mut p);
    p.truncate(12);
    let mut v = read_all(&p);
    // A PNG, a greyscale PNG and a greyscale JPEG of the first fixture image.
    if let Some(first) = v.first().cloned() {
        if let Ok(img) = image::load_from_memory(&first) {
            let small = img.resize_exact(24, 16, image::imageops::FilterType::Nearest);
            for (im, fmt) in [
                (small.clone(), image::ImageFormat::Png),
                (
                    image::DynamicImage::ImageLuma8(small.to_luma8()),
                    image::ImageFormat::Png,
                ),
                (
                    image::DynamicImage::ImageLuma8(small.to_luma8()),
                    image::ImageFormat::Jpeg,
                ),
                (small, image::ImageFormat::Jpeg),
            ] {
                let mut b = std::io::Cursor::new(Vec::new());
                if im.write_to(&mut b, fmt).is_ok() {
                    v.push(b.into_inner());
                }
            }
        }
    }
    v
}
