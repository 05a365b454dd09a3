//! The instruction-set levels of this machine as the kernels see them (`cargo run --release
//! -p furrow-kernels --example isa`): the CPU's name, the levels it has, and the level the
//! kernels run at under `FURROW_ISA`. `--levels` prints only the CPU's levels, best first,
//! separated by spaces (what `.ci/run` runs the tests at); `--cpu` only the CPU's name.
//! Exits with status 2 when `FURROW_ISA` holds an unknown value.

use furrow_kernels::cpu::cpu_name;
use furrow_kernels::simd::Level;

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
