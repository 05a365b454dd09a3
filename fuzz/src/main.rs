//! `furrow-fuzz`: a mutation fuzzer for furrow's readers that runs on stable Rust, with no
//! compiler instrumentation (see docs/fuzzing.md).
//!
//! Coverage-free, so it steers by what the target reports instead: each target returns an
//! outcome (`ok ...` or the error's message with its numbers blanked), and an input that gives
//! a new outcome joins the corpus. A panic is caught in-process and its input saved; an abort
//! (a failed allocation under the worker's memory limit, a stack overflow) or a hang kills the
//! worker, and the supervisor saves the input it was running from a shared mapped file and
//! starts another worker.
//!
//! ```text
//! furrow-fuzz list
//! furrow-fuzz run TARGET [--seconds N] [--out DIR] [--seed S] [--mem-mb M]
//! furrow-fuzz replay TARGET FILE...
//! furrow-fuzz seeds TARGET DIR      (the seed inputs as files, for AFL++'s -i)
//! ```

mod targets;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::collections::{HashMap, HashSet};
use std::hash::{Hash, Hasher};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use targets::Target;

/// An execution running longer than this is a hang.
const HANG_MS: u64 = 20_000;
/// Most inputs kept in the corpus.
const MAX_CORPUS: usize = 4000;
/// Header of the shared file: executions so far (u64), then the current input's length (u64).
const SHARED_HEADER: usize = 16;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let r = match args.first().map(String::as_str) {
        Some("list") => {
            for t in targets::all() {
                println!("{:12} {}", t.name, t.about);
            }
            Ok(())
        }
        Some("run") => supervise(&args[1..]),
        Some("worker") => worker(&args[1..]),
        Some("replay") => replay(&args[1..]),
        Some("seeds") => write_seeds(&args[1..]),
        _ => Err("usage: furrow-fuzz list | run TARGET [--seconds N] [--out DIR] [--seed S] [--mem-mb M] | replay TARGET FILE...".into()),
    };
    if let Err(e) = r {
        eprintln!("furrow-fuzz: {e}");
        std::process::exit(2);
    }
}

fn target(name: &str) -> Result<Target, String> {
    targets::all()
        .into_iter()
        .find(|t| t.name == name)
        .ok_or_else(|| format!("no target `{name}` (see `furrow-fuzz list`)"))
}

/// `--key value` options after the positional ones.
fn opt<'a>(args: &'a [String], key: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == key)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

fn hash_of(b: &[u8]) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    b.hash(&mut h);
    h.finish()
}

/// Runs workers until the time is up, saving the input of every worker that dies.
fn supervise(args: &[String]) -> Result<(), String> {
    let name = args.first().ok_or("run: which target?")?;
    let t = target(name)?;
    let seconds: u64 = opt(args, "--seconds")
        .unwrap_or("900")
        .parse()
        .map_err(|_| "--seconds: a whole number")?;
    let seed: u64 = opt(args, "--seed")
        .unwrap_or("1")
        .parse()
        .map_err(|_| "--seed: a whole number")?;
    let mem_mb: u64 = opt(args, "--mem-mb")
        .unwrap_or("4096")
        .parse()
        .map_err(|_| "--mem-mb: a whole number")?;
    let out = PathBuf::from(opt(args, "--out").unwrap_or("out")).join(t.name);
    for d in ["crashes", "corpus"] {
        std::fs::create_dir_all(out.join(d)).map_err(|e| format!("{}: {e}", out.display()))?;
    }
    let shared = out.join("current.bin");
    let start = Instant::now();
    let until = now_ms() + seconds * 1000;
    let (mut execs, mut deaths, mut hangs, mut restarts) = (0u64, 0u64, 0u64, 0u64);
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    while now_ms() + 500 < until {
        let mut cmd = Command::new(&exe);
        cmd.args([
            "worker",
            t.name,
            "--until",
            &until.to_string(),
            "--out",
            &out.to_string_lossy(),
            "--seed",
            &(seed + restarts).to_string(),
        ]);
        let limit = mem_mb << 20;
        // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(move || {
                let r = libc::rlimit {
                    rlim_cur: limit,
                    rlim_max: limit,
                };
                libc::setrlimit(libc::RLIMIT_AS, &r);
                Ok(())
            });
        }
        let status = cmd
            .status()
            .map_err(|e| format!("cannot start a worker: {e}"))?;
        restarts += 1;
        let bytes = std::fs::read(&shared).unwrap_or_default();
        let n = bytes
            .get(..8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
            .unwrap_or(0);
        execs += n;
        if status.success() {
            break;
        }
        let len = bytes
            .get(8..16)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()) as usize)
            .unwrap_or(0);
        let input = bytes
            .get(SHARED_HEADER..SHARED_HEADER + len)
            .unwrap_or(&[])
            .to_vec();
        let kind = if status.code() == Some(3) {
            hangs += 1;
            "hang"
        } else {
            deaths += 1;
            "abort"
        };
        let file = out
            .join("crashes")
            .join(format!("{kind}-{:016x}.bin", hash_of(&input)));
        std::fs::write(&file, &input).map_err(|e| format!("{}: {e}", file.display()))?;
        eprintln!(
            "furrow-fuzz {}: worker ended with {status} ({kind}); input saved to {}",
            t.name,
            file.display()
        );
    }
    let secs = start.elapsed().as_secs_f64();
    let panics = std::fs::read_dir(out.join("crashes"))
        .map(|rd| {
            rd.flatten()
                .filter(|e| {
                    let n = e.file_name().to_string_lossy().to_string();
                    n.starts_with("panic-") && n.ends_with(".bin")
                })
                .count()
        })
        .unwrap_or(0);
    let corpus = std::fs::read_dir(out.join("corpus"))
        .map(|rd| rd.count())
        .unwrap_or(0);
    let line = format!(
        "target {} seconds {:.0} execs {} execs/s {:.0} panics(saved, all runs) {} aborts {} hangs {} workers {} corpus {}",
        t.name,
        secs,
        execs,
        execs as f64 / secs,
        panics,
        deaths,
        hangs,
        restarts,
        corpus
    );
    println!("{line}");
    let mut summary = std::fs::read_to_string(out.join("summary.txt")).unwrap_or_default();
    summary.push_str(&line);
    summary.push('\n');
    std::fs::write(out.join("summary.txt"), summary).map_err(|e| e.to_string())?;
    Ok(())
}

