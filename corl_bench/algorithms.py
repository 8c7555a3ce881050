"""The `Algorithm` contract and the registry of algorithms and plugins.

An algorithm is built from the stream's dimensions (`StreamInfo`) and its own config dataclass.
The harness drives it: `begin_task`, `update()` many times, `end_task`, and batched `act` calls
for evaluation. The registry names no algorithm itself: every package, this project's own
(`corl_bench_baselines`, `cod`) and third-party ones alike, registers through entry points of its
`pyproject.toml`:

- the `corl_bench.algorithms` group: learners, each value an `AlgorithmSpec` or an `Algorithm`
  subclass (`register_algorithm` adds one at run time);
- the `corl_bench.plugins` group: continual-learning methods that ride on a learner
  (`corl_bench.learner.Plugin` subclasses), each value a plugin class or a `PluginSpec`
  (`register_plugin` adds one at run time).

Every registered name runs as an algorithm: a plugin named alone runs on the learner it names
(`Plugin.learner`, e.g. `ewc` is the BC learner with the EWC plugin), and `a+b+c` composes one
learner with plugins (`get_algorithm`).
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
PLUGIN_ENTRY_POINT_GROUP = "corl_bench.plugins"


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
    #: Config fields read only when acting, never in training (a sampler's settings): a finished
    #: run's weights can be evaluated again with them changed (`corl-run --reevaluate`).
    evaluation_fields: ClassVar[frozenset[str]] = frozenset()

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

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes kept for later tasks (the memory budget,
        recorded in config.json): 1.0 for a joint learner, which holds all data; else none."""
        return 1.0 if self.trains_jointly else 0.0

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
        return _import_target(self.target) if isinstance(self.target, str) else self.target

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


