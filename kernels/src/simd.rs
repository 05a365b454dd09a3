//! Run-time instruction-set dispatch, and the `FURROW_ISA` cap on it.
//!
//! The crate is built for the baseline target, so its auto-vectorised loops are 128-bit. Its
//! SIMD kernels are compiled for AVX-512F or for AVX2 with FMA (`#[target_feature]`) and
//! picked at run time by [`Level`]: a loop written once as an `#[inline(always)]` function is
//! compiled again inside functions with `avx512f` and with `avx2,fma` enabled
//! (`multiversion!`), and the hand-written kernels (gemm, convolutions, pooling) check the
//! level they need. Every run-time feature check of the crate goes through
//! [`Level::supported`] (the detection itself is [`Level::on_cpu`]).
//!
//! # `FURROW_ISA`
//!
//! `FURROW_ISA=scalar|avx2|avx512` caps the level the kernels run at, so that one machine
//! runs the lower levels' paths too (`.ci/run` runs the crate's tests once per level the
//! machine has):
//!
//! - `avx512` (or unset, or empty): the best level the CPU has;
//! - `avx2`: no AVX-512 path; AVX2 with FMA where the CPU has it, else the scalar build;
//! - `scalar`: none of this crate's SIMD kernels, only the baseline build of every loop.
//!
//! A level above what the CPU has is capped at the CPU's best, with a note on stderr (so
//! `FURROW_ISA=avx512` on an AVX2 machine runs the AVX2 paths). Case is ignored. Any other
//! value is an error: [`check_isa_env`] returns it, for a program to report at startup, and
//! a kernel call that picks its level panics with the same message (`FURROW_ISA=foo:
//! expected scalar, avx2 or avx512`). The variable is read once per process, at the first
//! such call or [`check_isa_env`] call; setting it later has no effect.
//!
//! `matrixmultiply` (the portable products, f64 and the CPUs without AVX-512) picks its own
//! kernels by its own run-time detection, which `FURROW_ISA` does not reach.

use std::sync::OnceLock;

/// An instruction-set level the SIMD kernels are built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Level {
    /// AVX-512F (`FURROW_ISA=avx512`).
    Avx512,
    /// AVX2 with FMA (`FURROW_ISA=avx2`).
    Avx2Fma,
    /// The baseline target, SSE2 on x86_64 (`FURROW_ISA=scalar`).
    Scalar,
}

impl Level {
    /// Every level, best first.
    pub const ALL: [Level; 3] = [Level::Avx512, Level::Avx2Fma, Level::Scalar];

