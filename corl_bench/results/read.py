"""Reading a run directory back: `read_run`, its curves and metrics."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from corl_bench import metrics as M
from corl_bench.results.store import (
    CONFIG_FILE,
    CURVES_FILE,
    CURVES_SCHEMA,
    MATRIX_FILE,
    MATRIX_KEY,
    MATRIX_SCHEMA,
    METRICS_FILE,
    START_FILE,
    START_KEY,
    START_SCHEMA,
    SUMMARY_FILE,
    RunFormatError,
    check_against_config,
    check_keys_unique,
    read_json,
    read_table,
    validate_config,
    write_json,
)
from corl_bench.stream_defs import pass_starts

# ----------------------------------------------------------------------------- readers

@dataclass(frozen=True)
class Curves:
    """The curves table as numpy columns; indexable by column name like a mapping."""

    step: np.ndarray
    train_task: np.ndarray
    eval_task: np.ndarray
    task_name: np.ndarray
    value: np.ndarray

    COLUMNS = tuple(CURVES_SCHEMA.names)

    @classmethod
    def from_table(cls, table: pa.Table) -> Curves:
        return cls(**{n: np.asarray(table.column(n).to_numpy(zero_copy_only=False)) for n in cls.COLUMNS})

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.COLUMNS:
            raise KeyError(key)
        return getattr(self, key)

    def keys(self) -> tuple[str, ...]:
        return self.COLUMNS

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def to_pandas(self) -> Any:
        """A pandas DataFrame (needs pandas, which corl-bench does not require)."""
        import pandas as pd

        return pd.DataFrame({n: getattr(self, n) for n in self.COLUMNS})


@dataclass(frozen=True)
class RunResult:
    """One run directory, read: config, the (I + 1, I) matrix, curves, summary, metrics."""

    path: Path
    config: dict[str, Any]
    matrix: np.ndarray  # (I + 1, I), NaN where no evaluation was recorded
    matrix_table: dict[str, np.ndarray]  # the long table, numpy columns (steps, episodes, ...)
    curves: Curves | None
    summary: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] | None = None  # metrics.json as written, if present
    start: np.ndarray | None = None  # (I,) p_i(start) from start_eval.parquet, NaN where missing; None without it

    @property
    def algo(self) -> str:
        return str(self.config["algo"])

    @property
    def data_version(self) -> str:
        """The run's data version (`corl_bench.data.versions`; "small" for runs recorded before versions)."""
        v = self.config.get("data_version")
        if not isinstance(v, str):
            rc = self.config.get("run_config")
            v = rc.get("data_version") if isinstance(rc, Mapping) else None
        return v if isinstance(v, str) and v else "small"

    @property
    def stream(self) -> str:
        """The stream's name, with `@<version>` for data other than the default version (cw10@paper):
        runs on two data versions are two streams in every table."""
        s, v = str(self.config["stream"]), self.data_version
        return s if v == "small" else f"{s}@{v}"

    @property
    def evals_per_task(self) -> int:
        """Evaluations of the current task during its training (the curve's resolution; 1 by default)."""
        for block in (self.config.get("protocol"), self.config.get("run_config")):
            v = block.get("evals_per_task") if isinstance(block, Mapping) else None
            if isinstance(v, int) and not isinstance(v, bool):
                return v
        return 1

    @property
    def reevaluated_from(self) -> str | None:
        """The run whose weights this one evaluated again (`corl-run --reevaluate`), None for a run
        that trained its own."""
        v = self.config.get("reevaluated_from")
        return str(v.get("run")) if isinstance(v, Mapping) and v.get("run") else None

    @property
    def obs_noise(self) -> str | None:
        """The run's training-data observation noise 'ETA:RHO' (None: clean data)."""
        rc = self.config.get("run_config")
        v = rc.get("obs_noise") if isinstance(rc, Mapping) else None
        return v if isinstance(v, str) else None

    @property
    def numerics(self) -> dict[str, str]:
        """{'train': 'fp32' | 'bf16' | 'unknown', 'sample': ...}: the precision each phase used, from
        config.json's `numerics`, else summary.json's record of the bf16 autocast, else the config's
        explicit `precision`; a run that had no precision field trained in fp32. 'auto' with no record
        is 'unknown', except on a CPU without bf16 instructions, where 'auto' is always fp32."""
        n = self.config.get("numerics")
        if isinstance(n, Mapping) and n.get("train") in ("fp32", "bf16"):
            return {"train": str(n["train"]), "sample": str(n.get("sample", "unknown"))}
        algo = self.summary.get("algorithm") if isinstance(self.summary, Mapping) else None
        ac = algo.get("bf16_autocast") if isinstance(algo, Mapping) else None
        if isinstance(ac, Mapping):
            return {k: "bf16" if ac.get(k) else "fp32" for k in ("train", "sample")}
        ac_cfg = self.config.get("algo_config")
        p = ac_cfg.get("precision") if isinstance(ac_cfg, Mapping) else None
        if p is None or p in ("fp32", "bf16"):
            return {"train": p or "fp32", "sample": p or "fp32"}
        m = self.config.get("machine")
        isa = m.get("cpu_isa") if isinstance(m, Mapping) else None
        if self.config.get("device", "cpu") == "cpu" and isinstance(isa, str) and not \
                {"avx512_bf16", "amx_bf16"} & set(isa.split("+")):
            return {"train": "fp32", "sample": "fp32"}
        return {"train": "unknown", "sample": "unknown"}

    @property
    def cpu_class(self) -> tuple[str, str | None]:
        """The machine class the run computed on: (CPU model, or 'unknown', with ', GPU' on a GPU run;
        its vector instruction sets, None where not recorded), from config.json's `machine`. Runs of two
        classes differ in their last bits for one seed, so paired comparisons say when a pair crosses."""
        m = self.config.get("machine")
        if not isinstance(m, Mapping) or not m.get("cpu"):
            return ("unknown", None)
        gpu = f", {m['gpu']}" if self.config.get("device", "cpu") != "cpu" and m.get("gpu") else ""
        return (str(m["cpu"]) + gpu, str(m["cpu_isa"]) if m.get("cpu_isa") else None)

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def preset(self) -> str:
        return str(self.config["preset"])

    @property
    def overrides(self) -> tuple[str, ...]:
        """The run's `--set` overrides (sorted), () when none or unreadable."""
        rc = self.config.get("run_config")
        ov = rc.get("overrides") if isinstance(rc, Mapping) else None
        return tuple(sorted(str(o) for o in ov)) if isinstance(ov, (list, tuple)) else ()

    @property
    def tasks(self) -> list[str]:
        return list(self.config["tasks"])

    @property
    def n_tasks(self) -> int:
        return len(self.config["tasks"])

    @property
    def metric_kind(self) -> str:
        return str(self.config["metric"])

    @property
    def missing_cells(self) -> list[tuple[int, int]]:
        """(after_task, eval_task) cells needed by the metrics (after_task >= 0) not recorded."""
        return [(int(r) - 1, int(c)) for r, c in np.argwhere(np.isnan(self.matrix[1:])) + (1, 0)]

    @property
    def complete(self) -> bool:
        """Every evaluation after every task is recorded (the "before" row is optional)."""
        return not self.missing_cells

    @property
    def steps_per_task(self) -> int:
        return int(self.config["steps_per_task"])

    @property
    def eval_episodes(self) -> list[int]:
        """The distinct numbers of evaluation episodes per task in the matrix (one value normally)."""
        return sorted({int(e) for e in self.matrix_table["episodes"].tolist()})

    @property
    def kept_data_fraction(self) -> float | None:
        """The fraction of each finished task's episodes the algorithm kept (None when not recorded)."""
        v = self.config.get("kept_data_fraction")
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    @property
    def ft_p0(self) -> str:
        """The run's p_0(start) convention for the paper's FT ("measured" when not recorded)."""
        v = self.config.get("ft_p0")
        return v if v in M.FT_P0 else "measured"


