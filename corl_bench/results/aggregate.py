"""Grouping runs into leaderboard entries (the seeds of one setting), reference AUCs, aggregation."""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.read import RunResult
from corl_bench.results.store import CURVES_FILE, RunFormatError

# ----------------------------------------------------------------------------- report



@dataclass
class Group:
    """The seeds of one (algo, stream, preset, budget, evaluation episodes, overrides, training data size)."""

    algo: str
    stream: str
    preset: str
    metric_kind: str
    tasks: list[str]
    steps_per_task: int
    runs: list[RunResult] = field(default_factory=list)
    label: str = ""  # the algorithm as shown (algo, plus what tells apart its groups on one stream)
    per_run: list[dict[str, Any]] = field(default_factory=list)  # run_metrics of each run
    eval_episodes: tuple[int, ...] = ()
    overrides: tuple[str, ...] = ()
    qualities: list[str | None] = field(default_factory=list)
    data_episodes: tuple[int, ...] = ()  # training episodes per position (empty: not recorded)

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    @property
    def kept_data_fractions(self) -> list[float | None]:
        return sorted({r.kept_data_fraction for r in self.runs}, key=lambda v: (v is None, v or 0.0))


#: Where `warn` collects while `collected_warnings` is active (None: it prints at once).
_COLLECTED: list[tuple[str, str]] | None = None


def warn(msg: str, kind: str | None = None) -> None:
    """A one-line corl-report warning: printed now, or collected (with its `kind`, default its first
    words) for `collected_warnings`' summary."""
    if _COLLECTED is not None:
        _COLLECTED.append((kind or " ".join(msg.split()[:3]), msg))
        return
    print(f"corl-report: warning: {msg}", file=sys.stderr)


@contextlib.contextmanager
def collected_warnings() -> Iterator[list[tuple[str, str]]]:
    """Collect `warn`'s (kind, message) pairs instead of printing them, for a report's summary line."""
    global _COLLECTED
    outer, _COLLECTED = _COLLECTED, []
    try:
        yield _COLLECTED
    finally:
        _COLLECTED = outer


#: Up to this many warnings print one per line; more print as one summary line (`--warnings all`: every one).
WARNINGS_SHOWN = 3


def print_warnings(collected: Sequence[tuple[str, str]], show_all: bool = False) -> None:
    """The collected warnings on stderr: each on its line when few (or `show_all`), else one line with
    the count per kind and how to see them all."""
    if not collected:
        return
    if show_all or len(collected) <= WARNINGS_SHOWN:
        for _, msg in collected:
            print(f"corl-report: warning: {msg}", file=sys.stderr)
        return
    kinds: dict[str, int] = {}
    for kind, _ in collected:
        kinds[kind] = kinds.get(kind, 0) + 1
    parts = "; ".join(f"{n} {k}" for k, n in sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0])))
    print(f"corl-report: {len(collected)} warnings ({parts}); see each with --warnings all", file=sys.stderr)


def _qualities_of(r: RunResult) -> list[str | None]:
    q = r.config.get("qualities")
    if isinstance(q, list) and len(q) == r.n_tasks:
        return [str(v) for v in q]
    return [None] * r.n_tasks


def _data_episodes_of(r: RunResult) -> tuple[int, ...]:
    """Training episodes per stream position, from config.json's `train_data` (empty when not recorded)."""
    td = r.config.get("train_data")
    if not isinstance(td, list) or not td:
        return ()
    try:
        return tuple(int(t["episodes"]) for t in td)
    except (KeyError, TypeError, ValueError):
        return ()


def _trained_mixed(r: RunResult) -> bool:
    """Whether `r` trained on datasets of differing sizes as a mix (`--mixed-data`, or before the
    run recorded that flag, sizes that differ off any data version): a data version's own per-task
    sizes (the paper's 999 episodes for Ant-dir goal 19 beside 1,000) are no mix."""
    rc = r.config.get("run_config") or {}
    if "mixed_data" in rc:
        return bool(rc["mixed_data"])
    return not rc.get("data_version")


