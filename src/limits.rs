//! Memory limits: the memory a request implies is computed before anything large is
//! allocated, and a request that cannot fit is a clear error with the figures, never an abort
//! on a failed allocation.

use crate::error::{Error, Result};

/// Fallback when neither `FURROW_MEMORY_LIMIT` nor /proc/meminfo says what the machine has.
const FALLBACK_BYTES: u64 = 8 << 30;

/// Bytes this process may use, and where the figure came from: `FURROW_MEMORY_LIMIT` (bytes;
/// for containers and tests) if set, else `MemAvailable` of /proc/meminfo, else an assumed
/// 8 GiB.
pub fn available_memory() -> (u64, &'static str) {
    if let Some(v) = std::env::var_os("FURROW_MEMORY_LIMIT") {
        if let Some(b) = v.to_str().and_then(|s| s.trim().parse::<u64>().ok()) {
            return (b, "FURROW_MEMORY_LIMIT");
        }
    }
    if let Ok(text) = std::fs::read_to_string("/proc/meminfo") {
        for key in ["MemAvailable:", "MemFree:"] {
            let kib = text
                .lines()
                .find_map(|l| l.strip_prefix(key))
                .and_then(|r| r.trim().trim_end_matches("kB").trim().parse::<u64>().ok());
            if let Some(k) = kib {
                return (k.saturating_mul(1024), "/proc/meminfo");
            }
        }
    }
    (FALLBACK_BYTES, "assumed; /proc/meminfo unreadable")
}

/// `bytes` in GiB (or MiB below one GiB), for messages.
pub fn human_bytes(bytes: u128) -> String {
    let b = bytes as f64;
    if b >= (1u64 << 40) as f64 {
        format!("{:.1} TiB", b / (1u64 << 40) as f64)
    } else if b >= (1u64 << 30) as f64 {
        format!("{:.1} GiB", b / (1u64 << 30) as f64)
    } else {
        format!("{:.1} MiB", b / (1u64 << 20) as f64)
    }
}

/// An `Invalid` error if `what` needs more than [`available_memory`]; the message gives the
/// estimate, what is available and where that figure came from.
pub fn check_memory(what: &str, bytes: u128) -> Result<()> {
    let (avail, source) = available_memory();
    if bytes > avail as u128 {
        return Err(Error::Invalid(format!(
            "{what} needs at least {} of memory, but {} is available ({source}); nothing was \
             allocated",
            human_bytes(bytes),
            human_bytes(avail as u128)
        )));
    }
    Ok(())
}

/// The product of `factors`, saturating (estimates of absurd requests must not overflow).
pub fn product(factors: &[u128]) -> u128 {
    factors.iter().fold(1u128, |a, &b| a.saturating_mul(b))
}
