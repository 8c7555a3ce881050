"""Aggregates across tasks and seeds with stratified-bootstrap intervals (`corl-report --aggregate`),
computed by rliable (Agarwal et al., 2021, "Deep RL at the edge of the statistical precipice"): per
stream and method the IQM, mean, median and optimality gap of the per-task final performance
p_i(end) over every (seed, task), the probability that one method improves on another, and
performance profiles; plus one figure per stream with every method's P and its interval on one axis.

rliable and its dependencies (arch, seaborn, pandas) are the optional extra `aggregate`:
`pip install corl-bench[aggregate]`.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.aggregate import Group
from corl_bench.results.tables import _fmt, _normalized, md_text, ordered_streams, slug

#: The aggregate metrics, in table order: (name, rliable function name, higher is better).
AGGREGATES = (("IQM", "aggregate_iqm", True), ("mean", "aggregate_mean", True),
              ("median", "aggregate_median", True), ("optimality gap", "aggregate_optimality_gap", False))
INSTALL = "pip install corl-bench[aggregate]"


class AggregateError(RuntimeError):
    """The aggregates cannot be computed: rliable missing, or a named method absent."""


def _rliable() -> tuple[Any, Any]:
    """(rliable.library, rliable.metrics), or AggregateError naming the extra that installs them."""
    try:
        from rliable import library, metrics
    except ImportError as exc:
        raise AggregateError(f"--aggregate needs rliable ({exc.name or exc} is missing): {INSTALL}") from None
    return library, metrics


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    """numpy's global generator seeded for rliable's profiles (which take no generator), restored after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch's notice that RandomState is deprecated: nothing to act on
            warnings.simplefilter("ignore", FutureWarning)
            yield
    finally:
        np.random.set_state(state)


def score_matrix(g: Group) -> np.ndarray:
    """(seeds, tasks) per-task final performance p_i(end) of `g`'s runs (NaN where undefined)."""
    rows = []
    for d in g.per_run:
        per = (d.get("per_task") or {}).get("performance") or []
        rows.append([float(v) if v is not None else math.nan for v in per] + [math.nan] * (len(g.tasks) - len(per)))
    return np.array(rows, dtype=float).reshape(len(rows), len(g.tasks))


@dataclass
class StreamAggregates:
    """One stream's aggregates: per method (label) each metric's point estimate and interval."""

    stream: str
    n_tasks: int
    methods: list[str]
    n_runs: dict[str, int]
    values: dict[str, dict[str, tuple[float, float, float]]]  # label -> metric -> (point, low, high)
    improvement: list[tuple[str, str, float, float, float]] = field(default_factory=list)  # (x, y, P(x > y), lo, hi)
    profile_tau: np.ndarray | None = None
    profiles: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)


def eligible(g: Group) -> bool:
    """Whether `g`'s scores lie on one scale across tasks: success rates, or data-normalized returns."""
    return g.metric_kind == "success" or _normalized(g)


def stream_aggregates(groups: Sequence[Group], confidence: float = 0.9, reps: int = 2000, seed: int = 0,
                      pairs: Sequence[tuple[str, str]] = ()) -> list[StreamAggregates]:
    """Every stream's aggregates (success streams and normalized return streams; raw returns are not
    on one scale across tasks). `pairs` (x, y) by label: P(x > y) on every stream that has both; with
    none, the best method by IQM against the runner-up."""
    library, metrics = _rliable()
    funcs = [getattr(metrics, f) for _, f, _ in AGGREGATES]

    def all_aggregates(x: np.ndarray) -> np.ndarray:
        return np.array([f(x) for f in funcs])

    out = []
    for s in ordered_streams(groups):
        members = [g for g in groups if g.stream == s and eligible(g)]
        scores = {g.label: score_matrix(g) for g in members}
        scores = {k: v for k, v in scores.items() if v.size and np.isfinite(v).all()}
        if not scores:
            continue
        with _seeded(seed):
            point, ci = library.get_interval_estimates(scores, all_aggregates, reps=reps,
                                                       confidence_interval_size=confidence,
                                                       random_state=np.random.RandomState(seed))
        values = {k: {name: (float(point[k][j]), float(ci[k][0][j]), float(ci[k][1][j]))
                      for j, (name, _, _) in enumerate(AGGREGATES)} for k in scores}
        methods = sorted(scores, key=lambda k: (-values[k]["IQM"][0], k))
        sa = StreamAggregates(s, len(members[0].tasks), methods, {k: len(v) for k, v in scores.items()}, values)
        want = [(x, y) for x, y in pairs if x in scores and y in scores] if pairs else (
            [(methods[0], methods[1])] if len(methods) > 1 else [])
        for x, y in want:
            with _seeded(seed):
                p, c = library.get_interval_estimates({"p": (scores[x], scores[y])}, metrics.probability_of_improvement,
                                                      reps=reps, confidence_interval_size=confidence,
                                                      random_state=np.random.RandomState(seed))
            sa.improvement.append((x, y, float(p["p"]), float(c["p"][0][0]), float(c["p"][1][0])))
        tau = np.linspace(0.0, 1.0, 41)
        with _seeded(seed):
            prof, prof_ci = library.create_performance_profile(scores, tau, reps=reps,
                                                               confidence_interval_size=confidence)
        sa.profile_tau = tau
        sa.profiles = {k: (np.asarray(prof[k]), np.asarray(prof_ci[k][0]), np.asarray(prof_ci[k][1])) for k in scores}
        out.append(sa)
    return out