    /// The level's name as `FURROW_ISA` spells it: `avx512`, `avx2` or `scalar`.
    pub fn name(self) -> &'static str {
        match self {
            Level::Avx512 => "avx512",
            Level::Avx2Fma => "avx2",
            Level::Scalar => "scalar",
        }
    }

    /// The level `FURROW_ISA` names by `name` (ASCII case ignored), if any.
    pub fn from_name(name: &str) -> Option<Level> {
        Level::ALL
            .into_iter()
            .find(|l| l.name().eq_ignore_ascii_case(name))
    }

    /// Higher for the wider instruction sets.
    fn rank(self) -> u8 {
        match self {
            Level::Scalar => 0,
            Level::Avx2Fma => 1,
            Level::Avx512 => 2,
        }
    }

    /// True when this CPU has the level's instructions, whatever `FURROW_ISA` says (the
    /// crate's only feature detection).
    pub fn on_cpu(self) -> bool {
        match self {
            Level::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            // (Every AVX-512 CPU has AVX2 and FMA; kernels at this level may use them.)
            Level::Avx512 => {
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// True when the kernels may run at this level: the CPU has it ([`Level::on_cpu`]) and
    /// `FURROW_ISA` does not cap it away.
    ///
    /// # Panics
    /// When `FURROW_ISA` holds an unknown value (see [`check_isa_env`]).
    pub fn supported(self) -> bool {
        self.rank() <= cap().rank() && self.on_cpu()
    }

    /// The best level the kernels may run at (capped by `FURROW_ISA`).
    ///
    /// # Panics
    /// As [`Level::supported`].
    pub fn best() -> Level {
        Level::ALL
            .into_iter()
            .find(|l| l.supported())
            .unwrap_or(Level::Scalar)
    }

    /// Every level the kernels may run at, best first (the tests run each of them).
    ///
    /// # Panics
    /// As [`Level::supported`].
    pub fn all_supported() -> Vec<Level> {
        Level::ALL.into_iter().filter(|l| l.supported()).collect()
    }

    /// The best level this CPU has, whatever `FURROW_ISA` says.
    pub fn cpu_best() -> Level {
        Level::ALL
            .into_iter()
            .find(|l| l.on_cpu())
            .unwrap_or(Level::Scalar)
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The cap a `FURROW_ISA` value sets: `Ok(None)` for none (unset or empty), the level it
/// names, or the error message for anything else.
pub fn parse_isa(value: Option<&str>) -> Result<Option<Level>, String> {
    match value.map(str::trim) {
        None | Some("") => Ok(None),
        Some(v) => Level::from_name(v)
            .map(Some)
            .ok_or_else(|| format!("FURROW_ISA={v}: expected scalar, avx2 or avx512")),
    }
}

/// `FURROW_ISA` as read once: the highest level it allows (`Avx512` when unset), or its
/// error message.
fn cap_state() -> &'static Result<Level, String> {
    static CAP: OnceLock<Result<Level, String>> = OnceLock::new();
    CAP.get_or_init(|| {
        let value = match std::env::var("FURROW_ISA") {
            Ok(v) => Some(v),
            Err(std::env::VarError::NotPresent) => None,
            Err(std::env::VarError::NotUnicode(v)) => {
                return Err(format!(
                    "FURROW_ISA={}: expected scalar, avx2 or avx512",
                    v.to_string_lossy()
                ))
            }
        };
        let requested = parse_isa(value.as_deref())?;
        let cpu = Level::cpu_best();
        if let Some(cap) = requested.filter(|l| l.rank() > cpu.rank()) {
            eprintln!(
                "furrow-kernels: FURROW_ISA={cap}, but this CPU's best level is {cpu}: \
                 the kernels run at {cpu}"
            );
        }
        Ok(requested.unwrap_or(Level::Avx512))
    })
}

/// The highest level `FURROW_ISA` allows; panics on an unknown value.
fn cap() -> Level {
    match cap_state() {
        Ok(level) => *level,
        Err(message) => panic!("{message}"),
    }
}

/// Reads `FURROW_ISA` (once per process) and returns the level the kernels run at: the
/// CPU's best, capped by `FURROW_ISA`; or, for a value other than `scalar`, `avx2`, `avx512`
/// (or unset/empty), the error message (`FURROW_ISA=foo: expected scalar, avx2 or avx512`),
/// which a kernel call that picks its level would otherwise panic with. A program calls this
/// at startup to report a bad value as an error.
pub fn check_isa_env() -> Result<Level, String> {
    cap_state().clone().map(|_| Level::best())
}

/// `multiversion!(fn name = inner<T>(args) -> R)` defines `name(level, args) -> R`, which runs
/// the `#[inline(always)]` function `inner` compiled for `level` (or the baseline build when
/// the level is not [`Level::supported`]).
macro_rules! multiversion {
    ($(#[$doc:meta])* fn $name:ident = $inner:ident<$T:ident>($($a:ident: $t:ty),* $(,)?) -> $r:ty) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        fn $name<$T: crate::Float>(level: crate::simd::Level, $($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                /// # Safety
                /// AVX-512F is available.
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v512<$T: crate::Float>($($a: $t),*) -> $r {
                    $inner($($a),*)
                }
                /// # Safety
                /// AVX2 and FMA are available.
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v2<$T: crate::Float>($($a: $t),*) -> $r {
                    $inner($($a),*)
                }
                if level.supported() {
                    match level {
                        // SAFETY: the CPU supports the level (checked just above).
                        crate::simd::Level::Avx512 => return unsafe { v512($($a),*) },
                        // SAFETY: as above.
                        crate::simd::Level::Avx2Fma => return unsafe { v2($($a),*) },
                        crate::simd::Level::Scalar => {}
                    }
                }
            }
            $inner($($a),*)
        }
    };
}
pub(crate) use multiversion;

/// What the tests use to run at every level and report the levels they skip.
///
/// A test that needs a level this run lacks (not on the CPU, or above `FURROW_ISA`) passes
/// without running that part, and says so: a line `SKIPPED: <test>: <level> ...` written to
/// the process's stderr directly, past the test harness's capture (which holds back the
/// `eprintln!` output of passing tests), so every `cargo test` run shows what it left out.
#[cfg(test)]
pub(crate) mod testing {
    use super::{cap, Level};
    use std::io::Write;

    /// The running test's name (the test harness names each test's thread after it).
    fn test_name() -> String {
        std::thread::current()
            .name()
            .map_or_else(|| "(unnamed test)".to_owned(), str::to_owned)
    }

    /// Why this run cannot use `level`.
    fn why_not(level: Level) -> String {
        if level.on_cpu() {
            format!("{level} is above FURROW_ISA={}", cap())
        } else {
            format!("{level} not available on this CPU")
        }
    }

    /// Writes `SKIPPED: <test>[ (<part>)]: <why>` straight to stderr.
    fn report(part: Option<&str>, why: &str) {
        let part = part.map_or_else(String::new, |p| format!(" ({p})"));
        let line = format!("SKIPPED: {}{part}: {why}\n", test_name());
        let _ = std::io::stderr().lock().write_all(line.as_bytes());
    }

    /// True when this run can use `level`; else reports the test as skipped at it.
    pub(crate) fn runs_at(level: Level) -> bool {
        level.supported() || {
            report(None, &why_not(level));
            false
        }
    }

    /// True when this run can use `level` for the part `part` of a test; else reports that
    /// part as skipped.
    pub(crate) fn part_runs_at(level: Level, part: &str) -> bool {
        level.supported() || {
            report(Some(part), &why_not(level));
            false
        }
    }

    /// True when `level` is this run's best (for checks of what the dispatch picks there);
    /// else reports the part `part` as skipped.
    pub(crate) fn part_runs_at_best(level: Level, part: &str) -> bool {
        let best = Level::best();
        if best == level {
            return true;
        }
        let why = if level.supported() {
            format!(
                "needs {level} as the best level, this run's is {best} \
                 (FURROW_ISA={level} runs it)"
            )
        } else {
            why_not(level)
        };
        report(Some(part), &why);
        false
    }

    /// The levels of `of` this run can use (in that order), reporting the others as
    /// skipped.
    pub(crate) fn levels(of: &[Level]) -> Vec<Level> {
        of.iter().copied().filter(|&l| runs_at(l)).collect()
    }

    /// Every level this run can use, best first, reporting the others as skipped.
    pub(crate) fn every_level() -> Vec<Level> {
        levels(&Level::ALL)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isa_values_parse_and_unknown_ones_are_errors() {
        assert_eq!(parse_isa(None), Ok(None));
        assert_eq!(parse_isa(Some("")), Ok(None));
        assert_eq!(parse_isa(Some("scalar")), Ok(Some(Level::Scalar)));
        assert_eq!(parse_isa(Some("AVX2")), Ok(Some(Level::Avx2Fma)));
        assert_eq!(parse_isa(Some(" avx512 ")), Ok(Some(Level::Avx512)));
        assert_eq!(
            parse_isa(Some("sse4")),
            Err("FURROW_ISA=sse4: expected scalar, avx2 or avx512".to_owned())
        );
        for level in Level::ALL {
            assert_eq!(Level::from_name(level.name()), Some(level));
            assert_eq!(level.to_string(), level.name());
        }
    }

    /// The levels are nested: each one this run uses implies the lower ones, the best is
    /// the first, and none is above the CPU's or `FURROW_ISA`'s. Prints this run's levels
    /// (straight to stderr, like the skip lines).
    #[test]
    fn levels_of_this_run() {
        use std::io::Write;
        let run = Level::all_supported();
        assert_eq!(run.first(), Some(&Level::best()));
        assert_eq!(run.last(), Some(&Level::Scalar));
        assert_eq!(check_isa_env(), Ok(Level::best()));
        for l in &run {
            assert!(l.on_cpu() && l.rank() <= Level::cpu_best().rank());
        }
        let names = |v: &[Level]| v.iter().map(|l| l.name()).collect::<Vec<_>>().join(" ");
        let cpu: Vec<Level> = Level::ALL.into_iter().filter(|l| l.on_cpu()).collect();
        let skipped: Vec<Level> = Level::ALL
            .into_iter()
            .filter(|l| !run.contains(l))
            .collect();
        let line = format!(
            "ISA: this CPU has {}; FURROW_ISA={}; the tests run at {}; skipped: {}\n",
            names(&cpu),
            std::env::var("FURROW_ISA").unwrap_or_else(|_| "(unset)".to_owned()),
            names(&run),
            if skipped.is_empty() {
                "none".to_owned()
            } else {
                names(&skipped)
            }
        );
        let _ = std::io::stderr().lock().write_all(line.as_bytes());
    }
}