def _import_target(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


@dataclass(frozen=True)
class PluginSpec:
    """A plugin's registry entry: the plugin class (or its import path, or the path of another
    `PluginSpec`), the registry name of the learner it runs on when named alone (empty: the
    class's own `learner`) and a one-line description (empty: the class docstring's first line)."""

    name: str
    target: str | type
    learner: str = ""
    description: str = ""

    def _entry(self) -> PluginSpec:
        obj = _import_target(self.target) if isinstance(self.target, str) else self.target
        if isinstance(obj, PluginSpec):  # an entry point naming a spec: its fields fill in this one's blanks
            inner = obj._entry()
            return PluginSpec(self.name, inner.target, self.learner or inner.learner,
                              self.description or inner.description)
        return PluginSpec(self.name, obj, self.learner, self.description)

    def load(self) -> type:
        """The plugin class."""
        return self._entry().target  # type: ignore[return-value]

    def alone_on(self) -> str:
        """The registry name of the learner this plugin runs on when named alone."""
        entry = self._entry()
        return entry.learner or str(getattr(entry.target, "learner", "") or "")

    def describe(self) -> str:
        """The registration's description, else the first paragraph of the class docstring."""
        entry = self._entry()
        doc = (getattr(entry.target, "__doc__", None) or "").strip().split("\n\n")[0]
        return entry.description or " ".join(doc.split())


_REGISTRY: dict[str, AlgorithmSpec] = {}
_PLUGINS: dict[str, PluginSpec] = {}
_ENTRY_POINTS_LOADED = False
#: compositions made so far: name -> (the registry entries of its parts, the composed entry)
_COMPOSED: dict[str, tuple[tuple[Any, ...], AlgorithmSpec]] = {}


def register_algorithm(name: str, factory: str | type, *, overrides: dict[str, Any] | None = None,
                       description: str = "", replace: bool = False) -> AlgorithmSpec:
    """Register an algorithm under `name`; `factory` is an `Algorithm` subclass or `"module:Class"`."""
    _check_new_name(name, replace, _PLUGINS, "a plugin")
    spec = AlgorithmSpec(name, factory, dict(overrides or {}), description)
    _REGISTRY[name] = spec
    return spec


def register_plugin(name: str, plugin: str | type, *, learner: str = "", description: str = "",
                    replace: bool = False) -> PluginSpec:
    """Register a continual-learning plugin under `name`: `plugin` is a `corl_bench.learner.Plugin`
    subclass or `"module:Class"`; `learner` the registry name of the learner it runs on when named
    alone (default: the class's `learner`). It then runs as `name`, `learner+name` and in any
    composition of one learner and plugins."""
    _check_new_name(name, replace, _REGISTRY, "an algorithm")
    spec = PluginSpec(name, plugin, learner, description)
    _PLUGINS[name] = spec
    return spec


def _check_new_name(name: str, replace: bool, other: dict[str, Any], other_kind: str) -> None:
    _load_entry_points()
    if "+" in name or not name.strip():
        raise ValueError(f"{name!r} cannot be a registry name: '+' joins the parts of a composition")
    if name in other:
        raise ValueError(f"{name!r} is already registered as {other_kind}")
    if not replace and (name in _REGISTRY or name in _PLUGINS):
        raise ValueError(f"{name!r} is already registered; pass replace=True to override it")


def _load_entry_points() -> None:
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    _COMPOSED.clear()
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
    for ep in group_entry_points(PLUGIN_ENTRY_POINT_GROUP):
        if ep.name in _PLUGINS:
            continue
        if ep.name in _REGISTRY:
            log.warning("plugin %r (%s) is not registered: an algorithm has that name", ep.name, ep.value)
            continue
        _PLUGINS[ep.name] = PluginSpec(ep.name, ep.value)  # loaded on first use: listing imports no torch


def _all_specs() -> dict[str, AlgorithmSpec]:
    _load_entry_points()
    return dict(_REGISTRY)


def list_plugins() -> list[str]:
    """Names of the registered plugins."""
    _load_entry_points()
    return sorted(_PLUGINS)


def get_plugin(name: str) -> PluginSpec:
    """The registry entry of plugin `name`; an unknown name suggests close ones."""
    _load_entry_points()
    if name not in _PLUGINS:
        raise unknown_name_error("plugin", name, sorted(_PLUGINS))
    return _PLUGINS[name]


def list_algorithms(available_only: bool = True) -> list[str]:
    """Every name `get_algorithm` runs: the algorithms and the plugins (each on its learner); with
    `available_only`, only those whose modules import."""
    _load_entry_points()
    names = sorted({*_REGISTRY, *_PLUGINS})
    if not available_only:
        return names
    out = []
    for n in names:
        try:
            (_REGISTRY[n] if n in _REGISTRY else _PLUGINS[n]).load()
        except (ImportError, AttributeError):
            continue
        out.append(n)
    return out


def _entry(name: str) -> AlgorithmSpec | PluginSpec:
    """The registry entry of one part of a name: an algorithm's, or a plugin's."""
    specs = _all_specs()
    if not specs:
        raise LookupError(f"no algorithm is registered, so {name!r} cannot be found: the registry is filled "
                          f"from the {ENTRY_POINT_GROUP!r} and {PLUGIN_ENTRY_POINT_GROUP!r} entry points of "
                          "installed packages; install this project (pip install -e .) rather than running it "
                          "from a bare source tree")
    if name in specs:
        return specs[name]
    if name in _PLUGINS:
        return _PLUGINS[name]
    raise unknown_name_error("algorithm", name, sorted({*specs, *_PLUGINS}))


def get_algorithm(name: str) -> AlgorithmSpec:
    """The registry entry for `name`; an unknown name suggests close ones. A plugin's name is that
    plugin on the learner it names (`PluginSpec.alone_on`). `a+b+...` composes one learner with
    plugins; with no learner named, the first plugin's. The learner's class decides how (its
    `compose(name, parts)` classmethod), or refuses with the reason (`CompositionError`).
    Compositions are made once and kept while their parts stay registered."""
    parts = [p.strip() for p in name.split("+")]
    if any(not p for p in parts):
        raise CompositionError(f"{name!r}: an empty part; compose registered names as LEARNER+PLUGIN (corl-run --list)")
    entries = [_entry(p) for p in parts]
    if len(entries) == 1 and isinstance(entries[0], AlgorithmSpec):
        return entries[0]
    if not any(isinstance(e, AlgorithmSpec) for e in entries):
        first = entries[0]
        assert isinstance(first, PluginSpec)
        learner = first.alone_on()
        if not learner:
            raise CompositionError(f"{name}: plugin {first.name} names no learner to run on alone; name one with it "
                                   f"(learner+{first.name})")
        entries.insert(0, _entry(learner))
    key = tuple(entries)
    kept = _COMPOSED.get(name)
    if kept is not None and len(kept[0]) == len(key) and all(a is b for a, b in zip(kept[0], key)):
        return kept[1]
    learner_spec = next(e for e in entries if isinstance(e, AlgorithmSpec))
    compose = getattr(learner_spec.load(), "compose", None)
    if compose is None:
        raise CompositionError(f"{name}: {learner_spec.name} does not compose with plugins")
    spec = compose(name, entries)
    _COMPOSED[name] = (key, spec)
    return spec
