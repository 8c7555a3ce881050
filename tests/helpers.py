"""Helpers shared by the learner tests (imported as `helpers`; pytest puts this folder on the path)."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

from corl_bench.algorithms import StreamInfo


def stream_info(num_tasks: int, obs_dim: int, act_dim: int, *, conditions: np.ndarray | None = None,
                low: float = -1.0, high: float = 1.0, prefix: str = "task", metric: str = "success") -> StreamInfo:
    """A StreamInfo for `num_tasks` made-up tasks: one-hot conditions unless given, a box action space."""
    cond = np.eye(num_tasks, dtype=np.float32) if conditions is None else np.asarray(conditions, np.float32)
    return StreamInfo(obs_dim, act_dim, num_tasks, cond, np.full(act_dim, low, np.float32),
                      np.full(act_dim, high, np.float32), tuple(f"{prefix}{i}" for i in range(num_tasks)), metric)


def benchmark(name: str) -> ModuleType:
    """`benchmarks/<name>.py` as a module (benchmarks/ is scripts, not a package), imported by its
    name with the folder on sys.path, as the scripts import each other: one module per script."""
    folder = str(Path(__file__).resolve().parents[1] / "benchmarks")
    if folder not in sys.path:
        sys.path.append(folder)
    return importlib.import_module(name)


def golden() -> ModuleType:
    """`benchmarks/golden.py` as a module."""
    return benchmark("golden")


def one_line(err: str) -> bool:
    """A command's stderr is one line (log and warning lines aside) and holds no traceback."""
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith(("INFO ", "WARNING ", "warning: "))]
    return len(lines) == 1 and "Traceback" not in err