def _cell(v: tuple[float, float, float], decimals: int) -> str:
    return f"{_fmt(v[0], decimals)} [{_fmt(v[1], decimals)}, {_fmt(v[2], decimals)}]"


def aggregates_markdown(aggs: Sequence[StreamAggregates], confidence: float, reps: int, decimals: int = 2) -> str:
    """The aggregates as markdown: per stream a table of methods and, below it, the probabilities of improvement."""
    pct = round(100 * confidence)
    lines = ["# Aggregates across tasks and seeds", "",
             f"Per-task final performance p_i(end) pooled over every (seed, task) of a method: interquartile mean "
             f"(IQM), mean, median and optimality gap (the mean shortfall below 1; lower is better), each with its "
             f"{pct}% stratified-bootstrap percentile interval ({reps:,} resamples of the seeds within each task; "
             "rliable). P(X > Y): the probability that a run of X beats a run of Y on a task picked at random."]
    for a in aggs:
        lines += ["", f"## {md_text(a.stream)}", "",
                  f"**{md_text(a.stream)}** ({a.n_tasks} tasks), methods by IQM.", "",
                  "| method | runs | " + " | ".join(n for n, _, _ in AGGREGATES) + " |",
                  "|---|---|" + "---|" * len(AGGREGATES)]
        for m in a.methods:
            lines.append(f"| {md_text(m)} | {a.n_runs[m]} | "
                         + " | ".join(_cell(a.values[m][n], decimals) for n, _, _ in AGGREGATES) + " |")
        if a.improvement:
            lines.append("")
            for x, y, p, lo, hi in a.improvement:
                lines.append(f"- P({md_text(x)} > {md_text(y)}) = {_fmt(p, decimals)} [{_fmt(lo, decimals)}, "
                             f"{_fmt(hi, decimals)}]")
    return "\n".join(lines) + "\n"


def aggregates_csv(aggs: Sequence[StreamAggregates]) -> str:
    """One row per (stream, method, metric): point estimate and interval; P(X > Y) rows with method 'X > Y'."""
    import csv
    import io

    from corl_bench.results.tables import csv_number, csv_text

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["stream", "method", "runs", "metric", "value", "ci_low", "ci_high"])
    for a in aggs:
        for m in a.methods:
            for n, _, _ in AGGREGATES:
                v = a.values[m][n]
                w.writerow([csv_text(a.stream), csv_text(m), a.n_runs[m], n] + [csv_number(x) for x in v])
        for x, y, p, lo, hi in a.improvement:
            w.writerow([csv_text(a.stream), csv_text(f"{x} > {y}"), "", "probability of improvement",
                        csv_number(p), csv_number(lo), csv_number(hi)])
    return buf.getvalue()


