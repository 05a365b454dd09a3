//! The convolution planner: which algorithm computes a convolution call.
//!
//! For a geometry ([`Conv2dGeom`]) and direction ([`ConvDirection`]), [`candidates`] lists the
//! algorithms ([`Algo`]) that can compute it at this run's instruction-set levels (im2col +
//! gemm, the AVX-512 shifted and implicit products, the channel-vector products, Winograd's
//! F(2x2, 3x3) in its variants, the stem kernel, ...). On a geometry's first f32 call the
//! planner times each candidate on scratch data (one warm-up call, then the best of up to three
//! calls in rounds over all candidates, [`measure`]) and keeps the fastest, in memory and in the plan file, so later calls and later
//! processes run the same algorithm without timing (as FFTW's wisdom and cuDNN's benchmark mode
//! do). `furrow tune` ([`tune`]) fills the file ahead of time.
//!
//! # `FURROW_TUNE` and `FURROW_PLAN`
//!
//! - `FURROW_TUNE=0`: no timing and no plan file; every call takes the built-in rule
//!   (`plan/builtin.rs`), the hand-tuned choice of the kernels before the planner, deterministic.
//!   f64 calls (gradient checks) always take it. The kernels crate's own tests default to it
//!   (a test of the planner times explicitly).
//! - unset or `1`: measure on first use, read and write the plan file.
//! - `FURROW_PLAN=<path>`: the plan file; default
//!   `$XDG_CACHE_HOME/furrow/plan-<cpu>-<level>-<threads>.txt` (or `~/.cache/furrow/...`),
//!   keyed by the CPU's vendor, family and model, the ISA level in effect and rayon's thread
//!   count. A malformed file is ignored with one warning naming it (then rewritten).
//!
//! # Determinism
//!
//! The algorithms agree within f32 rounding, not bit for bit. A process keeps one plan per
//! geometry for its whole life (decided once, under a lock), and each decision is written to
//! the plan file as it is made (atomically: a temporary file, then a rename), so a process that
//! resumes a killed one reads the same plans and computes the same bits. Two processes tuning
//! at the same time may choose differently; run `furrow tune` first, or set `FURROW_TUNE=0`,
//! where bit-identical runs matter across machines or concurrent runs.

pub(crate) mod builtin;
mod file;
mod fits;

use crate::geom::{Conv2dGeom, ConvDirection};
use crate::simd::Level;
use crate::Float;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

pub(crate) use self::builtin::builtin;
pub use self::file::{default_plan_path, PlanFile};
use self::fits::{
    has_work, winograd_f4_fits, winograd_fits, winograd_s2_input_fits, winograd_weight_fits,
};
pub use crate::algo::{direction_name, Algo};

/// The algorithms that can compute the f32 call `g` in direction `dir` at this run's levels
/// (`FURROW_ISA` caps them), the built-in rule's choice among them. Every one computes the
/// same convolution within f32 rounding (the tests check each against an f64 direct sum).
pub fn candidates(g: &Conv2dGeom, dir: ConvDirection) -> Vec<Algo> {
    let avx512 = Level::Avx512.supported();
    let avx2 = cfg!(target_arch = "x86_64") && Level::Avx2Fma.supported();
    let not_pw = !g.is_pointwise() && g.k_len() > 0;
    let channel = |g: &Conv2dGeom| not_pw && (g.stride == 1 || g.stride == 2);
    let mut v = Vec::new();
    let forward_family = |v: &mut Vec<Algo>, g: &Conv2dGeom, input: bool| {
        if !input {
            v.push(Algo::Im2colGemm);
        }
        if avx512 && not_pw {
            v.push(if input {
                Algo::FlipShifted
            } else {
                Algo::ShiftedGemm
            });
            v.push(if input {
                Algo::FlipInPlace
            } else {
                Algo::ShiftedInPlace
            });
        }
        if channel(g) {
            for l in [Level::Avx512, Level::Avx2Fma] {
                if (l == Level::Avx512 && avx512) || (l == Level::Avx2Fma && avx2) {
                    v.push(Algo::ChannelVectors(l));
                }
            }
        }
        if avx2 && winograd_fits(g) {
            for l in winograd_levels() {
                v.push(Algo::WinogradTiles(l));
                if g.stride == 1 {
                    v.push(Algo::WinogradPanels(l));
                }
            }
            if winograd_f4_fits(g) {
                v.extend(winograd_levels().map(Algo::WinogradF4Tiles));
            }
        }
        #[cfg(target_arch = "x86_64")]
        if !input && avx2 && crate::stem::ok(g, Level::Avx2Fma) {
            v.push(Algo::Stem);
        }
    };
    if !has_work(g) {
        return vec![builtin::<f32>(g, dir)];
    }
    match dir {
        ConvDirection::Forward => forward_family(&mut v, g, false),
        ConvDirection::BackwardInput => {
            v.push(Algo::Col2im);
            if avx512 && builtin::phased_fits(g) {
                v.push(Algo::Phased);
            }
            if avx2 && winograd_s2_input_fits(g) {
                v.extend(winograd_levels().map(Algo::WinogradS2Input));
            }
            if crate::geom::is_flippable(g) {
                v.push(Algo::FlipIm2col);
                forward_family(&mut v, &crate::geom::flipped_geometry(g), true);
            }
        }
        ConvDirection::BackwardWeight => {
            v.push(Algo::Im2colGemm);
            if g.is_pointwise() && g.c_out <= crate::conv::weight::FEW_OUTPUTS {
                v.push(Algo::FewOutputs);
            }
            if not_pw {
                v.push(Algo::Chunked);
                if avx512 {
                    v.push(Algo::ImplicitGemm);
                    v.push(Algo::ShiftedRows(Level::Avx512));
                }
                if avx2 {
                    v.push(Algo::ShiftedRows(Level::Avx2Fma));
                }
            }
            if avx2 && winograd_weight_fits(g) {
                for l in winograd_levels() {
                    v.extend([
                        Algo::WinogradFused(l),
                        Algo::WinogradByPositions(l),
                        Algo::WinogradTilesKernel(l),
                    ]);
                }
                v.push(Algo::WinogradTilesMatmul);
                if winograd_f4_fits(g) {
                    v.extend(winograd_levels().map(Algo::WinogradF4TilesKernel));
                }
            }
        }
    }
    let rule = builtin::<f32>(g, dir);
    debug_assert!(
        v.contains(&rule),
        "{g:?} {dir:?}: the rule's {rule} is no candidate"
    );
    if !v.contains(&rule) {
        v.push(rule);
    }
    v
}

