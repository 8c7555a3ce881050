"""The results store: the run-directory format, its writers and readers, and `corl-report`.

A run directory (one algorithm, one stream, one seed) holds:

- ``config.json``: ``algo``, ``stream``, ``seed``, ``preset``, ``tasks`` (names in stream order),
  ``metric`` ("success" | "return"), ``steps_per_task``, ``algo_config``, ``package_version``,
  ``git_revision`` and whatever else the harness records.
- ``eval_matrix.parquet``: one row per evaluation of the matrix, columns ``after_task`` (int,
  -1..I-1), ``eval_task`` (int stream position 0..I-1), ``task_name`` (str), ``value`` (float),
  ``step`` (int, global step), ``episodes`` (int).
- ``curves.parquet`` (optional): ``step`` (int, global), ``train_task`` (int, the position being
  trained; -1 for the evaluation before any training, which belongs to no window), ``eval_task``
  (int), ``task_name`` (str), ``value`` (float).
- ``start_eval.parquet`` (optional): p_i(start), position i evaluated after ``begin_task(i)`` and
  before its first update: ``eval_task`` (int), ``task_name`` (str), ``value`` (float), ``step``
  (int, global), ``episodes`` (int); one row per position.
  Global steps count from 0 at the start of the stream: global step = position *
  ``steps_per_task`` + step within the task (the plots draw task changes there).
- ``metrics.json``: `corl_bench.metrics.compute_all` of the run (written by `write_metrics`).
- ``summary.json``: ``wall_time_s``, ``peak_memory_mb`` (each may be absent), anything else.

Every file is written to a temporary file in the same directory and moved into place with
`os.replace`, so a reader never sees half a file. The format lives only here: the harness calls
`write_config`, `write_matrix` / `append_matrix`, `write_curves` / `append_curves`,
`write_start` / `append_start`, `write_summary` and `write_metrics`; everything else calls
`read_run`. `publish_run` copies these small files (no checkpoints, no logs) elsewhere, e.g. into
the repository's ``results/``.

Dependencies: pyarrow and numpy. pandas is optional (only `Curves.to_pandas`).
"""

from __future__ import annotations

import argparse
import csv
import functools
import io
import json
import math
import os
import re
import shlex
import sys
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from corl_bench import metrics as M
from corl_bench.fsutil import atomic_path
from corl_bench.jsonutil import json_ready
from corl_bench.machine import git_revision

CONFIG_FILE = "config.json"
MATRIX_FILE = "eval_matrix.parquet"
CURVES_FILE = "curves.parquet"
METRICS_FILE = "metrics.json"
SUMMARY_FILE = "summary.json"
START_FILE = "start_eval.parquet"
#: The files of a run that `publish_run` copies (the results; no checkpoints, logs or datasets).
PUBLISHED_FILES = (CONFIG_FILE, MATRIX_FILE, CURVES_FILE, START_FILE, METRICS_FILE, SUMMARY_FILE)

MATRIX_SCHEMA = pa.schema([
    ("after_task", pa.int64()),
    ("eval_task", pa.int64()),
    ("task_name", pa.string()),
    ("value", pa.float64()),
    ("step", pa.int64()),
    ("episodes", pa.int64()),
])
CURVES_SCHEMA = pa.schema([
    ("step", pa.int64()),
    ("train_task", pa.int64()),
    ("eval_task", pa.int64()),
    ("task_name", pa.string()),
    ("value", pa.float64()),
])
START_SCHEMA = pa.schema([
    ("eval_task", pa.int64()),
    ("task_name", pa.string()),
    ("value", pa.float64()),
    ("step", pa.int64()),
    ("episodes", pa.int64()),
])
#: Keys `write_config` insists on (with their types); the rest of the config is free.
CONFIG_REQUIRED: dict[str, type | tuple[type, ...]] = {
    "algo": str,
    "stream": str,
    "seed": int,
    "preset": str,
    "tasks": list,
    "metric": str,
    "steps_per_task": int,
}
_MATRIX_KEY = ("after_task", "eval_task")
_CURVES_KEY = ("step", "eval_task")
_START_KEY = ("eval_task",)


class RunFormatError(ValueError):
    """A run directory or rows that do not follow the format above."""


# ----------------------------------------------------------------------------- atomic files

def _atomic_write(path: Path, write: Any) -> Path:
    """Call `write(tmp_path)` on a temporary file beside `path`, then fsync and move it onto `path`
    (`corl_bench.fsutil.atomic_path`, the one atomic writer of the package)."""
    with atomic_path(path) as tmp:
        write(str(tmp))
    return path


def _write_json(path: Path, data: Mapping[str, Any]) -> Path:
    text = json.dumps(json_ready(data), indent=2, allow_nan=False) + "\n"
    return _atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RunFormatError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise RunFormatError(f"{path} must hold a JSON object")
    return data


# ----------------------------------------------------------------------------- tables

def _columns_of(rows: Any, what: str) -> dict[str, Any]:
    """Columns from rows given as a list of dicts, a dict of columns, a pyarrow Table or DataFrame."""
    if isinstance(rows, pa.Table):
        return {name: rows.column(name).to_pylist() for name in rows.column_names}
    if hasattr(rows, "keys") and hasattr(rows, "__getitem__") and not isinstance(rows, (list, tuple)):
        cols = {str(k): rows[k] for k in rows.keys()}
        if any(np.ndim(v) == 0 for v in cols.values()):
            raise RunFormatError(
                f"{what}: got one row as a dict; pass a list of row dicts or a dict of column lists"
            )
        return cols
    rows = list(rows)
    if not rows:
        return {}
    keys: list[str] = []
    for r in rows:
        if not isinstance(r, Mapping):
            raise RunFormatError(f"{what}: every row must be a mapping of column -> value; got {r!r}")
        for k in r:
            if k not in keys:
                keys.append(k)
    missing_in = [i for i, r in enumerate(rows) if set(r) != set(keys)]
    if missing_in:
        raise RunFormatError(f"{what}: rows {missing_in[:5]} do not have all of the columns {keys}")
    return {k: [r[k] for r in rows] for k in keys}


