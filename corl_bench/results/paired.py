"""Paired comparisons of two algorithms over the same seeds (`corl-report --paired A,B`).

Within one seed the protocol evaluates every algorithm on the same goals and starts and trains it
on the same data, so the per-seed difference A - B removes the goal-to-goal noise that two
unpaired means both carry. This module pairs runs by (stream, preset, seed), refuses pairs whose
evaluation seeds or data differ, and reports each seed's difference with the mean and a 90%
Student-t interval over seeds (`scipy.stats.t`; with 3 seeds a percentile bootstrap interval can
never be wider than the three values, so it overstates certainty).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.read import RunResult

#: The quantities compared, each a function of the (I + 1, I) matrix: name -> (function, meaning).
QUANTITIES: dict[str, tuple[Callable[[np.ndarray], float], str]] = {
    "forgetting_before_last": (M.forgetting_before_last,
                               "mean F_i over the tasks before the last (F_i = p_i(i) - p_i(I-1))"),
    "performance": (M.final_performance, "P: mean final success over all tasks"),
    "own_training": (lambda R: float(M.own_training_per_task(R).mean()),
                     "mean p_i(i): each task right after its own training"),
}


class PairingError(ValueError):
    """Two runs of one seed that cannot be compared (different goals, data or stream)."""


@dataclass(frozen=True)
class Pair:
    """The runs of algorithms A and B for one (stream, preset, seed)."""

    stream: str
    preset: str
    seed: int
    a: RunResult
    b: RunResult


@dataclass(frozen=True)
class PairedSummary:
    """Per-seed values of a quantity for A and B, their differences, the mean and its interval."""

    quantity: str
    seeds: tuple[int, ...]
    a: tuple[float, ...]
    b: tuple[float, ...]
    diff: tuple[float, ...]
    mean: float
    ci: tuple[float, float]
    confidence: float


def _check_pair(a: RunResult, b: RunResult) -> None:
    where = f"{a.stream} seed {a.seed}"
    if a.tasks != b.tasks:
        raise PairingError(f"{where}: {a.algo} ran tasks {a.tasks}, {b.algo} ran {b.tasks}")
    if a.config.get("eval_seeds") != b.config.get("eval_seeds"):
        raise PairingError(f"{where}: {a.algo} and {b.algo} were evaluated on different goals (eval_seeds differ); "
                           "rerun one of them with the same protocol")
    sha_a = [d.get("sha256") for d in a.config.get("train_data") or []]
    sha_b = [d.get("sha256") for d in b.config.get("train_data") or []]
    if sha_a != sha_b:
        raise PairingError(f"{where}: {a.algo} and {b.algo} trained on different datasets (train_data sha256 "
                           "differ); rerun one of them on the other's data")


def is_default_arm(r: RunResult) -> bool:
    """A run of its algorithm's defaults: no overrides, the protocol preset's own budget and curve
    evaluations (no --steps-per-task, no --evals-per-task: a run with 5 evaluations per task is a
    cell of its own, not a second default run of its seed), clean unmixed data (the cells of a grid
    or a factor table are compared by `corl-report --grid` / `--factors`). --eval-episodes is not
    checked: quick-track runs gave the preset's 20 explicitly."""
    rc = r.config.get("run_config")
    rc = rc if isinstance(rc, dict) else {}
    return (not r.overrides and rc.get("steps_per_task") is None and rc.get("evals_per_task") is None
            and not rc.get("mixed_data") and r.obs_noise is None)


