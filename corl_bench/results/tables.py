"""Leaderboard tables: cells, per-stream tables, markdown, LaTeX and CSV."""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.aggregate import (
    CSV_METRICS,
    CW_COLUMNS,
    NORMALIZED_RETURN_COLUMNS,
    RETURN_COLUMNS,
    SUCCESS_COLUMNS,
    Group,
)

#: Beyond this magnitude a cell switches to 3 significant digits in scientific notation.
_BIG = 1e6


def _fmt(x: float, decimals: int) -> str:
    """`x` at `decimals` decimals (no '-0.00'); huge values in scientific notation, never 300 digits."""
    if not math.isfinite(x):
        return "—"
    if abs(x) >= _BIG:
        return f"{x:.3g}"
    s = f"{x:.{decimals}f}"
    return s[1:] if re.fullmatch(r"-0\.?0*", s) else s


def md_text(text: str, limit: int = 120) -> str:
    """`text` safe inside a markdown table cell or caption: one line, `|`, backticks, angle and square
    brackets escaped (no raw HTML, no link such as `[x](javascript:...)`), at most `limit`
    characters (a name cannot break the table, add a heading or run on for a megabyte)."""
    one = " ".join(str(text).split())
    if len(one) > limit:
        one = one[:limit - 1] + "…"
    return re.sub(r"([\\|`<>\[\]])", r"\\\1", one)


def plain_text(text: Any, limit: int = 80) -> str:
    """A recorded string (a CPU model, a GPU name) reduced to letters, digits, spaces and plain
    punctuation: it goes into markdown, LaTeX and HTML alike, so it carries no markup of any."""
    return re.sub(r"[^\w .,:;+\-@/=#%()]", "", " ".join(str(text).split()))[:limit]


#: A CSV cell that starts with one of these is a formula to a spreadsheet (CSV injection).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_text(text: Any) -> Any:
    """A text cell for the CSV files, with a leading quote where a spreadsheet would read a formula."""
    return "'" + text if isinstance(text, str) and text.startswith(_FORMULA_START) else text


def csv_number(x: float) -> str:
    """A float for the CSV files: 12 significant digits (no binary noise such as -0.30000000000000004)."""
    return f"{x:.12g}"


def format_cell(agg: M.Aggregate | None, n_seeds: int, decimals: int) -> str:
    """'mean [CI low, CI high]' (the CI of the mean over seeds; the mean alone for one seed; an em
    dash when undefined)."""
    if agg is None:
        return "—"
    if n_seeds < 2:
        return _fmt(agg.mean, decimals)
    return f"{_fmt(agg.mean, decimals)} [{_fmt(agg.ci[0], decimals)}, {_fmt(agg.ci[1], decimals)}]"


def _fraction_cell(values: Sequence[float | None]) -> str:
    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.3g}%"
    return " / ".join(pct(v) for v in values) if values else "—"


def _normalized(g: Group) -> bool:
    return bool(g.per_run) and all(d.get("normalized") for d in g.per_run)


def _primary(g: Group) -> str:
    return "mean_return" if g.metric_kind == "return" and not _normalized(g) else "total_score"


def ci_phrase(confidence: float, method: str = "t") -> str:
    """What a bracket is: '90% Student-t CI of the mean' or '90% percentile-bootstrap CI of the mean'."""
    pct = round(100 * confidence)
    return f"{pct}% {'percentile-bootstrap' if method == 'bootstrap' else 'Student-t'} CI of the mean"


def ci_width_note(confidence: float, method: str = "t") -> str:
    """How wide a Student-t bracket is at 3 seeds (a sentence; empty for the bootstrap)."""
    if method == "bootstrap":
        return ""
    from scipy import stats

    k3 = float(stats.t.ppf((1 + confidence) / 2, df=2)) / math.sqrt(3)
    return f" At 3 seeds it is the mean ± {k3:.2f} sample standard deviations."


