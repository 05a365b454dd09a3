//! Writing outputs without replacing what furrow did not make.
//!
//! An output folder furrow makes holds a marker file `.furrow-<kind>` (`run`, `dataset`,
//! `eval`, `experiment`, `predict`) that lists, one a line, every file and folder furrow wrote
//! into it. A new output goes into a missing or empty folder; replacing one (`force`) is
//! allowed only where the marker is present, and removes only the entries it lists that are
//! still regular files (or empty folders). A single output file may replace only a regular,
//! writable file that furrow wrote (a furrow safetensors header, a PNG with furrow's `tEXt`
//! chunk). Nothing ever follows a symlink, or writes into a device or FIFO. Files are written
//! atomically: a temporary file in the same folder, synced, then renamed.
//!
//! Errors are `std::io::Error`s whose message says what is wrong and how to proceed; they do
//! not repeat the path (the caller names the path and the flag).

use std::collections::BTreeSet;
use std::fs::FileType;
use std::io::{self, ErrorKind, Read, Write};
use std::path::{Component, Path, PathBuf};

/// The marker file of an output folder of `kind`.
pub fn marker_name(kind: &str) -> String {
    format!(".furrow-{kind}")
}

fn refuse(kind: ErrorKind, msg: String) -> io::Error {
    io::Error::new(kind, msg)
}

/// What a file type is, in words.
pub fn describe(ft: &FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_char_device() {
            return "a character device";
        }
        if ft.is_block_device() {
            return "a block device";
        }
        if ft.is_fifo() {
            return "a FIFO";
        }
        if ft.is_socket() {
            return "a socket";
        }
    }
    if ft.is_symlink() {
        "a symbolic link"
    } else if ft.is_dir() {
        "a folder"
    } else if ft.is_file() {
        "a regular file"
    } else {
        "not a regular file"
    }
}

/// An output folder furrow writes into, and the list of what it wrote there (its marker).
#[derive(Debug)]
pub struct OutDir {
    root: PathBuf,
    kind: String,
    listed: BTreeSet<String>,
    kept: Vec<String>,
}

