//! The instruction-set levels of this machine as the kernels see them (`cargo run --release
//! -p furrow-kernels --example isa`): the CPU's name, the levels it has, and the level the
//! kernels run at under `FURROW_ISA`. `--levels` prints only the CPU's levels, best first,
//! separated by spaces (what `.ci/run` runs the tests at); `--cpu` only the CPU's name.
//! Exits with status 2 when `FURROW_ISA` holds an unknown value.

use furrow_kernels::simd::Level;

/// The CPU's brand string (CPUID leaves 0x80000002-4) with its family and model (leaf 1),
/// (elsewhere a placeholder).
#[allow(unused_unsafe)] // __cpuid is a safe function from Rust 1.87 on
fn cpu_name() -> String {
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
        format!("{name} (family {family}, model {model})")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        format!("an unnamed {} CPU", std::env::consts::ARCH)
    }
}

fn main() {
    let names = |v: &[Level]| v.iter().map(|l| l.name()).collect::<Vec<_>>().join(" ");
    let on_cpu: Vec<Level> = Level::ALL.into_iter().filter(|l| l.on_cpu()).collect();
    match std::env::args().nth(1).as_deref() {
        Some("--levels") => return println!("{}", names(&on_cpu)),
        Some("--cpu") => return println!("{}", cpu_name()),
        Some(other) => {
            eprintln!("isa: unknown argument {other} (expected --levels, --cpu or nothing)");
            std::process::exit(2)
        }
        None => {}
    }
    let level = furrow_kernels::check_isa_env().unwrap_or_else(|e| {
        eprintln!("isa: {e}");
        std::process::exit(2)
    });
    let missing: Vec<Level> = Level::ALL.into_iter().filter(|l| !l.on_cpu()).collect();
    println!("cpu: {}", cpu_name());
    println!("levels on this CPU: {}", names(&on_cpu));
    if !missing.is_empty() {
        println!("levels this CPU lacks: {}", names(&missing));
    }
    println!(
        "FURROW_ISA={}: the kernels run at {level}",
        std::env::var("FURROW_ISA").unwrap_or_else(|_| "(unset)".to_owned())
    );
}