/// The input being run, in a file mapped shared, so it outlives a worker that dies.
struct Shared {
    ptr: *mut u8,
    cap: usize,
}

impl Shared {
    fn open(path: &Path, max_len: usize) -> Result<Shared, String> {
        use std::os::unix::io::AsRawFd;
        let cap = SHARED_HEADER + max_len;
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        f.set_len(cap as u64).map_err(|e| e.to_string())?;
        // SAFETY: a fresh shared mapping of a file we own, `cap` bytes long; it stays mapped
        // for the life of the process (never unmapped), and only this thread writes it.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                cap,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err("mmap failed".into());
        }
        Ok(Shared {
            ptr: ptr as *mut u8,
            cap,
        })
    }

    fn set_input(&mut self, b: &[u8]) {
        let n = b.len().min(self.cap - SHARED_HEADER);
        // SAFETY: in bounds of the mapping (n <= cap - header).
        unsafe {
            std::ptr::copy_nonoverlapping((n as u64).to_le_bytes().as_ptr(), self.ptr.add(8), 8);
            std::ptr::copy_nonoverlapping(b.as_ptr(), self.ptr.add(SHARED_HEADER), n);
        }
    }

    fn set_execs(&mut self, n: u64) {
        // SAFETY: the first 8 bytes of the mapping.
        unsafe { std::ptr::copy_nonoverlapping(n.to_le_bytes().as_ptr(), self.ptr, 8) }
    }
}

static RUNNING_SINCE: AtomicU64 = AtomicU64::new(0);
static LAST_PANIC: Mutex<Option<String>> = Mutex::new(None);

/// What an outcome says, coarsely, as a corpus key: quoted text (from the first quote to the
/// last, which is where messages echo the input's names and values) and words with a digit
/// (numbers, hex, sizes) blanked, so that only a new kind of result counts.
fn outcome_key(s: &str) -> String {
    let mut s = s.to_string();
    for q in ['`', '"', '\''] {
        if let (Some(a), Some(b)) = (s.find(q), s.rfind(q)) {
            if a < b {
                s.replace_range(a..=b, "_");
            }
        }
    }
    let mut k = String::new();
    for w in s.split_whitespace() {
        let w = if w
            .chars()
            .all(|c| c.is_ascii_alphabetic() || ",.:;()[]{}!?-_/".contains(c))
        {
            w
        } else {
            "#"
        };
        if !(w == "#" && k.ends_with('#')) {
            k.push_str(w);
            k.push(' ');
        }
        if k.len() > 100 {
            break;
        }
    }
    k
}

