#!/usr/bin/env python3
"""Fails if two modules of a crate import each other, directly or through others.

For every crate root given (default: all of the workspace's lib.rs / main.rs), the module tree is
read by following `mod NAME;` declarations (and `#[path = "..."]`), and every path that names a
module of the same crate is an edge: `crate::a::b`, `super::x`, `self::x`, and in `use`
declarations also a first segment that is a child module (`use device::GpuContext;`). A path is
resolved to the longest prefix that is a module, so `crate::Foo` (an item re-exported by the root)
is an edge to the root, which imports every module it re-exports: importing through the root is a
cycle too. `mod` declarations themselves are not imports. Inline test modules (`mod tests { .. }`)
belong to their file. Cycles are found as strongly connected components of more than one module.
Any import of the crate root itself (`crate::Item`) is reported too: roots declare and
re-export, and nothing imports through them.

Folders too: for every depth d, each module is taken as its ancestor of depth d (`learn::data::
frames` as `learn` at depth 1), and the graph of those must have no cycle either, so that the
folders of a crate (`agent/src/learn/`, `agent/src/run/`, ...) import one another one way even
when no two files do.

Usage: scripts/check-module-cycles.py [ROOT.rs ...]
"""
from __future__ import annotations

import pathlib
import re
import sys

REPO = pathlib.Path(__file__).resolve().parent.parent
DEFAULT_ROOTS = [
    "env-server/core/src/lib.rs",
    "env-server/client/src/lib.rs",
    "env-server/src/lib.rs",
    "env-server/src/main.rs",
    "proto/src/lib.rs",
    "agent/src/lib.rs",
    "agent/src/main.rs",
]

# `mod NAME;` with the attributes before it (a `#[path]` among them names the file).
MOD_DECL = re.compile(r'((?:^[ \t]*#\[[^\]]*\][ \t]*\n)*)^[ \t]*(?:pub(?:\([^)]*\))?\s+)?mod\s+(\w+)\s*;', re.M)
PATH_ATTR = re.compile(r'#\[path\s*=\s*"([^"]+)"\]')