impl OutDir {
    /// Claims `dir` for a new output of `kind`: a missing or empty folder is created and
    /// marked. A non-empty folder is refused unless `force` and it holds this kind's marker;
    /// then the entries the marker lists are removed (regular files and empty folders only)
    /// and [`OutDir::kept`] lists what stayed.
    pub fn claim(dir: &Path, kind: &str, force: bool) -> io::Result<OutDir> {
        let marker = marker_name(kind);
        let listed = match Self::check(dir, kind, force)? {
            None => {
                std::fs::create_dir_all(dir)?;
                return Self::fresh(dir, kind);
            }
            Some(l) if l.is_empty() => return Self::fresh(dir, kind),
            Some(l) => l,
        };
        let mut kept = Vec::new();
        let (dirs, files): (Vec<&String>, Vec<&String>) =
            listed.iter().partition(|e| e.ends_with('/'));
        for f in files {
            let p = dir.join(f);
            match std::fs::symlink_metadata(&p) {
                Ok(m) if m.file_type().is_file() => std::fs::remove_file(&p)?,
                Ok(m) => kept.push(format!("{f} ({})", describe(&m.file_type()))),
                Err(e) if e.kind() == ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
        let mut dirs: Vec<&String> = dirs;
        dirs.sort_by_key(|d| std::cmp::Reverse(d.matches('/').count()));
        for d in dirs {
            let p = dir.join(d.trim_end_matches('/'));
            if std::fs::symlink_metadata(&p).is_ok_and(|m| m.file_type().is_dir()) {
                // A folder that still holds something furrow did not write stays.
                let _ = std::fs::remove_dir(&p);
            }
        }
        let top: BTreeSet<&str> = listed
            .iter()
            .map(|l| l.split('/').next().unwrap_or(""))
            .collect();
        for e in list_dir(dir)?.unwrap_or_default() {
            if e != marker && !top.contains(e.as_str()) {
                kept.push(e);
            }
        }
        let mut out = Self::fresh(dir, kind)?;
        out.kept = kept;
        Ok(out)
    }

    /// What [`OutDir::claim`] would do, without changing anything: an error where it would
    /// refuse, `None` for a missing folder, else the entries the marker lists (none for an
    /// empty folder).
    pub fn check(dir: &Path, kind: &str, force: bool) -> io::Result<Option<BTreeSet<String>>> {
        let marker = marker_name(kind);
        let Some(entries) = list_dir(dir)? else {
            return Ok(None);
        };
        // A folder holding only this kind's marker (an output that stopped before writing).
        if entries.iter().all(|e| *e == marker) {
            return Ok(Some(BTreeSet::new()));
        }
        let Some(listed) = read_marker(dir, kind)? else {
            let other = entries
                .iter()
                .find(|e| e.starts_with(".furrow-") && **e != marker)
                .map(|m| format!(" (it holds {m}: another kind of output)"))
                .unwrap_or_default();
            return Err(refuse(
                ErrorKind::AlreadyExists,
                format!(
                    "is not empty ({} entries) and furrow did not write it (no {marker} \
                     marker){other}; choose a new or empty folder{}",
                    entries.len(),
                    if force {
                        ": --force replaces only a folder furrow wrote; nothing was changed"
                    } else {
                        ""
                    }
                ),
            ));
        };
        if !force {
            return Err(refuse(
                ErrorKind::AlreadyExists,
                format!("holds an earlier {kind} that furrow wrote; --force replaces it"),
            ));
        }
        if std::fs::symlink_metadata(dir)?.file_type().is_symlink() {
            return Err(refuse(
                ErrorKind::InvalidInput,
                "is a symbolic link: --force does not follow it; give the folder itself".into(),
            ));
        }
        Ok(Some(listed))
    }

    /// Opens a folder furrow made (it holds the marker of one of `kinds`), or claims a
    /// missing or empty one as `new_kind`; a non-empty folder without such a marker is refused.
    pub fn open(dir: &Path, kinds: &[&str], new_kind: &str) -> io::Result<OutDir> {
        for k in kinds {
            if let Some(listed) = read_marker(dir, k)? {
                return Ok(OutDir {
                    root: dir.to_path_buf(),
                    kind: k.to_string(),
                    listed,
                    kept: vec![],
                });
            }
        }
        Self::claim(dir, new_kind, false)
    }

    /// Opens `dir` as a `kind` folder the caller knows furrow made (a run folder being
    /// resumed), writing the marker if it has none (folders from before markers existed).
    pub fn adopt(dir: &Path, kind: &str) -> io::Result<OutDir> {
        std::fs::create_dir_all(dir)?;
        match read_marker(dir, kind)? {
            Some(listed) => Ok(OutDir {
                root: dir.to_path_buf(),
                kind: kind.into(),
                listed,
                kept: vec![],
            }),
            None => Self::fresh(dir, kind),
        }
    }

    fn fresh(dir: &Path, kind: &str) -> io::Result<OutDir> {
        let d = OutDir {
            root: dir.to_path_buf(),
            kind: kind.into(),
            listed: BTreeSet::new(),
            kept: vec![],
        };
        d.save_marker()?;
        Ok(d)
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The marker's kind.
    pub fn kind(&self) -> &str {
        &self.kind
    }

    /// After a `force` claim: the entries that stayed because furrow did not write them.
    pub fn kept(&self) -> &[String] {
        &self.kept
    }

    /// Whether the marker lists `rel`.
    pub fn lists(&self, rel: &str) -> bool {
        self.listed.contains(rel)
    }

    /// Records entries (relative paths, `/`-separated; folders end with `/`) in the marker
    /// before they are written, so an interrupted write still leaves them listed.
    pub fn add<S: AsRef<str>>(&mut self, rels: impl IntoIterator<Item = S>) -> io::Result<()> {
        let mut changed = false;
        for r in rels {
            let r = r.as_ref();
            if !safe_rel(r) {
                return Err(refuse(
                    ErrorKind::InvalidInput,
                    format!("`{r}` is not a plain relative path inside the folder"),
                ));
            }
            changed |= self.listed.insert(r.to_string());
        }
        if changed {
            self.save_marker()?;
        }
        Ok(())
    }

    /// The path of `rel` inside the folder, checked for writing: a missing file, or with
    /// `force` a regular writable file the marker lists. Records it in the marker.
    pub fn prepare(&mut self, rel: &str, force: bool) -> io::Result<PathBuf> {
        let p = self.root.join(rel);
        match std::fs::symlink_metadata(&p) {
            Err(e) if e.kind() == ErrorKind::NotFound => {}
            Err(e) => return Err(with_path(&p, e)),
            Ok(m) => {
                let ft = m.file_type();
                if !force {
                    return Err(with_path(
                        &p,
                        refuse(
                            ErrorKind::AlreadyExists,
                            format!("exists ({}); --force replaces it", describe(&ft)),
                        ),
                    ));
                }
                if !ft.is_file() {
                    return Err(with_path(
                        &p,
                        refuse(
                            ErrorKind::InvalidInput,
                            format!(
                                "is {}: --force replaces only regular files furrow wrote",
                                describe(&ft)
                            ),
                        ),
                    ));
                }
                if !self.listed.contains(rel) {
                    return Err(with_path(
                        &p,
                        refuse(
                            ErrorKind::AlreadyExists,
                            format!(
                                "furrow did not write it (not listed in {}): --force does not \
                                 replace it",
                                marker_name(&self.kind)
                            ),
                        ),
                    ));
                }
                check_writable(&p, &m)?;
            }
        }
        self.add([rel])?;
        Ok(p)
    }

    /// Writes `bytes` to `rel` atomically, after [`OutDir::prepare`].
    pub fn write(&mut self, rel: &str, bytes: &[u8], force: bool) -> io::Result<PathBuf> {
        let p = self.prepare(rel, force)?;
        write_atomic(&p, bytes).map_err(|e| with_path(&p, e))?;
        Ok(p)
    }

    fn save_marker(&self) -> io::Result<()> {
        let mut s = format!("furrow {}\n", self.kind);
        for l in &self.listed {
            s.push_str(l);
            s.push('\n');
        }
        let p = self.root.join(marker_name(&self.kind));
        write_atomic(&p, s.as_bytes()).map_err(|e| with_path(&p, e))
    }
}

/// An error that names `path` (for errors about a file inside an output folder).
fn with_path(path: &Path, e: io::Error) -> io::Error {
    io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

/// A relative path with only normal components.
fn safe_rel(r: &str) -> bool {
    let p = Path::new(r.trim_end_matches('/'));
    !r.is_empty() && !r.contains('\n') && p.components().all(|c| matches!(c, Component::Normal(_)))
}

/// The entry names of `dir`: `None` if it does not exist; an error if it is not a folder or
/// cannot be read.
fn list_dir(dir: &Path) -> io::Result<Option<Vec<String>>> {
    match std::fs::metadata(dir) {
        Err(e) if e.kind() == ErrorKind::NotFound => {
            // A dangling symlink is not "missing": creating the folder would follow it.
            if let Ok(m) = std::fs::symlink_metadata(dir) {
                return Err(refuse(
                    ErrorKind::InvalidInput,
                    format!("is {} to nothing", describe(&m.file_type())),
                ));
            }
            return Ok(None);
        }
        Err(e) => return Err(e),
        Ok(m) if !m.is_dir() => {
            let ft = std::fs::symlink_metadata(dir)?.file_type();
            return Err(refuse(
                ErrorKind::AlreadyExists,
                format!("exists and is not a folder (it is {})", describe(&ft)),
            ));
        }
        Ok(_) => {}
    }
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir)? {
        v.push(e?.file_name().to_string_lossy().into_owned());
    }
    v.sort();
    Ok(Some(v))
}

/// The entries listed in `dir`'s marker of `kind`, if it has one (a regular file whose
/// first line is `furrow <kind>`).
fn read_marker(dir: &Path, kind: &str) -> io::Result<Option<BTreeSet<String>>> {
    let p = dir.join(marker_name(kind));
    match std::fs::symlink_metadata(&p) {
        Ok(m) if m.file_type().is_file() => {}
        Ok(_) => return Ok(None),
        Err(e) if e.kind() == ErrorKind::NotFound || e.kind() == ErrorKind::NotADirectory => {
            return Ok(None)
        }
        Err(e) => return Err(e),
    }
    let text = std::fs::read_to_string(&p)?;
    let mut lines = text.lines();
    if lines.next() != Some(&format!("furrow {kind}")) {
        return Ok(None);
    }
    Ok(Some(
        lines.filter(|l| safe_rel(l)).map(String::from).collect(),
    ))
}

fn check_writable(p: &Path, m: &std::fs::Metadata) -> io::Result<()> {
    if m.permissions().readonly() {
        return Err(with_path(
            p,
            refuse(
                ErrorKind::PermissionDenied,
                "is read-only: furrow does not replace it; make it writable or choose another \
                 file"
                    .into(),
            ),
        ));
    }
    Ok(())
}

/// Checks that `path` may receive a new output file: it does not exist, or `force` is given
/// and it is a regular, writable file for which `furrow_wrote` is true. Never follows a
/// symlink and never opens a device or FIFO.
pub fn check_replace(
    path: &Path,
    force: bool,
    furrow_wrote: impl Fn(&Path) -> bool,
) -> io::Result<()> {
    let m = match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == ErrorKind::NotFound => return check_parent(path),
        Err(e) => return Err(e),
        Ok(m) => m,
    };
    let ft = m.file_type();
    if !ft.is_file() {
        return Err(refuse(
            ErrorKind::AlreadyExists,
            format!(
                "exists and is {}: furrow writes only new files or replaces regular files it \
                 wrote{}",
                describe(&ft),
                if force {
                    " (--force does not change that)"
                } else {
                    ""
                }
            ),
        ));
    }
    if !furrow_wrote(path) {
        return Err(refuse(
            ErrorKind::AlreadyExists,
            format!(
                "exists and furrow did not write it; choose a new file{}",
                if force {
                    " (--force replaces only files furrow wrote; nothing was changed)"
                } else {
                    ""
                }
            ),
        ));
    }
    if !force {
        return Err(refuse(
            ErrorKind::AlreadyExists,
            "exists (furrow wrote it); --force replaces it".into(),
        ));
    }
    if m.permissions().readonly() {
        return Err(refuse(
            ErrorKind::PermissionDenied,
            "is read-only: furrow does not replace it; make it writable or choose another file"
                .into(),
        ));
    }
    Ok(())
}

/// The folder a new file goes into must exist and be a folder.
fn check_parent(path: &Path) -> io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => Err(refuse(
            ErrorKind::NotADirectory,
            format!("{} is not a directory", dir.display()),
        )),
        Err(e) if e.kind() == ErrorKind::NotFound => Err(refuse(
            ErrorKind::NotFound,
            format!("folder {} does not exist", dir.display()),
        )),
        Err(e) => Err(e),
    }
}

