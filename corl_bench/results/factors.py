"""A factor table: every arm and cell of an experiment against one base arm, paired by seed
(`corl-report --factors STREAM:ALGO`).

The base is the default-arm runs (no overrides, the preset's budget, clean data) of ALGO on
STREAM, e.g. `cod` on `cw10@paper`; or, where ALGO is a group's label as the tables print it
(`cod-norehearsal (temperature=0, re-evaluated)`), that group's runs, so that a cell can be the
base of its own comparisons. Every other group among the runs is a row if its tasks are
the base's tasks or their first k: another data version of the same stream (the data factor),
a `--set` cell (memory), a `--steps-per-task` cell (budget), another algorithm (an arm), or a
run on the stream's first k tasks. Within one seed a prefix stream trains exactly as the full
stream does up to its last task (same data order, same goals: tested), so such a row is compared
with the base's matrix cut to those k tasks after task k - 1.

Each row gives its own P, F and forgetting before the last task (means over its seeds) and the
paired differences row - base over the seeds both have, with a 90 % Student-t interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.aggregate import group_runs
from corl_bench.results.paired import (
    Pair,
    is_default_arm,
    machine_mismatches,
    mismatch_notes,
    precision_mismatches,
    same_machine_pairs,
)
from corl_bench.results.read import RunResult
from corl_bench.results.store import RunFormatError
from corl_bench.results.tables import md_text

#: (key, title, function of the matrix) of the quantities a factor table shows.
QUANTITIES = (("performance", "P", M.final_performance),
              ("forgetting", "F", M.forgetting),
              ("forgetting_before_last", "F before last", M.forgetting_before_last))


@dataclass(frozen=True)
class FactorRow:
    """One arm or cell: its label, stream, data size, budget, seeds, means and paired differences."""

    label: str
    stream: str
    data_episodes: str
    steps_per_task: int
    seeds: tuple[int, ...]
    means: dict[str, float]
    paired_seeds: tuple[int, ...]
    diffs: dict[str, tuple[float, tuple[float, float]]]  # key -> (mean difference, CI)
    is_base: bool = False
    mixed_precision: tuple[str, ...] = ()  # one line per kind of pair whose runs' numerics differ
    mixed_machines: tuple[str, ...] = ()  # one line per kind of pair whose runs' machine classes differ
    left_out: tuple[str, ...] = ()  # pairs --same-machine dropped, one line per kind


def parse_factor_spec(text: str) -> tuple[str, str]:
    """'STREAM:ALGO' (e.g. 'cw10@paper:cod') as (stream, algo)."""
    stream, sep, algo = text.rpartition(":")
    if not sep or not stream or not algo:
        raise RunFormatError(f"--factors takes STREAM:ALGO, e.g. cw10@paper:cod; got {text!r}")
    return stream, algo


def _cut(R: np.ndarray, k: int) -> np.ndarray:
    """The matrix of the first k positions after position k - 1 was trained: rows -1..k-1, columns 0..k-1."""
    return R[: k + 1, :k]


def _eval_seeds(r: RunResult, k: int) -> list:
    per = (r.config.get("eval_seeds") or {}).get("per_position")
    return list(per[:k]) if isinstance(per, list) else []


def factor_rows(runs: Sequence[RunResult], stream: str, algo: str, confidence: float = 0.9,
                same_machine: bool = False) -> list[FactorRow]:
    """The base row (ALGO's default arm on STREAM, or the group labelled ALGO) first, then every
    comparable group; `same_machine` pairs only runs of one recorded machine class."""
    groups = group_runs(list(runs))
    labelled = [g for g in groups if g.stream == stream and g.label == algo]
    if len(labelled) > 1:  # a label names its group; two alike would make the base a guess
        paths = "; ".join(str(g.runs[0].path) for g in labelled)
        raise RunFormatError(f"--factors {stream}:{algo}: {len(labelled)} groups have that label (first runs: "
                             f"{paths}); give corl-report the runs of one")
    if labelled:
        base_list = list(labelled[0].runs)
    else:
        base_list = [r for r in runs if r.stream == stream and r.algo == algo and is_default_arm(r)]
    if not base_list:
        have = sorted({f"{r.stream}:{r.algo}" for r in runs})
        labels = sorted(g.label for g in groups if g.stream == stream)
        raise RunFormatError(f"--factors {stream}:{algo}: no default-arm run of {algo} on {stream} "
                             f"(found: {', '.join(have[:12]) or 'none'}"
                             + (f"; or give a group's label: {', '.join(labels[:12])}" if labels else "") + ")")
    presets = sorted({r.preset for r in base_list})
    if len(presets) > 1:
        raise RunFormatError(f"--factors {stream}:{algo}: its default runs have several presets ({presets}); give "
                             "corl-report the runs of one")
    base_runs: dict[int, RunResult] = {}
    for r in base_list:
        if r.seed in base_runs:
            raise RunFormatError(f"{stream} seed {r.seed}: two default runs of {algo} ({base_runs[r.seed].path}, "
                                 f"{r.path}); give corl-report one of them")
        base_runs[r.seed] = r
    tasks = base_list[0].tasks
    rows = []
    for g in groups:
        k = len(g.tasks)
        if g.tasks != tasks[:k] or g.preset != presets[0]:
            continue
        is_base = (g is labelled[0] if labelled else
                   g.stream == stream and g.algo == algo and all(is_default_arm(r) for r in g.runs))
        means = {key: float(np.mean([fn(r.matrix) for r in g.runs])) for key, _, fn in QUANTITIES}
        diffs: dict[str, tuple[float, tuple[float, float]]] = {}
        pairs: list[Pair] = []
        dropped: list[Pair] = []
        if not is_base:
            for r in g.runs:
                b = base_runs.get(r.seed)
                if b is None:
                    continue
                if _eval_seeds(r, k) != _eval_seeds(b, k):
                    raise RunFormatError(f"{r.path} and {b.path} (seed {r.seed}) were evaluated on different goals; "
                                         "they cannot be paired")
                pairs.append(Pair(g.stream, g.preset, r.seed, r, b))
            if same_machine:
                pairs, dropped = same_machine_pairs(pairs)
            for key, _, fn in QUANTITIES:
                d = [fn(p.a.matrix) - fn(_cut(p.b.matrix, k)) for p in pairs]
                if d:
                    diffs[key] = (float(np.mean(d)), M.t_interval(d, confidence))
        sides = (g.label, "the base")
        mixed = tuple(precision_mismatches(pairs, sides))
        machines = tuple(machine_mismatches(pairs, sides))
        left_out = tuple(machine_mismatches(dropped, sides))
        label = g.label
        eps = "/".join(str(e) for e in sorted(set(g.data_episodes))) or "—"
        rows.append(FactorRow(label, g.stream, eps, g.steps_per_task, tuple(g.seeds), means,
                              tuple(p.seed for p in pairs), diffs, is_base, mixed, machines, left_out))
    rows.sort(key=lambda r: (not r.is_base, r.stream != stream, r.stream, r.label))
    return rows


def _diff_cell(v: tuple[float, tuple[float, float]] | None) -> str:
    if v is None:
        return "—"
    mean, (lo, hi) = v
    return f"{mean:+.2f}" if not math.isfinite(lo) else f"{mean:+.2f} [{lo:+.2f}, {hi:+.2f}]"


def factor_markdown(rows: Sequence[FactorRow], stream: str, algo: str, confidence: float = 0.9) -> str:
    """The factor table as markdown: a caption, then one row per arm or cell."""
    pct = round(100 * confidence)
    out = [f"**Factors against {algo} on {stream}, paired by seed** (each row's own means over its seeds; "
           f"Δ = row − base over the seeds both have, {pct}% Student-t interval, the value alone for one seed; "
           "a row on the stream's first k tasks is compared with the base after its task k − 1, on those tasks)",
           "", "| arm / cell | stream | data (ep/task) | steps/task | seeds | "
           + " | ".join(t for _, t, _ in QUANTITIES) + " | " + " | ".join(f"Δ {t}" for _, t, _ in QUANTITIES) + " |",
           "|---|---|---|---|---|" + "---|" * (2 * len(QUANTITIES))]
    for r in rows:
        label = f"**{r.label}** (base)" if r.is_base else r.label
        seeds = ",".join(map(str, r.seeds)) + ("" if r.is_base else f" ({len(r.paired_seeds)} paired)")
        cells = [f"{r.means[k]:.2f}" for k, _, _ in QUANTITIES]
        diffs = ["—" if r.is_base else _diff_cell(r.diffs.get(k)) for k, _, _ in QUANTITIES]
        head = f"| {md_text(label)} | {md_text(r.stream)} | {r.data_episodes} | {r.steps_per_task} | {seeds} | "
        out.append(head + " | ".join(cells + diffs) + " |")
    kinds = (("Precision", [line for r in rows for line in r.mixed_precision]),
             ("Machines", [line for r in rows for line in r.mixed_machines]),
             ("Left out by --same-machine", [line for r in rows for line in r.left_out]))
    for note in mismatch_notes(kinds, lambda line: md_text(line, 400)):
        out += ["", note]
    return "\n".join(out) + "\n"