def _to_table(rows: Any, schema: pa.Schema, what: str) -> pa.Table:
    """Validated pyarrow Table of `rows` with exactly the columns and types of `schema`."""
    cols = _columns_of(rows, what)
    if not cols:
        return schema.empty_table()
    names = set(schema.names)
    missing = sorted(names - set(cols))
    unknown = sorted(set(cols) - names)
    if missing or unknown:
        raise RunFormatError(
            f"{what}: columns must be exactly {schema.names}; missing {missing}, unknown {unknown}"
        )
    arrays = []
    for f in schema:
        values = cols[f.name]
        if pa.types.is_string(f.type):
            arr = np.asarray(values, dtype=object)
            if not all(isinstance(v, str) and v for v in arr):
                raise RunFormatError(f"{what}: column {f.name} must hold non-empty strings")
            arrays.append(pa.array(arr.tolist(), type=f.type))
            continue
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            raise RunFormatError(f"{what}: column {f.name} must be numeric") from None
        if arr.ndim != 1:
            raise RunFormatError(f"{what}: column {f.name} must be one value per row")
        if not np.all(np.isfinite(arr)):
            raise RunFormatError(f"{what}: column {f.name} holds NaN or infinite values")
        if pa.types.is_integer(f.type):
            if not np.all(arr == np.round(arr)):
                raise RunFormatError(f"{what}: column {f.name} must hold integers")
            arrays.append(pa.array(arr.astype(np.int64), type=f.type))
        else:
            arrays.append(pa.array(arr, type=f.type))
    lengths = {len(a) for a in arrays}
    if len(lengths) != 1:
        raise RunFormatError(f"{what}: columns have different lengths {sorted(lengths)}")
    return pa.Table.from_arrays(arrays, schema=schema)


def _check_keys_unique(table: pa.Table, key: tuple[str, ...], what: str) -> None:
    cols = [np.asarray(table.column(k).to_numpy()) for k in key]
    keys = np.stack(cols, axis=1) if table.num_rows else np.zeros((0, len(key)), dtype=np.int64)
    uniq, counts = np.unique(keys, axis=0, return_counts=True)
    dup = uniq[counts > 1]
    if len(dup):
        raise RunFormatError(f"{what}: duplicate rows for {key}: {[tuple(map(int, d)) for d in dup[:5]]}")


def _check_against_config(table: pa.Table, config: Mapping[str, Any] | None, what: str,
                          position_cols: Sequence[str]) -> None:
    """Positions within the stream and task names equal to config['tasks'][eval_task]."""
    if config is None or table.num_rows == 0:
        return
    tasks = list(config["tasks"])
    I = len(tasks)
    for col in position_cols:
        v = table.column(col).to_numpy()
        low = -1 if col in ("after_task", "train_task") else 0
        bad = np.flatnonzero((v < low) | (v >= I))
        if len(bad):
            raise RunFormatError(f"{what}: {col} must lie in {low}..{I - 1}; got {sorted(set(v[bad].tolist()))}")
    ev = table.column("eval_task").to_numpy()
    names = table.column("task_name").to_pylist()
    wrong = [(int(e), n) for e, n in zip(ev, names, strict=True) if n != tasks[int(e)]]
    if wrong:
        e, n = wrong[0]
        raise RunFormatError(
            f"{what}: task_name {n!r} at eval_task {e}, but config.json says position {e} is {tasks[e]!r}"
        )


def _config_if_any(run_dir: Path) -> dict[str, Any] | None:
    p = run_dir / CONFIG_FILE
    return _read_json(p) if p.exists() else None


def _write_table(run_dir: Path, name: str, table: pa.Table) -> Path:
    return _atomic_write(run_dir / name, lambda tmp: pq.write_table(table, tmp))


def _read_table(path: Path, schema: pa.Schema) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise RunFormatError(f"{path} is not a readable Parquet file: {exc}") from None
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise RunFormatError(f"{path} lacks the columns {missing} (expected {schema.names})")
    return table.select(schema.names).cast(schema)


def _merge(old: pa.Table, new: pa.Table, key: tuple[str, ...]) -> pa.Table:
    """`old` rows whose key is not in `new`, then `new` (new rows replace old ones, e.g. on resume)."""
    if old.num_rows == 0:
        return new
    new_keys = set(zip(*(new.column(k).to_pylist() for k in key), strict=True))
    keep = [k not in new_keys for k in zip(*(old.column(c).to_pylist() for c in key), strict=True)]
    return pa.concat_tables([old.filter(pa.array(keep, type=pa.bool_())), new])


# ----------------------------------------------------------------------------- writers

def package_version() -> str:
    """The installed corl-bench version."""
    from corl_bench import __version__

    return __version__


def validate_config(config: Mapping[str, Any]) -> None:
    """RunFormatError unless `config` has the required keys with the right types."""
    problems = []
    for key, typ in CONFIG_REQUIRED.items():
        if key not in config:
            problems.append(f"missing {key!r}")
        elif not isinstance(config[key], typ) or (typ is int and isinstance(config[key], bool)):
            problems.append(f"{key!r} must be {typ.__name__ if isinstance(typ, type) else typ}")
    if not problems:
        if not config["tasks"] or not all(isinstance(t, str) and t for t in config["tasks"]):
            problems.append("'tasks' must be a non-empty list of task names in stream order")
        if config["metric"] not in M.METRIC_KINDS:
            problems.append(f"'metric' must be one of {M.METRIC_KINDS}")
    if problems:
        raise RunFormatError("config.json: " + "; ".join(problems))


def write_config(run_dir: str | os.PathLike[str], config: Mapping[str, Any]) -> Path:
    """Validate and write ``run_dir/config.json`` (creating `run_dir`).

    Required: algo (str), stream (str), seed (int), preset (str), tasks (list of names in stream
    order; a repeated task appears twice), metric ("success" | "return"), steps_per_task (int).
    ``package_version`` and ``git_revision`` are filled in when absent. Returns the file's path.
    """
    cfg = dict(config)
    if isinstance(cfg.get("tasks"), tuple):
        cfg["tasks"] = list(cfg["tasks"])
    validate_config(cfg)
    cfg.setdefault("package_version", package_version())
    cfg.setdefault("git_revision", git_revision())
    return _write_json(Path(run_dir) / CONFIG_FILE, cfg)


@dataclass(frozen=True)
class _RowFile:
    """One Parquet file of a run: its name, schema, unique key and the columns that name tasks."""

    file: str
    schema: pa.Schema
    key: tuple[str, ...]
    what: str
    position_columns: tuple[str, ...]

    def write(self, run_dir: str | os.PathLike[str], rows: Any) -> Path:
        run_dir = Path(run_dir)
        table = _to_table(rows, self.schema, self.what)
        _check_keys_unique(table, self.key, self.what)
        _check_against_config(table, _config_if_any(run_dir), self.what, self.position_columns)
        return _write_table(run_dir, self.file, table)

    def append(self, run_dir: str | os.PathLike[str], rows: Any) -> Path:
        run_dir = Path(run_dir)
        new = _to_table(rows, self.schema, self.what)
        _check_keys_unique(new, self.key, self.what)
        path = run_dir / self.file
        old = _read_table(path, self.schema) if path.exists() else self.schema.empty_table()
        return self.write(run_dir, _merge(old, new, self.key))


