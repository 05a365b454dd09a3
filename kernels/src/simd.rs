//! Run-time instruction-set dispatch for plain loops ("multiversioning").
//!
//! The crate is built for the baseline target, so its auto-vectorised loops are 128-bit. A
//! loop written once as an `#[inline(always)]` function is compiled again inside functions
//! with `avx512f` and with `avx2,fma` enabled ([`multiversion!`]) and the best one the CPU has
//! is picked at run time; the baseline build is the scalar fallback.

/// An instruction-set level a multiversioned loop is built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Level {
    /// AVX-512F.
    Avx512,
    /// AVX2 with FMA.
    Avx2Fma,
    /// The baseline target (SSE2 on x86_64).
    Scalar,
}

impl Level {
    /// True when this CPU can run the level.
    pub(crate) fn supported(self) -> bool {
        match self {
            Level::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => std::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The best level this CPU supports.
    pub(crate) fn best() -> Level {
        [Level::Avx512, Level::Avx2Fma]
            .into_iter()
            .find(|l| l.supported())
            .unwrap_or(Level::Scalar)
    }

    /// Every level this CPU supports (for tests against the scalar build).
    #[cfg(test)]
    pub(crate) fn all_supported() -> Vec<Level> {
        [Level::Avx512, Level::Avx2Fma, Level::Scalar]
            .into_iter()
            .filter(|l| l.supported())
            .collect()
    }
}

/// `multiversion!(fn name = inner<T>(args) -> R)` defines `name(level, args) -> R`, which runs
/// the `#[inline(always)]` function `inner` compiled for `level` (or the baseline build when
/// the CPU lacks it).
macro_rules! multiversion {
    ($(#[$doc:meta])* fn $name:ident = $inner:ident<$T:ident>($($a:ident: $t:ty),* $(,)?) -> $r:ty) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        fn $name<$T: crate::Float>(level: crate::simd::Level, $($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v512<$T: crate::Float>($($a: $t),*) -> $r {
                    $inner($($a),*)
                }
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
