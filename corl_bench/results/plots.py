"""Leaderboard plots: learning curves and success matrices (matplotlib, Agg), in colour-blind-safe
colours (Okabe-Ito lines with line styles, viridis matrices)."""

from __future__ import annotations

import io
import textwrap
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench.fsutil import atomic_write_bytes
from corl_bench.results.aggregate import Group


def _title(ax: Any, fig: Any, text: str) -> None:
    """A title wrapped to the figure's width (a long label and stream name is never cut off)."""
    width = max(30, int(fig.get_figwidth() * 11))
    ax.set_title("\n".join(textwrap.wrap(text, width)), fontsize=10)


def _save(fig: Any, path: Path) -> None:
    """The figure as a PNG at `path`, written atomically (a reader never sees half an image)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())


def _task_boundaries(g: Group) -> list[float]:
    """Global steps where training moves to the next position: i * steps_per_task (the format's
    convention: global step = position * steps_per_task + step within the task)."""
    return [float(i * g.steps_per_task) for i in range(1, len(g.tasks))]


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")

#: Okabe & Ito's colour-blind-safe palette (black left out: it is the axes' colour).
OKABE_ITO = ("#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#999999")
#: SVG dash patterns, one per pass through the palette: 8 colours x 4 styles tell 32 lines apart.
DASHES = ("", "6,3", "2,2", "8,3,2,3")
#: The same line styles for matplotlib.
LINESTYLES = ("-", "--", ":", "-.")


def line_style(j: int) -> tuple[str, str, str]:
    """(colour, SVG dash pattern, matplotlib line style) of the `j`-th line: colours first, then styles."""
    k = (j // len(OKABE_ITO)) % len(DASHES)
    return OKABE_ITO[j % len(OKABE_ITO)], DASHES[k], LINESTYLES[k]


def curves_figure(g: Group) -> Any | None:
    """The curve figure of `g`: per eval task, the mean over seeds with a marker at every evaluation
    (open markers, one shape per task, so that overlapping curves stay visible), with more than one
    seed also each seed as a thin line and a ± std band; dashed lines at task changes. None when no
    run of the group has curves."""
    from matplotlib.figure import Figure

    runs = [r for r in g.runs if r.curves is not None and len(r.curves)]
    if not runs:
        return None
    step = np.concatenate([r.curves.step for r in runs])
    ev = np.concatenate([r.curves.eval_task for r in runs])
    val = np.concatenate([r.curves.value for r in runs])
    I = len(g.tasks)
    fig = Figure(figsize=(min(6 + 0.5 * I, 16), 4.5), layout="constrained")
    ax = fig.add_subplot()
    for j in range(I):
        sel = ev == j
        if not sel.any():
            continue
        s_u, inv = np.unique(step[sel], return_inverse=True)
        cnt = np.bincount(inv)
        mean = np.bincount(inv, weights=val[sel]) / cnt
        var = np.maximum(np.bincount(inv, weights=val[sel] ** 2) / cnt - mean ** 2, 0.0)
        color, _, ls = line_style(j)
        marker = MARKERS[j % len(MARKERS)]
        if len(runs) > 1:
            for r in runs:
                mine = r.curves.eval_task == j
                order = np.argsort(r.curves.step[mine], kind="stable")
                ax.plot(r.curves.step[mine][order], r.curves.value[mine][order], color=color, lw=0.6, alpha=0.45,
                        gid=f"seed-{r.seed}-task-{j}")
            sd = np.sqrt(var)
            lo, hi = mean - sd, mean + sd
            if g.metric_kind == "success":  # a success rate lies in [0, 1], and so does its band
                lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
            ax.fill_between(s_u, lo, hi, color=color, alpha=0.12, lw=0)
        ax.plot(s_u, mean, color=color, lw=1.5, ls=ls, marker=marker, ms=5, mfc="none", mew=1.2, alpha=0.9,
                label=f"{j}: {g.tasks[j]}", gid=f"mean-task-{j}")
    for b in _task_boundaries(g):
        ax.axvline(b, color="0.4", ls="--", lw=0.8)
    ax.set_xlabel("global training step")
    ax.set_ylabel("success rate" if g.metric_kind == "success" else "return")
    if g.metric_kind == "success":
        ax.set_ylim(-0.03, 1.03)
    what = f"mean of {len(runs)} seeds (markers), each seed (thin), ± std" if len(runs) > 1 else "one seed"
    _title(ax, fig, f"{g.label} on {g.stream}: {what}")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8 if I <= 12 else 7, frameon=False,
              ncol=1 if I <= 16 else 2)  # every task's entry fits beside the axes (cw20 included)
    return fig


def plot_curves(g: Group, path: Path) -> Path | None:
    """`curves_figure(g)` saved as a PNG at `path`; None when no run of the group has curves."""
    fig = curves_figure(g)
    if fig is None:
        return None
    _save(fig, path)
    return path


def plot_matrix(g: Group, path: Path) -> Path:
    """The evaluation matrix, mean over seeds, as an annotated heatmap."""
    from matplotlib.figure import Figure

    stack = np.stack([r.matrix for r in g.runs])
    with warnings.catch_warnings():  # an all-NaN "before" cell stays NaN (blank)
        warnings.simplefilter("ignore", RuntimeWarning)
        R = np.nanmean(stack, axis=0)
    I = len(g.tasks)
    size = max(4.0, 0.55 * I + 2.5)
    fig = Figure(figsize=(size + 1.5, size), layout="constrained")
    ax = fig.add_subplot()
    success = g.metric_kind == "success"
    masked = np.ma.masked_invalid(R)
    im = ax.imshow(masked, cmap="viridis", vmin=0.0 if success else None, vmax=1.0 if success else None,
                   aspect="auto")
    fig.colorbar(im, ax=ax, label="success rate" if success else "return")
    lo, hi = (0.0, 1.0) if success else (float(np.nanmin(R)), float(np.nanmax(R)))
    fs = 9 if I <= 10 else 6
    for r in range(I + 1):
        for c in range(I):
            v = R[r, c]
            if not np.isfinite(v):
                continue
            frac = (v - lo) / (hi - lo) if hi > lo else 0.5
            ax.text(c, r, f"{v:.2f}" if success else f"{v:.0f}", ha="center", va="center", fontsize=fs,
                    color="black" if frac > 0.6 else "white")
    ax.set_xticks(range(I), [f"{j}: {t}" for j, t in enumerate(g.tasks)], rotation=60, ha="right",
                  fontsize=fs)
    ax.set_yticks(range(I + 1), ["before"] + [f"after {k}" for k in range(I)], fontsize=fs)
    ax.set_xlabel("evaluated task (stream position)")
    ax.set_ylabel("after training position")
    _title(ax, fig, f"{g.label} on {g.stream}: evaluation matrix, mean over {len(g.runs)} seed(s)")
    _save(fig, path)
    return path
