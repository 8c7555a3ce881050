"""The structure facts of docs/architecture.md, read from the code so they cannot go stale: no import
circle between the modules of the project (imports inside functions included), and the floors
table is the code's own layering (each row exactly one floor above the highest row it imports),
with every module placed. `python tests/test_architecture.py` prints the floors the code has."""

from __future__ import annotations

import ast
import re
import sys
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("corl_bench", "cod", "corl_bench_baselines")
DOC = REPO / "docs" / "architecture.md"
#: The package's face: its public names, imported lazily by name (no import statement of the project).
FACE = "corl_bench/__init__.py"


def project_files() -> list[str]:
    """Every Python file of the three packages and the benchmark scripts, relative to the repo."""
    files = [p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")] + list((REPO / "benchmarks").glob("*.py"))
    return sorted(str(p.relative_to(REPO)) for p in files)


def _module_file(module: str) -> str | None:
    base = REPO / module.replace(".", "/")
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.exists():
            return str(cand.relative_to(REPO))
    return None


def imports_of(rel: str) -> set[str]:
    """The project files `rel` imports, at module level or inside functions, absolute or relative:
    `import a.b` and `from a.b import c` count as `a/b.py` (or `a/b/__init__.py`), and as `a/b/c.py`
    where `c` is a module."""
    package = rel.rsplit("/", 1)[0].replace("/", ".") if "/" in rel else ""
    out: set[str | None] = set()
    for node in ast.walk(ast.parse((REPO / rel).read_text(), filename=rel)):
        if isinstance(node, ast.Import):
            out |= {_module_file(a.name) for a in node.names if a.name.split(".")[0] in PACKAGES}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the file's package, one level up per dot after the first
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base]) if base else ".".join(parts)
            if base.split(".")[0] in PACKAGES:
                out |= {_module_file(f"{base}.{a.name}") or _module_file(base) for a in node.names}
    return {t for t in out if t is not None and t != rel}


def import_graph() -> dict[str, set[str]]:
    return {f: imports_of(f) for f in project_files()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected sets of more than one file (Tarjan): each is an import circle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def floors_table() -> dict[str, int]:
    """{entry: floor} of the floors table: files, or folders (ending in '/') standing for all their files."""
    table = DOC.read_text().split("## The floors, from the bottom up")[1]
    floors: dict[str, int] = {}
    for line in table.split("\n\n")[1].splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        for tok in re.findall(r"`([^`]+)`", cells[1]):
            key = tok if tok.startswith(("corl_bench/", "cod/", "corl_bench_baselines/", "benchmarks/")) \
                else "corl_bench/" + tok
            floors[key] = int(cells[0])
    return floors


def entry_of(rel: str, entries: dict[str, int]) -> str | None:
    """The table entry that places file `rel` (the file itself, or the deepest folder holding it)."""
    hits = [e for e in entries if rel == e or (e.endswith("/") and rel.startswith(e))]
    return max(hits, key=len) if hits else None


def code_floors(graph: dict[str, set[str]], entries: dict[str, int]) -> dict[str, int]:
    """The floor each table entry has in the code: 1 for an entry that imports no other entry, else
    one above the highest entry it imports (imports inside an entry, e.g. within a folder, do not
    count; the package's face is on no floor)."""
    deps: dict[str, set[str]] = defaultdict(set)
    for f, targets in graph.items():
        e = entry_of(f, entries)
        if e is None or f == FACE:
            continue
        deps[e] |= {t for t in (entry_of(t, entries) for t in targets if t != FACE) if t is not None and t != e}
    memo: dict[str, int] = {}

    def floor(e: str, seen: tuple[str, ...] = ()) -> int:
        if e in seen:
            raise AssertionError(f"the table's entries import each other: {' -> '.join((*seen, e))}")
        if e not in memo:
            memo[e] = 1 + max((floor(d, (*seen, e)) for d in deps[e]), default=0)
        return memo[e]

    return {e: floor(e) for e in entries}


def test_there_is_no_import_circle_not_even_through_a_function():
    found = circles(import_graph())
    assert not found, f"import circles (every import counted, inside functions too): {found}"


def test_the_floors_table_is_the_layering_the_code_has():
    """Every module is placed, and each row's floor is exactly one above the highest row it
    imports: the table says what the code is, neither more (an empty floor) nor less (an import up
    or sideways between rows)."""
    graph, entries = import_graph(), floors_table()
    unplaced = sorted(f for f in graph if f != FACE and entry_of(f, entries) is None)
    assert not unplaced, f"modules the floors table of docs/architecture.md does not place: {unplaced}"
    code = code_floors(graph, entries)
    wrong = {e: (entries[e], code[e]) for e in entries if entries[e] != code[e]}
    assert not wrong, f"docs/architecture.md floor (table, code) of each entry that disagrees: {wrong}"


def test_the_circle_finder_finds_a_circle_through_a_function():
    """The check above can fail: a function-level import back closes a circle it reports."""
    graph = {"a.py": {"b.py"}, "b.py": {"c.py"}, "c.py": {"a.py"}, "d.py": {"a.py"}}
    assert circles(graph) == [["a.py", "b.py", "c.py"]]
    source = "def f():\n    from corl_bench.suites import get_suite\n"
    tree = ast.parse(source)
    assert any(isinstance(n, ast.ImportFrom) and n.module == "corl_bench.suites" for n in ast.walk(tree))


if __name__ == "__main__":
    graph_, entries_ = import_graph(), floors_table()
    floors_ = code_floors(graph_, entries_)
    for floor_ in sorted(set(floors_.values())):
        print(floor_, " ".join(e for e in entries_ if floors_[e] == floor_))
    print("circles:", circles(graph_) or "none")
