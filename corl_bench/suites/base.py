"""What a task suite is: its tasks (`TaskSpec`), how to build their environments, its dataset
defaults and its scripted experts. One `Suite` subclass in one module is a whole suite."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

#: Steps per episode in every suite of the benchmark (Meta-World, Ant-dir, Cheetah-dir).
EPISODE_STEPS = 200


def episode_seed(base_seed: int, episode: int) -> int:
    """The seed of episode `episode` of an env built with `base_seed` (a 31-bit integer)."""
    return int(np.random.SeedSequence([int(base_seed), int(episode)]).generate_state(1)[0] & 0x7FFFFFFF)


@dataclass(frozen=True)
class TaskSpec:
    """One benchmark task: dims, episode length, condition vector, metric and how to build its env."""

    name: str
    suite: str
    obs_dim: int
    act_dim: int
    condition: tuple[float, ...]
    metric: str  # "success" or "return"
    max_episode_steps: int = EPISODE_STEPS
    params: tuple[tuple[str, Any], ...] = field(default_factory=tuple)
    description: str = ""

    @property
    def condition_vector(self) -> np.ndarray:
        return np.asarray(self.condition, np.float32)

    @property
    def param(self) -> dict[str, Any]:
        return dict(self.params)

    def make_env(self, seed: int = 0, **kwargs: Any):
        """A Gymnasium env of this task with a `max_episode_steps` limit, seeded reproducibly (by
        the suite named `suite`, found through the suite registry)."""
        if kwargs:
            raise TypeError(f"make_env got unexpected options {sorted(kwargs)}")
        return _find_suite(self.suite).make_env(self, seed)


def _no_registry(name: str) -> Suite:
    raise LookupError(f"no suite registry is bound, so suite {name!r} cannot be found: import corl_bench.suites")


#: How `TaskSpec.make_env` finds a suite by name. The registry (`corl_bench.suites`) imports this
#: module and binds its lookup here with `bind_suite_lookup`, so this module never imports it back.
_find_suite: Callable[[str], Suite] = _no_registry


def bind_suite_lookup(lookup: Callable[[str], Suite]) -> None:
    """Make `lookup` (the registry's `get_suite`) the way every `TaskSpec` finds its suite."""
    global _find_suite
    _find_suite = lookup


#: Sources of scripted experts: "metaworld" (the suite's shipped ones, the default and what the
#: committed cards used) and "corrected" (corl-bench's fixes where the shipped one often fails, the
#: shipped one elsewhere; `corl_bench.suites.metaworld_experts`).
SCRIPTED_EXPERTS = ("metaworld", "corrected")


def check_scripted_expert(expert: str) -> None:
    """Refuse an unknown scripted-expert source, naming the close match."""
    if expert not in SCRIPTED_EXPERTS:
        from corl_bench.naming import unknown_name_error

        raise unknown_name_error("scripted expert", expert, SCRIPTED_EXPERTS)


class Suite(ABC):
    """A family of tasks. Subclasses set `name` and `metric` and implement `tasks` and `make_env`;
    the rest has defaults. Register one with `corl_bench.suites.register_suite` or, from another
    package, an entry point in the `corl_bench.suites` group naming an instance."""

    name: ClassVar[str]
    metric: ClassVar[str]  # "success" or "return"
    description: ClassVar[str] = ""
    #: The paper's episodes per dataset, by quality (what `corl-collect` collects without --episodes).
    paper_episodes: ClassVar[dict[str, int]] = {"expert": 1000, "medium": 2000, "random": 1000}

    @abstractmethod
    def tasks(self) -> Sequence[TaskSpec]:
        """Every task of the suite, in a fixed order (their conditions are distinct)."""

    @abstractmethod
    def make_env(self, task: TaskSpec, seed: int) -> Any:
        """The Gymnasium env of `task` with base seed `seed`: episode k is seeded
        `episode_seed(seed, k)`, it stops after `task.max_episode_steps` steps and never renders."""

    def aliases(self, name: str) -> str | None:
        """The canonical name for another spelling of one of this suite's tasks, or None."""
        return None

    def scripted_policy(self, task: TaskSpec, expert: str = "metaworld") -> Any | None:
        """A hand-written expert for `task` (an object with `get_action(obs)`), or None (then
        expert data comes from SAC). `expert` picks the source (`SCRIPTED_EXPERTS`)."""
        return None

    def scripted_policy_name(self, task: TaskSpec, expert: str = "metaworld") -> str | None:
        """Where the scripted expert comes from (for cards), or None."""
        return None

    def default_episodes(self, quality: str) -> int:
        return self.paper_episodes[quality]


class SeededEpisodes(gym.Env):
    """The common part of the suites' envs: a base seed, an episode counter and the step limit."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: TaskSpec, seed: int) -> None:
        self.task = task
        self.base_seed = int(seed)
        self.episode = 0
        self.current_seed: int | None = None
        self.t = 0
        self.max_episode_steps = task.max_episode_steps

    def next_seed(self, seed: int | None) -> int:
        """Start an episode: the seed given, else `episode_seed(base_seed, k)` for the k-th episode."""
        s = episode_seed(self.base_seed, self.episode) if seed is None else int(seed)
        self.episode += 1
        self.current_seed = s
        self.t = 0
        return s
