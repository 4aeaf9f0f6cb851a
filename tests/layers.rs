//! The shape of `src/`, read as a newcomer reads it: the top-level modules form layers, each
//! `crate::<module>` a file names (outside its tests) points down or sideways to a module of a
//! lower or equal layer, never up, and there is no import cycle between folders. Files stay at or
//! under 800 lines.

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
    ("data", 3),
    ("voxel", 3),
    ("viz", 3),
    ("sim", 2),
    ("config", 1),
    ("lang", 1),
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