/// The tile-kernel levels the Winograd forms run at in this run: AVX2, and AVX-512 where it
/// is in effect (their transforms are AVX2's either way).
fn winograd_levels() -> impl Iterator<Item = Level> {
    [Level::Avx2Fma, Level::Avx512]
        .into_iter()
        .filter(|l| l.supported())
}

/// Where a plan came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// The built-in rule (`FURROW_TUNE=0`, f64, a degenerate geometry, or one candidate).
    Builtin,
    /// Timed in this process.
    Measured,
    /// Read from the plan file.
    File,
}

/// The plan a geometry runs by, and where it came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    /// The algorithm.
    pub algo: Algo,
    /// Where it came from.
    pub source: Source,
}

/// One candidate's timing in [`measure`].
#[derive(Clone, Debug, PartialEq)]
pub struct Timing {
    /// The candidate.
    pub algo: Algo,
    /// Its fastest timed call, seconds.
    pub best_s: f64,
    /// Calls timed after the warm-up (0: cut after the warm-up, too slow to be chosen).
    pub runs: usize,
}

/// The measured candidates of one geometry and direction, and the choice.
#[derive(Clone, Debug)]
pub struct Tuned {
    /// The geometry.
    pub geom: Conv2dGeom,
    /// The direction.
    pub dir: ConvDirection,
    /// Each candidate's timing (fastest call, warm-up excluded unless cut after it).
    pub timings: Vec<Timing>,
    /// The fastest.
    pub choice: Algo,
    /// Where the choice kept by this process came from (file: read, not re-timed by [`tune`]).
    pub source: Source,
}

/// Most timed calls per candidate after its warm-up.
const TIMED_CALLS: usize = 3;

/// A candidate whose warm-up takes over this many times the fastest warm-up is not timed again.
const CUT_RATIO: f64 = 3.0;

/// When even the fastest warm-up took over this many seconds, one timed round only.
const LONG_CALL_S: f64 = 0.05;

/// Deterministic pseudo-random values in [-1, 1) (a plain LCG: the data's values do not
/// change the timings; only NaN-free, denormal-free data matters).
fn fill(v: &mut [f32], mut seed: u64) {
    for x in v {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *x = ((seed >> 40) as f32) / (1u64 << 23) as f32 - 1.0;
    }
}

/// Scratch operands of one geometry, for timing its candidates.
struct Operands {
    x: Vec<f32>,
    w: Vec<f32>,
    gy: Vec<f32>,
    out: Vec<f32>,
}

