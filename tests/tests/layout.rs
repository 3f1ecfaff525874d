//! The workspace's layout rules (docs/DESIGN.md §9), checked on the sources themselves:
//! - inside each crate no file imports a file that imports it (no strongly connected group of
//!   files in the import graph; a `mod.rs` re-exporting a child counts as importing it, so a
//!   child that imports through its parent's re-exports closes a cycle);
//! - library files stay under 800 lines;
//! - the runner, the Python binding and the candle-free core and convolution kernels never
//!   depend on candle or on the crates built on it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Longest library file allowed (docs/DESIGN.md §9).
const MAX_FILE_LINES: usize = 800;

/// The source folders of the workspace's crates, relative to the repository root.
const CRATES: &[&str] = &[
    "src/core/src",
    "src/conv/src",
    "src/kernels/src",
    "export/src",
    "src/nn/src",
    "src/train/src",
    "src/cli/src",
    "runner/src",
    "python/src",
    "tests/src",
];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// `a::b` for `src/a/b.rs` or `src/a/b/mod.rs`; "" for the crate root.
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("mod" | "lib" | "main")
    ) {
        parts.pop();
    }
    parts.join("::")
}

/// The code without line comments and without a trailing `#[cfg(test)] mod tests { .. }`.
fn code_of(text: &str) -> String {
    let body = match text.find("#[cfg(test)]\nmod tests {") {
        Some(i) => &text[..i],
        None => text,
    };
    body.lines()
        .map(|l| match l.find("//") {
            Some(i) => &l[..i],
            None => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn ident_at(s: &[u8], mut i: usize) -> (String, usize) {
    let start = i;
    while i < s.len() && (s[i].is_ascii_alphanumeric() || s[i] == b'_') {
        i += 1;
    }
    (String::from_utf8_lossy(&s[start..i]).into_owned(), i)
}

/// Every path written after `crate::` or `super::` (the keyword resolved against `module`,
/// braces expanded one level), as segment lists from the crate root.
fn paths_in(code: &str, module: &str) -> Vec<Vec<String>> {
    let s = code.as_bytes();
    let mut out = Vec::new();
    let here: Vec<String> = module
        .split("::")
        .filter(|p| !p.is_empty())
        .map(String::from)
        .collect();
    let mut i = 0;
    while i < s.len() {
        let boundary = i == 0 || !(s[i - 1].is_ascii_alphanumeric() || s[i - 1] == b'_');
        let (base, skip) = if boundary && code[i..].starts_with("crate::") {
            (Vec::new(), 7)
        } else if boundary && code[i..].starts_with("super::") {
            // `super` of a file module is its folder's module; of a mod.rs, the parent's
            let mut b = here.clone();
            b.pop();
            (b, 7)
        } else {
            i += 1;
            continue;
        };
        i += skip;
        let mut prefix = base;
        loop {
            if i < s.len() && s[i] == b'{' {
                let end = code[i..].find('}').map_or(s.len(), |e| i + e);
                for item in code[i + 1..end].split(',') {
                    let mut p = prefix.clone();
                    p.extend(
                        item.trim()
                            .split("::")
                            .map(|x| x.trim().to_string())
                            .filter(|x| !x.is_empty()),
                    );
                    out.push(p);
                }
                i = end;
                break;
            }
            let (id, j) = ident_at(s, i);
            if id.is_empty() {
                out.push(prefix);
                break;
            }
            prefix.push(id);
            i = j;
            if code[i..].starts_with("::") {
                i += 2;
            } else {
                out.push(prefix);
                break;
            }
        }
    }
    out
}

/// The longest prefix of `path` that names a module of the crate.
fn resolve(path: &[String], modules: &BTreeSet<String>) -> Option<String> {
    (1..=path.len())
        .rev()
        .map(|n| path[..n].join("::"))
        .find(|m| modules.contains(m))
}

/// The file-level import graph of one crate.
fn graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeSet<String> = files.iter().map(|f| module_of(src, f)).collect();
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let m = module_of(src, f);
        let name = f.file_name().unwrap().to_string_lossy();
        let dir_module = matches!(name.as_ref(), "mod.rs" | "lib.rs" | "main.rs");
        let code = code_of(&std::fs::read_to_string(f).unwrap());
        let mut to = BTreeSet::new();
        for p in paths_in(&code, &m) {
            if let Some(t) = resolve(&p, &modules) {
                if t != m && !t.is_empty() {
                    to.insert(t);
                }
            }
        }
        if dir_module {
            for line in code.lines() {
                let l = line.trim_start();
                let rest = l
                    .strip_prefix("pub use ")
                    .or_else(|| l.strip_prefix("pub(crate) use "));
                if let Some(rest) = rest {
                    let rest = rest.strip_prefix("self::").unwrap_or(rest);
                    let (child, _) = ident_at(rest.as_bytes(), 0);
                    let full = if m.is_empty() {
                        child
                    } else {
                        format!("{m}::{child}")
                    };
                    if modules.contains(&full) {
                        to.insert(full);
                    }
                }
            }
        }
        edges.insert(m, to);
    }
    edges
}

/// Strongly connected groups of more than one module (Tarjan).
fn cycles(edges: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    struct St<'a> {
        edges: &'a BTreeMap<String, BTreeSet<String>>,
        index: BTreeMap<&'a str, usize>,
        low: BTreeMap<&'a str, usize>,
        stack: Vec<&'a str>,
        on: BTreeSet<&'a str>,
        next: usize,
        found: Vec<Vec<String>>,
    }
    fn visit<'a>(st: &mut St<'a>, v: &'a str) {
        st.index.insert(v, st.next);
        st.low.insert(v, st.next);
        st.next += 1;
        st.stack.push(v);
        st.on.insert(v);
        let edges = st.edges;
        for w in edges.get(v).into_iter().flatten() {
            let w = w.as_str();
            if !st.index.contains_key(w) {
                visit(st, w);
                let lw = st.low[w];
                let lv = st.low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if st.on.contains(w) {
                let iw = st.index[w];
                let lv = st.low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if st.low[v] == st.index[v] {
            let mut group = Vec::new();
            loop {
                let w = st.stack.pop().unwrap();
                st.on.remove(w);
                group.push(w.to_string());
                if w == v {
                    break;
                }
            }
            if group.len() > 1 {
                group.sort();
                st.found.push(group);
            }
        }
    }
    let mut st = St {
        edges,
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        next: 0,
        found: Vec::new(),
    };
    for v in edges.keys() {
        if !st.index.contains_key(v.as_str()) {
            visit(&mut st, v);
        }
    }
    st.found
}

#[test]
fn the_checker_finds_a_cycle_through_a_parent_reexport() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    std::fs::create_dir_all(src.join("loss")).unwrap();
    std::fs::write(src.join("lib.rs"), "pub mod loss;\n").unwrap();
    std::fs::write(
        src.join("loss/mod.rs"),
        "mod a;\nmod b;\npub use a::A;\npub use b::B;\n",
    )
    .unwrap();
    std::fs::write(src.join("loss/a.rs"), "pub struct A;\n").unwrap();
    // b imports A through the parent, which re-exports b: a cycle
    std::fs::write(
        src.join("loss/b.rs"),
        "use crate::loss::A;\npub struct B(A);\n",
    )
    .unwrap();
    assert_eq!(
        cycles(&graph(src)),
        vec![vec!["loss".to_string(), "loss::b".to_string()]]
    );
    // importing the sibling by its own path is fine
    std::fs::write(
        src.join("loss/b.rs"),
        "use super::a::A;\npub struct B(A);\n",
    )
    .unwrap();
    assert!(cycles(&graph(src)).is_empty());
}

#[test]
fn no_crate_has_an_import_cycle_between_files() {
    let root = root();
    let mut bad = Vec::new();
    for c in CRATES {
        for group in cycles(&graph(&root.join(c))) {
            bad.push(format!("{c}: {}", group.join(" <-> ")));
        }
    }
    assert!(bad.is_empty(), "import cycles:\n{}", bad.join("\n"));
}

#[test]
fn library_files_stay_under_the_line_limit() {
    let root = root();
    let mut long = Vec::new();
    for c in CRATES {
        let mut files = Vec::new();
        rust_files(&root.join(c), &mut files);
        for f in files {
            let n = std::fs::read_to_string(&f).unwrap().lines().count();
            if n > MAX_FILE_LINES {
                long.push(format!("{} ({n} lines)", f.display()));
            }
        }
    }
    assert!(
        long.is_empty(),
        "files over {MAX_FILE_LINES} lines: {long:?}"
    );
}

/// The names in a manifest's `[dependencies]` table.
fn dependencies(manifest: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(manifest).unwrap();
    let mut in_deps = false;
    let mut names = Vec::new();
    for line in text.lines().map(str::trim) {
        if line.starts_with('[') {
            in_deps = line == "[dependencies]" || line.ends_with(".dependencies]");
            continue;
        }
        if in_deps && !line.is_empty() && !line.starts_with('#') {
            let name = line.split(['=', '.', ' ']).next().unwrap().trim();
            names.push(name.to_string());
        }
    }
    names
}

#[test]
fn the_runner_and_the_core_never_depend_on_candle() {
    let root = root();
    let candle_side = [
        "candle-core",
        "candle-nn",
        "candle-onnx",
        "cbem-kernels",
        "cbem-export",
        "cbem-nn",
        "cbem-train",
        "cbem",
    ];
    for krate in ["runner", "src/core", "src/conv", "python"] {
        let deps = dependencies(&root.join(krate).join("Cargo.toml"));
        assert!(!deps.is_empty(), "{krate}: no dependencies parsed");
        let bad: Vec<_> = deps
            .iter()
            .filter(|d| candle_side.contains(&d.as_str()))
            .collect();
        assert!(bad.is_empty(), "{krate} depends on {bad:?}");
    }
    // and the runner's only project dependencies are the core and the convolution kernels
    let runner = dependencies(&root.join("runner/Cargo.toml"));
    let project: Vec<_> = runner.iter().filter(|d| d.starts_with("cbem")).collect();
    assert_eq!(project, ["cbem-core", "cbem-conv"]);
    let conv = dependencies(&root.join("src/conv/Cargo.toml"));
    assert!(
        !conv.iter().any(|d| d.starts_with("cbem")),
        "cbem-conv depends on {conv:?}"
    );
}
