//! The shape of `src/`, read as a newcomer reads it: the top-level modules form layers, each
//! `crate::<module>` a file names (outside its tests) points down or sideways to a module of a
//! lower or equal layer, never up, and there is no import cycle between folders. Files stay at or
//! under 800 lines, functions at or under 100, and the files of a folder import each other
//! without a cycle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Layer of each top-level module, from the top (the CLI) down to the leaves.
const LAYERS: &[(&str, u32)] = &[
    ("cli", 9),
    ("experiment", 8),
    ("train", 7),
    ("eval", 7),
    ("strategy", 6),
    ("provenance", 6),
    ("model", 5),
    ("kernels", 4),
    ("teacher", 4),
    ("data", 3),
    ("voxel", 3),
    ("viz", 3),
    ("sim", 2),
    ("config", 1),
    ("lang", 1),
    ("device", 1),
    ("util", 1),
];

const MAX_LINES: usize = 800;

fn sources(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// (top-level module, the modules its files name) and each file's length.
fn graph() -> (BTreeMap<String, BTreeSet<String>>, Vec<(String, usize)>) {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut lengths = Vec::new();
    for f in files {
        let rel = f.strip_prefix(&src).unwrap().to_string_lossy().replace('\\', "/");
        let top = rel.split('/').next().unwrap().trim_end_matches(".rs").to_string();
        let text = std::fs::read_to_string(&f).unwrap();
        lengths.push((rel.clone(), text.lines().count()));
        // the file's own code: unit tests (after `#[cfg(test)]`, or a whole `*_tests.rs` file)
        // may reach anywhere
        let code = if rel.ends_with("_tests.rs") { "" } else { text.split("#[cfg(test)]").next().unwrap() };
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let name: String = rest.chars().take_while(|c| c.is_ascii_lowercase() || *c == '_').collect();
            if !name.is_empty() && name != top {
                edges.entry(top.clone()).or_default().insert(name);
            }
        }
        edges.entry(top).or_default();
    }
    (edges, lengths)
}

#[test]
fn modules_point_down_and_never_in_a_cycle() {
    let (edges, _) = graph();
    let layer: BTreeMap<&str, u32> = LAYERS.iter().copied().collect();
    let mut wrong = Vec::new();
    for (from, tos) in &edges {
        if matches!(from.as_str(), "lib" | "main") {
            continue;
        }
        let Some(&lf) = layer.get(from.as_str()) else {
            wrong.push(format!("{from}: a module with no layer (add it to LAYERS)"));
            continue;
        };
        for to in tos {
            match layer.get(to.as_str()) {
                None => wrong.push(format!("{from} -> {to}: a module with no layer")),
                Some(&lt) if lt > lf => wrong.push(format!("{from} (layer {lf}) -> {to} (layer {lt}): points up")),
                _ => {}
            }
        }
    }
    // same-layer arrows are allowed one way only: no cycle at all
    fn reaches(edges: &BTreeMap<String, BTreeSet<String>>, a: &str, b: &str, seen: &mut BTreeSet<String>) -> bool {
        a == b || edges.get(a).is_some_and(|ns| ns.iter().any(|n| seen.insert(n.clone()) && reaches(edges, n, b, seen)))
    }
    for (from, tos) in &edges {
        for to in tos {
            if reaches(&edges, to, from, &mut BTreeSet::new()) {
                wrong.push(format!("cycle: {from} -> {to} -> ... -> {from}"));
            }
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn files_stay_short() {
    let (_, lengths) = graph();
    let wrong: Vec<String> = lengths
        .iter()
        .filter(|(_, n)| *n > MAX_LINES)
        .map(|(f, n)| format!("src/{f}: {n} lines, at most {MAX_LINES}"))
        .collect();
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

/// Lines of each function of `code` (from its `fn` line to its closing brace), by brace
/// counting that skips string and char literals and comments: (first line, name, lines).
fn function_lengths(code: &str) -> Vec<(usize, String, usize)> {
    // the code with literals and comments blanked, so that only the program's braces count
    let mut clean = String::with_capacity(code.len());
    let b = code.as_bytes();
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if c == b'/' && b.get(i + 1) == Some(&b'/') {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
            continue;
        }
        if c == b'"' {
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    i += 1;
                } else if b[i] == b'\n' {
                    clean.push('\n');
                }
                i += 1;
            }
            i += 1;
            clean.push_str("\"\"");
            continue;
        }
        // a char literal ('x' or '\x'), not a lifetime
        if c == b'\'' {
            let end = if b.get(i + 1) == Some(&b'\\') { i + 3 } else { i + 2 };
            if b.get(end) == Some(&b'\'') {
                i = end + 1;
                clean.push_str("' '");
                continue;
            }
        }
        clean.push(c as char);
        i += 1;
    }
    let lines: Vec<&str> = clean.lines().collect();
    let mut out = Vec::new();
    for (n, line) in lines.iter().enumerate() {
        let mut t = line.trim_start();
        for q in ["pub(crate) ", "pub(super) ", "pub ", "const ", "unsafe ", "async ", "extern \"\" "] {
            t = t.strip_prefix(q).unwrap_or(t);
        }
        let Some(rest) = t.strip_prefix("fn ") else { continue };
        let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        // from the `fn` line: the first `{` opens the body (a `;` outside brackets first is a
        // declaration; `-> [f32; 4]` is not)
        let mut depth = 0i64;
        let mut brackets = 0i64;
        let mut opened = false;
        let mut end = None;
        'scan: for (k, l) in lines.iter().enumerate().skip(n) {
            for ch in l.chars() {
                match ch {
                    '(' | '[' if !opened => brackets += 1,
                    ')' | ']' if !opened => brackets -= 1,
                    ';' if !opened && brackets == 0 => break 'scan,
                    '{' => {
                        depth += 1;
                        opened = true;
                    }
                    '}' => {
                        depth -= 1;
                        if opened && depth == 0 {
                            end = Some(k);
                            break 'scan;
                        }
                    }
                    _ => {}
                }
            }
        }
        if let Some(e) = end {
            out.push((n + 1, name, e - n + 1));
        }
    }
    out
}

