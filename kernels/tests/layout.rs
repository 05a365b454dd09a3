//! The crate's layout rules, checked on its sources: every x86-64 intrinsic sits behind
//! `#[cfg(target_arch = "x86_64")]` (so the crate compiles on aarch64, which this machine
//! cannot build for), and every `unsafe fn` has a `# Safety` section.

use std::path::{Path, PathBuf};

fn sources() -> Vec<PathBuf> {
    fn walk(d: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    let mut v = Vec::new();
    walk(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"), &mut v);
    v.sort();
    v
}

/// The module path of a source file relative to `src/` (`conv/shifted.rs` -> `conv::shifted`,
/// `plan/mod.rs` -> `plan`, `lib.rs` -> ``).
fn module_of(p: &Path) -> String {
    let rel = p
        .strip_prefix(Path::new(env!("CARGO_MANIFEST_DIR")).join("src"))
        .unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().trim_end_matches(".rs").to_owned())
        .collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts.join("::")
}

/// The code of a line without its `//` comment (string literals holding `//` do not occur in
/// the intrinsic or import lines this reads).
fn code(line: &str) -> &str {
    line.find("//").map_or(line, |i| &line[..i])
}

/// True when `line` names an x86-64 intrinsic, vector type or the arch module.
fn uses_x86(line: &str) -> bool {
    let c = code(line);
    c.contains("x86_64::")
        || c.contains("_mm_")
        || c.contains("_mm256")
        || c.contains("_mm512")
        || c.contains("__m128")
        || c.contains("__m256")
        || c.contains("__m512")
        || c.contains("__mmask")
        || c.contains("__cpuid")
        || c.contains("asm!(")
}

/// Modules compiled for x86-64 only (their `mod` line in lib.rs carries the cfg).
fn x86_only_modules() -> Vec<String> {
    let lib =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    let lines: Vec<&str> = lib.lines().collect();
    let mut v = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        let l = l.trim();
        if let Some(name) = l
            .strip_prefix("mod ")
            .or_else(|| l.strip_prefix("pub mod "))
            .or_else(|| l.strip_prefix("pub(crate) mod "))
        {
            if i > 0 && lines[i - 1].contains("#[cfg(target_arch = \"x86_64\")]") {
                v.push(name.trim_end_matches(';').to_owned());
            }
        }
    }
    v
}

/// Lines (`file:line`) that use an x86-64 intrinsic outside any item or block marked
/// `#[cfg(target_arch = "x86_64")]` (tracked by brace depth).
fn ungated_x86(path: &Path, text: &str) -> Vec<String> {
    let mut bad = Vec::new();
    // Per open brace: whether it opened an x86-only scope.
    let mut stack: Vec<bool> = Vec::new();
    let mut pending = false;
    // Open parentheses and brackets (a `;` inside `[__m512; 8]` ends no statement).
    let mut nest = 0usize;
    for (i, line) in text.lines().enumerate() {
        let c = code(line);
        if c.contains("#[cfg(target_arch = \"x86_64\")]")
            || c.contains("#[cfg(all(target_arch = \"x86_64\"")
        {
            pending = true;
        }
        let gated = pending || stack.iter().any(|&x| x);
        if uses_x86(line) && !gated {
            bad.push(format!("{}:{}: {}", path.display(), i + 1, line.trim()));
        }
        for ch in c.chars() {
            match ch {
                '{' => {
                    stack.push(pending);
                    pending = false;
                }
                '}' => {
                    stack.pop();
                }
                '(' | '[' => nest += 1,
                ')' | ']' => nest = nest.saturating_sub(1),
                ';' if pending && nest == 0 && !c.trim_start().starts_with("#[") => pending = false,
                _ => {}
            }
        }
    }
    bad
}

#[test]
fn every_x86_intrinsic_is_behind_a_target_arch_cfg() {
    let x86_mods = x86_only_modules();
    assert!(x86_mods.iter().any(|m| m == "winograd"), "{x86_mods:?}");
    let mut bad = Vec::new();
    for p in sources() {
        let m = module_of(&p);
        let top = m.split("::").next().unwrap_or("").to_owned();
        if x86_mods.contains(&top) {
            continue;
        }
        bad.extend(ungated_x86(&p, &std::fs::read_to_string(&p).unwrap()));
    }
    assert!(
        bad.is_empty(),
        "x86-64 intrinsics without a target_arch cfg:\n{}",
        bad.join("\n")
    );
}

#[test]
fn every_unsafe_fn_has_a_safety_section() {
    let mut bad = Vec::new();
    for p in sources() {
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        for (i, l) in lines.iter().enumerate() {
            let t = l.trim_start();
            let is_unsafe_fn = ["unsafe fn ", "pub unsafe fn ", "pub(crate) unsafe fn "]
                .iter()
                .any(|p| t.starts_with(p));
            if !is_unsafe_fn {
                continue;
            }
            let mut j = i;
            let mut documented = false;
            while j > 0 {
                j -= 1;
                let d = lines[j].trim_start();
                if d.starts_with("///") || d.starts_with("#[") || d.starts_with("//") {
                    documented |= d.contains("# Safety");
                } else {
                    break;
                }
            }
            if !documented {
                bad.push(format!("{}:{}: {}", p.display(), i + 1, t));
            }
        }
    }
    assert!(
        bad.is_empty(),
        "unsafe fns without `# Safety`:\n{}",
        bad.join("\n")
    );
}
