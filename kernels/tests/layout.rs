//! The crate's layout rules, checked on its sources: no import cycle among its files, none
//! over 1,000 lines, every x86-64 intrinsic behind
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

/// The code of a file that the module graph counts: comments dropped, and an inline
/// `#[cfg(test)] mod tests { .. }` cut off (tests may reach anywhere).
fn graph_code(text: &str) -> String {
    let mut out = String::new();
    let lines: Vec<&str> = text.lines().collect();
    for (i, l) in lines.iter().enumerate() {
        if l.starts_with("#[cfg(test)]")
            && lines
                .get(i + 1)
                .is_some_and(|n| n.ends_with("mod tests {") && !n.starts_with(' '))
        {
            break;
        }
        out.push_str(code(l));
        out.push('\n');
    }
    out
}

/// Paths `a::b::c` following `prefix` (`crate::` or `super::`) in `code`.
fn paths_after<'a>(code: &'a str, prefix: &str) -> Vec<&'a str> {
    let mut v = Vec::new();
    let mut rest = code;
    while let Some(i) = rest.find(prefix) {
        let before = rest[..i].chars().last();
        let start = i + prefix.len();
        let tail = &rest[start..];
        let end = tail
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
            .unwrap_or(tail.len());
        if !before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_') {
            v.push(tail[..end].trim_end_matches(':'));
        }
        rest = &tail[end..];
    }
    v
}

/// The file-level module graph: for each source file's module, the other modules its
/// (non-test) code names through `crate::` or `super::` paths (resolved to the longest
/// module prefix that is a file of its own).
fn module_graph() -> std::collections::BTreeMap<String, std::collections::BTreeSet<String>> {
    let files = sources();
    let mods: std::collections::BTreeSet<String> = files.iter().map(|p| module_of(p)).collect();
    let resolve = |path: &str| -> Option<String> {
        let parts: Vec<&str> = path.split("::").filter(|s| !s.is_empty()).collect();
        (1..=parts.len())
            .rev()
            .map(|n| parts[..n].join("::"))
            .find(|m| mods.contains(m))
    };
    let mut g = std::collections::BTreeMap::new();
    for p in &files {
        let m = module_of(p);
        let code = graph_code(&std::fs::read_to_string(p).unwrap());
        // `super` of `a::b` (file a/b.rs or a/b/mod.rs) is `a`.
        let parent: Vec<&str> = m.split("::").filter(|s| !s.is_empty()).collect();
        let parent = parent[..parent.len().saturating_sub(1)].join("::");
        let mut deps = std::collections::BTreeSet::new();
        let mut add = |target: Option<String>| {
            if let Some(t) = target {
                // A module naming itself is no edge out (its parent is: a child file using
                // its `mod.rs`'s items depends on them).
                if t != m {
                    deps.insert(t);
                }
            }
        };
        for path in paths_after(&code, "crate::") {
            add(resolve(path));
        }
        for path in paths_after(&code, "self::") {
            add(resolve(&format!("{m}::{path}")));
        }
        // `use child::item;` in a `mod.rs` (or lib.rs): a path relative to the module.
        for l in code.lines() {
            let t = l.trim_start();
            let t = t
                .strip_prefix("pub(crate) use ")
                .or_else(|| t.strip_prefix("pub use "))
                .or_else(|| t.strip_prefix("use "));
            if let Some(first) = t.and_then(|t| t.split("::").next()) {
                let child = if m.is_empty() {
                    first.to_owned()
                } else {
                    format!("{m}::{first}")
                };
                if mods.contains(&child) {
                    add(Some(child));
                }
            }
        }
        for path in paths_after(&code, "super::") {
            let full = if parent.is_empty() {
                path.to_owned()
            } else {
                format!("{parent}::{path}")
            };
            add(resolve(&full));
        }
        g.insert(m, deps);
    }
    g
}

/// A cycle of the graph, if it has one (depth-first search).
fn find_cycle(
    g: &std::collections::BTreeMap<String, std::collections::BTreeSet<String>>,
) -> Option<Vec<String>> {
    fn visit(
        v: &str,
        g: &std::collections::BTreeMap<String, std::collections::BTreeSet<String>>,
        state: &mut std::collections::BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(v.to_owned(), 1);
        stack.push(v.to_owned());
        for w in g.get(v).into_iter().flatten() {
            match state.get(w.as_str()).copied().unwrap_or(0) {
                1 => {
                    let i = stack.iter().position(|s| s == w).unwrap();
                    let mut c = stack[i..].to_vec();
                    c.push(w.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(w, g, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(v.to_owned(), 2);
        None
    }
    let mut state = std::collections::BTreeMap::new();
    for v in g.keys() {
        if state.get(v.as_str()).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(v, g, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

/// No import cycle among the crate's files: the leaf modules (geometry, row copies, im2col,
/// the gemm micro-kernels) sit below the algorithm modules, the planner above them and the
/// public convolution calls (`conv`) on top. Prints the graph.
#[test]
fn the_module_graph_has_no_cycle() {
    use std::io::Write;
    let g = module_graph();
    let mut text = String::new();
    for (m, deps) in &g {
        let deps: Vec<&str> = deps.iter().map(String::as_str).collect();
        text += &format!(
            "MODULES: {} -> {}\n",
            if m.is_empty() { "lib" } else { m },
            deps.join(" ")
        );
    }
    let _ = std::io::stderr().lock().write_all(text.as_bytes());
    // The graph sees the edges that matter.
    assert!(
        g["conv"].contains("plan") && g["conv"].contains("conv::forward"),
        "{text}"
    );
    assert!(g["winograd::forward"].contains("winograd"), "{text}");
    assert!(g["plan"].contains("conv::forward"), "{text}");
    let cycle = find_cycle(&g);
    assert!(
        cycle.is_none(),
        "import cycle: {}",
        cycle.unwrap().join(" -> ")
    );
}

/// A cycle is found where there is one (the check can fail).
#[test]
fn the_cycle_check_finds_a_cycle() {
    let mut g = std::collections::BTreeMap::new();
    let set = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
    g.insert("a".to_owned(), set(&["b"]));
    g.insert("b".to_owned(), set(&["c"]));
    g.insert("c".to_owned(), set(&["a"]));
    assert_eq!(find_cycle(&g).map(|c| c.len()), Some(4));
    g.insert("c".to_owned(), set(&[]));
    assert_eq!(find_cycle(&g), None);
}

/// No source file is over 1,000 lines.
#[test]
fn no_file_is_over_1000_lines() {
    let long: Vec<String> = sources()
        .iter()
        .filter_map(|p| {
            let n = std::fs::read_to_string(p).unwrap().lines().count();
            (n > 1000).then(|| format!("{}: {n} lines", p.display()))
        })
        .collect();
    assert!(long.is_empty(), "{}", long.join("\n"));
}