def pair_runs(runs: Sequence[RunResult], algo_a: str, algo_b: str) -> list[Pair]:
    """Every (stream, preset, seed) where both algorithms have a default-arm run (`is_default_arm`), in order;
    PairingError when a pair's goals or data differ, ValueError when no pair exists."""
    by_key: dict[tuple[str, str, int, str], RunResult] = {}
    for r in runs:
        if r.algo in (algo_a, algo_b) and is_default_arm(r):
            key = (r.stream, r.preset, r.seed, r.algo)
            if key in by_key:
                raise PairingError(f"{r.stream} seed {r.seed}: two runs of {r.algo} with its defaults "
                                   f"({by_key[key].path}, {r.path}); give corl-report one of them")
            by_key[key] = r
    pairs = []
    for (stream, preset, seed, algo), ra in sorted(by_key.items()):
        if algo != algo_a or (stream, preset, seed, algo_b) not in by_key:
            continue
        rb = by_key[(stream, preset, seed, algo_b)]
        _check_pair(ra, rb)
        pairs.append(Pair(stream, preset, seed, ra, rb))
    if not pairs:
        have = sorted({f"{r.algo} seed {r.seed}" for r in runs if r.algo in (algo_a, algo_b)})
        raise ValueError(f"no seed has runs of both {algo_a} and {algo_b} (found: {', '.join(have) or 'none'})")
    return pairs


def precision_mismatches(pairs: Sequence[Pair], names: tuple[str, str] | None = None) -> list[str]:
    """One line per kind of precision mismatch among the pairs, naming its seeds: the two runs trained
    or sampled at different precisions, or either run's precision is unknown. A paired difference
    then mixes numerics with the method. `names` are what to call the two sides (default: the
    runs' algorithms)."""
    kinds: dict[tuple[str, str, str, str, str, str], list[int]] = {}
    for p in pairs:
        na, nb = p.a.numerics, p.b.numerics
        if na != nb or "unknown" in (*na.values(), *nb.values()):
            def desc(n: dict[str, str]) -> str:
                return f"train {n['train']}, sample {n['sample']}"
            verb = "different precisions" if na != nb else "runs of unrecorded precision"
            a, b = names or (p.a.algo, p.b.algo)
            kinds.setdefault((p.stream, verb, a, desc(na), b, desc(nb)), []).append(p.seed)
    return [f"{stream} {_seeds_pair(seeds)} {verb}: {a} ({da}) against {b} ({db})"
            for (stream, verb, a, da, b, db), seeds in kinds.items()]


def _seeds_pair(seeds: Sequence[int]) -> str:
    """'seed 0 pairs' or 'seeds 0, 1 pair': the subject and verb of a mismatch line."""
    many = len(seeds) > 1
    return f"seed{'s' if many else ''} {', '.join(map(str, seeds))} pair{'' if many else 's'}"


def _machine_verb(a: RunResult, b: RunResult) -> str | None:
    """How two runs' machine records differ (None: one recorded class, model and instruction sets)."""
    (ma, ia), (mb, ib) = a.cpu_class, b.cpu_class
    if ma != mb or (ia and ib and ia != ib):
        return "two machine classes"
    if "unknown" in (ma, mb):
        return "unrecorded machines"
    if (ia is None) != (ib is None):
        return "one CPU model whose instruction sets only one run recorded"
    return None


def machine_mismatches(pairs: Sequence[Pair], names: tuple[str, str] | None = None) -> list[str]:
    """One line per kind of machine mismatch among the pairs, naming its seeds: runs on different
    machine classes (CPU model, or vector instruction sets where both runs recorded them), on
    unrecorded ones, or of one model whose sets only one run recorded. Such a pair is still paired by
    data and goals, but its difference also holds the two machines' numerics, so a table says so.
    `names` are what to call the two sides (default: the runs' algorithms)."""
    from corl_bench.results.tables import machine_class_text  # recorded strings carry no markup

    kinds: dict[tuple[str, str, str, str, str, str], list[int]] = {}
    for p in pairs:
        verb = _machine_verb(p.a, p.b)
        if verb is None:
            continue
        a, b = names or (p.a.algo, p.b.algo)
        kinds.setdefault((p.stream, verb, a, machine_class_text(*p.a.cpu_class), b,
                          machine_class_text(*p.b.cpu_class)), []).append(p.seed)
    return [f"{stream} {_seeds_pair(seeds)} runs of {verb}: {a} on {da} against {b} on {db}"
            for (stream, verb, a, da, b, db), seeds in kinds.items()]