def legend(groups: Sequence[Group], confidence: float, show_cw: bool, method: str = "t") -> str:
    """What the cells are; the one- and two-seed clauses only where `groups` has such rows."""
    seed_counts = {len(g.runs) for g in groups}
    one_seed = "; one seed: the mean" if 1 in seed_counts else ""
    # two seeds a, b resample to the means a, (a + b) / 2, b with probabilities 1/4, 1/2, 1/4: above
    # 50% confidence the percentile interval is exactly [min, max]
    two_seeds = ("; two seeds: the bracket is the two seeds' range (all a bootstrap of two values can give)"
                 if method == "bootstrap" and confidence > 0.5 and 2 in seed_counts else "")
    return (
        f"Cells: mean over seeds [{ci_phrase(confidence, method)}]"
        f"{one_seed}{two_seeds}.{ci_width_note(confidence, method)} train ep/task: the training data's episodes "
        "per task; eval ep: evaluation episodes per task per evaluation; steps/task: gradient steps per "
        "task (the budget); kept data: fraction of each finished task's episodes the method keeps (100% for "
        "joint learners). P: final average performance; FT: forward transfer (paper formula, "
        "FT_i = p_i(start) + p_i(end) - 1 with p_i(start) measured after begin_task, before the first "
        "update); FT paper: the same formula with the paper's and t-DGR's start, the model trained through "
        "task i-1 evaluated on task i (0 for the first task); F: forgetting; P+FT-F: total score (with FT). "
        "CW P / CW F: Continual World's performance and "
        "forgetting (means of the last 5 evaluations logged in a window; with one evaluation per "
        "task they equal P and F)."
        + (" CW FT: Continual World's forward transfer against single-task reference runs." if show_cw else "")
        + " Wall: minutes per run (summary.json). Return-metric streams report the final mean return, "
        "or with --normalize-returns P/FT/F on returns divided by the mean episode return of each task's "
        "training data."
    )


def _ft_note(members: Sequence[Group]) -> str:
    conv = sorted({d.get("ft_p0", "measured") for g in members for d in g.per_run} - {None})
    if conv == ["zero"]:
        return "FT with p_0(start) := 0 (t-DGR's convention)."
    if conv == ["measured"] or not conv:
        return "FT with p_0(start) measured."
    return "FT: runs mix the p_0(start) conventions " + " and ".join(conv) + "."


def _cw_ft_note(members: Sequence[Group], n_tasks: int) -> str:
    """Where CW FT is undefined for some tasks (a reference run that ends at 1.0), how many it averages."""
    counts = sorted({d["cw_ft_tasks"] for g in members for d in g.per_run
                     if isinstance(d.get("cw_ft_tasks"), int)})
    if not counts or counts == [n_tasks]:
        return ""
    if counts == [0]:
        return f" CW FT is undefined: every reference run of the {n_tasks} tasks ends at 1.0."
    k = "/".join(str(c) for c in counts)
    return (f" CW FT averages the {k} of {n_tasks} tasks whose reference run ends below 1.0"
            " (undefined where the reference is already perfect).")


def machine_class_text(cpu: Any, isa: Any = None) -> str:
    """'CPU model [vector instruction sets]' from recorded strings, through `plain_text` (no markup)."""
    return plain_text(cpu) + (f" [{plain_text(isa, 200)}]" if isa else "")


def machine_note(members: Sequence[Group]) -> str:
    """'Machine: <CPU> [<vector instruction sets>] (<n> CPUs[, GPU])' from the runs' config.json
    (several: joined by '; '); runs recorded before the instruction sets were name the model only."""
    seen: dict[str, None] = {}
    for g in members:
        for r in g.runs:
            m = r.config.get("machine")
            if isinstance(m, Mapping) and m.get("cpu"):
                cpus = m.get("cpus") if isinstance(m.get("cpus"), int) else "?"
                desc = (f"{machine_class_text(m['cpu'], m.get('cpu_isa'))} ({cpus} CPUs"
                        + (f", {plain_text(m['gpu'])}" if m.get("gpu") else "") + ")")
                seen[desc] = None
    if not seen:
        return ""
    return (" Machine: " if len(seen) == 1 else " Machines: ") + "; ".join(seen) + "."


@dataclass
class StreamTable:
    """One stream's leaderboard table, before it is rendered (markdown or LaTeX)."""

    stream: str
    what: str  # "success", "return", or the normalized-return phrase
    n_tasks: int
    notes: str  # FT convention and machine
    columns: list[tuple[str, str]]  # (metrics key, title)
    members: list[int]  # group indices, best first


