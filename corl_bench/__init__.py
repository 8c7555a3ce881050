"""corl-bench: datasets, task streams, one harness and metrics for continual offline RL.

The public API is re-exported here and imported lazily, so `import corl_bench` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "TaskSpec": "corl_bench.tasks", "get_task": "corl_bench.tasks", "list_tasks": "corl_bench.tasks",
    "make_env": "corl_bench.envs",
    "OfflineDataset": "corl_bench.data.dataset", "GaussianNormalizer": "corl_bench.data.dataset",
    "load_dataset": "corl_bench.data.loaders", "DatasetError": "corl_bench.data.format",
    "DatasetNotFoundError": "corl_bench.data.format",
    "make_stream": "corl_bench.streams", "list_streams": "corl_bench.streams", "Stream": "corl_bench.streams",
    "Algorithm": "corl_bench.algorithms", "AlgorithmSpec": "corl_bench.algorithms",
    "StreamInfo": "corl_bench.algorithms", "register_algorithm": "corl_bench.algorithms",
    "list_algorithms": "corl_bench.algorithms", "get_algorithm": "corl_bench.algorithms",
    "register_plugin": "corl_bench.algorithms", "get_plugin": "corl_bench.algorithms",
    "list_plugins": "corl_bench.algorithms", "PluginSpec": "corl_bench.algorithms",
    "RehearsalBuffer": "corl_bench.rehearsal", "RehearsalSchedule": "corl_bench.rehearsal",
    # the harness, as corl-run uses it (docs/harness.md, "From Python")
    "run_experiment": "corl_bench.harness.api", "plan": "corl_bench.harness.api",
    "leaderboard": "corl_bench.harness.api", "MissingDatasetsError": "corl_bench.harness.api",
    "markdown_leaderboard": "corl_bench.harness.api",
    "RunConfig": "corl_bench.harness.runner", "Protocol": "corl_bench.harness.runner",
    "PROTOCOLS": "corl_bench.harness.runner", "run": "corl_bench.harness.runner",
    "resume": "corl_bench.harness.runner",
    "RunResult": "corl_bench.results", "read_run": "corl_bench.results", "find_runs": "corl_bench.results",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'corl_bench' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