def read_config(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """``run_dir/config.json``, validated."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise RunFormatError(
            f"{run_dir} is not a run directory: it has no {CONFIG_FILE} (a run directory holds "
            f"{CONFIG_FILE} and {MATRIX_FILE}, written by the harness / corl-run)"
        )
    cfg = read_json(path)
    try:
        validate_config(cfg)
    except RunFormatError as exc:
        raise RunFormatError(f"{path}: {exc}") from None
    return cfg


def matrix_from_table(table: Mapping[str, Any], n_tasks: int) -> np.ndarray:
    """The (I + 1, I) matrix from the long table's columns; NaN where a cell has no row."""
    R = np.full((n_tasks + 1, n_tasks), np.nan)
    after = np.asarray(table["after_task"], dtype=np.int64)
    ev = np.asarray(table["eval_task"], dtype=np.int64)
    R[after + 1, ev] = np.asarray(table["value"], dtype=np.float64)
    return R


def read_run(run_dir: str | os.PathLike[str]) -> RunResult:
    """Read a run directory. A missing eval_matrix.parquet gives an all-NaN matrix
    (`complete` False); a malformed file raises RunFormatError naming it."""
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    I = len(config["tasks"])
    mpath = run_dir / MATRIX_FILE
    mtable = read_table(mpath, MATRIX_SCHEMA) if mpath.exists() else MATRIX_SCHEMA.empty_table()
    check_keys_unique(mtable, MATRIX_KEY, str(mpath))
    check_against_config(mtable, config, str(mpath), ("after_task", "eval_task"))
    cols = {n: np.asarray(mtable.column(n).to_numpy(zero_copy_only=False)) for n in MATRIX_SCHEMA.names}
    curves = None
    cpath = run_dir / CURVES_FILE
    if cpath.exists():
        ctable = read_table(cpath, CURVES_SCHEMA)
        check_against_config(ctable, config, str(cpath), ("train_task", "eval_task"))
        curves = Curves.from_table(ctable)
    start = None
    spath = run_dir / START_FILE
    if spath.exists():
        stable = read_table(spath, START_SCHEMA)
        check_keys_unique(stable, START_KEY, str(spath))
        check_against_config(stable, config, str(spath), ("eval_task",))
        start = np.full(I, np.nan)
        start[np.asarray(stable.column("eval_task").to_numpy(), dtype=np.int64)] = \
            np.asarray(stable.column("value").to_numpy(), dtype=np.float64)
    summary = read_json(run_dir / SUMMARY_FILE) if (run_dir / SUMMARY_FILE).exists() else {}
    metrics = read_json(run_dir / METRICS_FILE) if (run_dir / METRICS_FILE).exists() else None
    success = str(config.get("metric")) == "success"
    for what, values in ((mpath, cols["value"]), (cpath, None if curves is None else curves.value),
                         (spath, None if start is None else start[np.isfinite(start)])):
        check_values(values, success, what)
    return RunResult(run_dir, config, matrix_from_table(cols, I), cols, curves, summary, metrics, start)


def check_values(values: np.ndarray | None, success: bool, where: Any) -> None:
    """RunFormatError unless every value is finite and, for a success metric, within [0, 1]: a
    results tree with a success of 5.0 would show P 2.50."""
    if values is None or not len(values):
        return
    v = np.asarray(values, np.float64)
    bad = ~np.isfinite(v) | ((v < 0) | (v > 1) if success else False)
    if bad.any():
        rng = "a success rate in [0, 1]" if success else "a finite number"
        raise RunFormatError(f"{where}: {int(bad.sum())} value(s) are not {rng} (e.g. {v[bad][0]!r})")


def _pass_starts(run: RunResult) -> tuple[int, ...]:
    """`pass_starts` of the run's (task, quality) sequence: where a repeated stream (cw20) begins again."""
    tasks = list(run.tasks)
    qualities = run.config.get("qualities") or [None] * len(tasks)
    return pass_starts([f"{t}:{q}" for t, q in zip(tasks, qualities)])


def run_metrics(
    run: RunResult,
    *,
    reference_aucs: Sequence[float] | None = None,
    return_range: tuple[Any, Any] | None = None,
    ft_p0: str | None = None,
) -> dict[str, Any]:
    """`compute_all` of a complete run, with algo/stream/seed/preset/tasks for context.

    The paper's FT uses the run's p_i(start) (start_eval.parquet; a run without it falls back to
    the matrix's R[i, i]) and `ft_p0`, by default the convention recorded in the run's config;
    `ft_paper` restarts at each new pass of a repeated stream (cw20: position 10), as t-DGR's does."""
    if not run.complete:
        raise RunFormatError(
            f"{run.path}: incomplete evaluation matrix, missing (after_task, eval_task) cells "
            f"{run.missing_cells[:10]}{' ...' if len(run.missing_cells) > 10 else ''}"
        )
    out = {
        "algo": run.algo, "stream": run.stream, "seed": run.seed, "preset": run.preset,
        "tasks": run.tasks,
    }
    curves = run.curves if run.curves is not None and len(run.curves) else None
    out.update(M.compute_all(run.matrix, run.metric_kind, start=run.start, ft_p0=ft_p0 or run.ft_p0,
                             curves=curves, reference_aucs=reference_aucs if curves is not None else None,
                             return_range=return_range, paper_restarts=_pass_starts(run)))
    return out


def write_metrics(
    run_dir: str | os.PathLike[str],
    *,
    reference_aucs: Sequence[float] | None = None,
    return_range: tuple[Any, Any] | None = None,
    ft_p0: str | None = None,
) -> dict[str, Any]:
    """Compute `compute_all` of the run and write ``run_dir/metrics.json``; returns the dict.

    Raises RunFormatError when the matrix is incomplete (rows after_task 0..I-1 are all needed).
    `reference_aucs` (AUC^b per stream position) adds Continual World's `cw_ft`; `return_range`
    normalizes a return-metric run; `ft_p0` (default: the run's config, else "measured") is the
    p_0(start) convention of the paper's FT (see `metrics.compute_all`).
    """
    run = read_run(run_dir)
    out = run_metrics(run, reference_aucs=reference_aucs, return_range=return_range, ft_p0=ft_p0)
    write_json(run.path / METRICS_FILE, out)
    return out
