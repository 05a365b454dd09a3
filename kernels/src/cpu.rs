//! The CPU's identity: its brand string, and the vendor, family and model that key the
//! planner's plan file ([`cpu_key`]).

/// The CPU's brand string (CPUID leaves 0x80000002-4) with its family and model (leaf 1),
/// (elsewhere a placeholder).
#[allow(unused_unsafe)] // __cpuid is a safe function from Rust 1.87 on
pub fn cpu_name() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::__cpuid;
        // SAFETY: CPUID exists on every x86-64 CPU; leaf 0x80000000 gives the highest
        // extended leaf, checked before reading the brand leaves.
        let max = unsafe { __cpuid(0x8000_0000) }.eax;
        let mut name = String::new();
        if max >= 0x8000_0004 {
            let mut bytes = Vec::with_capacity(48);
            for leaf in 0x8000_0002u32..=0x8000_0004 {
                // SAFETY: as above, the leaf exists.
                let r = unsafe { __cpuid(leaf) };
                for v in [r.eax, r.ebx, r.ecx, r.edx] {
                    bytes.extend_from_slice(&v.to_le_bytes());
                }
            }
            let brand = String::from_utf8_lossy(&bytes);
            name = brand
                .trim_matches(char::from(0))
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" ");
        }
        if name.is_empty() {
            name = "an unnamed x86-64 CPU".to_owned();
        }
        let (family, model) = family_model();
        format!("{name} (family {family}, model {model})")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        format!("an unnamed {} CPU", std::env::consts::ARCH)
    }
}

/// The CPU's vendor, family and model as a file-name part, e.g. `authenticamd-f25-m17`
/// (`<arch>-unknown` off x86-64): plans measured on one model are kept apart from another's.
#[allow(unused_unsafe)] // __cpuid is a safe function from Rust 1.87 on
pub fn cpu_key() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::__cpuid;
        // SAFETY: CPUID leaf 0 (the vendor string) exists on every x86-64 CPU.
        let r = unsafe { __cpuid(0) };
        let mut bytes = Vec::with_capacity(12);
        for v in [r.ebx, r.edx, r.ecx] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let vendor: String = String::from_utf8_lossy(&bytes)
            .chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .collect::<String>()
            .to_ascii_lowercase();
        let (family, model) = family_model();
        format!("{vendor}-f{family}-m{model}")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        format!("{}-unknown", std::env::consts::ARCH)
    }
}

/// The display family and model from CPUID leaf 1 (extended fields folded in as the vendors
/// specify).
#[cfg(target_arch = "x86_64")]
#[allow(unused_unsafe)] // __cpuid is a safe function from Rust 1.87 on
fn family_model() -> (u32, u32) {
    use std::arch::x86_64::__cpuid;
    // SAFETY: leaf 1 exists on every x86-64 CPU.
    let sig = unsafe { __cpuid(1) }.eax;
    let (base_family, base_model) = ((sig >> 8) & 0xf, (sig >> 4) & 0xf);
    let family = base_family
        + if base_family == 0xf {
            (sig >> 20) & 0xff
        } else {
            0
        };
    let model = base_model
        + if base_family >= 6 {
            ((sig >> 16) & 0xf) << 4
        } else {
            0
        };
    (family, model)
}
