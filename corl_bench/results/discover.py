"""Finding run directories below paths, and telling single-task reference runs apart."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from corl_bench.results.store import CONFIG_FILE, MATRIX_FILE, RunFormatError

#: Folder name under which single-task reference runs live (`corl-run --reference` writes <out>/reference/).
REFERENCE_DIR = "reference"


def find_runs(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Run directories among `paths` (one path, str or Path, or several): each path that holds
    config.json, or every directory below it that does. Sorted, without duplicates. Raises
    FileNotFoundError / RunFormatError with what is expected when a path does not exist or holds no run."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]  # one path, not the characters of its name
    found: dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist")
        if not p.is_dir():
            raise RunFormatError(f"{p} is not a directory (pass run directories or folders holding them)")
        if (p / CONFIG_FILE).is_file():
            found[p.resolve()] = None
            continue
        below = sorted(c.parent.resolve() for c in p.rglob(CONFIG_FILE) if c.is_file())
        if not below:
            raise RunFormatError(
                f"no runs found in {p}: expected a run directory holding {CONFIG_FILE} and {MATRIX_FILE} "
                f"(as written by the harness / corl-run), or a folder with such directories below it"
            )
        for d in below:
            found[d] = None
    return sorted(found)


def split_reference_runs(paths: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]
                         ) -> tuple[list[Path], list[Path]]:
    """(run directories, reference run directories) below `paths`: a run below a folder named
    `reference` directly inside a given path (where `corl-run --reference` puts them) is a
    single-task reference run, not a leaderboard entry."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    runs: list[Path] = []
    refs: list[Path] = []
    for p in paths:
        root = Path(p).resolve()
        for d in find_runs([p]):
            rel = d.relative_to(root).parts if d != root and root in d.parents else ()
            (refs if rel and rel[0] == REFERENCE_DIR else runs).append(d)
    return sorted(dict.fromkeys(runs)), sorted(dict.fromkeys(refs))
