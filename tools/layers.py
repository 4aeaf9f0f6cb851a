#!/usr/bin/env python3
"""Folder-level imports of src/: every `crate::<module>` a file outside tests names, the graph of
top-level modules, and its cycles. Exit 1 if there is a cycle (tests/layers.rs does the same check
in Rust for CI)."""
import collections, os, re, sys

edges = collections.defaultdict(set)
files = collections.defaultdict(set)
for root, _, fs in os.walk("src"):
    for f in fs:
        if not f.endswith(".rs"):
            continue
        p = os.path.join(root, f)
        rel = os.path.relpath(p, "src")
        top = rel.split("/")[0].removesuffix(".rs")
        body = "" if f.endswith("_tests.rs") else open(p).read().split("#[cfg(test)]")[0]
        for m in re.finditer(r"crate::([a-z_]+)", body):
            if m.group(1) != top:
                edges[top].add(m.group(1))
                files[(top, m.group(1))].add(rel)

def reaches(a, b, seen):
    if a == b:
        return True
    for n in edges[a] - seen:
        seen.add(n)
        if reaches(n, b, seen):
            return True
    return False

for a in sorted(edges):
    print(a, "->", ", ".join(sorted(edges[a])))
cycles = [(a, b) for a in sorted(edges) for b in sorted(edges[a]) if reaches(b, a, set())]
for a, b in cycles:
    print("cycle:", a, "->", b, "in", ", ".join(sorted(files[(a, b)])))
sys.exit(1 if cycles else 0)