def methods_figure(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], stream: str,
                   key: str = "performance", title: str = "P") -> Any | None:
    """One stream, every method on one axis: `key`'s mean over seeds (a dot) and its interval (a bar), best on top."""
    from matplotlib.figure import Figure

    rows = [(g.label, aggs[i][key]) for i, g in enumerate(groups) if g.stream == stream and key in aggs[i]]
    rows = [(lab, a) for lab, a in rows if math.isfinite(a.mean)]
    if not rows:
        return None
    rows.sort(key=lambda r: (r[1].mean, r[0]))
    fig = Figure(figsize=(6.4, 0.9 + 0.32 * len(rows)), layout="constrained")
    ax = fig.add_subplot()
    y = np.arange(len(rows))
    means = np.array([a.mean for _, a in rows])
    lo = np.array([a.ci[0] if math.isfinite(a.ci[0]) else a.mean for _, a in rows])
    hi = np.array([a.ci[1] if math.isfinite(a.ci[1]) else a.mean for _, a in rows])
    ax.errorbar(means, y, xerr=[means - lo, hi - means], fmt="o", color="#0072B2", ecolor="#56B4E9", elinewidth=3,
                capsize=0, ms=5)
    ax.set_yticks(y, [lab for lab, _ in rows], fontsize=8)
    ax.set_xlabel(f"{title} (mean over seeds, interval over seeds)")
    if key == "performance":
        ax.set_xlim(-0.02, 1.02)
    ax.grid(axis="x", color="0.9")
    ax.set_title(f"{stream}: {title} of every method", fontsize=10)
    return fig


def aggregates_figure(a: StreamAggregates) -> Any:
    """One stream's aggregate intervals: a panel per metric, a bar per method (rliable's interval-estimate plot)."""
    from matplotlib.figure import Figure

    from corl_bench.results.plots import line_style

    n = len(a.methods)
    fig = Figure(figsize=(2.6 * len(AGGREGATES) + 1.5, 0.8 + 0.3 * n), layout="constrained")
    axes = fig.subplots(1, len(AGGREGATES), sharey=True)
    order = a.methods[::-1]
    for ax, (name, _, _) in zip(axes, AGGREGATES):
        for k, m in enumerate(order):
            v, lo, hi = a.values[m][name]
            color = line_style(a.methods.index(m))[0]
            ax.barh(k, hi - lo, left=lo, height=0.6, color=color, alpha=0.75)
            ax.vlines(v, k - 0.3, k + 0.3, color="black", lw=1.2)
        ax.set_title(name + (" (lower is better)" if name == "optimality gap" else ""), fontsize=9)
        ax.set_xlabel("p_i(end)", fontsize=8)
        ax.set_xlim(-0.02, 1.02)
        ax.grid(axis="x", color="0.9")
    axes[0].set_yticks(range(n), order, fontsize=8)
    fig.suptitle(f"{a.stream}: aggregates over tasks and seeds (stratified bootstrap)", fontsize=10)
    return fig


def profile_figure(a: StreamAggregates) -> Any:
    """One stream's performance profiles: the fraction of (seed, task) runs scoring above tau, with intervals."""
    from matplotlib.figure import Figure

    from corl_bench.results.plots import line_style

    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for j, m in enumerate(a.methods):
        prof, lo, hi = a.profiles[m]
        color, _, ls = line_style(j)
        ax.plot(a.profile_tau, prof, color=color, ls=ls, lw=1.6, label=m)
        ax.fill_between(a.profile_tau, lo, hi, color=color, alpha=0.15, lw=0)
    ax.set_xlabel("final performance p_i(end) threshold tau")
    ax.set_ylabel("fraction of runs with score > tau")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{a.stream}: performance profiles", fontsize=10)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7, frameon=False,
              ncol=1 if len(a.methods) <= 16 else 2)
    return fig


def write_aggregates(out: Path, groups: Sequence[Group], leader_aggs: Mapping[int, dict[str, M.Aggregate]],
                     aggs: Sequence[StreamAggregates], md: str, plots: bool = True) -> list[Path]:
    """aggregates.md, aggregates.csv and per stream the figures (P of every method, aggregates, profiles) in `out`."""
    from corl_bench.fsutil import atomic_write_text
    from corl_bench.results.plots import _save

    out.mkdir(parents=True, exist_ok=True)
    written = [out / "aggregates.md", out / "aggregates.csv"]
    atomic_write_text(written[0], md)
    atomic_write_text(written[1], aggregates_csv(aggs))
    if not plots:
        return written
    for s in ordered_streams(groups):
        fig = methods_figure(groups, leader_aggs, s)
        if fig is not None:
            _save(fig, out / f"methods_{slug(s)}.png")
            written.append(out / f"methods_{slug(s)}.png")
    for a in aggs:
        for stem, fig in (("aggregates", aggregates_figure(a)), ("profiles", profile_figure(a))):
            _save(fig, out / f"{stem}_{slug(a.stream)}.png")
            written.append(out / f"{stem}_{slug(a.stream)}.png")
    return written
