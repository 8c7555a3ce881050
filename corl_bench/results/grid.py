"""A sensitivity grid of one algorithm over two config fields (`corl-report --grid ALGO:ROW,COL`).

For the paper's rehearsal study (upsilon = `rehearsal_every` down the rows, xi =
`rehearsal_fraction` across the columns): each cell is the mean over the seeds run at that
setting, read from the run's own recorded config, so a run without overrides fills the cell of the
defaults. Runs that set any other field are a different experiment and are left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from corl_bench.results.paired import QUANTITIES
from corl_bench.results.read import RunResult

#: What a grid shows, one table each (the paired comparison's quantities).
GRID_QUANTITIES = ("performance", "forgetting_before_last", "own_training")


def parse_grid(spec: str) -> tuple[str, str, str]:
    """`"ALGO:ROW_FIELD,COLUMN_FIELD"` -> (algorithm, row field, column field)."""
    algo, _, keys = spec.partition(":")
    fields = [k.strip() for k in keys.split(",") if k.strip()]
    if not algo.strip() or len(fields) != 2 or fields[0] == fields[1]:
        raise ValueError(f"--grid takes ALGO:ROW_FIELD,COLUMN_FIELD (two different config fields), got {spec!r}; "
                         "corl-report --help shows an example")
    return algo.strip(), fields[0], fields[1]


def grid_cells(runs: Sequence[RunResult], algo: str, row: str, col: str) -> dict[tuple[Any, Any], list[RunResult]]:
    """(row value, column value) -> the runs of `algo` at that setting, all of one stream and preset."""
    cells: dict[tuple[Any, Any], list[RunResult]] = {}
    where: set[tuple[str, str]] = set()
    for r in runs:
        if r.algo != algo:
            continue
        set_keys = {o.split("=", 1)[0] for o in r.overrides}
        if not set_keys <= {row, col}:
            continue
        cfg = r.config.get("algo_config") or {}
        if row not in cfg or col not in cfg:
            raise ValueError(f"{algo} has no config field {row if row not in cfg else col!r} (see corl-run --algo "
                             f"{algo} --show-config)")
        where.add((r.stream, r.config.get("preset", "")))
        cells.setdefault((cfg[row], cfg[col]), []).append(r)
    if not cells:
        raise ValueError(f"no complete runs of {algo} varying only {row} and {col}")
    if len(where) > 1:
        raise ValueError(f"the runs of {algo} span {sorted(where)} (stream, preset): give one stream's runs")
    return cells


def grid_markdown(cells: dict[tuple[Any, Any], list[RunResult]], algo: str, row: str, col: str) -> str:
    """One table per quantity: rows the values of `row`, columns those of `col`; each cell the
    mean over its seeds with the number of seeds in parentheses; '-' where nothing ran; the cell
    of the algorithm's defaults (runs without overrides) marked with *."""
    from corl_bench.results.tables import md_text

    rows = sorted({k[0] for k in cells})
    cols = sorted({k[1] for k in cells})
    stream = md_text(next(iter(cells.values()))[0].stream)
    algo, row, col = md_text(algo), md_text(row), md_text(col)
    defaults = {k for k, rs in cells.items() if any(not r.overrides for r in rs)}
    out = [f"**{algo}: sensitivity to {row} (rows) and {col} (columns)** ({stream}; mean over seeds, "
           "seeds in parentheses; * the defaults)", ""]
    for q in GRID_QUANTITIES:
        fn, meaning = QUANTITIES[q]
        out += [f"*{q}*: {meaning}", "", f"| {row} \\ {col} | " + " | ".join(md_text(c) for c in cols) + " |",
                "|---|" + "---|" * len(cols)]
        for rv in rows:
            line = []
            for cv in cols:
                rs = cells.get((rv, cv), [])
                mark = "*" if (rv, cv) in defaults else ""
                line.append(f"{np.mean([fn(r.matrix) for r in rs]):.2f} ({len(rs)}){mark}" if rs else "-")
            out.append(f"| {md_text(rv)} | " + " | ".join(line) + " |")
        out.append("")
    return "\n".join(out)
