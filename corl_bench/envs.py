"""Building a task's Gymnasium environment, seeded and reproducible, without rendering.

Each suite builds its own environments (`corl_bench.suites.metaworld`, `.locomotion`); this
module is the one entry point, `make_env(task, seed)`, plus `episode_seed`: episode k of an env
built with base seed s is seeded `episode_seed(s, k)`, so goals and starts are a pure function of
(seed, episode). Every env stops at the task's 200-step limit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym

from corl_bench.suites.base import episode_seed

if TYPE_CHECKING:
    from corl_bench.tasks import TaskSpec

__all__ = ["episode_seed", "make_env"]


def make_env(task: TaskSpec, seed: int = 0, **kwargs: Any) -> gym.Env:
    """The environment of `task`, seeded with `seed` (see the module docstring)."""
    return task.make_env(seed, **kwargs)