_MATRIX_FILE = _RowFile(MATRIX_FILE, MATRIX_SCHEMA, _MATRIX_KEY, "eval_matrix rows", ("after_task", "eval_task"))
_CURVES_FILE = _RowFile(CURVES_FILE, CURVES_SCHEMA, _CURVES_KEY, "curves rows", ("train_task", "eval_task"))
_START_FILE = _RowFile(START_FILE, START_SCHEMA, _START_KEY, "start_eval rows", ("eval_task",))


def write_matrix(run_dir: str | os.PathLike[str], rows: Any) -> Path:
    """Write ``run_dir/eval_matrix.parquet`` from `rows`, replacing the file.

    `rows`: a list of dicts (or a dict of columns, a pyarrow Table, a DataFrame) with exactly the
    columns after_task, eval_task, task_name, value, step, episodes. At most one row per
    (after_task, eval_task). When config.json is already there, positions and task names are
    checked against its `tasks`.
    """
    return _MATRIX_FILE.write(run_dir, rows)


def append_matrix(run_dir: str | os.PathLike[str], rows: Any) -> Path:
    """Add `rows` to the matrix file (created if absent); a row with the (after_task, eval_task)
    of an existing one replaces it, so re-evaluating after a resume is harmless."""
    return _MATRIX_FILE.append(run_dir, rows)


def write_curves(run_dir: str | os.PathLike[str], rows: Any) -> Path:
    """Write ``run_dir/curves.parquet`` from `rows` (columns step, train_task, eval_task,
    task_name, value), replacing the file. At most one row per (step, eval_task)."""
    return _CURVES_FILE.write(run_dir, rows)


def append_curves(run_dir: str | os.PathLike[str], rows: Any) -> Path:
    """Add `rows` to the curves file (created if absent); same (step, eval_task) replaces."""
    return _CURVES_FILE.append(run_dir, rows)


def write_start(run_dir: str | os.PathLike[str], rows: Any) -> Path:
    """Write ``run_dir/start_eval.parquet`` (columns eval_task, task_name, value, step, episodes),
    replacing the file: p_i(start) of each position. At most one row per eval_task."""
    return _START_FILE.write(run_dir, rows)


def append_start(run_dir: str | os.PathLike[str], rows: Any) -> Path:
    """Add `rows` to the start-evaluation file (created if absent); the same eval_task replaces."""
    return _START_FILE.append(run_dir, rows)


def write_summary(run_dir: str | os.PathLike[str], summary: Mapping[str, Any]) -> Path:
    """Write ``run_dir/summary.json`` (e.g. wall_time_s, peak_memory_mb; any JSON-able keys)."""
    for key in ("wall_time_s", "peak_memory_mb"):
        if key in summary and summary[key] is not None and not isinstance(summary[key], (int, float)):
            raise RunFormatError(f"summary.json: {key!r} must be a number")
    return _write_json(Path(run_dir) / SUMMARY_FILE, summary)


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
    _write_json(run.path / METRICS_FILE, out)
    return out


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
    def stream(self) -> str:
        return str(self.config["stream"])

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def preset(self) -> str:
        return str(self.config["preset"])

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
    cfg = _read_json(path)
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
    mtable = _read_table(mpath, MATRIX_SCHEMA) if mpath.exists() else MATRIX_SCHEMA.empty_table()
    _check_keys_unique(mtable, _MATRIX_KEY, str(mpath))
    _check_against_config(mtable, config, str(mpath), ("after_task", "eval_task"))
    cols = {n: np.asarray(mtable.column(n).to_numpy(zero_copy_only=False)) for n in MATRIX_SCHEMA.names}
    curves = None
    cpath = run_dir / CURVES_FILE
    if cpath.exists():
        ctable = _read_table(cpath, CURVES_SCHEMA)
        _check_against_config(ctable, config, str(cpath), ("train_task", "eval_task"))
        curves = Curves.from_table(ctable)
    start = None
    spath = run_dir / START_FILE
    if spath.exists():
        stable = _read_table(spath, START_SCHEMA)
        _check_keys_unique(stable, _START_KEY, str(spath))
        _check_against_config(stable, config, str(spath), ("eval_task",))
        start = np.full(I, np.nan)
        start[np.asarray(stable.column("eval_task").to_numpy(), dtype=np.int64)] = \
            np.asarray(stable.column("value").to_numpy(), dtype=np.float64)
    summary = _read_json(run_dir / SUMMARY_FILE) if (run_dir / SUMMARY_FILE).exists() else {}
    metrics = _read_json(run_dir / METRICS_FILE) if (run_dir / METRICS_FILE).exists() else None
    return RunResult(run_dir, config, matrix_from_table(cols, I), cols, curves, summary, metrics, start)


def run_metrics(
    run: RunResult,
    *,
    reference_aucs: Sequence[float] | None = None,
    return_range: tuple[Any, Any] | None = None,
    ft_p0: str | None = None,
) -> dict[str, Any]:
    """`compute_all` of a complete run, with algo/stream/seed/preset/tasks for context.

    The paper's FT uses the run's p_i(start) (start_eval.parquet; a run without it falls back to
    the matrix's R[i, i]) and `ft_p0`, by default the convention recorded in the run's config."""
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
                             return_range=return_range))
    return out


@functools.lru_cache(maxsize=256)
def _dataset_return(path: str, mtime_ns: int, size: int) -> tuple[str, float]:
    """(sha256, mean episode return) of a dataset file, checksum verified; cached per file version,
    since every seed of a group trained on the same files."""
    from corl_bench.data.format import read_dataset

    ds = read_dataset(path, verify=True)
    return str(ds.metadata.get("sha256")), float(ds.statistics()["mean_return"])


def data_return_range(run: RunResult,
                      data_root: str | os.PathLike[str] | None = None) -> tuple[list[float], list[float]]:
    """(low, high) per stream position for normalizing a return-metric run: low 0 and high the mean
    episode return of the dataset the run trained on, so 1.0 means "as good as its data".

    The dataset is the file recorded in config.json's `train_data` (or `data_root/<task>/<quality>.hdf5`),
    read with its checksum verified and required to be the recorded version (same sha256)."""
    from corl_bench.data.format import DatasetError

    entries = sorted(run.config.get("train_data") or [], key=lambda e: int(e["position"]))
    if len(entries) != run.n_tasks:
        raise RunFormatError(f"{run.path}: config.json records {len(entries)} training datasets for "
                             f"{run.n_tasks} tasks; cannot normalize its returns")
    highs = []
    for e in entries:
        if data_root is not None:
            path = Path(data_root) / e["task"] / f"{e['quality']}.hdf5"
        else:  # a published config records the path relative to the datasets root
            from corl_bench.data.cache import datasets_dir

            path = Path(e["path"]) if os.path.isabs(e["path"]) else datasets_dir() / e["path"]
        try:
            stat = path.stat()
            sha, high = _dataset_return(str(path.resolve()), stat.st_mtime_ns, stat.st_size)
        except (DatasetError, FileNotFoundError) as exc:
            raise RunFormatError(f"{run.path}: normalizing returns needs the training data of {e['task']}: "
                                 f"{exc} (or point --data-root at a copy of the run's datasets)") from exc
        if e.get("sha256") and sha != e["sha256"]:
            raise RunFormatError(f"{run.path}: {path} is not the dataset the run trained on (sha256 "
                                 f"{sha[:12]}..., recorded {e['sha256'][:12]}...)")
        if not math.isfinite(high) or high <= 0:
            raise RunFormatError(f"{run.path}: the mean episode return of {path} is {high}; "
                                 "normalizing by it is undefined (pass no --normalize-returns)")
        highs.append(high)
    return [0.0] * len(highs), highs


