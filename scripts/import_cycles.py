#!/usr/bin/env python3
"""Lists import cycles between the library's source files (the `crate::` and `super::` paths
of each file, test modules and comments left out) and what `cpu/` imports from outside it.
Exit status 1 when there is a cycle. Usage: scripts/import_cycles.py (from the repository root)."""
import glob
import re
import sys

# Test-only files (declared under #[cfg(test)]) are left out.
files = [f for f in glob.glob("src/**/*.rs", recursive=True) if not f.endswith("_tests.rs")]


def module(f):
    parts = f[4:-3].split("/")
    if parts[-1] in ("mod", "lib"):
        parts = parts[:-1]
    return "::".join(parts)


mods = {module(f): f for f in files}
edges = {}
for m, f in mods.items():
    s = open(f).read()
    s = re.sub(r"#\[cfg\(test\)\]\s*mod tests \{.*", "", s, flags=re.S)
    s = "\n".join(l for l in s.split("\n") if not l.strip().startswith("//"))
    deps = set()
    for x in re.findall(r"crate::([a-z_]+(?:::[a-z_]+)*)", s):
        parts = x.split("::")
        for k in range(len(parts), 0, -1):
            cand = "::".join(parts[:k])
            if cand in mods:
                if cand != m:
                    deps.add(cand)
                break
    parent = "::".join(m.split("::")[:-1])
    for x in re.findall(r"\bsuper::([a-z_]+)", s):
        cand = f"{parent}::{x}" if parent else x
        if cand in mods and cand != m:
            deps.add(cand)
        elif parent in mods and parent != m:
            deps.add(parent)
    edges[m] = deps

index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]
sys.setrecursionlimit(10000)


def visit(v):
    index[v] = low[v] = counter[0]
    counter[0] += 1
    stack.append(v)
    on.add(v)
    for w in edges.get(v, ()):
        if w not in index:
            visit(w)
            low[v] = min(low[v], low[w])
        elif w in on:
            low[v] = min(low[v], index[w])
    if low[v] == index[v]:
        comp = []
        while True:
            w = stack.pop()
            on.discard(w)
            comp.append(w)
            if w == v:
                break
        if len(comp) > 1:
            cycles.append(sorted(comp))


for v in edges:
    if v not in index:
        visit(v)
for c in cycles:
    print("cycle:", " <-> ".join(c))
outside = sorted({d for m in edges if m.startswith("cpu") for d in edges[m] if not d.startswith("cpu")})
print("cpu/ imports from outside it:", ", ".join(outside))
sys.exit(1 if cycles else 0)
