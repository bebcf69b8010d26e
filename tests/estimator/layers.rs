//! The estimator stays free of async, HTTP and disk, as a check that fails the build's tests:
//! every file under `src/slam` is read as Rust tokens (comments and literals dropped), its `use`
//! trees expanded, and every path in it resolved. A path may name the estimator itself
//! (`crate::slam`, `super::…` inside it), `std`/`core` outside `fs`, `net`, `process` and `os`,
//! and of slamd's dependencies only the math and error crates in [`ALLOWED_CRATES`]; `async` and
//! `.await` may not appear. Lifting `src/slam` out into a crate of its own would then need no
//! change but its `Cargo.toml`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The dependencies the estimator may use: math, errors, (de)serialisable settings, seeded noise.
const ALLOWED_CRATES: &[&str] = &[
    "nalgebra",
    "thiserror",
    "serde",
    "rand",
    "rand_chacha",
    "rand_distr",
    "approx",
    "proptest",
];

/// Parts of the standard library that reach the disk, the network or other processes.
const FORBIDDEN_STD: &[&str] = &["fs", "net", "process", "os"];

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Ident(String),
    PathSep,
    Punct(char),
}

/// The tokens of `src` that matter for paths: identifiers, `::` and single punctuation;
/// comments, strings, chars and lifetimes dropped.
fn tokens(src: &str) -> Vec<Tok> {
    let s: Vec<char> = src.chars().collect();
    let (mut i, mut out) = (0, Vec::new());
    let at = |i: usize| s.get(i).copied().unwrap_or('\0');
    while i < s.len() {
        let c = s[i];
        if c == '/' && at(i + 1) == '/' {
            while i < s.len() && s[i] != '\n' {
                i += 1;
            }
        } else if c == '/' && at(i + 1) == '*' {
            let (mut depth, mut j) = (1, i + 2);
            while j < s.len() && depth > 0 {
                if s[j] == '/' && at(j + 1) == '*' {
                    depth += 1;
                    j += 1;
                } else if s[j] == '*' && at(j + 1) == '/' {
                    depth -= 1;
                    j += 1;
                }
                j += 1;
            }
            i = j;
        } else if let Some(end) = matches!(c, '"' | 'r' | 'b')
            .then(|| skip_string(&s, i))
            .flatten()
        {
            i = end;
        } else if c == '\'' {
            // A char literal ('x', '\n', '\u{..}') or a lifetime ('a), which is skipped alone.
            i += if at(i + 1) == '\\' {
                3 + s[i + 3..].iter().position(|&x| x == '\'').unwrap_or(0) + 1
            } else if at(i + 2) == '\'' {
                3
            } else {
                1
            };
        } else if c.is_alphabetic() || c == '_' {
            let start = i;
            while i < s.len() && (s[i].is_alphanumeric() || s[i] == '_') {
                i += 1;
            }
            out.push(Tok::Ident(s[start..i].iter().collect()));
        } else if c == ':' && at(i + 1) == ':' {
            out.push(Tok::PathSep);
            i += 2;
        } else {
            if !c.is_whitespace() {
                out.push(Tok::Punct(c));
            }
            i += 1;
        }
    }
    out
}

/// The index after the string literal starting at `i` (`"…"`, `b"…"`, `r#"…"#`, `br"…"`),
/// or `None` when `i` starts an identifier instead.
fn skip_string(s: &[char], mut i: usize) -> Option<usize> {
    if s[i] == 'b' {
        i += 1;
    }
    let raw = s.get(i) == Some(&'r');
    if raw {
        i += 1;
    }
    let hashes = s[i..].iter().take_while(|&&c| c == '#').count();
    i += hashes;
    if s.get(i) != Some(&'"') || (!raw && hashes > 0) {
        return None;
    }
    i += 1;
    while i < s.len() {
        if !raw && s[i] == '\\' {
            i += 2;
            continue;
        }
        if s[i] == '"'
            && s[i + 1..]
                .iter()
                .take(hashes)
                .filter(|&&c| c == '#')
                .count()
                == hashes
        {
            return Some(i + 1 + hashes);
        }
        i += 1;
    }
    Some(i)
}