def find_runs(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Run directories among `paths`: each path that holds config.json, or every directory below it
    that does. Sorted, without duplicates. Raises FileNotFoundError / RunFormatError with what is
    expected when a path does not exist or holds no run."""
    found: dict[Path, None] = {}
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist")
        if not p.is_dir():
            raise RunFormatError(f"{p} is not a directory (pass run directories or folders holding them)")
        if (p / CONFIG_FILE).is_file():
            found[p.resolve()] = None
            continue
        below = sorted(c.parent.resolve() for c in p.rglob(CONFIG_FILE) if c.is_file())
        if not below:
            raise RunFormatError(
                f"no runs found in {p}: expected a run directory holding {CONFIG_FILE} and {MATRIX_FILE} "
                f"(as written by the harness / corl-run), or a folder with such directories below it"
            )
        for d in below:
            found[d] = None
    return sorted(found)


# ----------------------------------------------------------------------------- publishing

#: Command-line options whose value is a place on the machine that ran (hidden when published).
_PATH_OPTIONS = ("--out", "--data-root", "--publish", "--resume")


def public_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """`config` without the places of the machine that ran it: dataset paths relative to the
    datasets root (`<task>/<quality>.hdf5`; the sha256 beside each names the data), absolute
    directories of the run settings and the command as `DIR`, the program by its name."""
    out = json.loads(json.dumps(config))
    for e in out.get("train_data") or []:
        if isinstance(e, dict) and e.get("task") and e.get("quality"):
            e["path"] = f"{e['task']}/{e['quality']}.hdf5"
    rc = out.get("run_config")
    if isinstance(rc, dict):
        for k in ("out", "data_root"):
            if isinstance(rc.get(k), str) and os.path.isabs(rc[k]):
                rc[k] = "DIR"
    if isinstance(out.get("command"), str):
        argv = out["command"].split(" ")
        argv[0] = os.path.basename(argv[0])
        for i in range(1, len(argv)):
            opt, eq, val = argv[i].partition("=")
            if eq and opt in _PATH_OPTIONS and os.path.isabs(val):
                argv[i] = f"{opt}=DIR"
            elif argv[i - 1] in _PATH_OPTIONS and os.path.isabs(argv[i]):
                argv[i] = "DIR"
        out["command"] = " ".join(argv)
    return out


def publish_run(run_dir: str | os.PathLike[str], dest: str | os.PathLike[str]) -> Path:
    """Copy the small result files of a finished run (config, matrix, curves, start evaluations,
    metrics, summary; never checkpoints, logs or datasets) into the run directory `dest`,
    replacing what an earlier copy left there; config.json as `public_config` makes it.
    RunFormatError for an unreadable or incomplete run."""
    src, dest = Path(run_dir), Path(dest)
    run = read_run(src)
    if not run.complete:
        raise RunFormatError(f"{src}: not finished (missing (after_task, eval_task) cells {run.missing_cells[:6]}); "
                             "only finished runs are published")
    if src.resolve() == dest.resolve():
        return dest
    dest.mkdir(parents=True, exist_ok=True)
    for name in PUBLISHED_FILES:
        if name == CONFIG_FILE:
            _write_json(dest / name, public_config(run.config))
        elif (src / name).exists():
            data = (src / name).read_bytes()
            _atomic_write(dest / name, lambda tmp, d=data: Path(tmp).write_bytes(d))
        elif (dest / name).exists():
            (dest / name).unlink()
    return dest


# ----------------------------------------------------------------------------- report

#: Folder name under which single-task reference runs live (`corl-run --reference` writes <out>/reference/).
REFERENCE_DIR = "reference"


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


def _warn(msg: str) -> None:
    print(f"corl-report: warning: {msg}", file=sys.stderr)


def _overrides_of(r: RunResult) -> tuple[str, ...]:
    rc = r.config.get("run_config")
    ov = rc.get("overrides") if isinstance(rc, Mapping) else None
    return tuple(sorted(str(o) for o in ov)) if isinstance(ov, (list, tuple)) else ()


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


def group_runs(runs: Sequence[RunResult]) -> list[Group]:
    """Runs grouped by (algo, stream, preset, steps per task, evaluation episodes, overrides,
    training episodes per task), sorted; tasks must agree within a group. Groups of one algorithm
    on one stream get labels that say what tells them apart (e.g. `alpha (paper)`, `alpha (500
    steps)`, `alpha (data 50 ep/task)`)."""
    groups: dict[tuple[Any, ...], Group] = {}
    for r in runs:
        key = (r.algo, r.stream, r.preset, r.steps_per_task, tuple(r.eval_episodes), _overrides_of(r),
               _data_episodes_of(r))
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
        if len({o[6] for o in others}) > 1:
            eps = sorted(set(g.data_episodes))
            parts.append(f"data {'/'.join(map(str, eps))} ep/task" if eps else "data not recorded")
        g.label = f"{g.algo} ({', '.join(parts)})" if parts else g.algo
        seeds = g.seeds
        if len(set(seeds)) != len(seeds):
            _warn(f"{g.label} on {g.stream}: the same seed appears more than once ({seeds}); all are counted")
    return [groups[k] for k in sorted(groups, key=lambda k: (k[0], k[1], k[2], k[3], k[4], k[5], k[6]))]


RefKey = tuple[str, str | None, int, str]


def reference_aucs(ref_runs: Sequence[RunResult]) -> dict[RefKey, float]:
    """AUC^b of every (task, quality, steps per task, algorithm) with single-task reference runs:
    the mean over the reference seeds of the curve AUC (Continual World averages over seeds
    before normalizing). The quality is None where a run does not record it."""
    per_key: dict[RefKey, list[float]] = {}
    for r in ref_runs:
        if r.n_tasks != 1:
            _warn(f"reference {r.path} has {r.n_tasks} tasks, not 1; ignored")
            continue
        if r.curves is None or not len(r.curves):
            _warn(f"reference {r.path} has no {CURVES_FILE}; ignored")
            continue
        auc = float(M.curve_aucs(r.curves, 1)[0])
        if math.isfinite(auc):
            per_key.setdefault((r.tasks[0], _qualities_of(r)[0], r.steps_per_task, r.algo), []).append(auc)
    return {k: float(np.mean(v)) for k, v in per_key.items()}


def reference_aucs_by_task(ref_runs: Sequence[RunResult]) -> dict[str, float]:
    """AUC^b by task name alone (every quality, budget and algorithm pooled); see `reference_aucs`."""
    pooled: dict[str, list[float]] = {}
    for (task, *_), auc in reference_aucs(ref_runs).items():
        pooled.setdefault(task, []).append(auc)
    return {t: float(np.mean(v)) for t, v in pooled.items()}


def group_reference(g: Group, refs: Mapping[RefKey, float]) -> tuple[list[float], set[str]]:
    """AUC^b per position of `g` and the algorithms it came from: reference runs of the same task,
    quality (where both record one) and steps per task (Continual World compares curves on the
    same steps), of `g`'s own algorithm when there are such, else of every algorithm (averaged).
    NaN where none."""
    out, used = [], set()
    for task, q in zip(g.tasks, g.qualities or [None] * len(g.tasks)):
        cands = {k: v for k, v in refs.items()
                 if k[0] == task and k[2] == g.steps_per_task and (k[1] == q or k[1] is None or q is None)}
        own = {k: v for k, v in cands.items() if k[3] == g.algo}
        pick = own or cands
        out.append(float(np.mean(list(pick.values()))) if pick else math.nan)
        used |= {k[3] for k in pick}
    return out, used


def split_reference_runs(paths: Sequence[str | os.PathLike[str]]) -> tuple[list[Path], list[Path]]:
    """(run directories, reference run directories) below `paths`: a run below a folder named
    `reference` directly inside a given path (where `corl-run --reference` puts them) is a
    single-task reference run, not a leaderboard entry."""
    runs: list[Path] = []
    refs: list[Path] = []
    for p in paths:
        root = Path(p).resolve()
        for d in find_runs([p]):
            rel = d.relative_to(root).parts if d != root and root in d.parents else ()
            (refs if rel and rel[0] == REFERENCE_DIR else runs).append(d)
    return sorted(dict.fromkeys(runs)), sorted(dict.fromkeys(refs))


#: (key in the metrics dict, column title) of the leaderboard, success streams and return streams.
SUCCESS_COLUMNS = [("performance", "P"), ("ft", "FT"), ("forgetting", "F"), ("total_score", "P+FT-F")]
CW_COLUMNS = [("cw_performance", "CW P"), ("cw_forgetting", "CW F")]
RETURN_COLUMNS = [("mean_return", "mean return")]
NORMALIZED_RETURN_COLUMNS = SUCCESS_COLUMNS + [("mean_return", "mean return")]
CSV_METRICS = ["performance", "ft", "forgetting", "total_score", "bwt", "mean_return",
               "cw_performance", "cw_forgetting", "cw_ft", "cw_ft_tasks", "wall_time_s"]


def _aggregate_group(g: Group, confidence: float, n_resamples: int, seed: int) -> dict[str, M.Aggregate]:
    out = {}
    for key in CSV_METRICS:
        vals = [d.get(key) for d in g.per_run]
        vals = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)]
        if vals:
            out[key] = M.aggregate(vals, confidence, n_resamples, np.random.default_rng(seed))
    return out


def _fmt(x: float, decimals: int) -> str:
    s = f"{x:.{decimals}f}"
    return s[1:] if re.fullmatch(r"-0\.?0*", s) else s


def format_cell(agg: M.Aggregate | None, n_seeds: int, decimals: int) -> str:
    """'mean [CI low, CI high]' (the bootstrap CI of the mean over seeds; the mean alone for one
    seed; an em dash when undefined)."""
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


def _legend(confidence: float, show_cw: bool) -> str:
    return (
        f"Cells: mean over seeds [{round(100 * confidence)}% percentile-bootstrap CI of the mean]; one seed: "
        "the mean. episodes: evaluation episodes per task per evaluation; steps/task: gradient steps per "
        "task (the budget); kept data: fraction of each finished task's episodes the method keeps (100% for "
        "joint learners). P: final average performance; FT: forward transfer (paper definition, "
        "FT_i = p_i(start) + p_i(end) - 1 with p_i(start) measured after begin_task, before the first "
        "update); F: forgetting; P+FT-F: total score. CW P / CW F: Continual World's performance and "
        "forgetting (means of the last 5 logged evaluations)."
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


def _machine_note(members: Sequence[Group]) -> str:
    """'Machine: <CPU> (<n> CPUs[, GPU])' from the runs' config.json (several: joined by '; ')."""
    seen: dict[str, None] = {}
    for g in members:
        for r in g.runs:
            m = r.config.get("machine")
            if isinstance(m, Mapping) and m.get("cpu"):
                desc = f"{m['cpu']} ({m.get('cpus', '?')} CPUs" + (f", {m['gpu']}" if m.get("gpu") else "") + ")"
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


def _stream_table_data(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]],
                       show_cw: bool = False) -> list[StreamTable]:
    """The per-stream tables' content: columns by metric kind, groups sorted by their primary metric."""
    out = []
    for s in sorted({g.stream for g in groups}):
        members = [i for i, g in enumerate(groups) if g.stream == s]
        kind = groups[members[0]].metric_kind
        normalized = kind == "return" and all(_normalized(groups[i]) for i in members)
        cols = list(NORMALIZED_RETURN_COLUMNS if normalized else
                    RETURN_COLUMNS if kind == "return" else SUCCESS_COLUMNS)
        if kind == "success" or normalized:
            if any(k in aggs[i] for i in members for k, _ in CW_COLUMNS):
                cols += CW_COLUMNS
            if show_cw and kind == "success":
                cols.append(("cw_ft", "CW FT"))
        members.sort(key=lambda i: (-(aggs[i][_primary(groups[i])].mean
                                      if _primary(groups[i]) in aggs[i] else -math.inf), groups[i].label))
        what = "return normalized by the training data's mean return" if normalized else kind
        mem = [groups[i] for i in members]
        cw_note = _cw_ft_note(mem, len(mem[0].tasks)) if ("cw_ft", "CW FT") in cols else ""
        out.append(StreamTable(s, what, len(mem[0].tasks), f"{_ft_note(mem)}{cw_note}{_machine_note(mem)}",
                               cols, members))
    return out


