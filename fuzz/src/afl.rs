//! `furrow-fuzz-afl`: the same targets under AFL++ (coverage-guided), one target per process,
//! chosen by `FURROW_FUZZ_TARGET` (docs/fuzzing.md). Build with `cargo afl build --release
//! --features afl`.

#[allow(dead_code)] // the mutator's fields (seeds, dictionary) are not used under AFL++
mod targets;

fn main() {
    let name = std::env::var("FURROW_FUZZ_TARGET").unwrap_or_default();
    let Some(t) = targets::all().into_iter().find(|t| t.name == name) else {
        eprintln!("set FURROW_FUZZ_TARGET to one of: safetensors, csv, index, image");
        std::process::exit(2);
    };
    let run = t.run;
    afl::fuzz!(|data: &[u8]| {
        let _ = run(data);
    });
}