impl Operands {
    fn new(g: &Conv2dGeom, dir: ConvDirection) -> Operands {
        let mut o = Operands {
            x: vec![0.0; g.x_len()],
            w: vec![0.0; g.w_len()],
            gy: vec![0.0; g.y_len()],
            out: vec![
                0.0;
                match dir {
                    ConvDirection::Forward => g.y_len(),
                    ConvDirection::BackwardInput => g.x_len(),
                    ConvDirection::BackwardWeight => g.w_len(),
                }
            ],
        };
        fill(&mut o.x, 1);
        fill(&mut o.w, 2);
        fill(&mut o.gy, 3);
        o
    }
}

/// Runs `algo` once on `g` in direction `dir` (sizes as the public calls check them).
pub(crate) fn run_f32(
    algo: Algo,
    g: &Conv2dGeom,
    dir: ConvDirection,
    (x, w, gy): (&[f32], &[f32], &[f32]),
    out: &mut [f32],
) {
    match dir {
        ConvDirection::Forward => crate::conv::forward::forward_by(algo, x, w, false, None, g, out),
        ConvDirection::BackwardInput => crate::conv::input::backward_input_by(algo, gy, w, g, out),
        ConvDirection::BackwardWeight => {
            crate::conv::weight::backward_weight_by(algo, x, gy, g, out)
        }
    }
}

/// Times every candidate of the f32 call `g` in direction `dir` (a warm-up call each, then up
/// to 3 timed rounds over the candidates in turn, keeping each one's fastest call; a
/// candidate whose warm-up took over 3 times the fastest warm-up is not timed further) and
/// returns the timings with the fastest, without touching the cache or the plan file.
///
/// Rounds visit every candidate in turn (alternating the order), so a slow phase of a shared
/// host that lasts a few milliseconds costs every candidate a call instead of deciding the
/// choice.
pub fn measure(g: &Conv2dGeom, dir: ConvDirection) -> Tuned {
    let cands = candidates(g, dir);
    let mut timings: Vec<Timing> = Vec::with_capacity(cands.len());
    if cands.len() > 1 && has_work(g) {
        let mut o = Operands::new(g, dir);
        let mut call = |algo: Algo| {
            let t = Instant::now();
            run_f32(algo, g, dir, (&o.x, &o.w, &o.gy), &mut o.out);
            t.elapsed().as_secs_f64()
        };
        let mut best_warm = f64::INFINITY;
        for algo in cands {
            let warm = call(algo);
            best_warm = best_warm.min(warm);
            timings.push(Timing {
                algo,
                best_s: warm,
                runs: 0,
            });
        }
        let timed: Vec<usize> = (0..timings.len())
            .filter(|&i| timings[i].best_s <= CUT_RATIO * best_warm)
            .collect();
        let rounds = if best_warm > LONG_CALL_S {
            1
        } else {
            TIMED_CALLS
        };
        for r in 0..rounds {
            for k in 0..timed.len() {
                let i = timed[if r % 2 == 0 { k } else { timed.len() - 1 - k }];
                let t = &mut timings[i];
                let s = call(t.algo);
                t.best_s = t.best_s.min(s);
                t.runs += 1;
            }
        }
    }
    let choice = timings
        .iter()
        .min_by(|a, b| a.best_s.total_cmp(&b.best_s))
        .map_or_else(|| builtin::<f32>(g, dir), |t| t.algo);
    let source = if timings.is_empty() {
        Source::Builtin
    } else {
        Source::Measured
    };
    Tuned {
        geom: *g,
        dir,
        timings,
        choice,
        source,
    }
}

/// How calls choose: `FURROW_TUNE=0` takes the built-in rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// The built-in rule, no timing, no plan file.
    Builtin,
    /// Measure on first use, keep the plan file.
    Measure,
}

/// The mode `FURROW_TUNE` holds: `0` built-in, `1` measure; unset: measure (the kernels
/// crate's own unit tests: built-in). Another value is ignored with a warning.
pub fn parse_tune(value: Option<&str>) -> Result<Option<Mode>, String> {
    match value.map(str::trim) {
        None | Some("") => Ok(None),
        Some("0") => Ok(Some(Mode::Builtin)),
        Some("1") => Ok(Some(Mode::Measure)),
        Some(v) => Err(format!("FURROW_TUNE={v}: expected 0 or 1")),
    }
}

/// This process's mode (read once).
pub fn mode() -> Mode {
    static MODE: OnceLock<Mode> = OnceLock::new();
    *MODE.get_or_init(|| {
        let default = if cfg!(test) {
            Mode::Builtin
        } else {
            Mode::Measure
        };
        match parse_tune(std::env::var("FURROW_TUNE").ok().as_deref()) {
            Ok(m) => m.unwrap_or(default),
            Err(e) => {
                eprintln!("warning: {e}; measuring as if unset");
                default
            }
        }
    })
}