/// Writes `bytes` to `path` atomically: a new temporary file in the same folder (never an
/// existing one, never through a symlink), synced, then renamed over `path`. A replaced
/// regular file keeps its permission bits; a new file gets the default mode (umask).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(
        ".{name}.tmp-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let old = std::fs::symlink_metadata(path)
        .ok()
        .filter(|m| m.file_type().is_file());
    let r = (|| {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)?;
        f.write_all(bytes)?;
        if let Some(m) = &old {
            f.set_permissions(m.permissions())?;
        }
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes `bytes` to a new file `path` (an error if anything is there already, a symlink
/// included), without syncing: for the many files of a fresh output folder, whose marker
/// lists them before they are written.
pub fn write_new(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)?;
    f.write_all(bytes)
}

/// Writes a new output file, or with `force` replaces one furrow wrote ([`check_replace`]),
/// atomically.
pub fn write_file(
    path: &Path,
    bytes: &[u8],
    force: bool,
    furrow_wrote: impl Fn(&Path) -> bool,
) -> io::Result<()> {
    check_replace(path, force, furrow_wrote)?;
    write_atomic(path, bytes)
}

/// The first `n` bytes of a regular file (fewer if it is shorter); `None` for anything else.
fn head(path: &Path, n: usize) -> Option<Vec<u8>> {
    let m = std::fs::symlink_metadata(path).ok()?;
    if !m.file_type().is_file() {
        return None;
    }
    let mut buf = Vec::new();
    std::fs::File::open(path)
        .ok()?
        .take(n as u64)
        .read_to_end(&mut buf)
        .ok()?;
    Some(buf)
}

/// Whether `path` is a checkpoint furrow wrote (safetensors metadata `format` =
/// `furrow-checkpoint`), judged from its header alone.
pub fn is_furrow_checkpoint(path: &Path) -> bool {
    safetensors_header(path).is_some_and(|t| t.contains("\"format\":\"furrow-checkpoint\""))
}

/// Whether `path` is an image cache furrow wrote (safetensors metadata `furrow_cache`).
pub fn is_furrow_cache(path: &Path) -> bool {
    safetensors_header(path).is_some_and(|t| t.contains("\"furrow_cache\":\"1\""))
}

/// The JSON header of a regular safetensors file, if it has one with metadata.
fn safetensors_header(path: &Path) -> Option<String> {
    let h = head(path, 8)?;
    let n = u64::from_le_bytes(<[u8; 8]>::try_from(h.as_slice()).ok()?);
    if n > 100 << 20 {
        return None;
    }
    let h = head(path, 8 + n as usize)?;
    let text = String::from_utf8(h.get(8..)?.to_vec()).ok()?;
    text.contains("\"__metadata__\"").then_some(text)
}

/// The `tEXt` chunk furrow puts right after a PNG's IHDR: `Software` = `furrow`.
const PNG_TEXT: &[u8] = b"Software\0furrow";
/// PNG signature (8) and IHDR chunk (25).
const PNG_IHDR_END: usize = 33;

/// PNG-encodes `img` with furrow's `tEXt` chunk, so a later `--force` knows furrow wrote it.
pub fn png_bytes(img: &image::RgbImage) -> io::Result<Vec<u8>> {
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(
            img,
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(io::Error::other)?;
    let mut chunk = Vec::with_capacity(12 + PNG_TEXT.len());
    chunk.extend((PNG_TEXT.len() as u32).to_be_bytes());
    chunk.extend(b"tEXt");
    chunk.extend(PNG_TEXT);
    chunk.extend(crc32(&chunk[4..]).to_be_bytes());
    buf.splice(PNG_IHDR_END..PNG_IHDR_END, chunk);
    Ok(buf)
}

use image::ImageEncoder;

/// Whether `path` is a PNG furrow wrote ([`png_bytes`]).
pub fn is_furrow_png(path: &Path) -> bool {
    let want = PNG_IHDR_END + 8 + PNG_TEXT.len();
    head(path, want).is_some_and(|h| {
        h.len() == want
            && h.starts_with(b"\x89PNG\r\n\x1a\n")
            && &h[PNG_IHDR_END + 4..PNG_IHDR_END + 8] == b"tEXt"
            && &h[PNG_IHDR_END + 8..] == PNG_TEXT
    })
}

/// CRC-32 (ISO-HDLC, PNG's) of `data`.
fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// The image extensions a `--preview` file may have.
pub const PREVIEW_EXTENSIONS: &[&str] = &["png"];

/// Checks a preview file's name: an extension, and one of [`PREVIEW_EXTENSIONS`].
pub fn check_preview_name(path: &Path) -> Result<(), String> {
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if PREVIEW_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()) => Ok(()),
        Some(e) => Err(format!(
            "{}: unknown image extension `.{e}`; the preview is written as {}",
            path.display(),
            allowed()
        )),
        None => Err(format!(
            "{}: no file extension; the preview is written as {}",
            path.display(),
            allowed()
        )),
    }
}

fn allowed() -> String {
    PREVIEW_EXTENSIONS
        .iter()
        .map(|e| format!(".{e}"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_of_the_png_iend_chunk_type_is_the_known_value() {
        assert_eq!(crc32(b"IEND"), 0xae42_6082);
    }
}
