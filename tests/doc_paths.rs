//! Docs and module comments point at files that exist: every repository path named in
//! README.md, docs/*.md and the `//!` / `///` comments of the crates' sources (a path that
//! starts with one of the repository's top-level folders) is checked.

use std::path::{Path, PathBuf};

const TOP: [&str; 11] = [
    "src/",
    "train/",
    "datasets/",
    "tests/",
    "scripts/",
    "benches/",
    "examples/",
    "results/",
    "docs/",
    "fuzz/",
    ".ci/",
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The repository paths named in `text`.
fn paths(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let bytes = text.as_bytes();
    for top in TOP {
        let mut from = 0;
        while let Some(at) = text[from..].find(top) {
            let start = from + at;
            from = start + top.len();
            // A path starts a word: not `foo/src/...` nor `../shared/...`.
            if start > 0 {
                let prev = bytes[start - 1] as char;
                if prev.is_alphanumeric() || matches!(prev, '/' | '.' | '_' | '-') {
                    continue;
                }
            }
            let end = text[start..]
                .find(|c: char| !(c.is_alphanumeric() || matches!(c, '/' | '.' | '_' | '-')))
                .map_or(text.len(), |e| start + e);
            let p = text[start..end].trim_end_matches(['.', ',']);
            out.push(p.to_string());
        }
    }
    out
}

/// A path written as a pattern or a placeholder, not a file (`results/X/best`, `*.toml`).
fn is_pattern(p: &str) -> bool {
    p.split('/')
        .any(|part| part.chars().all(|c| c.is_ascii_uppercase() || c == '_') && !part.is_empty())
        || p.ends_with('-')
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd {
        let p = e.unwrap().path();
        if p.is_dir() && !p.ends_with("target") {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn every_path_named_in_docs_and_module_comments_exists() {
    let root = root();
    let mut files: Vec<(PathBuf, String)> = Vec::new();
    let mut docs = vec![root.join("README.md")];
    for e in std::fs::read_dir(root.join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            docs.push(p);
        }
    }
    for d in docs {
        let text = std::fs::read_to_string(&d).unwrap();
        files.push((d, text));
    }
    let mut rs = Vec::new();
    for dir in ["src", "train/src", "datasets/src"] {
        sources(&root.join(dir), &mut rs);
    }
    for f in rs {
        let comments: String = std::fs::read_to_string(&f)
            .unwrap()
            .lines()
            .map(str::trim_start)
            .filter(|l| l.starts_with("//!") || l.starts_with("///"))
            .collect::<Vec<_>>()
            .join("\n");
        files.push((f, comments));
    }
    let mut missing = Vec::new();
    let mut checked = 0;
    for (file, text) in &files {
        for p in paths(text) {
            if is_pattern(&p) {
                continue;
            }
            checked += 1;
            if !root.join(&p).exists() {
                missing.push(format!(
                    "{}: {p}",
                    file.strip_prefix(&root).unwrap().display()
                ));
            }
        }
    }
    // File names with a module path, `parameterization/discrete.rs` or `dropout.rs`: some
    // source file of the repository ends with it.
    let mut all = Vec::new();
    for dir in [
        "src", "train", "datasets", "tests", "benches", "examples", "fuzz",
    ] {
        sources(&root.join(dir), &mut all);
    }
    let all: Vec<String> = all
        .iter()
        .map(|p| format!("/{}", p.strip_prefix(&root).unwrap().display()))
        .collect();
    for (file, text) in &files {
        for w in text.split(|c: char| !(c.is_alphanumeric() || matches!(c, '/' | '.' | '_' | '-')))
        {
            let w = w.trim_start_matches("./");
            if !w.ends_with(".rs") || w.starts_with('.') || TOP.iter().any(|t| w.starts_with(t)) {
                continue;
            }
            checked += 1;
            if !all.iter().any(|p| p.ends_with(&format!("/{w}"))) {
                missing.push(format!(
                    "{}: {w}",
                    file.strip_prefix(&root).unwrap().display()
                ));
            }
        }
    }
    missing.sort();
    missing.dedup();
    assert!(
        missing.is_empty(),
        "{} paths that do not exist:\n{}",
        missing.len(),
        missing.join("\n")
    );
    assert!(checked > 100, "only {checked} paths checked");
}