def _cw_equals_matrix(members: Sequence[Group]) -> bool:
    """Whether every run's CW P and CW F equal its P and F (one evaluation per task): columns that add nothing."""
    def same(d: Mapping[str, Any], cw: str, key: str) -> bool:
        a, b = d.get(cw), d.get(key)
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(a, b, rel_tol=1e-9,
                                                                                           abs_tol=1e-9)

    runs = [d for g in members for d in g.per_run]
    return bool(runs) and all(same(d, "cw_performance", "performance") and same(d, "cw_forgetting", "forgetting")
                              for d in runs)


#: The stream a shared page opens with: the paper's data for the paper's ten-task stream.
HEADLINE_STREAM = "cw10@paper"


def ordered_streams(groups: Sequence[Group]) -> list[str]:
    """The streams of `groups` in reading order: the headline stream (`HEADLINE_STREAM`), then other
    streams on the paper's data, then the other success streams, then return streams, by name within each."""
    kinds: dict[str, str] = {}
    for g in groups:
        kinds.setdefault(g.stream, g.metric_kind)
    return sorted(kinds, key=lambda s: (s != HEADLINE_STREAM, kinds[s] == "return", not s.endswith("@paper"), s))


def stream_table_data(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]],
                       show_cw: bool = False, headline_first: bool = False) -> list[StreamTable]:
    """The per-stream tables' content: columns by metric kind, groups sorted by their primary metric;
    streams by name, or in `ordered_streams`' reading order with `headline_first`."""
    out = []
    streams = ordered_streams(groups) if headline_first else sorted({g.stream for g in groups})
    for s in streams:
        members = [i for i, g in enumerate(groups) if g.stream == s]
        kind = groups[members[0]].metric_kind
        normalized = kind == "return" and all(_normalized(groups[i]) for i in members)
        cols = list(NORMALIZED_RETURN_COLUMNS if normalized else
                    RETURN_COLUMNS if kind == "return" else SUCCESS_COLUMNS)
        cw_same = ""
        if kind == "success" or normalized:
            if any(k in aggs[i] for i in members for k, _ in CW_COLUMNS):
                if _cw_equals_matrix([groups[i] for i in members]):
                    cw_same = " CW P / CW F equal P / F in every run here (one evaluation per task) and are left out."
                else:
                    cols += CW_COLUMNS
            if show_cw and kind == "success":
                cols.append(("cw_ft", "CW FT"))
        members.sort(key=lambda i: (-(aggs[i][_primary(groups[i])].mean
                                      if _primary(groups[i]) in aggs[i] else -math.inf), groups[i].label))
        what = "return normalized by the training data's mean return" if normalized else kind
        mem = [groups[i] for i in members]
        cw_note = _cw_ft_note(mem, len(mem[0].tasks)) if ("cw_ft", "CW FT") in cols else ""
        out.append(StreamTable(s, what, len(mem[0].tasks), f"{_ft_note(mem)}{cw_note}{cw_same}{machine_note(mem)}",
                               cols, members))
    return out


def protocol_cells(g: Group) -> list[str]:
    """seeds, training episodes per task (from config.json's train_data), evaluation episodes,
    steps per task, kept data."""
    train = "/".join(f"{n:,}" for n in sorted(set(g.data_episodes))) or "—"
    return [str(len(g.runs)), train, "/".join(map(str, g.eval_episodes)) or "—", str(g.steps_per_task),
            _fraction_cell(g.kept_data_fractions)]


def wall_cell(aggs: Mapping[str, M.Aggregate]) -> str:
    wall = aggs.get("wall_time_s")
    return "—" if wall is None else _fmt(wall.mean / 60, 1)


TABLE_HEAD = ["algorithm", "seeds", "train ep/task", "eval ep", "steps/task", "kept data"]


