"""Continual-learning metrics as pure functions of the evaluation matrix and of curves.

NumPy (and SciPy's t quantile): no torch, no environments, no pandas. Every function takes arrays and returns
numbers or arrays; nothing reads or writes files (that is `corl_bench.results`).

The evaluation matrix
---------------------
`R` has shape (I + 1, I) for a stream of I tasks. Row 0 is the evaluation before any training
(k = -1); row k + 1 the evaluation after training task k. `R[k + 1, j] = p_j(k)`: the success rate
(or the return) on the task at stream position j after training the task at position k.

The matrix is *positional*: a task that appears twice in a stream (CW20 = CW10 twice) is two
columns, and every metric is per stream position. Nothing here looks at task names.

Row 0 (before any training) may hold NaN when that evaluation was skipped. Rows 1..I must be
finite.

p_i(start)
----------
The paper's forward transfer needs p_i at the start of position i's training: evaluated after
`begin_task(i)` (data attached, normalizer fitted) and before the first update. The harness
measures it for every position (`start_eval.parquet`) and passes it as `start`. Without it the
matrix's R[i, i] (evaluated before `begin_task(i)`, i.e. without task i's normalizer) stands in.
`ft_p0="zero"` applies t-DGR's convention p_0(start) := 0; the default `"measured"` uses the
measured value, as the paper's text says.

Two forward-transfer definitions
--------------------------------
`forward_transfer` is the paper's FT formula from the matrix. With p_i(start) measured after
`begin_task(i)` it is reported as `ft`; with the paper's and t-DGR's own start value, the model
trained through task i-1 evaluated on task i (R[i-1][i]) and 0 for the first task, as `ft_paper`.
`cw_forward_transfer` is Continual World's FT from curves and a single-task reference run,
reported as `cw_ft`. They measure different things and must never share a name. See
docs/metrics.md.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

#: The paper's constant reference AUC in its forward transfer (a task learned "from nothing").
AUC_REF = 0.5

METRIC_KINDS = ("success", "return")

#: Conventions for p_0(start) in the paper's FT: the measured value, or t-DGR's p_0 := 0.
FT_P0 = ("measured", "zero")

#: Continual World's performance and forgetting average the last this many logged evaluations of a window.
CW_LAST = 5


# ----------------------------------------------------------------------------- the matrix

def check_matrix(R: Any) -> np.ndarray:
    """`R` as a float64 array of shape (I + 1, I), I >= 1, with finite rows 1..I; else ValueError."""
    M = np.asarray(R, dtype=np.float64)
    if M.ndim != 2 or M.shape[1] < 1 or M.shape[0] != M.shape[1] + 1:
        raise ValueError(
            f"an evaluation matrix has shape (I + 1, I) (row 0 = before training, row k + 1 = after "
            f"task k); got shape {M.shape}"
        )
    if not np.all(np.isfinite(M[1:])):
        bad = [(int(r) - 1, int(c)) for r, c in np.argwhere(~np.isfinite(M[1:])) + (1, 0)]
        raise ValueError(f"evaluation matrix has missing/non-finite cells (after_task, eval_task): {bad[:10]}")
    return M


def n_tasks(R: Any) -> int:
    """The number of stream positions I of an (I + 1, I) matrix."""
    return int(check_matrix(R).shape[1])


def final_performance_per_task(R: Any) -> np.ndarray:
    """p_j(I - 1) for every position j: the last row of the matrix."""
    return check_matrix(R)[-1].copy()


def final_performance(R: Any) -> float:
    """P = mean_j p_j(I - 1): the average performance after training the whole stream."""
    return float(final_performance_per_task(R).mean())


def forgetting_per_task(R: Any) -> np.ndarray:
    """F_i = p_i(i) - p_i(I - 1) for every position i (the last position has F = 0)."""
    M = check_matrix(R)
    idx = np.arange(M.shape[1])
    return M[idx + 1, idx] - M[-1]


def forgetting(R: Any) -> float:
    """F = mean_i F_i (paper): how much of what was reached at the end of its training was lost."""
    return float(forgetting_per_task(R).mean())


def own_training_per_task(R: Any) -> np.ndarray:
    """p_i(i) for every position: the performance on task i right after its own training (what a
    method that shares its steps with old tasks, such as rehearsal, may pay for)."""
    M = check_matrix(R)
    idx = np.arange(M.shape[1])
    return M[idx + 1, idx].copy()


def forgetting_before_last(R: Any) -> float:
    """Mean F_i over the positions before the last (the last cannot be forgotten: its F is 0 by
    definition, which dilutes F); NaN for a one-task stream."""
    f = forgetting_per_task(R)[:-1]
    return float(f.mean()) if f.size else float("nan")


def start_values(R: Any, start: Any = None, ft_p0: str = "measured") -> np.ndarray:
    """p_i(start) for every position: `start` (the harness's evaluation after `begin_task(i)`,
    before the first update) or, without it, the matrix's R[i, i]; `ft_p0="zero"` sets p_0 := 0
    (t-DGR's convention). ValueError when a needed value is missing."""
    if ft_p0 not in FT_P0:
        raise ValueError(f"ft_p0 must be one of {FT_P0}; got {ft_p0!r}")
    M = check_matrix(R)
    idx = np.arange(M.shape[1])
    if start is None:
        s = M[idx, idx].copy()
    else:
        s = np.array(start, dtype=np.float64).reshape(-1)
        if s.shape != (M.shape[1],):
            raise ValueError(f"start needs one value per position ({M.shape[1]}); got shape {s.shape}")
    if ft_p0 == "zero":
        s[0] = 0.0
    bad = np.flatnonzero(~np.isfinite(s))
    if bad.size:
        raise ValueError(f"p_i(start) is missing for positions {bad.tolist()} (pass start=, or ft_p0='zero' "
                         "when only p_0 is missing)")
    return s


def forward_transfer_per_task(R: Any, start: Any = None, ft_p0: str = "measured") -> np.ndarray:
    """The paper's FT_i = (AUC_i - 0.5) / (1 - 0.5), AUC_i = (p_i(start) + p_i(i)) / 2.

    Equivalently FT_i = p_i(start) + p_i(i) - 1 <= p_i(start): FT near 1 needs near-perfect
    zero-shot success. `start` and `ft_p0` as in `start_values`.
    """
    M = check_matrix(R)
    idx = np.arange(M.shape[1])
    auc = (start_values(M, start, ft_p0) + M[idx + 1, idx]) / 2.0
    return (auc - AUC_REF) / (1.0 - AUC_REF)


def forward_transfer(R: Any, start: Any = None, ft_p0: str = "measured") -> float:
    """FT = mean_i FT_i, the paper's forward transfer (reported as `ft`)."""
    return float(forward_transfer_per_task(R, start, ft_p0).mean())


def paper_start_values(R: Any, restarts: Sequence[int] = ()) -> np.ndarray:
    """The paper's and t-DGR's p_i(start): R[i-1][i], the model trained through task i - 1
    evaluated on task i (the matrix's row i), and 0 for the first task and for every position in
    `restarts` (t-DGR's CW20 starts its second pass of CW10 at 0 again: position 10)."""
    s = start_values(R, None, "zero")
    ks = [int(k) for k in restarts]
    bad = [k for k in ks if not 0 < k < s.size]
    if bad:
        raise ValueError(f"restart positions {bad} are outside 1..{s.size - 1}")
    s[ks] = 0.0
    return s


def forward_transfer_paper_per_task(R: Any, restarts: Sequence[int] = ()) -> np.ndarray:
    """FT_i with the paper's start value (`paper_start_values`): R[i-1][i] + p_i(i) - 1."""
    return forward_transfer_per_task(R, paper_start_values(R, restarts))


def forward_transfer_paper(R: Any, restarts: Sequence[int] = ()) -> float:
    """The paper's and t-DGR's FT, reported as `ft_paper`: mean of `forward_transfer_paper_per_task`."""
    return float(forward_transfer_paper_per_task(R, restarts).mean())


def forward_transfer_end_per_task(R: Any) -> np.ndarray:
    """FT_i with the success after the task's own training in both AUC points: 2 p_i(i) - 1. Not a
    transfer measure (it never looks before training); it is the reading under which numbers near
    the CoD paper's 0.89 come out, reported as `ft_end` so that it never passes for `ft`."""
    M = check_matrix(R)
    idx = np.arange(M.shape[1])
    return 2.0 * M[idx + 1, idx] - 1.0


def forward_transfer_end(R: Any) -> float:
    """`ft_end`: the mean of `forward_transfer_end_per_task`."""
    return float(forward_transfer_end_per_task(R).mean())


def total_score(R: Any, start: Any = None, ft_p0: str = "measured") -> float:
    """The paper's total score P + FT - F."""
    return final_performance(R) + forward_transfer(R, start, ft_p0) - forgetting(R)


def backward_transfer_per_task(R: Any) -> np.ndarray:
    """p_i(I - 1) - p_i(i) for positions i < I - 1 (Lopez-Paz & Ranzato, 2017); length I - 1."""
    M = check_matrix(R)
    idx = np.arange(M.shape[1] - 1)
    return M[-1, idx] - M[idx + 1, idx]


def backward_transfer(R: Any) -> float:
    """BWT = mean over i < I - 1 of p_i(I - 1) - p_i(i); NaN for a one-task stream (empty mean)."""
    v = backward_transfer_per_task(R)
    return float(v.mean()) if v.size else float("nan")


def normalize_returns(R: Any, low: Any, high: Any) -> np.ndarray:
    """(R - low) / (high - low), `low`/`high` scalars or one value per position (columns)."""
    M = np.asarray(R, dtype=np.float64)
    lo = np.broadcast_to(np.asarray(low, dtype=np.float64), (M.shape[1],))
    hi = np.broadcast_to(np.asarray(high, dtype=np.float64), (M.shape[1],))
    if np.any(hi <= lo):
        raise ValueError(f"return range needs high > low for every task; got low={lo}, high={hi}")
    return (M - lo) / (hi - lo)


# ----------------------------------------------------------------------------- curves (Continual World)

def _curve_columns(curves: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """step, train_task, eval_task, value from a mapping of columns (dict, DataFrame, ...)."""
    try:
        cols = [np.asarray(curves[k]) for k in ("step", "train_task", "eval_task", "value")]
    except (KeyError, IndexError, TypeError) as exc:
        raise ValueError(
            "curves need the columns step, train_task, eval_task and value (a mapping of column "
            f"name to array); {exc!r}"
        ) from None
    n = {c.shape for c in cols}
    if len(n) != 1 or cols[0].ndim != 1:
        raise ValueError(f"curve columns must be 1-D and of equal length; got shapes {sorted(n)}")
    step, train, ev = (c.astype(np.int64) for c in cols[:3])
    return step, train, ev, cols[3].astype(np.float64)


def _infer_n(train: np.ndarray, ev: np.ndarray, n: int | None) -> int:
    if n is not None:
        return int(n)
    if train.size == 0:
        raise ValueError("empty curves: give n_tasks or at least one row")
    return int(max(train.max(), ev.max())) + 1


def curve_aucs(curves: Mapping[str, Sequence[Any]] | Any, n_tasks: int | None = None) -> np.ndarray:
    """Continual World's AUC_i for every position i: the mean of position i's own curve over its
    training window, i.e. of the rows with `train_task == i` and `eval_task == i`.

    These are the evaluations logged while position i trained (the last one at the window's
    end); the evaluation before any training is stored with `train_task = -1` and never counts,
    as Continual World logs no untrained point. With evenly spaced evaluations this is
    (1 / Delta) * integral of p_i(t) over the window. NaN for a position without such rows.
    `curves` is a mapping of columns (`step`, `train_task`, `eval_task`, `value`): a dict of
    arrays, a `Curves`, a DataFrame.
    """
    _, train, ev, val = _curve_columns(curves)
    n = _infer_n(train, ev, n_tasks)
    out = np.full(n, np.nan)
    for i in range(n):
        sel = (train == i) & (ev == i)
        if sel.any():
            out[i] = val[sel].mean()
    return out


def _tail_mean(step: np.ndarray, val: np.ndarray, sel: np.ndarray, last: int) -> float:
    """Mean value of the `last` selected rows with the largest steps (fewer if fewer exist)."""
    if last < 1:
        raise ValueError(f"last must be >= 1; got {last}")
    rows = np.flatnonzero(sel)
    if rows.size == 0:
        return float("nan")
    order = rows[np.argsort(step[rows], kind="stable")]
    return float(val[order[-last:]].mean())


def cw_end_of_training(curves: Any, n_tasks: int | None = None, last: int = CW_LAST) -> np.ndarray:
    """p_i at the end of position i's own training: the mean of its last `last` (Continual World:
    5) evaluations logged in its own window."""
    step, train, ev, val = _curve_columns(curves)
    n = _infer_n(train, ev, n_tasks)
    return np.array([_tail_mean(step, val, (train == i) & (ev == i), last) for i in range(n)])


def cw_final_per_task(curves: Any, n_tasks: int | None = None, last: int = CW_LAST) -> np.ndarray:
    """p_i at the end of the sequence: the mean of position i's last `last` (Continual World: 5)
    evaluations logged in the final training window (NaN where that window has none).

    Continual World evaluates many times per task, so its last 5 points always lie in the last
    window. With fewer evaluations per window, reaching back further would average in values
    from before a task was trained (a task never seen would count as forgotten), so the tail
    stops at the final window: with one evaluation per task this is the matrix's last row."""
    step, train, ev, val = _curve_columns(curves)
    n = _infer_n(train, ev, n_tasks)
    final = int(train.max()) if train.size else -1
    if final < 0:  # nothing trained yet: no window, no final value
        return np.full(n, np.nan)
    return np.array([_tail_mean(step, val, (train == final) & (ev == i), last) for i in range(n)])


def cw_performance(curves: Any, n_tasks: int | None = None, last: int = CW_LAST) -> float:
    """Continual World's performance: mean over positions of `cw_final_per_task`."""
    return float(np.mean(cw_final_per_task(curves, n_tasks, last)))


def cw_forgetting_per_task(curves: Any, n_tasks: int | None = None, last: int = CW_LAST) -> np.ndarray:
    """Continual World's F_i: `cw_end_of_training` minus `cw_final_per_task` (0 for the last position)."""
    return cw_end_of_training(curves, n_tasks, last) - cw_final_per_task(curves, n_tasks, last)


def cw_forgetting(curves: Any, n_tasks: int | None = None, last: int = CW_LAST) -> float:
    """Mean over all positions of `cw_forgetting_per_task` (Continual World divides by I, the last included)."""
    return float(np.mean(cw_forgetting_per_task(curves, n_tasks, last)))


def cw_forward_transfer(auc_curve_i: Any, auc_ref_i: Any) -> Any:
    """Continual World's FT_i = (AUC_i - AUC_i^b) / (1 - AUC_i^b), elementwise.

    `auc_curve_i`: AUC of position i in the continual run (`curve_aucs`); `auc_ref_i`: the AUC of
    a single-task reference run on the same task. Undefined (NaN) where AUC_i^b >= 1 (a reference
    that is already perfect leaves nothing to transfer). Returns a float for scalar inputs.
    """
    a = np.asarray(auc_curve_i, dtype=np.float64)
    b = np.broadcast_to(np.asarray(auc_ref_i, dtype=np.float64), a.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(b < 1.0, (a - b) / (1.0 - b), np.nan)
    return float(out) if out.ndim == 0 else out


# ----------------------------------------------------------------------------- seeds

#: How `aggregate` makes its interval over seeds: Student t (the default) or a percentile bootstrap.
CI_METHODS = ("t", "bootstrap")


class Aggregate(NamedTuple):
    """Mean, sample standard deviation (ddof = 1; 0.0 for a single seed) and the CI of the mean."""

    mean: float
    std: float
    ci: tuple[float, float]


def bootstrap_ci(
    values: Any,
    confidence: float = 0.9,
    n_resamples: int = 10_000,
    rng: np.random.Generator | int | None = 0,
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of `values` (e.g. one value per seed).

    Resamples the values with replacement `n_resamples` times (one vectorized draw) and returns the
    (1 - confidence) / 2 and (1 + confidence) / 2 quantiles of the resampled means. Deterministic
    given `rng` (a Generator, or an int seed; the default seed 0 makes reports reproducible).
    A single value gives (v, v). NaN values are dropped; none left gives (NaN, NaN).
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size == 1:
        return float(v[0]), float(v[0])
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    idx = gen.integers(0, v.size, size=(int(n_resamples), v.size))
    means = v[idx].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def t_interval(values: Any, confidence: float = 0.9) -> tuple[float, float]:
    """Student-t interval of the mean of `values`: mean +- t_{(1+c)/2, n-1} s / sqrt(n), NaNs
    dropped; NaN bounds for fewer than 2 values. With 3 seeds at 90 % the half-width is 1.69 s
    (t = 2.92), where a percentile bootstrap can never reach past the three values themselves."""
    from scipy import stats

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size < 2:
        return (float("nan"), float("nan"))
    half = float(stats.t.ppf((1 + confidence) / 2, df=v.size - 1)) * float(v.std(ddof=1)) / np.sqrt(v.size)
    return (float(v.mean() - half), float(v.mean() + half))


def aggregate(
    values_per_seed: Any,
    confidence: float = 0.9,
    n_resamples: int = 10_000,
    rng: np.random.Generator | int | None = 0,
    method: str = "t",
) -> Aggregate:
    """Mean, sample std (ddof = 1) and the CI of the mean of one value per seed; NaNs are dropped.

    `method` "t": `t_interval` (the default: with 3 to 5 seeds a percentile bootstrap is 2.5-3
    times narrower and overstates certainty); "bootstrap": `bootstrap_ci`. ddof = 1 (the unbiased
    variance) because runs are a sample of seeds; a single seed has std 0.0 and the degenerate CI
    (v, v). No value at all gives NaNs.
    """
    if method not in CI_METHODS:
        raise ValueError(f"method must be one of {CI_METHODS}; got {method!r}")
    v = np.asarray(values_per_seed, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        nan = float("nan")
        return Aggregate(nan, nan, (nan, nan))
    std = float(v.std(ddof=1)) if v.size > 1 else 0.0
    if v.size == 1:
        return Aggregate(float(v[0]), 0.0, (float(v[0]), float(v[0])))
    ci = t_interval(v, confidence) if method == "t" else bootstrap_ci(v, confidence, n_resamples, rng)
    return Aggregate(float(v.mean()), std, ci)


# ----------------------------------------------------------------------------- everything at once

def compute_all(
    R: Any,
    metric_kind: str = "success",
    *,
    start: Any = None,
    ft_p0: str = "measured",
    curves: Any = None,
    reference_aucs: Any = None,
    return_range: tuple[Any, Any] | None = None,
    paper_restarts: Sequence[int] = (),
) -> dict[str, Any]:
    """Every metric of one run, JSON-ready (lists and floats; NaN stays NaN, see `results`).

    Scalars: `performance` (P), `forgetting` (F), `ft` (the paper's FT formula with p_i(start)
    measured after `begin_task`), `ft_paper` (the same formula with the paper's and t-DGR's start,
    R[i-1][i], and 0 for the first task and at each of `paper_restarts`, recorded as
    `ft_paper_restarts`), `ft_end` (2 p_i(i) - 1: the success after the task's own
    training in both AUC points), `total_score` (P + FT - F), `total_score_paper`
    (P + FT_paper - F), `bwt`, and `ft_p0`, the p_0(start) convention of `ft`. Per position in
    `per_task`: `performance`, `forgetting`, `ft`, `ft_paper`, `bwt`, `start` (p_i(start)). `matrix`: R as
    nested lists. `start` and `ft_p0` as in `start_values`; where p_i(start) is unknown, `ft`
    and `total_score` are None.

    `metric_kind="return"`: `mean_return` (P over raw returns) is added. Without `return_range`
    the metrics are computed on raw returns and `ft` / `total_score` are None (their 0.5 reference
    only means something on [0, 1] scores). With `return_range=(low, high)` (scalars or one per
    position) the matrix is normalized first and every metric is computed on normalized returns.

    `curves` (mapping of columns step/train_task/eval_task/value) adds Continual World's
    `cw_performance`, `cw_forgetting` (last `CW_LAST` logged evaluations) and per-task `cw_auc`,
    `cw_forgetting`, and `cw_ft_half`, the mean of Continual World's FT_i against a constant
    reference AUC of 0.5 (with one evaluation per task the AUC is p_i(i), so it equals `ft_end`;
    with several it is the area under task i's curve during its own training); `reference_aucs`
    (AUC^b per position from single-task runs, NaN where none) adds per-task `cw_ft`, their mean as
    `cw_ft` over the positions whose reference is below 1.0 (FT_i is 0/0 at a perfect reference; a
    missing reference or curve keeps the mean NaN), and that count as `cw_ft_tasks` (success or
    normalized streams only).
    """
    if metric_kind not in METRIC_KINDS:
        raise ValueError(f"metric_kind must be one of {METRIC_KINDS}; got {metric_kind!r}")
    if ft_p0 not in FT_P0:
        raise ValueError(f"ft_p0 must be one of {FT_P0}; got {ft_p0!r}")
    raw = check_matrix(R)
    I = raw.shape[1]
    out: dict[str, Any] = {"metric_kind": metric_kind, "n_tasks": I, "normalized": False, "ft_p0": ft_p0}
    M = raw
    st = None if start is None else np.array(start, dtype=np.float64).reshape(-1)
    if metric_kind == "return":
        out["mean_return"] = final_performance(raw)
        if return_range is not None:
            M = normalize_returns(raw, *return_range)
            if st is not None:
                st = normalize_returns(st[None, :], *return_range)[0]
            out["normalized"] = True
    scores_01 = metric_kind == "success" or out["normalized"]
    try:
        st_used = start_values(M, st, ft_p0)
    except ValueError:
        st_used = None
    has_ft = scores_01 and st_used is not None
    out["performance"] = final_performance(M)
    out["forgetting"] = forgetting(M)
    out["ft"] = forward_transfer(M, st_used) if has_ft else None
    out["total_score"] = total_score(M, st_used) if has_ft else None
    restarts = [int(k) for k in paper_restarts]
    out["ft_paper"] = forward_transfer_paper(M, restarts) if scores_01 else None
    out["ft_paper_restarts"] = restarts
    out["ft_end"] = forward_transfer_end(M) if scores_01 else None
    out["total_score_paper"] = out["performance"] + out["ft_paper"] - out["forgetting"] if scores_01 else None
    out["bwt"] = backward_transfer(M)
    per: dict[str, Any] = {
        "performance": final_performance_per_task(M).tolist(),
        "forgetting": forgetting_per_task(M).tolist(),
        "ft": forward_transfer_per_task(M, st_used).tolist() if has_ft else None,
        "ft_paper": forward_transfer_paper_per_task(M, restarts).tolist() if scores_01 else None,
        "ft_end": forward_transfer_end_per_task(M).tolist() if scores_01 else None,
        "bwt": backward_transfer_per_task(M).tolist(),
        "start": None if st_used is None else st_used.tolist(),
    }
    if curves is not None:
        scale = 1.0
        shift = 0.0
        if out["normalized"]:
            lo = np.broadcast_to(np.asarray(return_range[0], dtype=np.float64), (I,))  # type: ignore[index]
            hi = np.broadcast_to(np.asarray(return_range[1], dtype=np.float64), (I,))  # type: ignore[index]
            shift, scale = lo, 1.0 / (hi - lo)
        aucs = (curve_aucs(curves, I) - shift) * scale
        cw_f = cw_forgetting_per_task(curves, I) * scale
        cw_final = (cw_final_per_task(curves, I) - shift) * scale
        out["cw_performance"] = float(np.mean(cw_final))
        out["cw_forgetting"] = float(np.mean(cw_f))
        if scores_01:  # Continual World's FT against a constant reference AUC of 0.5, as the paper's formula uses
            out["cw_ft_half"] = float(np.mean(cw_forward_transfer(aucs, AUC_REF)))
        per["cw_auc"] = aucs.tolist()
        per["cw_forgetting"] = cw_f.tolist()
        if reference_aucs is not None and scores_01:
            ref = np.broadcast_to(np.asarray(reference_aucs, dtype=np.float64), (I,))
            ref = (ref - shift) * scale
            ft = np.asarray(cw_forward_transfer(aucs, ref))
            # With one evaluation per task a reference often ends at exactly 1.0, where FT_i is
            # 0/0: leave those positions out and say how many remain. A missing reference or a
            # position without curves still makes the mean NaN: that is missing data, not 0/0.
            perfect = np.isfinite(ref) & (ref >= 1.0)
            kept = ft[~perfect]
            out["cw_ft"] = float(np.mean(kept)) if kept.size else float("nan")
            out["cw_ft_tasks"] = int(kept.size)
            per["cw_ft"] = ft.tolist()
    out["per_task"] = per
    out["matrix"] = raw.tolist()
    return out