def _protocol_cells(g: Group) -> list[str]:
    return [str(len(g.runs)), "/".join(map(str, g.eval_episodes)) or "—", str(g.steps_per_task),
            _fraction_cell(g.kept_data_fractions)]


def _wall_cell(aggs: Mapping[str, M.Aggregate]) -> str:
    wall = aggs.get("wall_time_s")
    return "—" if wall is None else _fmt(wall.mean / 60, 1)


TABLE_HEAD = ["algorithm", "seeds", "episodes", "steps/task", "kept data"]


def stream_tables(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int = 2,
                  show_cw: bool = False) -> dict[str, str]:
    """One paper-style markdown table per stream (caption line, blank line, table), by stream name."""
    out: dict[str, str] = {}
    for t in _stream_table_data(groups, aggs, show_cw):
        lines = [f"**{t.stream}** ({t.what}, {t.n_tasks} tasks). {t.notes}", ""]
        lines.append("| " + " | ".join(TABLE_HEAD) + " | " + " | ".join(title for _, title in t.columns)
                     + " | wall (min) |")
        lines.append("|---|---|---|---|---|" + "---|" * (len(t.columns) + 1))
        for i in t.members:
            g = groups[i]
            cells = _protocol_cells(g) + [format_cell(aggs[i].get(k), len(g.runs), decimals) for k, _ in t.columns]
            cells.append(_wall_cell(aggs[i]))
            lines.append(f"| {g.label} | " + " | ".join(cells) + " |")
        out[t.stream] = "\n".join(lines) + "\n"
    return out


_LATEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                  "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "—": "--",
                  "±": r"$\pm$"}


def latex_escape(text: str) -> str:
    """`text` with LaTeX's special characters escaped (and an em dash as `--`)."""
    return "".join(_LATEX_SPECIAL.get(c, c) for c in text)


def _latex_cell(agg: M.Aggregate | None, n_seeds: int, decimals: int) -> str:
    """The mean and its CI in `\\scriptsize` (one seed: the mean alone)."""
    if agg is None:
        return "--"
    if n_seeds < 2:
        return _fmt(agg.mean, decimals)
    return f"{_fmt(agg.mean, decimals)} {{\\scriptsize [{_fmt(agg.ci[0], decimals)}, {_fmt(agg.ci[1], decimals)}]}}"


def leaderboard_latex(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int = 2,
                      show_cw: bool = False, confidence: float = 0.9) -> str:
    """The per-stream tables as LaTeX `table` environments (booktabs rules), the same numbers as the
    markdown: mean [CI] over seeds; the caption says what the cells are."""
    parts = [f"% corl-bench leaderboard (needs \\usepackage{{booktabs}}). {latex_escape(_legend(confidence, show_cw))}"]
    for t in _stream_table_data(groups, aggs, show_cw):
        head = TABLE_HEAD + [title for _, title in t.columns] + ["wall (min)"]
        lines = ["", r"\begin{table}[t]", r"\centering", r"\small",
                 rf"\caption{{{latex_escape(t.stream)} ({latex_escape(t.what)}, {t.n_tasks} tasks): mean over seeds "
                 rf"[{round(100 * confidence)}\% bootstrap CI]. {latex_escape(t.notes.strip())}}}",
                 rf"\label{{tab:corl-bench-{_slug(t.stream)}}}",
                 r"\begin{tabular}{l" + "r" * (len(head) - 1) + "}", r"\toprule",
                 " & ".join(latex_escape(h) for h in head) + r" \\", r"\midrule"]
        for i in t.members:
            g = groups[i]
            cells = [latex_escape(c) for c in [g.label] + _protocol_cells(g)]
            cells += [_latex_cell(aggs[i].get(k), len(g.runs), decimals) for k, _ in t.columns]
            cells.append(latex_escape(_wall_cell(aggs[i])))
            lines.append(" & ".join(cells) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        parts.append("\n".join(lines))
    return "\n".join(parts) + "\n"


def leaderboard_markdown(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]],
                         decimals: int = 2, show_cw: bool = False, confidence: float = 0.9) -> str:
    """The leaderboard: an algorithm x stream overview, then one paper-style table per stream."""
    lines = ["# corl-bench leaderboard", "", _legend(confidence, show_cw), ""]
    streams = sorted({g.stream for g in groups})
    labels = sorted({g.label for g in groups})
    by = {(g.label, g.stream): i for i, g in enumerate(groups)}
    lines += ["## Overview (P+FT-F; mean return for return-metric streams)", ""]
    lines.append("| algorithm | " + " | ".join(streams) + " |")
    lines.append("|---|" + "---|" * len(streams))
    for lab in labels:
        cells = []
        for s in streams:
            i = by.get((lab, s))
            cells.append("" if i is None else format_cell(aggs[i].get(_primary(groups[i])),
                                                          len(groups[i].runs), decimals))
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    for s, table in stream_tables(groups, aggs, decimals, show_cw).items():
        lines += ["", f"## {s}", "", table.rstrip("\n")]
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
        row: list[Any] = [g.algo, g.label, g.stream, g.preset, g.metric_kind, len(g.tasks), len(g.runs),
                          ";".join(map(str, g.seeds)), g.steps_per_task, ";".join(map(str, g.eval_episodes)),
                          kept, conv, " ".join(g.overrides), ";".join(map(str, g.data_episodes))]
        for k in CSV_METRICS:
            a = aggs[i].get(k)
            row += ["", "", "", ""] if a is None else [repr(a.mean), repr(a.std), repr(a.ci[0]), repr(a.ci[1])]
        w.writerow(row)
    return buf.getvalue()


def per_task_csv(groups: Sequence[Group]) -> str:
    """One row per (group, stream position): mean and std over seeds of each per-task metric."""
    keys = ["performance", "forgetting", "ft", "start", "cw_auc", "cw_forgetting", "cw_ft"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["algo", "label", "stream", "preset", "position", "task_name", "n_seeds"]
               + [f"{k}_{s}" for k in keys for s in ("mean", "std")])
    for g in groups:
        for j, name in enumerate(g.tasks):
            row: list[Any] = [g.algo, g.label, g.stream, g.preset, j, name, len(g.runs)]
            for k in keys:
                vals = [d["per_task"].get(k) for d in g.per_run]
                vals = [v[j] for v in vals if v is not None and v[j] is not None and math.isfinite(v[j])]
                if vals:
                    std = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
                    row += [repr(float(np.mean(vals))), repr(std)]
                else:
                    row += ["", ""]
            w.writerow(row)
    return buf.getvalue()


def _slug(*parts: str) -> str:
    return "_".join(re.sub(r"[^A-Za-z0-9.+-]+", "-", p).strip("-") for p in parts)


def _task_boundaries(g: Group) -> list[float]:
    """Global steps where training moves to the next position: i * steps_per_task (the format's
    convention: global step = position * steps_per_task + step within the task)."""
    return [float(i * g.steps_per_task) for i in range(1, len(g.tasks))]


MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "<", ">")