def stream_tables(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int = 2,
                  show_cw: bool = False) -> dict[str, str]:
    """One paper-style markdown table per stream (caption line, blank line, table), by stream name."""
    out: dict[str, str] = {}
    for t in stream_table_data(groups, aggs, show_cw):
        lines = [f"**{md_text(t.stream)}** ({t.what}, {t.n_tasks} tasks). {t.notes}", ""]
        lines.append("| " + " | ".join(TABLE_HEAD) + " | " + " | ".join(title for _, title in t.columns)
                     + " | wall (min) |")
        lines.append("|" + "---|" * (len(TABLE_HEAD) + len(t.columns) + 1))
        for i in t.members:
            g = groups[i]
            cells = protocol_cells(g) + [format_cell(aggs[i].get(k), len(g.runs), decimals) for k, _ in t.columns]
            cells.append(wall_cell(aggs[i]))
            lines.append(f"| {md_text(g.label)} | " + " | ".join(cells) + " |")
        out[t.stream] = "\n".join(lines) + "\n"
    return out


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                  "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "—": "--",
                  "±": r"$\pm$"}


def latex_escape(text: str) -> str:
    """`text` with LaTeX's special characters escaped (and an em dash as `--`)."""
    return "".join(_LATEX_SPECIAL.get(c, c) for c in text)


def _latex_cell(agg: M.Aggregate | None, n_seeds: int, decimals: int, intervals: bool = True,
                bold: bool = False) -> str:
    """The mean (bold where `bold`), with its CI in `\\scriptsize` where `intervals` (one seed: the mean alone)."""
    if agg is None:
        return "--"
    mean = _fmt(agg.mean, decimals)
    if bold:
        mean = rf"\textbf{{{mean}}}"
    if n_seeds < 2 or not intervals:
        return mean
    return f"{mean} {{\\scriptsize [{_fmt(agg.ci[0], decimals)}, {_fmt(agg.ci[1], decimals)}]}}"


#: Metrics where lower is better (forgetting); every other leaderboard metric is better higher.
LOWER_IS_BETTER = frozenset({"forgetting", "cw_forgetting"})
#: The LaTeX table's default columns (titles): what fits one column of a two-column paper.
LATEX_COLUMNS = ("P", "FT", "F")


def parse_columns(text: str | None) -> list[str] | None:
    """`--columns P,F,FT` as column titles (None: the default; `all`: every column and the protocol)."""
    if text is None:
        return None
    cols = [c.strip() for c in text.split(",") if c.strip()]
    if not cols:
        raise ValueError(f"--columns {text!r} names no column; e.g. --columns P,FT,F (or all)")
    return cols


def _best_rows(t: StreamTable, key: str, aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int) -> set[int]:
    """The rows of `t` whose `key` is best as printed (ties at `decimals` all count), by the metric's direction."""
    vals = {i: round(aggs[i][key].mean, decimals) for i in t.members
            if key in aggs[i] and math.isfinite(aggs[i][key].mean)}
    if len(vals) < 2:
        return set()
    best = min(vals.values()) if key in LOWER_IS_BETTER else max(vals.values())
    return {i for i, v in vals.items() if v == best}


def _latex_columns(t: StreamTable, wanted: Sequence[str] | None) -> list[tuple[str, str]]:
    """`t`'s metric columns named by `wanted` (titles, any case), in the order given; the default
    `LATEX_COLUMNS` where `t` has them, else its first column (a return stream's mean return)."""
    by_title = {title.lower(): (k, title) for k, title in t.columns}
    names = list(LATEX_COLUMNS) if wanted is None else list(wanted)
    if any(n.lower() == "all" for n in names):
        return list(t.columns)
    cols = [by_title[n.lower()] for n in names if n.lower() in by_title]
    return cols or [t.columns[0]]


def _latex_protocol(members: Sequence[Group]) -> str:
    """The protocol of a table's rows in a clause: seeds, gradient steps, evaluation and training episodes per task."""
    def values(xs: Sequence[Any]) -> str:
        return "/".join(f"{x:,}" if isinstance(x, int) else str(x) for x in sorted(set(xs)))

    seeds = values([len(g.runs) for g in members])
    steps = values([g.steps_per_task for g in members])
    ev = values([e for g in members for e in g.eval_episodes])
    train = values([n for g in members for n in g.data_episodes])
    parts = [f"{seeds} seed{'s' if seeds != '1' else ''}", f"{steps} gradient steps per task"]
    if ev:
        parts.append(f"{ev} evaluation episodes per task")
    if train:
        parts.append(f"{train} training episodes per task")
    return ", ".join(parts)