/// Expands the use tree at `t[*i..]` under `prefix` into full paths; stops after the tree.
fn use_tree(t: &[Tok], i: &mut usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) {
    let mut path = prefix;
    loop {
        match t.get(*i) {
            Some(Tok::Ident(id)) if id == "as" => {
                *i += 2; // `as name`: the path is what counts.
                break;
            }
            Some(Tok::Ident(id)) => {
                path.push(id.clone());
                *i += 1;
            }
            Some(Tok::PathSep) => *i += 1,
            Some(Tok::Punct('{')) => {
                *i += 1;
                while !matches!(t.get(*i), Some(Tok::Punct('}')) | None) {
                    use_tree(t, i, path.clone(), out);
                    if t.get(*i) == Some(&Tok::Punct(',')) {
                        *i += 1;
                    }
                }
                *i += 1;
                return;
            }
            Some(Tok::Punct('*')) => *i += 1,
            _ => break,
        }
    }
    out.push(path);
}

/// A path and how many inline modules (`mod tests { … }`) deep it was written.
type Found = (Vec<String>, usize);

/// Every path in `src`: the expanded `use` trees and each `a::b::c` elsewhere.
fn paths(src: &str) -> (Vec<Found>, bool) {
    let t = tokens(src);
    let (mut found, mut asynchronous, mut i) = (Vec::new(), false, 0);
    // Brace depth, and the depths at which the inline modules open.
    let (mut depth, mut mods) = (0usize, Vec::<usize>::new());
    while i < t.len() {
        let mut out = Vec::new();
        match &t[i] {
            Tok::Punct('{') => {
                depth += 1;
                i += 1;
            }
            Tok::Punct('}') => {
                if mods.last() == Some(&depth) {
                    mods.pop();
                }
                depth = depth.saturating_sub(1);
                i += 1;
            }
            Tok::Ident(id)
                if id == "mod"
                    && matches!(t.get(i + 1), Some(Tok::Ident(_)))
                    && t.get(i + 2) == Some(&Tok::Punct('{')) =>
            {
                mods.push(depth + 1);
                i += 2;
            }
            Tok::Ident(id) if id == "async" || id == "await" => {
                asynchronous = true;
                i += 1;
            }
            Tok::Ident(id) if id == "use" => {
                i += 1;
                use_tree(&t, &mut i, Vec::new(), &mut out);
            }
            Tok::Ident(id)
                if id == "extern" && t.get(i + 1) == Some(&Tok::Ident("crate".into())) =>
            {
                if let Some(Tok::Ident(name)) = t.get(i + 2) {
                    out.push(vec![name.clone()]);
                }
                i += 3;
            }
            Tok::Ident(first) if i == 0 || t[i - 1] != Tok::PathSep => {
                let mut path = vec![first.clone()];
                let mut j = i + 1;
                while t.get(j) == Some(&Tok::PathSep) {
                    match t.get(j + 1) {
                        Some(Tok::Ident(next)) => path.push(next.clone()),
                        _ => break,
                    }
                    j += 2;
                }
                if path.len() > 1 {
                    out.push(path);
                }
                i = j.max(i + 1);
            }
            _ => i += 1,
        }
        found.extend(out.into_iter().map(|p| (p, mods.len())));
    }
    (found, asynchronous)
}

/// Why `path`, written `depth` modules below the crate root (`slam::filter` is 2), leaves
/// the estimator.
fn violation(path: &[String], depth: usize) -> Option<String> {
    let joined = path.join("::");
    let first = path.first()?.as_str();
    match first {
        "crate" => (path.get(1).map(String::as_str) != Some("slam"))
            .then(|| format!("{joined}: only crate::slam")),
        "super" => {
            let ups = path.iter().take_while(|s| *s == "super").count();
            (ups >= depth).then(|| format!("{joined}: leaves crate::slam"))
        }
        "std" | "core" | "alloc" => {
            let part = path.get(1).map(String::as_str).unwrap_or("");
            FORBIDDEN_STD
                .contains(&part)
                .then(|| format!("{joined}: std::{part} reaches outside"))
        }
        _ => (dependencies().contains(first) && !ALLOWED_CRATES.contains(&first))
            .then(|| format!("{joined}: the estimator may not use the `{first}` crate")),
    }
}

