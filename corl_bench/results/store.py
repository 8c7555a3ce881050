"""The run-directory format: file names, schemas and validation, and the writers the harness calls."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from corl_bench import metrics as M
from corl_bench.fsutil import atomic_path, atomic_write_text
from corl_bench.jsonutil import json_ready, loads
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
MATRIX_KEY = ("after_task", "eval_task")
CURVES_KEY = ("step", "eval_task")
START_KEY = ("eval_task",)


class RunFormatError(ValueError):
    """A run directory or rows that do not follow the format above."""


# ----------------------------------------------------------------------------- atomic files

def write_json(path: Path, data: Mapping[str, Any]) -> Path:
    text = json.dumps(json_ready(data), indent=2, allow_nan=False) + "\n"
    atomic_write_text(path, text)
    return path


def check_regular(path: Path) -> None:
    """RunFormatError unless `path` is a regular file: a FIFO would block the report forever, a
    device or socket is no result."""
    import stat

    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise RunFormatError(f"{path} cannot be read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        raise RunFormatError(f"{path} is not a regular file (a FIFO, device or socket), so it was not read")


def read_json(path: Path) -> dict[str, Any]:
    check_regular(path)
    try:
        data = loads(path.read_text(encoding="utf-8"), str(path))
    except ValueError as exc:
        raise RunFormatError(f"{path} is not valid JSON: {exc}") from None
    except OSError as exc:
        raise RunFormatError(f"{path} cannot be read ({exc.strerror or exc})") from None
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


def check_keys_unique(table: pa.Table, key: tuple[str, ...], what: str) -> None:
    cols = [np.asarray(table.column(k).to_numpy()) for k in key]
    keys = np.stack(cols, axis=1) if table.num_rows else np.zeros((0, len(key)), dtype=np.int64)
    uniq, counts = np.unique(keys, axis=0, return_counts=True)
    dup = uniq[counts > 1]
    if len(dup):
        raise RunFormatError(f"{what}: duplicate rows for {key}: {[tuple(map(int, d)) for d in dup[:5]]}")


def check_against_config(table: pa.Table, config: Mapping[str, Any] | None, what: str,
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
    return read_json(p) if p.exists() else None


def _write_table(run_dir: Path, name: str, table: pa.Table) -> Path:
    with atomic_path(run_dir / name) as tmp:
        pq.write_table(table, str(tmp))
    return run_dir / name


def read_table(path: Path, schema: pa.Schema) -> pa.Table:
    check_regular(path)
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
    return write_json(Path(run_dir) / CONFIG_FILE, cfg)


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
        check_keys_unique(table, self.key, self.what)
        check_against_config(table, _config_if_any(run_dir), self.what, self.position_columns)
        return _write_table(run_dir, self.file, table)

    def append(self, run_dir: str | os.PathLike[str], rows: Any) -> Path:
        run_dir = Path(run_dir)
        new = _to_table(rows, self.schema, self.what)
        check_keys_unique(new, self.key, self.what)
        path = run_dir / self.file
        old = read_table(path, self.schema) if path.exists() else self.schema.empty_table()
        return self.write(run_dir, _merge(old, new, self.key))


_MATRIX_FILE = _RowFile(MATRIX_FILE, MATRIX_SCHEMA, MATRIX_KEY, "eval_matrix rows", ("after_task", "eval_task"))
_CURVES_FILE = _RowFile(CURVES_FILE, CURVES_SCHEMA, CURVES_KEY, "curves rows", ("train_task", "eval_task"))
_START_FILE = _RowFile(START_FILE, START_SCHEMA, START_KEY, "start_eval rows", ("eval_task",))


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
    return write_json(Path(run_dir) / SUMMARY_FILE, summary)