def group_runs(runs: Sequence[RunResult]) -> list[Group]:
    """Runs grouped by (algo, stream, preset, steps per task, evaluation episodes, overrides,
    training episodes per task, observation noise, evaluations per task, re-evaluated or not), sorted;
    tasks must agree within a group. Groups of one algorithm on one stream get labels that say what
    tells them apart (e.g. `alpha (paper)`, `alpha (500 steps)`, `alpha (data 50 ep/task)`, `alpha (5
    evaluations per task)`); a re-evaluation (`corl-run --reevaluate`) always says so."""
    groups: dict[tuple[Any, ...], Group] = {}
    for r in runs:
        key = (r.algo, r.stream, r.preset, r.steps_per_task, tuple(r.eval_episodes), r.overrides,
               _data_episodes_of(r), r.obs_noise or "", r.evals_per_task, r.reevaluated_from is not None)
        g = groups.get(key)
        if g is None:
            g = groups[key] = Group(r.algo, r.stream, r.preset, r.metric_kind, r.tasks, r.steps_per_task,
                                    eval_episodes=tuple(r.eval_episodes), overrides=key[5],
                                    qualities=_qualities_of(r), data_episodes=key[6])
        elif r.tasks != g.tasks or r.metric_kind != g.metric_kind:
            raise RunFormatError(
                f"runs of {r.algo} on {r.stream} ({r.preset}) disagree on the task list or metric: "
                f"{g.runs[0].path} vs {r.path}; report them separately"
            )
        g.runs.append(r)
    siblings: dict[tuple[str, str], list[tuple[Any, ...]]] = {}
    for k in groups:
        siblings.setdefault((k[0], k[1]), []).append(k)
    for k, g in groups.items():
        g.runs.sort(key=lambda r: (r.seed, str(r.path)))
        others = siblings[(k[0], k[1])]
        parts = []
        if len({o[2] for o in others}) > 1:
            parts.append(g.preset)
        if len({o[3] for o in others}) > 1:
            parts.append(f"{g.steps_per_task} steps")
        if len({o[4] for o in others}) > 1:
            parts.append(f"{'/'.join(map(str, g.eval_episodes))} episodes")
        if len({o[5] for o in others}) > 1:
            parts.append(" ".join(g.overrides) or "defaults")
        if len(set(g.data_episodes)) > 1 and any(_trained_mixed(r) for r in g.runs):  # the label always says so
            parts.append(f"mixed data {'/'.join(map(str, sorted(set(g.data_episodes))))} ep/task")
        elif len({o[6] for o in others}) > 1:
            eps = sorted(set(g.data_episodes))
            parts.append(f"data {'/'.join(map(str, eps))} ep/task" if eps else "data not recorded")
        if len({o[7] for o in others}) > 1:
            parts.append(f"obs noise {k[7]}" if k[7] else "clean data")
        if k[8] != 1 and len({o[8] for o in others}) > 1:  # only the denser curve is marked
            parts.append(f"{k[8]} evaluations per task")
        if k[9]:  # always said: its wall time is evaluations only, its weights another row's
            parts.append("re-evaluated")
        g.label = f"{g.algo} ({', '.join(parts)})" if parts else g.algo
        seeds = g.seeds
        if len(set(seeds)) != len(seeds):
            warn(f"{g.label} on {g.stream}: the same seed appears more than once ({seeds}); all are counted")
    return [groups[k] for k in sorted(groups, key=lambda k: (k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8],
                                                              k[9]))]


#: (task, quality, steps per task, algorithm, data version) of single-task reference runs.
RefKey = tuple[str, str | None, int, str, str]


def reference_aucs(ref_runs: Sequence[RunResult]) -> dict[RefKey, float]:
    """AUC^b of every (task, quality, steps per task, algorithm, data version) with single-task reference runs:
    the mean over the reference seeds of the curve AUC (Continual World averages over seeds
    before normalizing). The quality is None where a run does not record it."""
    per_key: dict[RefKey, list[float]] = {}
    for r in ref_runs:
        if r.n_tasks != 1:
            warn(f"reference {r.path} has {r.n_tasks} tasks, not 1; ignored")
            continue
        if r.curves is None or not len(r.curves):
            warn(f"reference {r.path} has no {CURVES_FILE}; ignored")
            continue
        auc = float(M.curve_aucs(r.curves, 1)[0])
        if math.isfinite(auc):
            key = (r.tasks[0], _qualities_of(r)[0], r.steps_per_task, r.algo, r.data_version)
            per_key.setdefault(key, []).append(auc)
    return {k: float(np.mean(v)) for k, v in per_key.items()}


def reference_aucs_by_task(ref_runs: Sequence[RunResult]) -> dict[str, float]:
    """AUC^b by task name alone (every quality, budget and algorithm pooled); see `reference_aucs`."""
    pooled: dict[str, list[float]] = {}
    for (task, *_), auc in reference_aucs(ref_runs).items():
        pooled.setdefault(task, []).append(auc)
    return {t: float(np.mean(v)) for t, v in pooled.items()}


def group_reference(g: Group, refs: Mapping[RefKey, float]) -> tuple[list[float], set[str]]:
    """AUC^b per position of `g` and the algorithms it came from: reference runs of the same task,
    quality (where both record one), steps per task (Continual World compares curves on the
    same steps) and data version, of `g`'s own algorithm when there are such, else of every
    algorithm (averaged). NaN where none."""
    out, used = [], set()
    version = g.runs[0].data_version if g.runs else "small"
    for task, q in zip(g.tasks, g.qualities or [None] * len(g.tasks)):
        cands = {k: v for k, v in refs.items()
                 if k[0] == task and k[2] == g.steps_per_task and (k[1] == q or k[1] is None or q is None)
                 and k[4] == version}
        own = {k: v for k, v in cands.items() if k[3] == g.algo}
        pick = own or cands
        out.append(float(np.mean(list(pick.values()))) if pick else math.nan)
        used |= {k[3] for k in pick}
    return out, used


#: (key in the metrics dict, column title) of the leaderboard, success streams and return streams.
SUCCESS_COLUMNS = [("performance", "P"), ("ft", "FT"), ("ft_paper", "FT paper"), ("forgetting", "F"),
                   ("total_score", "P+FT-F")]
CW_COLUMNS = [("cw_performance", "CW P"), ("cw_forgetting", "CW F")]
RETURN_COLUMNS = [("mean_return", "mean return")]
NORMALIZED_RETURN_COLUMNS = SUCCESS_COLUMNS + [("mean_return", "mean return")]
CSV_METRICS = ["performance", "ft", "ft_paper", "ft_end", "forgetting", "total_score", "total_score_paper", "bwt",
               "mean_return",
               "cw_performance", "cw_forgetting", "cw_ft", "cw_ft_tasks", "wall_time_s"]


def aggregate_group(g: Group, confidence: float, n_resamples: int, seed: int,
                    method: str = "t") -> dict[str, M.Aggregate]:
    """Every metric of `g` over its seeds (`metrics.aggregate`: mean, std, CI by `method`)."""
    out = {}
    for key in CSV_METRICS:
        vals = [d.get(key) for d in g.per_run]
        vals = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
        if vals:
            out[key] = M.aggregate(vals, confidence, n_resamples, np.random.default_rng(seed), method=method)
    return out