def same_machine_pairs(pairs: Sequence[Pair]) -> tuple[list[Pair], list[Pair]]:
    """(kept, left out): `--same-machine` keeps only the pairs whose two runs recorded one machine
    class, so a difference holds no second machine's numerics (at the cost of seeds)."""
    same = [_machine_verb(p.a, p.b) is None for p in pairs]
    return [p for p, s in zip(pairs, same) if s], [p for p, s in zip(pairs, same) if not s]


def mismatch_notes(kinds: Sequence[tuple[str, Sequence[str]]], escape: Callable[[str], str] = str) -> list[str]:
    """Warn each (title, lines) kind's lines and return one '*Title*: a; b.' note per kind that has
    any (`escape`: how a line goes into the note): the *Precision* and *Machines* notes of a table."""
    from corl_bench.results.aggregate import warn

    notes = []
    for title, lines in kinds:
        for line in lines:
            warn(line)
        if lines:
            notes.append(f"*{title}*: " + "; ".join(escape(line) for line in lines) + ".")
    return notes


def summarize(pairs: Sequence[Pair], quantity: str, confidence: float = 0.9) -> PairedSummary:
    """The per-seed values of `quantity` (a key of `QUANTITIES`) for A and B and their paired difference."""
    fn = QUANTITIES[quantity][0]
    a = tuple(fn(p.a.matrix) for p in pairs)
    b = tuple(fn(p.b.matrix) for p in pairs)
    diff = tuple(x - y for x, y in zip(a, b))
    return PairedSummary(quantity, tuple(p.seed for p in pairs), a, b, diff, float(np.mean(diff)),
                         M.t_interval(diff, confidence), confidence)


def _f(x: float) -> str:
    return "—" if not math.isfinite(x) else f"{x:+.2f}"


def paired_markdown(pairs: Sequence[Pair], confidence: float = 0.9, left_out: Sequence[Pair] = ()) -> str:
    """Markdown: one table per quantity (a row per seed, then the mean and its t interval), then
    each task's success (or return) right after its own training and its forgetting, for both
    algorithms; `left_out`: pairs `--same-machine` dropped, named in a note."""
    from corl_bench.results.tables import md_text

    a_name, b_name = md_text(pairs[0].a.algo), md_text(pairs[0].b.algo)
    value = "return" if pairs[0].a.metric_kind == "return" else "success"  # what the cells hold
    streams = sorted({md_text(p.stream) for p in pairs})
    out = [f"**{a_name} against {b_name}, paired by seed** ({', '.join(streams)}; {len(pairs)} seed(s); "
           f"difference = {a_name} - {b_name}; {int(confidence * 100)}% Student-t interval over seeds)", ""]
    for q, (_, meaning) in QUANTITIES.items():
        s = summarize(pairs, q, confidence)
        out += [f"*{q}*: {meaning.replace('success', value)}", "",
                f"| seed | {a_name} | {b_name} | difference |", "|---|---|---|---|"]
        out += [f"| {seed} | {x:.2f} | {y:.2f} | {_f(d)} |" for seed, x, y, d in zip(s.seeds, s.a, s.b, s.diff)]
        ci = "—" if not math.isfinite(s.ci[0]) else f"[{s.ci[0]:+.2f}, {s.ci[1]:+.2f}]"
        out += [f"| mean | {np.mean(s.a):.2f} | {np.mean(s.b):.2f} | {_f(s.mean)} {ci} |", ""]
    for note in mismatch_notes((("Precision", precision_mismatches(pairs)), ("Machines", machine_mismatches(pairs)),
                                ("Left out by --same-machine", machine_mismatches(left_out)))):
        out += [note, ""]
    tasks = [md_text(t) for t in pairs[0].a.tasks]
    per_task = ((f"{value.capitalize()} right after its own training", "p_i(i)", M.own_training_per_task),
                ("Forgetting per task", "F_i = p_i(i) - p_i(I-1); negative: the task gained later",
                 M.forgetting_per_task))
    for title, what, fn in per_task:
        out += [f"*{title}* ({what}, mean over seeds)", "",
                "| task | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
        for name, runs in ((a_name, [p.a for p in pairs]), (b_name, [p.b for p in pairs])):
            vals = np.mean([fn(r.matrix) for r in runs], axis=0)
            out.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
        out.append("")
    return "\n".join(out)
