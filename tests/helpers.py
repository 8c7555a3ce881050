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


def collect_expert(stream: str, root: Path, episodes: int) -> Path:
    """Scripted-expert datasets of every task of `stream` (comma-separated names) under `root`."""
    from corl_bench.collect import collect_dataset

    for t in stream.split(","):
        collect_dataset(t, "expert", episodes=episodes, root=root, progress=False)
    return root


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


def learners_taking_plugins() -> list[str]:
    """The registered learners (not plugins) a composition may give plugins to."""
    from corl_bench.algorithms import get_algorithm, list_algorithms, list_plugins
    from corl_bench.learner import refusal

    return [n for n in list_algorithms() if n not in list_plugins() and refusal(get_algorithm(n)) is None]


def representative_learners(plugin: str) -> list[str]:
    """The learner `plugin` runs on alone, and the first registered learner of every other model."""
    from corl_bench.algorithms import get_algorithm, get_plugin

    own = get_plugin(plugin).alone_on()
    out, models = [own], {get_algorithm(own).load().model}
    for n in learners_taking_plugins():
        model = get_algorithm(n).load().model
        if model not in models:
            out.append(n)
            models.add(model)
    return out


def fits(learner: str, plugin: str) -> bool:
    """Whether `learner+plugin` composes by what the two declare: the plugin's `models`, a
    row-mixing replay only on a learner that mixes rows, and no plugin the learner runs itself."""
    from corl_bench.algorithms import get_algorithm, get_plugin
    from corl_bench.learner import ReplayPlugin

    base, p = get_algorithm(learner).load(), get_plugin(plugin).load()
    if p.models is not None and base.model not in p.models:
        return False
    if issubclass(p, ReplayPlugin) and p.mixes_rows() and not base.mixes_replay_rows:
        return False
    return p not in base.builtin_plugins


#: The project's own plugins (the documented composition table lists exactly these).
BUILTIN_PLUGINS = ("l2", "ewc", "mas", "agem", "il-rehearsal", "dgr", "tdgr", "cril", "packnet", "si", "der")
