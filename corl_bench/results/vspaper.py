"""Our rows beside the CoD paper's: `corl-report --vs-paper STREAM`.

Every group of runs on STREAM (e.g. `cw10@paper`) gets a row with our P and F (or mean return) and
their interval beside the paper's number for the same algorithm and memory, our `ft_paper` and
`ft_end` beside the paper's FT column, and a verdict on P and F (mean return on a return stream):

- **reproduced**: every one within the tolerance of the paper's (0.05 on success rates, 5 % of the
  paper's value on returns), over three or more seeds;
- **within the interval**: not within the tolerance, but the paper's value lies inside our
  interval (no contradiction found, and no confirmation);
- **not reproduced**: outside the tolerance and outside our interval (the metric is named);
- over two seeds or one the verdict says so (`n = 2`; `one seed: ...`: a seed shows, it does not
  establish); **no paper number** where the paper has no row.

The paper's numbers are in `corl_bench/_data/paper_table1.json` (its Table 1, the rehearsal
ablation and the appendix's CW4 at 10 % memory), matched by algorithm and overrides.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from functools import lru_cache
from importlib import resources
from typing import Any

from corl_bench import metrics as M
from corl_bench.results.aggregate import Group
from corl_bench.results.tables import format_cell, machine_note, md_text

#: Tolerance of "reproduced": absolute on success rates, relative (to the paper's value) on returns.
SUCCESS_TOL = 0.05
RETURN_TOL = 0.05


@lru_cache(maxsize=1)
def paper_table() -> dict[str, Any]:
    """The paper's numbers by stream (without `@version`) and algorithm key."""
    text = resources.files("corl_bench").joinpath("_data/paper_table1.json").read_text(encoding="utf-8")
    return json.loads(text)


def paper_key(g: Group) -> str:
    """The paper-table key of a group: its algorithm, with its overrides in brackets when it has any."""
    return g.algo if not g.overrides else f"{g.algo} ({' '.join(g.overrides)})"


def paper_row(stream: str, g: Group) -> Mapping[str, Any] | None:
    """The paper's numbers for group `g` on `stream` (its data version dropped), None without a row."""
    return paper_table()["streams"].get(stream.split("@")[0], {}).get(paper_key(g))


def _close(ours: float, paper: float, kind: str) -> bool:
    tol = SUCCESS_TOL if kind == "success" else RETURN_TOL * max(abs(paper), 1.0)
    return abs(ours - paper) <= tol + 1e-12


def verdict(aggs: Mapping[str, M.Aggregate], n_seeds: int, paper: Mapping[str, Any] | None, kind: str) -> str:
    """The row's verdict on P and F (success) or the mean return (return stream); see the module."""
    keys = ["performance", "forgetting"] if kind == "success" else ["mean_return"]
    if paper is None:
        return "no paper number"
    pairs = [(k, aggs.get(k), paper.get(k)) for k in keys if isinstance(paper.get(k), (int, float))]
    pairs = [(k, a, float(p)) for k, a, p in pairs if a is not None and math.isfinite(a.mean)]
    if not pairs:
        return "no paper number"
    names = {"performance": "P", "forgetting": "F", "mean_return": "return"}
    only = f" ({', '.join(names[k] for k, _a, _p in pairs)} only)" if len(pairs) < len(keys) else ""
    off = [k for k, a, p in pairs if not _close(a.mean, p, kind)]
    if n_seeds < 2:
        if not off:
            return "one seed: at the paper's" + only
        return "one seed: off in " + ", ".join(f"{names[k]} ({a.mean - p:+.2f})" for k, a, p in pairs if k in off)
    outside = [k for k, a, p in pairs if k in off and not (a.ci[0] <= p <= a.ci[1])]
    small = (f" (n = {n_seeds})" if n_seeds < 3 else "") + only
    if outside:
        return "not reproduced: " + ", ".join(names[k] for k in outside) + small
    if off:
        return "within the interval" + small
    return "reproduced" + small if n_seeds >= 3 else f"within the tolerance{small}"


def _paper_cell(paper: Mapping[str, Any] | None, key: str, decimals: int) -> str:
    v = None if paper is None else paper.get(key)
    return f"{v:.{decimals}f}" if isinstance(v, (int, float)) else "—"


def vs_paper_markdown(groups: Sequence[Group], aggs: Mapping[int, Mapping[str, M.Aggregate]], stream: str,
                      decimals: int = 2) -> str:
    """The markdown table of every group on `stream` beside the paper's row, best P first."""
    members = [i for i, g in enumerate(groups) if g.stream == stream]
    if not members:
        raise ValueError(f"no runs of stream {stream!r} among those given (streams: "
                         f"{', '.join(sorted({g.stream for g in groups}))})")
    kind = groups[members[0]].metric_kind
    if kind == "success":
        head = ["algorithm", "seeds", "train ep/task", "P", "P paper", "F", "F paper", "FT paper", "FT end",
                "FT (paper's)", "verdict"]
        sort_key = "performance"
    else:
        head = ["algorithm", "seeds", "train ep/task", "mean return", "paper", "verdict"]
        sort_key = "mean_return"

    def mean(i: int) -> float:
        a = aggs[i].get(sort_key)
        return a.mean if a is not None and math.isfinite(a.mean) else -math.inf

    caption = (f"**{md_text(stream)}** beside the CoD paper ({'success' if kind == 'success' else 'return'}, "
               f"{len(groups[members[0]].tasks)} tasks): ours is the mean over seeds [90% Student-t CI]; the verdict "
               f"compares {'P and F' if kind == 'success' else 'the mean return'} with the paper's (docs/metrics.md, "
               f"\"Our rows beside the paper's\").{machine_note([groups[i] for i in members])}")
    lines = [caption, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i in sorted(members, key=lambda i: (-mean(i), groups[i].label)):
        g, a = groups[i], aggs[i]
        paper = paper_row(stream, g)
        n = len(g.runs)

        def cell(k: str, a: Mapping[str, M.Aggregate] = a, n: int = n) -> str:
            return format_cell(a.get(k), n, decimals)

        train = "/".join(f"{e:,}" for e in sorted(set(g.data_episodes))) or "—"
        if kind == "success":
            cells = [cell("performance"), _paper_cell(paper, "performance", decimals), cell("forgetting"),
                     _paper_cell(paper, "forgetting", decimals), cell("ft_paper"), cell("ft_end"),
                     _paper_cell(paper, "ft", decimals)]
        else:
            cells = [cell("mean_return"), _paper_cell(paper, "mean_return", decimals)]
        lines.append(f"| {md_text(g.label)} | {n} | {train} | " + " | ".join(cells)
                     + f" | {verdict(a, n, paper, kind)} |")
    return "\n".join(lines) + "\n"