fn worker(args: &[String]) -> Result<(), String> {
    let t = target(args.first().ok_or("worker: target")?)?;
    let until: u64 = opt(args, "--until")
        .ok_or("--until")?
        .parse()
        .map_err(|_| "--until")?;
    let seed: u64 = opt(args, "--seed")
        .unwrap_or("1")
        .parse()
        .map_err(|_| "--seed")?;
    let out = PathBuf::from(opt(args, "--out").ok_or("--out")?);
    let mut shared = Shared::open(&out.join("current.bin"), t.max_len)?;
    std::panic::set_hook(Box::new(|info| {
        let loc = info
            .location()
            .map(|l| format!("{}:{}", l.file(), l.line()))
            .unwrap_or_default();
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        if RUNNING_SINCE.load(Ordering::Relaxed) == 0 {
            // Not in the target: the harness's own bug, say so.
            eprintln!("furrow-fuzz: harness panic at {loc}: {msg}");
        }
        *LAST_PANIC.lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{loc}: {msg}"));
    }));
    std::thread::spawn(|| loop {
        std::thread::sleep(Duration::from_millis(500));
        let s = RUNNING_SINCE.load(Ordering::Relaxed);
        if s != 0 && now_ms().saturating_sub(s) > HANG_MS {
            eprintln!("furrow-fuzz: an execution ran over {HANG_MS} ms");
            // SAFETY: ends the process at once; the supervisor reads the shared input.
            unsafe { libc::_exit(3) }
        }
    });
    let mut corpus: Vec<Vec<u8>> = (t.seeds)();
    let seeds = corpus.len();
    if let Ok(rd) = std::fs::read_dir(out.join("corpus")) {
        for e in rd.flatten() {
            if let Ok(b) = std::fs::read(e.path()) {
                corpus.push(b);
            }
        }
    }
    corpus.retain(|c| c.len() <= t.max_len);
    if corpus.is_empty() {
        corpus.push(Vec::new());
    }
    eprintln!(
        "furrow-fuzz {}: {} seeds, {} corpus inputs from earlier runs",
        t.name,
        seeds,
        corpus.len() - seeds
    );
    let mut seen: HashSet<String> = HashSet::new();
    let mut panics: HashMap<String, u64> = HashMap::new();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut execs = 0u64;
    // The seeds' own outcomes first, so that only new ones grow the corpus.
    for c in corpus.clone() {
        shared.set_input(&c);
        if let Ok(o) = std::panic::catch_unwind(|| (t.run)(&c)) {
            seen.insert(outcome_key(&o));
        }
    }
    while now_ms() < until {
        let parent = &corpus[rng.random_range(0..corpus.len())];
        let other = &corpus[rng.random_range(0..corpus.len())];
        let input = mutate(parent, other, &mut rng, t.dict, t.max_len);
        shared.set_input(&input);
        RUNNING_SINCE.store(now_ms(), Ordering::Relaxed);
        let r = std::panic::catch_unwind(|| (t.run)(&input));
        RUNNING_SINCE.store(0, Ordering::Relaxed);
        execs += 1;
        if execs.is_multiple_of(64) {
            shared.set_execs(execs);
        }
        match r {
            Ok(o) => {
                let k = outcome_key(&o);
                if !seen.contains(&k) && corpus.len() < MAX_CORPUS {
                    seen.insert(k);
                    let f = out.join("corpus").join(format!("{:016x}", hash_of(&input)));
                    let _ = std::fs::write(f, &input);
                    corpus.push(input);
                }
            }
            Err(_) => {
                let msg = LAST_PANIC
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .take()
                    .unwrap_or_default();
                let loc = msg.split(": ").next().unwrap_or("").to_string();
                let n = panics.entry(loc).or_insert(0);
                *n += 1;
                if *n == 1 {
                    let base = out
                        .join("crashes")
                        .join(format!("panic-{:016x}", hash_of(&input)));
                    let _ = std::fs::write(base.with_extension("bin"), &input);
                    let _ = std::fs::write(base.with_extension("txt"), &msg);
                    eprintln!("furrow-fuzz {}: PANIC {msg}", t.name);
                }
            }
        }
    }
    shared.set_execs(execs);
    eprintln!(
        "furrow-fuzz {}: worker done, {execs} executions, {} outcomes, {} panic site(s)",
        t.name,
        seen.len(),
        panics.len()
    );
    Ok(())
}

/// Numbers that break parsers, as text.
const TEXT_NUMBERS: &[&str] = &[
    "0",
    "-0",
    "1",
    "-1",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e39",
    "-1e39",
    "1e-46",
    "3.4e38",
    "99999999999",
    "4294967296",
    "18446744073709551616",
    "",
    " ",
    "0.5",
    "(1, 2)",
    "(nan, 1)",
];
/// Numbers that break binary formats, little-endian.
const BIN_NUMBERS: &[u64] = &[
    0,
    1,
    2,
    7,
    8,
    0x7f,
    0x80,
    0xff,
    0x100,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    0x1_0000_0000,
    u64::MAX,
    u64::MAX / 2,
];