def curves_figure(g: Group) -> Any | None:
    """The curve figure of `g`: per eval task, the mean over seeds with a marker at every evaluation
    (open markers, one shape per task, so that overlapping curves stay visible), with more than one
    seed also each seed as a thin line and a ± std band; dashed lines at task changes. None when no
    run of the group has curves."""
    import matplotlib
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
    cmap = matplotlib.colormaps["tab10" if I <= 10 else "tab20"]
    for j in range(I):
        sel = ev == j
        if not sel.any():
            continue
        s_u, inv = np.unique(step[sel], return_inverse=True)
        cnt = np.bincount(inv)
        mean = np.bincount(inv, weights=val[sel]) / cnt
        var = np.maximum(np.bincount(inv, weights=val[sel] ** 2) / cnt - mean ** 2, 0.0)
        color = cmap(j % cmap.N)
        marker = MARKERS[j % len(MARKERS)]
        if len(runs) > 1:
            for r in runs:
                mine = r.curves.eval_task == j
                order = np.argsort(r.curves.step[mine], kind="stable")
                ax.plot(r.curves.step[mine][order], r.curves.value[mine][order], color=color, lw=0.6, alpha=0.45,
                        gid=f"seed-{r.seed}-task-{j}")
            sd = np.sqrt(var)
            ax.fill_between(s_u, mean - sd, mean + sd, color=color, alpha=0.12, lw=0)
        ax.plot(s_u, mean, color=color, lw=1.5, marker=marker, ms=5, mfc="none", mew=1.2, alpha=0.9,
                label=f"{j}: {g.tasks[j]}", gid=f"mean-task-{j}")
    for b in _task_boundaries(g):
        ax.axvline(b, color="0.4", ls="--", lw=0.8)
    ax.set_xlabel("global training step")
    ax.set_ylabel("success rate" if g.metric_kind == "success" else "return")
    if g.metric_kind == "success":
        ax.set_ylim(-0.03, 1.03)
    what = f"mean of {len(runs)} seeds (markers), each seed (thin), ± std" if len(runs) > 1 else "one seed"
    ax.set_title(f"{g.label} on {g.stream}: {what}")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
    return fig


def plot_curves(g: Group, path: Path) -> Path | None:
    """`curves_figure(g)` saved as a PNG at `path`; None when no run of the group has curves."""
    fig = curves_figure(g)
    if fig is None:
        return None
    fig.savefig(path, dpi=110)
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
    ax.set_title(f"{g.label} on {g.stream}: evaluation matrix, mean over {len(g.runs)} seed(s)")
    fig.savefig(path, dpi=110)
    return path


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default where it has one (not for flags and options without a default)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="corl-report",
        description=(
            "Leaderboard and plots from corl-bench run directories. Runs are grouped by "
            "(algorithm, stream, preset, steps per task, evaluation episodes, overrides, training episodes per "
            "task): runs of different presets or budgets are never averaged together; each group's "
            "seeds are aggregated as the mean with a percentile-bootstrap confidence interval (std and CI "
            "in the CSV). Success streams report P, FT (paper), F and P+FT-F, and Continual World's "
            "performance, forgetting and (with reference runs) forward transfer; return streams report the "
            "final mean return."
        ),
        epilog=(
            "A run directory holds config.json and eval_matrix.parquet (curves.parquet and "
            "start_eval.parquet optional), as written by the harness. Runs below a folder named "
            f"'{REFERENCE_DIR}' directly inside a given folder are single-task reference runs (corl-run "
            "--reference puts them there) and serve for CW FT unless --reference is given. Examples: "
            "corl-report runs/ --out report/ ; corl-report results/ --out docs/leaderboard/ ; "
            "corl-report --check-docs docs/*.md (tables marked <!-- corl-report: ARGS --> ... "
            "<!-- /corl-report --> must equal what corl-report ARGS computes)"
        ),
        formatter_class=_HelpFormatter,
    )
    p.add_argument("runs", nargs="*", metavar="RUN_DIR",
                   help="run directories, or folders searched recursively for them (by config.json)")
    p.add_argument("--out", metavar="DIR", type=Path, default=None,
                   help="write leaderboard.md, leaderboard.csv, leaderboard.tex, per_task.csv and PNG plots here")
    p.add_argument("--format", choices=["markdown", "csv", "latex"], default="markdown",
                   help="what is printed: the markdown leaderboard, its CSV (mean, std, CI per metric) or LaTeX "
                        "tables (booktabs)")
    p.add_argument("--reference", metavar="DIR", action="append", default=None,
                   help="single-task reference runs (or folders of them) for Continual World's forward "
                        "transfer, matched by task, quality and steps per task; repeatable")
    p.add_argument("--ft-p0", choices=M.FT_P0, default=None,
                   help="p_0(start) in the paper's FT: measured, or zero (t-DGR's convention); default: each "
                        "run's recorded choice (measured when none)")
    p.add_argument("--decimals", type=int, default=2, help="decimals in the markdown table")
    p.add_argument("--confidence", type=float, default=0.9, help="bootstrap confidence level")
    p.add_argument("--n-resamples", type=int, default=10_000, help="bootstrap resamples")
    p.add_argument("--bootstrap-seed", type=int, default=0, help="seed of the bootstrap generator")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--normalize-returns", action="store_true",
                   help="for return-metric streams (Ant-dir, Cheetah-dir), divide each task's returns by the "
                        "mean episode return of its training dataset (read from the path in config.json, "
                        "checksum verified) and report P, FT, F and P+FT-F on that scale")
    p.add_argument("--data-root", metavar="DIR", default=None,
                   help="with --normalize-returns: look for datasets under DIR/<task>/<quality>.hdf5 instead "
                        "of the paths the runs recorded")
    p.add_argument("--check-docs", metavar="MD", nargs="+", default=None,
                   help="check that the tables marked <!-- corl-report: ARGS --> in these markdown files equal "
                        "what corl-report computes (paths in ARGS relative to the current directory); "
                        "exit 1 naming the stale ones")
    p.add_argument("--update-docs", metavar="MD", nargs="+", default=None,
                   help="rewrite the marked tables of these markdown files from the runs")
    return p


def _load(paths: Sequence[str | os.PathLike[str]], what: str) -> list[RunResult]:
    """Complete runs among `paths`; an incomplete or unreadable run is skipped with a one-line warning."""
    runs = []
    for d in find_runs(paths):
        runs += _read_or_warn(d, what)
    return runs


def _read_or_warn(d: Path, what: str) -> list[RunResult]:
    try:
        r = read_run(d)
    except RunFormatError as exc:
        _warn(f"skipping {what} {d}: " + " ".join(str(exc).split()))
        return []
    if not r.complete:
        _warn(f"skipping incomplete {what} {d}: missing (after_task, eval_task) {r.missing_cells[:6]}"
              f"{' ...' if len(r.missing_cells) > 6 else ''}")
        return []
    return [r]