/// The planner's state: this process's plans and the plan file they are kept in.
struct State {
    plans: HashMap<(Conv2dGeom, ConvDirection), Plan>,
    file: Option<PathBuf>,
    loaded: bool,
}

fn state() -> &'static Mutex<State> {
    static STATE: OnceLock<Mutex<State>> = OnceLock::new();
    STATE.get_or_init(|| {
        Mutex::new(State {
            plans: HashMap::new(),
            file: default_plan_path(),
            loaded: false,
        })
    })
}

fn lock() -> std::sync::MutexGuard<'static, State> {
    state().lock().unwrap_or_else(|e| e.into_inner())
}

impl State {
    /// Reads the plan file once (its entries for this CPU, level and thread count).
    fn load(&mut self) {
        if self.loaded {
            return;
        }
        self.loaded = true;
        let Some(path) = self.file.clone() else {
            return;
        };
        if let Some(f) = PlanFile::read_or_warn(&path) {
            for ((g, dir), algo) in f.entries {
                if candidates(&g, dir).contains(&algo) {
                    self.plans.entry((g, dir)).or_insert(Plan {
                        algo,
                        source: Source::File,
                    });
                }
            }
        }
    }

    /// Writes this process's measured and read plans to the plan file (merged with what the
    /// file holds now, for another process's entries); a failure is a warning.
    fn save(&self) {
        let Some(path) = &self.file else {
            return;
        };
        let mut f = PlanFile::read_quiet(path).unwrap_or_default();
        for (&key, p) in &self.plans {
            if p.source != Source::Builtin {
                f.entries.insert(key, p.algo);
            }
        }
        if let Err(e) = f.write_atomic(path) {
            eprintln!("warning: plan file {}: {e}", path.display());
        }
    }
}

/// The plan of `conv2d_*::<T>` for `g` in direction `dir`: the built-in rule for f64, under
/// `FURROW_TUNE=0` and for degenerate shapes; else this process's plan, read from the plan
/// file or measured now (and saved) on first use.
pub fn choose<T: Float>(g: &Conv2dGeom, dir: ConvDirection) -> Algo {
    if !builtin::is_f32::<T>() || mode() == Mode::Builtin || !has_work(g) {
        return builtin::<T>(g, dir);
    }
    plan_f32(g, dir, false).algo
}

/// The f32 plan of `g` in `dir` in measuring mode (`retime`: measure even where the file had
/// it). Decided under the lock, so every thread of the process runs the same plan.
fn plan_f32(g: &Conv2dGeom, dir: ConvDirection, retime: bool) -> Plan {
    let mut s = lock();
    s.load();
    if let Some(p) = s.plans.get(&(*g, dir)) {
        if !retime || p.source == Source::Measured {
            return *p;
        }
    }
    let t = measure(g, dir);
    let plan = Plan {
        algo: t.choice,
        source: t.source,
    };
    s.plans.insert((*g, dir), plan);
    if plan.source == Source::Measured {
        s.save();
    }
    plan
}

/// The plan `conv2d_*::<f32>` runs `g` by in direction `dir` in this process, if it has
/// decided one (in measuring mode the first call decides; the built-in rule is known ahead).
pub fn plan_of(g: &Conv2dGeom, dir: ConvDirection) -> Option<Plan> {
    if mode() == Mode::Builtin || !has_work(g) {
        return Some(Plan {
            algo: builtin::<f32>(g, dir),
            source: Source::Builtin,
        });
    }
    lock().plans.get(&(*g, dir)).copied()
}

/// Measures every geometry and direction of `geoms` (f32) and keeps the choices, in memory
/// and in the plan file: what `furrow tune` runs. Entries the plan file already holds are
/// measured again and replaced. Under `FURROW_TUNE=0` nothing is kept (each result still
/// lists its candidates' times).
pub fn tune(geoms: &[(Conv2dGeom, ConvDirection)]) -> Vec<Tuned> {
    let mut out = Vec::with_capacity(geoms.len());
    if mode() == Mode::Measure {
        // Read (and warn about) the file before the first save below replaces it, even when
        // the first geometry has a single candidate (as at FURROW_ISA=scalar).
        lock().load();
    }
    for &(g, dir) in geoms {
        let t = measure(&g, dir);
        if mode() == Mode::Measure && t.source == Source::Measured {
            lock().plans.insert(
                (g, dir),
                Plan {
                    algo: t.choice,
                    source: Source::Measured,
                },
            );
        }
        out.push(t);
    }
    if mode() == Mode::Measure {
        lock().save();
    }
    out
}

/// The plan file this process reads and writes (`FURROW_PLAN` or the default), if any.
pub fn plan_path() -> Option<PathBuf> {
    lock().file.clone()
}

#[cfg(test)]
mod tests;