const MAX_FUNCTION_LINES: usize = 100;

#[test]
fn functions_stay_short() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    let mut wrong = Vec::new();
    let mut longest = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (line, name, n) in function_lengths(&text) {
            longest = longest.max(n);
            if n > MAX_FUNCTION_LINES {
                wrong.push(format!("{}:{line}: fn {name} is {n} lines, at most {MAX_FUNCTION_LINES}", f.display()));
            }
        }
    }
    assert!(longest > 20, "the scan found functions ({longest} lines at most)");
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn function_lengths_count_braces_of_code_only() {
    let code = "fn a() {\n    let s = \"}}}\";\n    let c = '}';\n    // }\n}\nfn b<'x>(y: &'x u8) -> [u8; 2] {\n    [*y; 2]\n}\ntrait T {\n    fn c(&self);\n}\n";
    let got: Vec<(String, usize)> = function_lengths(code).into_iter().map(|(_, n, l)| (n, l)).collect();
    assert_eq!(got, vec![("a".to_string(), 5), ("b".to_string(), 3)]);
}

/// Files of one folder import each other one way only: `super::x` and `crate::<folder>::x` name
/// a sibling file `x.rs` (or folder `x/`); `mod.rs` is the folder's own front and is left out.
#[test]
fn files_of_a_folder_import_each_other_without_a_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in &files {
        let name = f.file_stem().unwrap().to_string_lossy().to_string();
        if name == "mod" || name.ends_with("_tests") {
            continue;
        }
        let dir = f.parent().unwrap();
        let folder = dir.strip_prefix(&src).unwrap().to_string_lossy().replace('/', "::");
        let siblings: BTreeSet<String> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir() || p.extension().is_some_and(|x| x == "rs"))
            .map(|p| p.file_stem().unwrap().to_string_lossy().to_string())
            .filter(|s| s != "mod" && *s != name)
            .collect();
        let text = std::fs::read_to_string(f).unwrap();
        let code = text.split("#[cfg(test)]").next().unwrap();
        let mut named = BTreeSet::new();
        let mut prefixes = vec!["super::".to_string()];
        if !folder.is_empty() {
            prefixes.push(format!("crate::{folder}::"));
        }
        for prefix in &prefixes {
            let mut rest = code;
            while let Some(i) = rest.find(prefix.as_str()) {
                rest = &rest[i + prefix.len()..];
                if let Some(group) = rest.strip_prefix('{') {
                    let inner = &group[..group.find('}').unwrap_or(0)];
                    named.extend(inner.split(',').map(|x| x.trim().split("::").next().unwrap().to_string()));
                } else {
                    named.insert(rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect());
                }
            }
        }
        let me = format!("{}/{name}", dir.display());
        for n in named.into_iter().filter(|n| siblings.contains(n)) {
            edges.entry(me.clone()).or_default().insert(format!("{}/{n}", dir.display()));
        }
    }
    fn reaches(edges: &BTreeMap<String, BTreeSet<String>>, a: &str, b: &str, seen: &mut BTreeSet<String>) -> bool {
        a == b || edges.get(a).is_some_and(|ns| ns.iter().any(|n| seen.insert(n.clone()) && reaches(edges, n, b, seen)))
    }
    let mut wrong = Vec::new();
    for (from, tos) in &edges {
        for to in tos {
            if reaches(&edges, to, from, &mut BTreeSet::new()) {
                wrong.push(format!("file cycle: {from} -> {to} -> ... -> {from}"));
            }
        }
    }
    assert!(!edges.is_empty(), "the scan found imports between files");
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}