/// slamd's dependencies by crate name, from Cargo.toml (every table whose name ends in
/// `dependencies`).
fn dependencies() -> BTreeSet<&'static str> {
    static DEPS: std::sync::OnceLock<BTreeSet<String>> = std::sync::OnceLock::new();
    let deps = DEPS.get_or_init(|| {
        let toml = std::fs::read_to_string(root().join("Cargo.toml")).expect("Cargo.toml");
        let mut in_deps = false;
        let mut out = BTreeSet::new();
        for line in toml.lines().map(str::trim) {
            if line.starts_with('[') {
                in_deps = line.trim_end_matches(']').ends_with("dependencies");
            } else if let (true, Some((name, _))) = (in_deps, line.split_once('=')) {
                if !line.starts_with('#') {
                    out.insert(name.trim().replace('-', "_"));
                }
            }
        }
        out
    });
    deps.iter().map(String::as_str).collect()
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The module path of a file under src (`src/slam/filter.rs` → `slam::filter`).
fn module_of(file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(root().join("src")).expect("under src");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    let last = parts
        .pop()
        .expect("a file")
        .trim_end_matches(".rs")
        .to_string();
    if last != "mod" {
        parts.push(last);
    }
    parts
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read src/slam") {
        let p = entry.expect("entry").path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// What is wrong with the file `src` at module `module`.
fn check(src: &str, module: &[String]) -> Vec<String> {
    let (paths, asynchronous) = paths(src);
    let mut bad: Vec<String> = paths
        .iter()
        .filter_map(|(p, inline)| violation(p, module.len() + inline))
        .collect();
    if asynchronous {
        bad.push("async code".into());
    }
    bad
}

#[test]
fn the_estimator_uses_no_async_http_or_disk() {
    let mut files = Vec::new();
    rust_files(&root().join("src/slam"), &mut files);
    assert!(files.len() >= 5, "src/slam has its files");
    let (mut bad, mut seen) = (Vec::new(), 0);
    for f in &files {
        let src = std::fs::read_to_string(f).expect("read");
        seen += paths(&src).0.len();
        for why in check(&src, &module_of(f)) {
            bad.push(format!("{}: {why}", f.display()));
        }
    }
    assert!(seen > 200, "the scan sees the estimator's paths ({seen})");
    assert!(
        bad.is_empty(),
        "src/slam must stay free of async, HTTP and disk (tests/estimator/layers.rs):\n{}",
        bad.join("\n")
    );
}

#[test]
fn the_check_finds_what_it_looks_for() {
    let filter = ["slam".to_string(), "filter".to_string()];
    let bad = |src: &str| check(src, &filter);
    assert_eq!(bad("use std::{fs, collections::HashMap};").len(), 1);
    assert_eq!(
        bad("use std::{collections::{HashMap, BTreeMap as B}, f64::consts::PI};"),
        Vec::<String>::new()
    );
    assert_eq!(
        bad("fn f() { let _ = std::net::TcpStream::connect(\"x\"); }").len(),
        1
    );
    assert_eq!(bad("use tokio::sync::Mutex;").len(), 1);
    assert_eq!(bad("use ::reqwest as r;").len(), 1);
    assert_eq!(bad("use crate::sessions::Session;").len(), 1);
    assert_eq!(bad("use crate::{slam::Pose2, http::dto};").len(), 1);
    assert_eq!(bad("use super::super::server;").len(), 1);
    assert_eq!(
        bad("use super::geometry::Pose2; use crate::slam::wrap_angle;"),
        Vec::<String>::new()
    );
    assert_eq!(bad("async fn f() {}").len(), 1);
    assert_eq!(bad("fn f() { x.await; }").len(), 1);
    assert_eq!(bad("#[tokio::test] fn t() {}").len(), 1);
    // Comments, strings, chars and lifetimes say nothing.
    let quiet = "// use tokio;\n/* std::fs /* nested */ axum::x */ /// [`crate::sessions`]\n\
                 fn f<'a>(s: &'a str) -> char { let _ = \"std::fs::read\"; \
                 let _ = r#\"tokio::spawn \" \"#; let _ = b\"async\"; '\"' }";
    assert_eq!(bad(quiet), Vec::<String>::new());
    // Inside an inline module, `super` is that module's parent.
    assert_eq!(
        check("mod tests { use super::*; }", &["slam".to_string()]),
        Vec::<String>::new()
    );
    assert_eq!(
        check("mod a { fn f() {} } use super::x;", &["slam".to_string()]).len(),
        1
    );
    // Relative paths are checked against the file's place.
    assert_eq!(
        check("use super::sessions;", &["slam".to_string()]).len(),
        1
    );
    assert_eq!(
        check(
            "use super::super::state;",
            &["slam", "filter", "update"].map(String::from)
        ),
        Vec::<String>::new()
    );
}