def machine_line(members: Sequence[Group]) -> str:
    """The machines of a table's runs in one short clause: the one CPU model, or the count and the most used."""
    seen: dict[str, int] = {}
    for g in members:
        for r in g.runs:
            m = r.config.get("machine")
            if isinstance(m, Mapping) and m.get("cpu"):
                desc = plain_text(m["cpu"]) + (f" + {plain_text(m['gpu'])}" if m.get("gpu") else "")
                seen[desc] = seen.get(desc, 0) + 1
    if not seen:
        return ""
    if len(seen) == 1:
        return f" Machine: {next(iter(seen))}."
    top = max(seen, key=lambda k: (seen[k], k))
    return f" Machines: {len(seen)} models, most runs on {top}."


def leaderboard_latex(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int = 2,
                      show_cw: bool = False, confidence: float = 0.9, method: str = "t",
                      columns: Sequence[str] | None = None, intervals: bool = False) -> str:
    """The per-stream tables as LaTeX `table` environments (booktabs rules) to paste into a paper:
    by default algorithm, seeds, P, FT and F (one column of a two-column paper), `columns` to choose
    (titles; `all` for every column and the protocol), the best value per column in bold by the
    metric's direction, the CIs with `intervals`; the caption names the protocol and the machines."""
    if columns is not None:
        known = {title.lower() for t in stream_table_data(groups, aggs, show_cw) for _, title in t.columns} | {"all"}
        unknown = [c for c in columns if c.lower() not in known]
        if unknown:
            titles = sorted({title for t in stream_table_data(groups, aggs, show_cw) for _, title in t.columns})
            raise ValueError(f"--columns: no column {', '.join(map(repr, unknown))} in these tables; they have "
                             f"{', '.join(titles)} (or all)")
    full = columns is not None and any(c.lower() == "all" for c in columns)
    parts = [f"% corl-bench leaderboard (needs \\usepackage{{booktabs}}). "
             f"{latex_escape(legend(groups, confidence, show_cw, method))}"]
    for t in stream_table_data(groups, aggs, show_cw):
        mem = [groups[i] for i in t.members]
        cols = _latex_columns(t, columns)
        arrows = {k: r"$\downarrow$" if k in LOWER_IS_BETTER else r"$\uparrow$" for k, _ in cols}
        head = ([latex_escape(h) for h in (TABLE_HEAD if full else ["algorithm", "seeds"])]
                + [latex_escape(title) + arrows[k] for k, title in cols] + (["wall (min)"] if full else []))
        what = (f"mean over seeds [{ci_phrase(confidence, method)}]" if intervals or full
                else "mean over seeds")
        caption = (f"{latex_escape(t.stream)} ({latex_escape(t.what)}, {t.n_tasks} tasks; "
                   f"{latex_escape(_latex_protocol(mem))}): {latex_escape(what)}; best per column in bold "
                   r"($\uparrow$ higher is better, $\downarrow$ lower)." + latex_escape(machine_line(mem)))
        lines = ["", r"\begin{table}[t]", r"\centering", r"\small",
                 rf"\caption{{{caption}}}",
                 rf"\label{{tab:corl-bench-{slug(t.stream)}}}",
                 r"\begin{tabular}{l" + "r" * (len(head) - 1) + "}", r"\toprule",
                 " & ".join(head) + r" \\", r"\midrule"]
        best = {k: _best_rows(t, k, aggs, decimals) for k, _ in cols}
        for i in t.members:
            g = groups[i]
            cells = [latex_escape(c) for c in ([g.label] + protocol_cells(g) if full else [g.label, str(len(g.runs))])]
            cells += [_latex_cell(aggs[i].get(k), len(g.runs), decimals, intervals or full, i in best[k])
                      for k, _ in cols]
            if full:
                cells.append(latex_escape(wall_cell(aggs[i])))
            lines.append(" & ".join(cells) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        parts.append("\n".join(lines))
    return "\n".join(parts) + "\n"


def leaderboard_markdown(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]],
                         decimals: int = 2, show_cw: bool = False, confidence: float = 0.9, method: str = "t") -> str:
    """The leaderboard: an algorithm x stream overview, then one paper-style table per stream."""
    lines = ["# corl-bench leaderboard", "", legend(groups, confidence, show_cw, method), ""]
    streams = sorted({g.stream for g in groups})
    labels = sorted({g.label for g in groups})
    by = {(g.label, g.stream): i for i, g in enumerate(groups)}
    lines += ["## Overview (P+FT-F; mean return for return-metric streams)", ""]
    lines.append("| algorithm | " + " | ".join(md_text(s) for s in streams) + " |")
    lines.append("|---|" + "---|" * len(streams))
    for lab in labels:
        cells = []
        for s in streams:
            i = by.get((lab, s))
            cells.append("" if i is None else format_cell(aggs[i].get(_primary(groups[i])),
                                                          len(groups[i].runs), decimals))
        lines.append(f"| {md_text(lab)} | " + " | ".join(cells) + " |")
    for s, table in stream_tables(groups, aggs, decimals, show_cw).items():
        lines += ["", f"## {md_text(s)}", "", table.rstrip("\n")]
    return "\n".join(lines) + "\n"