def strip(text: str) -> str:
    """Removes comments and the contents of string and char literals (keeps line structure)."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            chunk = text[i : (n if j < 0 else j + 2)]
            out.append("\n" * chunk.count("\n"))
            i = n if j < 0 else j + 2
        elif c == '"' or (c == "r" and re.match(r'r#*"', text[i:]) and (i == 0 or not text[i - 1].isalnum())):
            if c == "r":
                m = re.match(r'r(#*)"', text[i:])
                end = '"' + m.group(1)
                j = text.find(end, i + len(m.group(0)))
                chunk = text[i : (n if j < 0 else j + len(end))]
                i = n if j < 0 else j + len(end)
            else:
                j = i + 1
                while j < n and text[j] != '"':
                    j += 2 if text[j] == "\\" else 1
                chunk = text[i : j + 1]
                i = j + 1
            out.append('""' + "\n" * chunk.count("\n"))
        elif c == "'" and re.match(r"'(\\.|[^\\'])'", text[i:]):
            m = re.match(r"'(\\.|[^\\'])'", text[i:])
            out.append("' '")
            i += len(m.group(0))
        else:
            out.append(c)
            i += 1
    return "".join(out)


class Crate:
    def __init__(self, root: pathlib.Path):
        self.root = root
        self.files: dict[tuple[str, ...], pathlib.Path] = {}
        self.texts: dict[tuple[str, ...], str] = {}
        self._walk((), root, is_mod_rs=True)

    def _walk(self, module: tuple[str, ...], path: pathlib.Path, is_mod_rs: bool) -> None:
        self.files[module] = path
        text = strip(path.read_text())
        self.texts[module] = text
        directory = path.parent if is_mod_rs else path.parent / path.stem
        # Inline modules (`pub mod v1 { include!(..) }`) are modules too: a path into one is not
        # an import of its parent. Their imports stay with the file (see `_imports`).
        for name in re.findall(r"^[ \t]*(?:pub(?:\([^)]*\))?\s+)?mod\s+(\w+)\s*\{", text, re.M):
            if name != "tests":
                self.files.setdefault(module + (name,), path)
                self.texts.setdefault(module + (name,), "")
        for attrs, name in MOD_DECL.findall(text):
            explicit = PATH_ATTR.search(attrs)
            if explicit:
                candidates = [(path.parent / explicit.group(1), explicit.group(1).endswith("mod.rs"))]
            else:
                candidates = [(directory / f"{name}.rs", False), (directory / name / "mod.rs", True)]
            for candidate, mod_rs in candidates:
                if candidate.exists():
                    # A second `#[cfg]` alternative of the same module gets a node of its own
                    # (its imports are checked; paths resolve to the first).
                    key = module + (name,)
                    if key in self.files:
                        key = module + (f"{name}@{candidate.name}",)
                    self._walk(key, candidate, is_mod_rs=mod_rs)
                    break

    def resolve(self, segments: tuple[str, ...]) -> tuple[str, ...]:
        """The longest prefix of `segments` that is a module of this crate."""
        for k in range(len(segments), -1, -1):
            if segments[:k] in self.files:
                return segments[:k]
        return ()

    def edges(self) -> dict[tuple[str, ...], set[tuple[str, ...]]]:
        graph: dict[tuple[str, ...], set[tuple[str, ...]]] = {m: set() for m in self.files}
        for module, text in self.texts.items():
            for target in self._imports(module, text):
                if target != module:
                    graph[module].add(target)
        return graph

    def _imports(self, module: tuple[str, ...], text: str):
        # Inline modules (`mod tests {`) shift `super::`/`self::`, but stay in this file's node.
        inline: list[tuple[str, int]] = []
        depth = 0
        for line in text.split("\n"):
            scope = module + tuple(name for name, _ in inline)
            for m in re.finditer(r"\b(crate|super|self)((?:::\w+)+)", line):
                head, rest = m.group(1), [s for s in m.group(2).split("::") if s]
                if head == "crate":
                    base: tuple[str, ...] = ()
                elif head == "self":
                    base = scope
                else:
                    base, parts = scope[:-1], rest
                    while parts and parts[0] == "super":
                        base, parts = base[:-1], parts[1:]
                    rest = parts
                yield self._file_node(self.resolve(base + tuple(rest)), module)
            use = re.match(r"\s*(?:pub(?:\([^)]*\))?\s+)?use\s+(\w+)", line)
            if use and use.group(1) not in ("crate", "super", "self", "std", "core", "alloc"):
                child = scope + (use.group(1),)
                if child in self.files:
                    yield child
            # `use crate::{a, b::c}` groups: resolve each member under the group's prefix.
            for g in re.finditer(r"\b(crate|super|self)((?:::\w+)*)::\{([^}]*)\}", line):
                head, prefix, members = g.group(1), [s for s in g.group(2).split("::") if s], g.group(3)
                base = () if head == "crate" else scope if head == "self" else scope[:-1]
                for member in members.split(","):
                    seg = [s for s in member.strip().split("::") if s and s not in ("*", "{")]
                    if seg:
                        yield self._file_node(self.resolve(base + tuple(prefix) + (seg[0].split()[0],)), module)
            opened = re.match(r"\s*(?:pub(?:\([^)]*\))?\s+)?mod\s+(\w+)\s*\{", line)
            if opened:
                inline.append((opened.group(1), depth))
            depth += line.count("{") - line.count("}")
            while inline and depth <= inline[-1][1]:
                inline.pop()

    def _file_node(self, target: tuple[str, ...], module: tuple[str, ...]) -> tuple[str, ...]:
        return target


def cycles(graph: dict[tuple[str, ...], set[tuple[str, ...]]]) -> list[list[tuple[str, ...]]]:
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def collapse(graph: dict[tuple[str, ...], set[tuple[str, ...]]], depth: int) -> dict[tuple[str, ...], set[tuple[str, ...]]]:
    """The graph with every module replaced by its ancestor of `depth` segments (a shallower
    module stays itself); edges inside one such folder are dropped."""
    out: dict[tuple[str, ...], set[tuple[str, ...]]] = {}
    for module, targets in graph.items():
        node = out.setdefault(module[:depth], set())
        for t in targets:
            if t[:depth] != module[:depth]:
                node.add(t[:depth])
    for targets in list(out.values()):
        for t in targets:
            out.setdefault(t, set())
    return out


def name(module: tuple[str, ...]) -> str:
    return "::".join(("crate",) + module)


def main(argv: list[str]) -> int:
    roots = [pathlib.Path(a) for a in argv] or [REPO / r for r in DEFAULT_ROOTS]
    failed = False
    for root in roots:
        if not root.exists():
            continue
        crate = Crate(root)
        graph = crate.edges()
        found = cycles(graph)
        for depth in range(1, max(map(len, graph), default=0)):
            for component in cycles(collapse(graph, depth)):
                failed = True
                rel = root.relative_to(REPO) if root.is_relative_to(REPO) else root
                print(f"{rel}: the folders {', '.join(name(m) for m in component)} import each other")
                for a in component:
                    for b in component:
                        via = sorted(f"{name(m)} -> {name(t)}" for m, ts in graph.items() for t in ts
                                     if a != b and m[:depth] == a and t[:depth] == b)
                        if via:
                            print(f"    {name(a)} imports {name(b)}: {'; '.join(via[:4])}")
        rel = root.relative_to(REPO) if root.is_relative_to(REPO) else root
        through_root = sorted(name(m) for m, targets in graph.items() if m != () and () in targets)
        if through_root:
            failed = True
            print(f"{rel}: modules importing through the crate root (import from the defining module): "
                  + ", ".join(through_root))
        if found:
            failed = True
            for component in found:
                print(f"{rel}: import cycle between {', '.join(name(m) for m in component)}")
                for m in component:
                    inside = sorted(name(t) for t in graph[m] if t in component)
                    print(f"    {name(m)} ({crate.files[m].relative_to(REPO)}) imports {', '.join(inside)}")
        else:
            print(f"{rel}: {len(graph)} modules, {sum(len(e) for e in graph.values())} import edges, no cycle")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