def _wall_time(r: RunResult) -> float | None:
    """summary.json's wall_time_s; a value that is not a finite number is left out with a warning."""
    w = r.summary.get("wall_time_s")
    if w is None:
        return None
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w):
        _warn(f"{r.path / SUMMARY_FILE}: wall_time_s {w!r} is not a number; this run's wall time is left out")
        return None
    return float(w)


@dataclass
class Report:
    """What `corl-report` computed: the groups with their per-run metrics and aggregates."""

    groups: list[Group]
    aggs: dict[int, dict[str, M.Aggregate]]
    show_cw: bool


def build_report(args: argparse.Namespace, root: Path | None = None) -> Report:
    """Read, group and aggregate the runs named by parsed `corl-report` arguments (paths relative
    to `root` when given). RunFormatError / FileNotFoundError when nothing usable is found."""
    def at(p: str) -> Path:
        return Path(p) if root is None or Path(p).is_absolute() else root / p

    if not args.runs:
        raise RunFormatError("no run directories given")
    run_dirs, auto_refs = split_reference_runs([at(p) for p in args.runs])
    runs = [r for d in run_dirs for r in _read_or_warn(d, "run")]
    if not runs:
        raise RunFormatError(f"no complete runs in {', '.join(args.runs)} (every run was incomplete or unreadable)")
    groups = group_runs(runs)
    refs: dict[RefKey, float] = {}
    if args.reference:
        refs = reference_aucs(_load([at(p) for p in args.reference], "reference run"))
        if not refs:
            raise RunFormatError(f"no usable single-task reference runs in {', '.join(args.reference)}")
    elif auto_refs:
        refs = reference_aucs([r for d in auto_refs for r in _read_or_warn(d, "reference run")])
    for g in groups:
        ref = None
        if refs and g.metric_kind == "success":
            ref, used = group_reference(g, refs)
            if used - {g.algo}:
                _warn(f"CW FT of {g.label} on {g.stream}: reference runs of {sorted(used)} (averaged where several)")
            missing = sorted({t for t, v in zip(g.tasks, ref) if not math.isfinite(v)})
            if missing:
                _warn(f"no reference run with {g.steps_per_task} steps per task for {missing}: CW FT of {g.label} "
                      f"on {g.stream} is undefined")
        norm = args.normalize_returns and g.metric_kind == "return"
        g.per_run = [run_metrics(r, reference_aucs=ref, ft_p0=args.ft_p0,
                                 return_range=data_return_range(r, args.data_root) if norm else None)
                     for r in g.runs]
        for d, r in zip(g.per_run, g.runs):  # the run's wall time, for the table (not in metrics.json)
            d["wall_time_s"] = _wall_time(r)
    aggs = {i: _aggregate_group(g, args.confidence, args.n_resamples, args.bootstrap_seed)
            for i, g in enumerate(groups)}
    return Report(groups, aggs, bool(refs))


MARKER = re.compile(r"^(<!-- corl-report: (?P<args>.*?) -->\n)(?P<body>.*?)(<!-- /corl-report -->)", re.S | re.M)
_FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def _markers(text: str) -> list[re.Match[str]]:
    """The marked regions of `text`, except those inside fenced code blocks (examples)."""
    fences = [m.span() for m in _FENCE.finditer(text)]
    return [m for m in MARKER.finditer(text) if not any(a <= m.start() < b for a, b in fences)]


def marked_table(marker_args: str, root: Path | None = None) -> str:
    """The content `corl-report` puts between `<!-- corl-report: ARGS -->` and `<!-- /corl-report -->`:
    the per-stream tables of `corl-report ARGS` (paths relative to `root`)."""
    args = build_parser().parse_args(shlex.split(marker_args))
    rep = build_report(args, root)
    tables = stream_tables(rep.groups, rep.aggs, args.decimals, rep.show_cw)
    return "\n".join(tables.values())


def update_marked_tables(text: str, root: Path | None = None) -> str:
    """`text` (markdown) with every marked table regenerated from the runs it names."""
    out, pos = [], 0
    for m in _markers(text):
        out += [text[pos:m.start()], m.group(1), marked_table(m.group("args"), root), m.group(4)]
        pos = m.end()
    return "".join(out) + text[pos:]


def marked_args(text: str) -> list[str]:
    """The ARGS of every `<!-- corl-report: ARGS -->` marker in `text`."""
    return [m.group("args") for m in _markers(text)]


def _docs(paths: Sequence[str], update: bool) -> int:
    stale = []
    for p in paths:
        text = Path(p).read_text(encoding="utf-8")
        new = update_marked_tables(text)
        if new != text:
            if update:
                _atomic_write(Path(p), lambda tmp, t=new: Path(tmp).write_text(t, encoding="utf-8"))
                print(f"updated {p}", file=sys.stderr)
            else:
                stale.append(p)
    for p in stale:
        print(f"corl-report: {p}: a marked table differs from what corl-report computes "
              f"(refresh it with: corl-report --update-docs {p})", file=sys.stderr)
    return 1 if stale else 0


def main(argv: Sequence[str] | None = None) -> int:
    """`corl-report RUN_DIRS... [--out DIR] [--reference DIR]`; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0.0 < args.confidence < 1.0:
        parser.error("--confidence must be in (0, 1)")
    try:
        if args.check_docs or args.update_docs:
            return _docs(args.update_docs or args.check_docs, update=bool(args.update_docs))
        if not args.runs:
            parser.error("give run directories (or --check-docs / --update-docs)")
        rep = build_report(args)
    except (RunFormatError, FileNotFoundError) as exc:
        print(f"corl-report: error: {exc}", file=sys.stderr)
        return 2
    groups, aggs = rep.groups, rep.aggs
    md = leaderboard_markdown(groups, aggs, args.decimals, show_cw=rep.show_cw, confidence=args.confidence)
    tex = leaderboard_latex(groups, aggs, args.decimals, show_cw=rep.show_cw, confidence=args.confidence)
    table = leaderboard_csv(groups, aggs)
    sys.stdout.write({"markdown": md, "csv": table, "latex": tex}[args.format])
    if args.out is not None:
        out: Path = args.out
        out.mkdir(parents=True, exist_ok=True)
        for name, text in (("leaderboard.md", md), ("leaderboard.csv", table), ("leaderboard.tex", tex),
                           ("per_task.csv", per_task_csv(groups))):
            _atomic_write(out / name, lambda tmp, t=text: Path(tmp).write_text(t, encoding="utf-8"))
        if not args.no_plots:
            for g in groups:
                stem = _slug(g.label, g.stream)
                if plot_curves(g, out / f"curves_{stem}.png") is None:
                    _warn(f"{g.label} on {g.stream}: no curves.parquet, no curve plot")
                plot_matrix(g, out / f"matrix_{stem}.png")
        print(f"\nwrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