/// One to eight stacked random edits of `parent` (some take bytes from `other`).
fn mutate(
    parent: &[u8],
    other: &[u8],
    rng: &mut StdRng,
    dict: &[&[u8]],
    max_len: usize,
) -> Vec<u8> {
    let mut b = parent.to_vec();
    let edits = 1 << rng.random_range(0..4);
    for _ in 0..edits {
        let len = b.len();
        let pos = if len == 0 {
            0
        } else {
            rng.random_range(0..len)
        };
        match rng.random_range(0..14) {
            0 if len > 0 => b[pos] ^= 1 << rng.random_range(0..8),
            1 if len > 0 => b[pos] = rng.random(),
            2 if len > 0 => {
                b[pos] = *[
                    0u8, 0xff, 0x7f, 0x80, b',', b'"', b'\n', b'\r', b'(', b')', b'-', b'.',
                ]
                .get(rng.random_range(0..12))
                .unwrap()
            }
            3 => {
                let n = rng.random_range(1..=16);
                let ins: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                b.splice(pos..pos, ins);
            }
            4 if len > 0 => {
                let n = rng.random_range(1..=(len - pos).min(64));
                b.drain(pos..pos + n);
            }
            5 if len > 0 => {
                let n = rng.random_range(1..=(len - pos).min(256));
                let chunk = b[pos..pos + n].to_vec();
                let at = rng.random_range(0..=len);
                b.splice(at..at, chunk);
            }
            6 if !other.is_empty() => {
                // Splice: a piece of another input.
                let s = rng.random_range(0..other.len());
                let n = rng.random_range(1..=(other.len() - s).min(512));
                let at = rng.random_range(0..=len);
                b.splice(at..at, other[s..s + n].iter().copied());
            }
            7 if !dict.is_empty() => {
                let w = dict[rng.random_range(0..dict.len())];
                b.splice(pos..pos, w.iter().copied());
            }
            8 if len > 0 => b.truncate(rng.random_range(0..len)),
            9 if len >= 8 => {
                let v = BIN_NUMBERS[rng.random_range(0..BIN_NUMBERS.len())];
                let w = [1usize, 2, 4, 8][rng.random_range(0..4)];
                let p = rng.random_range(0..=len - w);
                b[p..p + w].copy_from_slice(&v.to_le_bytes()[..w]);
            }
            10 => {
                // Replace a run of digits (a number in text) with a troublesome one.
                if let Some(s) = (pos..len).find(|&i| b[i].is_ascii_digit()) {
                    let e = (s..len).find(|&i| !b[i].is_ascii_digit()).unwrap_or(len);
                    let w = TEXT_NUMBERS[rng.random_range(0..TEXT_NUMBERS.len())];
                    b.splice(s..e, w.bytes());
                }
            }
            11 if len > 0 => {
                // Delete or duplicate a whole line / field.
                let sep = if rng.random_bool(0.5) { b'\n' } else { b',' };
                let s = b[..pos]
                    .iter()
                    .rposition(|&c| c == sep)
                    .map_or(0, |i| i + 1);
                let e = b[pos..]
                    .iter()
                    .position(|&c| c == sep)
                    .map_or(len, |i| pos + i + 1);
                if rng.random_bool(0.5) {
                    b.drain(s..e);
                } else {
                    let piece = b[s..e].to_vec();
                    b.splice(s..s, piece);
                }
            }
            12 if len > 1 => {
                let a = rng.random_range(0..len);
                b.swap(pos, a);
            }
            _ => {
                let n = rng.random_range(1..=4);
                const PUNCT: &[u8] = b" ,\"\n()0.-e";
                let ins: Vec<u8> = (0..n)
                    .map(|_| PUNCT[rng.random_range(0..PUNCT.len())])
                    .collect();
                b.splice(pos..pos, ins);
            }
        }
    }
    b.truncate(max_len);
    b
}

/// Writes a target's seeds into a folder, one file each.
fn write_seeds(args: &[String]) -> Result<(), String> {
    let t = target(args.first().ok_or("seeds: which target?")?)?;
    let dir = PathBuf::from(args.get(1).ok_or("seeds: into which folder?")?);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let seeds = (t.seeds)();
    for (i, s) in seeds.iter().enumerate() {
        let f = dir.join(format!("seed-{i:03}"));
        std::fs::write(&f, s).map_err(|e| format!("{}: {e}", f.display()))?;
    }
    println!("{} seeds written to {}", seeds.len(), dir.display());
    Ok(())
}

/// Runs a target on saved inputs (a crash reproduces as a panic here).
fn replay(args: &[String]) -> Result<(), String> {
    let t = target(args.first().ok_or("replay: which target?")?)?;
    for f in &args[1..] {
        let b = std::fs::read(f).map_err(|e| format!("{f}: {e}"))?;
        let start = Instant::now();
        let o = (t.run)(&b);
        println!("{f}: {} ({:.3} s)", o, start.elapsed().as_secs_f64());
    }
    Ok(())
}
