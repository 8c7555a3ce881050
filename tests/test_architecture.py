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
                face = face_exports() if base == "corl_bench" else {}
                out |= {_module_file(f"{base}.{a.name}") or _module_file(face.get(a.name, base)) for a in node.names}
    if rel != FACE:   # the face's names resolve where they are used (`face_exports`)
        out |= named_imports(rel)
    return {t for t in out if t is not None and t != rel}


def face_exports() -> dict[str, str]:
    """{public name: module} of the package face's lazy export table: `from corl_bench import X`
    imports X's module (and nothing else) when X is used."""
    tree = ast.parse((REPO / FACE).read_text(), filename=FACE)
    for node in ast.walk(tree):
        if isinstance(node, ast.AnnAssign | ast.Assign) and isinstance(node.value, ast.Dict):
            return {k.value: v.value for k, v in zip(node.value.keys, node.value.values)
                    if isinstance(k, ast.Constant) and isinstance(v, ast.Constant)}
    return {}


def named_imports(rel: str) -> set[str | None]:
    """The project modules a file imports by name at run time (`importlib.import_module` of a
    computed name): those its string constants name as `a.b` or `a.b:attr` (the package face's
    export table, the built-in suites' targets); a file that imports by name must name its modules
    so, and the registry's entry points are the downstream packages' own declarations."""
    tree = ast.parse((REPO / rel).read_text(), filename=rel)
    if not any(isinstance(n, ast.Attribute) and n.attr == "import_module" for n in ast.walk(tree)):
        return set()
    out: set[str | None] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and re.fullmatch(r"(corl_bench|cod|corl_bench_baselines)(\.\w+)+(:\w+)?", node.value):
            out.add(_module_file(node.value.split(":")[0]))
    return out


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


#: Front ends: they may name algorithms (a default, help examples); the core may not.
FRONT_ENDS = ("corl_bench/harness/cli.py", "corl_bench/results/cli.py", "corl_bench/quickstart.py",
              "corl_bench/data_cli.py", "corl_bench/console.py")
#: Strings that are a registry name by coincidence: a SAC training record's fine-tune entry.
NOT_AN_ALGORITHM = {("corl_bench/collect/sac.py", "finetune"), ("corl_bench/data/cards.py", "finetune")}


def downstream_names() -> set[str]:
    """Every name the core must not use: the registered algorithms and plugins, the models' tags,
    the downstream packages, and the fields their configs add to the learner core's."""
    from corl_bench.algorithms import get_algorithm, list_algorithms, list_plugins

    names = set(list_algorithms()) | set(list_plugins()) | {"cod", "corl_bench_baselines"}
    for n in list_algorithms():
        names.add(get_algorithm(n).load().model)
    return {n for n in names if n}


def downstream_fields() -> set[str]:
    """The fields downstream configs have that not every learner's config has (CoD's `rehearsal`,
    a plugin's `memory_fraction`): the core reads none of them."""
    from corl_bench.algorithms import get_algorithm, get_plugin, list_algorithms, list_plugins

    learner = [set(getattr(get_algorithm(n).load().Config, "__dataclass_fields__", {})) for n in list_algorithms()
               if n not in list_plugins()]
    fields = set().union(*learner) - set.intersection(*learner)
    for n in list_plugins():
        fields |= set(getattr(get_plugin(n).load().Config, "__dataclass_fields__", {}))
    return fields


def _is_config(node: ast.expr) -> bool:
    """True for an expression that names a config (`config`, `cfg`, `self.config`, ...)."""
    name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""
    return name in ("cfg", "c") or name.endswith("config")


def names_in_code(rel: str, names: set[str], fields: set[str] = frozenset()) -> list[str]:
    """(line, what) of each identifier, attribute or string constant of `rel` that is one of
    `names` (docstrings excluded: prose may explain what sits above), and of each config attribute
    (`config.x`) or `getattr` of one of `fields`."""
    tree = ast.parse((REPO / rel).read_text(), filename=rel)
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            found = set(re.split(r"[\s,+:()'\"`=]+", node.value)) & names
            hits += [f"{node.lineno} {w!r}" for w in found if (rel, w) not in NOT_AN_ALGORITHM]
        elif isinstance(node, ast.Name) and node.id in names:
            hits.append(f"{node.lineno} {node.id}")
        elif isinstance(node, ast.Attribute) and (node.attr in names or node.attr in fields and _is_config(node.value)):
            hits.append(f"{node.lineno} .{node.attr}")
        elif isinstance(node, ast.Call) and getattr(node.func, "id", "") in ("getattr", "hasattr") \
                and len(node.args) > 1 and getattr(node.args[1], "value", None) in fields:
            hits.append(f"{node.lineno} getattr {node.args[1].value!r}")
    return hits


def test_the_core_names_nothing_above_it():
    """No module of `corl_bench/` but the front ends names an algorithm, a plugin, a model's tag,
    a downstream package or a field of a downstream config, in code or in strings: the defaults
    live in the CLI, model kinds are declared by the models, memory by each method."""
    names, fields = downstream_names(), downstream_fields()
    core = [f for f in project_files() if f.startswith("corl_bench/") and f not in FRONT_ENDS]
    offenders = {f: h for f in core if (h := names_in_code(f, names, fields))}
    assert not offenders, f"core modules naming what sits above them: {offenders}"


def test_the_names_check_catches_an_algorithm_named_in_the_core():
    """The check itself fails on a core module that names one (so the test above can fail)."""
    bad = REPO / "corl_bench" / "_names_probe.py"
    bad.write_text('DEFAULT = "finetune"\n\n\ndef f(algo):\n    return algo.config.rehearsal\n')
    try:
        hits = names_in_code("corl_bench/_names_probe.py", downstream_names(), downstream_fields())
    finally:
        bad.unlink()
    assert any("'finetune'" in h for h in hits) and any(".rehearsal" in h for h in hits), hits
