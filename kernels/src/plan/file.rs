//! The plan file: one chosen algorithm per convolution geometry and direction, as text.
//!
//! ```text
//! # furrow plan file (`furrow tune` fills it; delete it to measure again)
//! # key: authenticamd-f25-m17 avx512 2
//! # dir n c_in h w c_out kh kw stride pad algorithm
//! fwd 5 64 56 80 64 3 3 1 1 channel_vectors_avx512
//! ```
//!
//! The `key` line names the CPU ([`crate::cpu::cpu_key`]), the ISA level in effect and rayon's
//! thread count; a file with another key (a `FURROW_PLAN` shared between machines) is
//! ignored with a warning, as is a malformed one.

use crate::algo::{direction_name, Algo};
use crate::geom::{Conv2dGeom, ConvDirection};
use crate::simd::Level;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The parsed contents of a plan file.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PlanFile {
    /// The chosen algorithm per geometry and direction.
    pub entries: BTreeMap<(Conv2dGeom, ConvDirection), Algo>,
}

/// This process's plan-file key: CPU, ISA level in effect, thread count.
pub fn plan_key() -> String {
    format!(
        "{} {} {}",
        crate::cpu::cpu_key(),
        Level::best().name(),
        rayon::current_num_threads()
    )
}

/// The default plan file: `$FURROW_PLAN`, else
/// `$XDG_CACHE_HOME/furrow/plan-<cpu>-<level>-<threads>.txt`, else the same under
/// `~/.cache` (`None` when neither variable nor a home directory is set).
pub fn default_plan_path() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("FURROW_PLAN").filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    let cache = std::env::var_os("XDG_CACHE_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .filter(|p| !p.is_empty())
                .map(|h| PathBuf::from(h).join(".cache"))
        })?;
    let name = format!("plan-{}.txt", plan_key().replace(' ', "-"));
    Some(cache.join("furrow").join(name))
}

fn direction_from(name: &str) -> Option<ConvDirection> {
    [
        ConvDirection::Forward,
        ConvDirection::BackwardInput,
        ConvDirection::BackwardWeight,
    ]
    .into_iter()
    .find(|&d| direction_name(d) == name)
}

impl PlanFile {
    /// Parses `text` (the contents of `path`, named in errors): `Err` names the line and what
    /// is wrong with it, or a key other than this process's.
    pub fn parse(text: &str, path: &Path) -> Result<PlanFile, String> {
        let mut f = PlanFile::default();
        let mut keyed = false;
        for (i, line) in text.lines().enumerate() {
            let at = || format!("{}:{}", path.display(), i + 1);
            let line = line.trim();
            if let Some(key) = line.strip_prefix("# key:") {
                if key.trim() != plan_key() {
                    return Err(format!(
                        "{}: plans for {:?}, this run is {:?}",
                        at(),
                        key.trim(),
                        plan_key()
                    ));
                }
                keyed = true;
                continue;
            }
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.len() != 11 {
                return Err(format!(
                    "{}: expected `dir n c_in h w c_out kh kw stride pad algorithm`, got {line:?}",
                    at()
                ));
            }
            let dir = direction_from(fields[0]).ok_or_else(|| {
                format!(
                    "{}: direction {:?} (expected fwd, bwd_input or bwd_weight)",
                    at(),
                    fields[0]
                )
            })?;
            let mut n = [0usize; 9];
            for (v, s) in n.iter_mut().zip(&fields[1..10]) {
                *v = s
                    .parse()
                    .map_err(|_| format!("{}: {s:?} is not a size", at()))?;
            }
            let g = Conv2dGeom {
                n: n[0],
                c_in: n[1],
                h: n[2],
                w: n[3],
                c_out: n[4],
                kh: n[5],
                kw: n[6],
                stride: n[7],
                pad: n[8],
            };
            let algo = Algo::from_name(fields[10])
                .ok_or_else(|| format!("{}: unknown algorithm {:?}", at(), fields[10]))?;
            f.entries.insert((g, dir), algo);
        }
        if !keyed && !f.entries.is_empty() {
            return Err(format!("{}: no `# key:` line", path.display()));
        }
        Ok(f)
    }

    /// The file's text (entries sorted by geometry, then direction).
    pub fn render(&self) -> String {
        let mut s = String::from(
            "# furrow plan file (`furrow tune` fills it; delete it to measure again)\n",
        );
        s += &format!("# key: {}\n", plan_key());
        s += "# dir n c_in h w c_out kh kw stride pad algorithm\n";
        for ((g, dir), algo) in &self.entries {
            s += &format!(
                "{} {} {} {} {} {} {} {} {} {} {}\n",
                direction_name(*dir),
                g.n,
                g.c_in,
                g.h,
                g.w,
                g.c_out,
                g.kh,
                g.kw,
                g.stride,
                g.pad,
                algo.name()
            );
        }
        s
    }

    /// Reads `path`: `None` when it does not exist (silently) or does not parse (with one
    /// warning on stderr naming the file and the line).
    pub fn read_or_warn(path: &Path) -> Option<PlanFile> {
        match std::fs::read_to_string(path) {
            Ok(text) => match PlanFile::parse(&text, path) {
                Ok(f) => Some(f),
                Err(e) => {
                    eprintln!("warning: ignoring the plan file {e}");
                    None
                }
            },
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => {
                eprintln!("warning: ignoring the plan file {}: {e}", path.display());
                None
            }
        }
    }

    /// Reads `path` without warnings (for merging before a write).
    pub(crate) fn read_quiet(path: &Path) -> Option<PlanFile> {
        let text = std::fs::read_to_string(path).ok()?;
        PlanFile::parse(&text, path).ok()
    }

    /// Writes the file atomically: a temporary file beside it (this process's id in its
    /// name), then a rename over `path`; creates the folder.
    pub fn write_atomic(&self, path: &Path) -> std::io::Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(format!(".tmp{}", std::process::id()));
        let tmp = PathBuf::from(tmp);
        std::fs::write(&tmp, self.render())?;
        std::fs::rename(&tmp, path).inspect_err(|_| {
            let _ = std::fs::remove_file(&tmp);
        })
    }
}
