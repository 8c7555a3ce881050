"""The `Algorithm` contract and the algorithm registry.

An algorithm is built from the stream's dimensions (`StreamInfo`) and its own config dataclass.
The harness drives it: `begin_task`, `update()` many times, `end_task`, and batched `act` calls
for evaluation. The registry names no algorithm itself: every package, this project's own
(`corl_bench_baselines`, `cod`) and third-party ones alike, registers through the
`corl_bench.algorithms` entry-point group of its `pyproject.toml`, whose value names either an
`AlgorithmSpec` or an `Algorithm` subclass; `register_algorithm` adds one at run time.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from corl_bench.config import apply_overrides
from corl_bench.entrypoints import group_entry_points
from corl_bench.naming import unknown_name_error

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset
    from corl_bench.tasks import TaskSpec

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "corl_bench.algorithms"


@dataclass(frozen=True)
class StreamInfo:
    """What an algorithm knows of the stream when it is built: dims, conditions, action box."""

    obs_dim: int
    act_dim: int
    num_tasks: int
    conditions: np.ndarray  # (num_tasks, cond_dim) float32, one distinct row per task
    action_low: np.ndarray  # (act_dim,)
    action_high: np.ndarray  # (act_dim,)
    task_names: tuple[str, ...]
    metric: str = "success"  # "success" or "return"

    @property
    def cond_dim(self) -> int:
        return int(self.conditions.shape[1])


class Algorithm(ABC):
    """Base class of every continual offline RL algorithm run by the harness.

    Subclasses set `Config` (a dataclass with `steps_per_task` and `batch_size` fields and a `doc`
    metadata entry on each field) and `presets()` (named instances: at least `smoke`, `cpu`, `paper`).
    """

    Config: ClassVar[type]

    def __init__(self, info: StreamInfo, config: Any, *, device: str = "cpu", seed: int = 0) -> None:
        self.info = info
        self.config = config
        self.device = device
        self.seed = seed

    @classmethod
    def presets(cls) -> dict[str, Any]:
        """Named instances of `Config`; override to tune the `smoke`/`cpu`/`paper` budgets."""
        base = cls.Config()
        return {"smoke": base, "cpu": base, "paper": base}

    @property
    def trains_jointly(self) -> bool:
        """True for multitask learners: the harness hands them every task's data before step 0."""
        return False

    @abstractmethod
    def begin_task(self, i: int, task: TaskSpec, data: OfflineDataset) -> None:
        """Start training on task `i` of the stream with its offline dataset."""

    @abstractmethod
    def update(self) -> dict[str, float]:
        """One gradient step; returns scalar logs (must include `loss`)."""

    def end_task(self, i: int, task: TaskSpec, data: OfflineDataset) -> None:  # noqa: B027 - optional hook
        """Finish task `i` (consolidate, prune, fill rehearsal buffers...)."""

    @abstractmethod
    def act(self, obs: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        """Actions `[B, act_dim]` for observations `[B, obs_dim]` of tasks `task_index[B]`."""

    def act_episodes(self, obs: np.ndarray, task_index: np.ndarray, episodes: np.ndarray) -> np.ndarray:
        """`act` for the evaluation episodes `episodes` (positions in the mask of the last
        `reset_episodes`); algorithms that keep per-episode state, such as a plan being executed,
        override it. The evaluator calls this one."""
        return self.act(obs, task_index)

    def reset_episodes(self, mask: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Called by the evaluator when the environments in `mask` start a new episode."""

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: tensors, numpy arrays, plain Python values (no objects)."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned."""

    def num_parameters(self) -> int:
        """Trainable parameter count (0 when unknown)."""
        return 0

    def run_details(self) -> dict[str, Any]:
        """What the run's `summary.json` should record that the config cannot say, such as a
        choice the machine made (JSON values); nothing by default."""
        return {}


class CompositionError(ValueError):
    """An `a+b` algorithm name whose parts cannot be combined; the message says why."""


@dataclass(frozen=True)
class AlgorithmSpec:
    """A registry entry: the class (or its import path) and the config overrides of this variant."""

    name: str
    target: str | type  # "package.module:Class" or the class itself
    overrides: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    def load(self) -> type[Algorithm]:
        if isinstance(self.target, str):
            module, _, attr = self.target.partition(":")
            return getattr(importlib.import_module(module), attr)
        return self.target

    def make_config(self, preset: str = "cpu", overrides: dict[str, str] | list[str] | None = None) -> Any:
        """The resolved config: the named preset, then this variant's overrides, then the user's."""
        cls = self.load()
        presets = cls.presets()
        if preset not in presets:
            raise unknown_name_error(f"preset of {self.name}", preset, sorted(presets))
        config = presets[preset]
        if self.overrides:
            config = dataclasses.replace(config, **self.overrides)
        return apply_overrides(config, overrides)

    def build(self, info: StreamInfo, config: Any, *, device: str = "cpu", seed: int = 0) -> Algorithm:
        return self.load()(info, config, device=device, seed=seed)


_REGISTRY: dict[str, AlgorithmSpec] = {}
_ENTRY_POINTS_LOADED = False


def register_algorithm(name: str, factory: str | type, *, overrides: dict[str, Any] | None = None,
                       description: str = "", replace: bool = False) -> AlgorithmSpec:
    """Register an algorithm under `name`; `factory` is an `Algorithm` subclass or `"module:Class"`."""
    if not replace and name in _all_specs():
        raise ValueError(f"algorithm {name!r} is already registered; pass replace=True to override it")
    spec = AlgorithmSpec(name, factory, dict(overrides or {}), description)
    _REGISTRY[name] = spec
    return spec


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in group_entry_points(ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:
            continue
        try:
            obj = ep.load()
        except Exception as exc:  # a broken plugin must not break the registry
            log.warning("could not load algorithm plugin %r (%s): %s", ep.name, ep.value, exc)
            continue
        if isinstance(obj, AlgorithmSpec):
            _REGISTRY[ep.name] = dataclasses.replace(obj, name=ep.name)
        else:
            _REGISTRY[ep.name] = AlgorithmSpec(ep.name, obj, {}, (obj.__doc__ or "").strip().split("\n")[0])


def _all_specs() -> dict[str, AlgorithmSpec]:
    _load_entry_points()
    return dict(_REGISTRY)


def list_algorithms(available_only: bool = True) -> list[str]:
    """Names of registered algorithms; with `available_only`, only those whose module imports."""
    names = sorted(_all_specs())
    if not available_only:
        return names
    out = []
    for n in names:
        try:
            get_algorithm(n).load()
        except (ImportError, AttributeError):
            continue
        out.append(n)
    return out


def get_algorithm(name: str) -> AlgorithmSpec:
    """The registry entry for `name`; an unknown name suggests close ones. `a+b+...` composes
    registered algorithms: the first part whose class has a `compose(name, specs)` classmethod
    decides how, or refuses with the reason (`CompositionError`)."""
    if "+" in name:
        parts = [p.strip() for p in name.split("+")]
        if any(not p for p in parts):
            raise CompositionError(f"{name!r}: an empty part; compose registered names like ewc+agem")
        specs = [get_algorithm(p) for p in parts]
        composers = [getattr(spec.load(), "compose", None) for spec in specs]
        compose = next((c for c in composers if c is not None), None)
        if compose is None:
            raise CompositionError(f"{name}: none of {', '.join(parts)} composes with other algorithms")
        return compose(name, specs)
    specs = _all_specs()
    if not specs:
        raise LookupError(f"no algorithm is registered, so {name!r} cannot be found: the registry is filled "
                          f"from the {ENTRY_POINT_GROUP!r} entry points of installed packages; install "
                          "this project (pip install -e .) rather than running it from a bare source tree")
    if name not in specs:
        raise unknown_name_error("algorithm", name, sorted(specs))
    return specs[name]