def leaderboard_csv(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]]) -> str:
    """One row per group: mean, std, CI bounds of every metric (empty: undefined), and the protocol."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["algo", "label", "stream", "preset", "metric_kind", "n_tasks", "n_seeds", "seeds", "steps_per_task",
            "eval_episodes", "kept_data_fraction", "ft_p0", "overrides", "train_episodes"]
    for k in CSV_METRICS:
        head += [f"{k}_mean", f"{k}_std", f"{k}_ci_low", f"{k}_ci_high"]
    w.writerow(head)
    for i, g in enumerate(groups):
        kept = ";".join("" if v is None else repr(v) for v in g.kept_data_fractions)
        conv = ";".join(sorted({str(d.get("ft_p0")) for d in g.per_run}))
        row: list[Any] = [csv_text(g.algo), csv_text(g.label), csv_text(g.stream), csv_text(g.preset),
                          g.metric_kind, len(g.tasks), len(g.runs), ";".join(map(str, g.seeds)), g.steps_per_task,
                          ";".join(map(str, g.eval_episodes)), kept, conv, csv_text(" ".join(g.overrides)),
                          ";".join(map(str, g.data_episodes))]
        for k in CSV_METRICS:
            a = aggs[i].get(k)
            row += ["", "", "", ""] if a is None else [csv_number(a.mean), csv_number(a.std), csv_number(a.ci[0]),
                                                       csv_number(a.ci[1])]
        w.writerow(row)
    return buf.getvalue()


def per_task_csv(groups: Sequence[Group]) -> str:
    """One row per (group, stream position): mean and std over seeds of each per-task metric."""
    keys = ["performance", "forgetting", "ft", "ft_paper", "start", "cw_auc", "cw_forgetting", "cw_ft"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["algo", "label", "stream", "preset", "position", "task_name", "n_seeds"]
               + [f"{k}_{s}" for k in keys for s in ("mean", "std")])
    for g in groups:
        for j, name in enumerate(g.tasks):
            row: list[Any] = [csv_text(g.algo), csv_text(g.label), csv_text(g.stream), csv_text(g.preset), j,
                              csv_text(name), len(g.runs)]
            for k in keys:
                vals = [d["per_task"].get(k) for d in g.per_run]
                vals = [v[j] for v in vals if v is not None and v[j] is not None and math.isfinite(v[j])]
                if vals:
                    std = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
                    row += [csv_number(float(np.mean(vals))), csv_number(std)]
                else:
                    row += ["", ""]
            w.writerow(row)
    return buf.getvalue()


def slug(*parts: str) -> str:
    """A file-name stem for `parts` (e.g. a label and a stream): safe characters only, at most 100
    long (a longer one ends in a hash of the whole, so two long names never collide)."""
    out = "_".join(re.sub(r"[^A-Za-z0-9.+-]+", "-", p).strip("-") for p in parts)
    if len(out) > 100:
        import hashlib

        out = out[:90] + "-" + hashlib.sha256("\0".join(parts).encode("utf-8", "surrogateescape")).hexdigest()[:9]
    return out
