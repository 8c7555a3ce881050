"""The learner core: what every trainable model of the project shares, and its plugin hooks.

Two models stand on it: the behaviour-cloning policy (`corl_bench_baselines.bc.BCLearner`) and
the diffusion planner (`cod.agent.CoD`). Both take from here
- `derive_seeds`: the one way a run's seed becomes the learner's independent streams;
- `TaskBook`: which tasks are in progress, the step counters and the one resume protocol;
- `TaskIO`: the stream's per-task input and output (per-task normalizers, condition vectors, the
  action box, each task's normalized data range) and the one act path: check the observations,
  normalize them, and turn the model's normalized actions into clipped actions;
- `LearnerCore`: what both models inherit: the plugin host, the one `begin_task` / `end_task`,
  the one `update()` (the order in which every model draws its batch, steps its optimizer and
  calls the plugins; a model supplies `backward`), the random streams (`np_rng`, `train_gen`),
  the one checkpoint skeleton and the one way presets are made (`merge_presets`), with small
  model hooks; both models name the same things alike (`network`, `optimizer`, `torch_device`,
  `np_rng`, `train_gen`) and hooks of one name have one signature;
- `corl_bench.nn.ema.WarmupEMA`: the evaluated weights of a model that keeps an EMA (the planner,
  the generative replays' generators);
- `Plugin`: a continual-learning method as a registry entry of its own (the `corl_bench.plugins`
  entry-point group or `register_plugin`, `corl_bench.algorithms`) whose config holds only its
  own fields; `PluginHost.compose` makes `a+b+c` one learner running plugins, with one config
  (`compose_config`), or refuses with the reason a part declares.

A plugin reaches the learner only through the names of the `Learner` protocol below, so one
plugin (rehearsal, EWC, L2, MAS, SI, A-GEM) runs on either model: `cod` is the planner with the
rehearsal plugin (`corl_bench.rehearsal.RehearsalPlugin`), `il-rehearsal` the BC policy with the
same plugin. A plugin that needs one model's batches or policy (the generative replays' labelled
BC rows) says so in `Plugin.models`. This module names no algorithm, variant or field of a
downstream package: what it shows users (what composes) is read from the registry.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import torch

from corl_bench.algorithms import (
    Algorithm,
    AlgorithmSpec,
    CompositionError,
    PluginSpec,
    StreamInfo,
    get_algorithm,
    get_plugin,
    list_algorithms,
    list_plugins,
)
from corl_bench.data.dataset import GaussianNormalizer, TaskNormalizers

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset
    from corl_bench.tasks import TaskSpec


def derive_seeds(seed: int, n: int) -> list[int]:
    """`n` independent 32-bit seeds from a run's seed (numpy's `SeedSequence`), one per stream of
    randomness a learner keeps (initialization, training noise, sampling, data order)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


# ------------------------------------------------------------------------------------ task I/O
class TaskIO:
    """Per-task input/output of a stream: normalizers, conditions, action box, data ranges.

    `fit(i, normalizer, data)` at the start of task i; `observations(obs, task_index)` checks
    what `act` receives, `normalize_obs` / `normalize_act` put rows in their task's units, and
    `actions(normalized, task_index)` unnormalizes with each row's task and clips to the action
    box. The data range (each channel of `[obs | act]` in the task's normalized units) is what the
    planner clips its x0 estimates to."""

    def __init__(self, info: StreamInfo) -> None:
        self.num_tasks, self.obs_dim, self.act_dim = info.num_tasks, info.obs_dim, info.act_dim
        self.normalizers = TaskNormalizers(info.num_tasks, info.obs_dim, info.act_dim)
        self.conditions = np.asarray(info.conditions, np.float32)
        self.action_low = np.asarray(info.action_low, np.float32)
        self.action_high = np.asarray(info.action_high, np.float32)
        width = info.obs_dim + info.act_dim
        self.data_low = np.full((info.num_tasks, width), -np.inf, np.float32)
        self.data_high = np.full((info.num_tasks, width), np.inf, np.float32)

    def check_data(self, i: int, data: OfflineDataset) -> None:
        """Refuse task data that does not belong to task `i` of this stream (index, widths)."""
        if not 0 <= i < self.num_tasks:
            raise IndexError(f"task index {i} outside the stream's {self.num_tasks} tasks")
        if data.obs_dim != self.obs_dim or data.act_dim != self.act_dim:
            raise ValueError(f"task {i}'s data has obs/act dims {data.obs_dim}/{data.act_dim}, the stream "
                             f"{self.obs_dim}/{self.act_dim}")

    def fit(self, i: int, normalizer: GaussianNormalizer, data: OfflineDataset | None = None) -> None:
        """Task `i`'s normalizer, and with `data` its per-channel range in normalized units."""
        self.normalizers.set(i, normalizer)
        if data is None:
            return
        idx = np.array([i])
        for fn, out in ((np.min, self.data_low), (np.max, self.data_high)):
            out[i] = np.concatenate([self.normalizers.normalize_obs(fn(data.observations, 0)[None], idx),
                                     self.normalizers.normalize_act(fn(data.actions, 0)[None], idx)], -1)[0]

    def normalize_obs(self, obs: np.ndarray, task: np.ndarray) -> np.ndarray:
        return self.normalizers.normalize_obs(obs, task)

    def normalize_act(self, act: np.ndarray, task: np.ndarray) -> np.ndarray:
        return self.normalizers.normalize_act(act, task)

    def observations(self, obs: np.ndarray, task_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obs as float32 [B, obs_dim], task index int64 [B]) checked: one task per row (a
        single index is broadcast), every index a task of the stream."""
        obs = np.asarray(obs, np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"act expects observations [B, {self.obs_dim}], got {obs.shape}")
        ti = np.asarray(task_index, np.int64).reshape(-1)
        if len(ti) == 1 and len(obs) != 1:
            ti = np.repeat(ti, len(obs))
        if len(ti) != len(obs):
            raise ValueError(f"task_index has {len(ti)} entries for {len(obs)} observations")
        if len(ti) and (ti.min() < 0 or ti.max() >= self.num_tasks):
            raise IndexError(f"task_index outside 0..{self.num_tasks - 1}")
        return obs, np.ascontiguousarray(ti)

    def actions(self, normalized: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        """Normalized actions [B, act] of rows of tasks `task_index` [B] -> clipped actions."""
        act = self.normalizers.unnormalize_act(np.asarray(normalized, np.float32), np.asarray(task_index))
        return np.clip(act, self.action_low, self.action_high).astype(np.float32)

    def state_dict(self, ranges: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {"normalizers": self.normalizers.state_dict()}
        if ranges:
            out.update(data_low=self.data_low.copy(), data_high=self.data_high.copy())
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.normalizers.load_state_dict(state["normalizers"])
        if "data_low" in state:
            self.data_low = np.asarray(state["data_low"], np.float32).copy()
            self.data_high = np.asarray(state["data_high"], np.float32).copy()


# -------------------------------------------------------------------------------- task book
class TaskBook:
    """A learner's task bookkeeping and its one resume protocol.

    `begin(i, data)` returns True when task i starts now (the learner then fits its normalizer
    and runs `on_begin_task`), False when task i is in progress and only gets its data back (a
    resume; the learner then runs `on_resume_task`). Both orders of a resume work: the harness's
    (`begin_task` on a fresh learner, then `load_state_dict`, which overwrites everything the
    begin set up and keeps the data) and the reverse (`load_state_dict`, then `begin_task` of the
    tasks in progress, which `awaiting` lists until their data is back). A sequential learner
    holds one task's data at a time; a joint one (`joint`) every begun task's."""

    def __init__(self, joint: bool) -> None:
        self.joint = joint
        self.task = -1             # the task being trained (the last one begun)
        self.step_in_task = 0      # updates since it began
        self.total_steps = 0       # updates since the stream began
        self.active: list[int] = []                    # begun and not yet ended
        self.data: dict[int, OfflineDataset] = {}     # the data of active tasks, handed in by begin
        self.awaiting: set[int] = set()                # active tasks whose data a resume still needs

    def begin(self, i: int, data: OfflineDataset) -> bool:
        if i in self.awaiting:
            self.awaiting.discard(i)
            self.data[i] = data
            return False
        if not self.joint:
            self.data.clear()
            self.active = []
        self.data[i] = data
        self.task, self.step_in_task = i, 0
        if i not in self.active:
            self.active.append(i)
        return True

    def end(self, i: int) -> None:
        if i in self.active:
            self.active.remove(i)
        self.data.pop(i, None)

    def check_ready(self) -> None:
        """Refuse an update before every task in progress has its data."""
        if not self.data or self.awaiting:
            raise RuntimeError("update() before begin_task() handed this task's data to the learner")

    def step(self) -> None:
        self.step_in_task += 1
        self.total_steps += 1

    def state_dict(self) -> dict[str, Any]:
        return {"task": self.task, "step_in_task": self.step_in_task, "total_steps": self.total_steps,
                "active_tasks": list(self.active)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the counters; data handed over by `begin` before this call is kept for tasks
        still in progress, the others' is awaited."""
        self.task, self.step_in_task = int(state["task"]), int(state["step_in_task"])
        self.total_steps = int(state["total_steps"])
        self.active = [int(t) for t in state["active_tasks"]]
        self.data = {i: d for i, d in self.data.items() if i in self.active}
        self.awaiting = set(self.active) - set(self.data)


# ------------------------------------------------------------------------------------- plugins
class Learner(Protocol):
    """What a plugin may use of the learner it rides on (both models provide all of it)."""

    config: Any
    seed: int
    task: int                 # the task being trained (the last one begun)
    step_in_task: int         # updates since it began
    torch_device: torch.device
    np_rng: np.random.Generator     # the learner's data-order generator (batches, rehearsal choices)
    train_gen: torch.Generator      # the learner's training-noise generator
    network: torch.nn.Module        # the trained network (what regularizers hold and A-GEM projects)
    optimizer: torch.optim.Optimizer

    def importance(self, kind: str, i: int, data: OfflineDataset, samples: int,
                   chunk: int) -> dict[str, torch.Tensor]:
        """Per-parameter importance of task i, keyed like `network.named_parameters()`:
        'fisher' (empirical diagonal Fisher of the training loss), 'fisher-exact' (under the
        model's own Gaussian, where it has one) or 'mas' (sensitivity of the squared output norm),
        each the mean over `samples` rows of task i's data, `chunk` per-sample gradients at a time."""
        ...

    def memory_loss(self, memory: Any, n: int) -> tuple[torch.Tensor, Any]:
        """(differentiable training loss of the current network on `n` rows drawn uniformly from
        `memory`, a `corl_bench.rehearsal.RehearsalBuffer`, those rows): A-GEM's reference gradient."""
        ...


class Plugin:
    """A continual-learning method as a plugin of a learner (`PluginHost`), and a registry entry of
    its own (the `corl_bench.plugins` entry-point group, or `corl_bench.algorithms.register_plugin`).

    It sees the learner's hooks, keeps its own state (`extra_state`, saved under `name`), and reads
    its settings from the learner's config, which holds every field of its `Config` (a frozen
    dataclass of this plugin's own fields only, checked in its `__post_init__`)."""

    #: Name of the method inside a learner (the key of its state in the checkpoint).
    name: ClassVar[str] = ""
    #: Keys its state had in older checkpoints (still read).
    former_names: ClassVar[tuple[str, ...]] = ()
    #: A frozen dataclass of this method's own settings (None: it has none).
    Config: ClassVar[type | None] = None
    #: The registry name of the learner this plugin runs on when named alone (`ewc` = this learner
    #: with the plugin); a registration (`PluginSpec.learner`) may say it instead.
    learner: ClassVar[str] = ""
    #: The models (`PluginHost.model`) this plugin can ride on.
    models: ClassVar[tuple[str, ...]] = ("bc", "diffusion")
    #: Why not on the other models (shown when a composition is refused).
    models_why: ClassVar[str] = ""
    #: True for a method that decides which rows of a step are replayed (at most one per learner):
    #: through `batch_source` (rehearsal) or the BC learner's `replay_rows` (generative replays).
    replays: ClassVar[bool] = False
    #: Log keys that show this method at work: from the second task on, every update's logs hold
    #: at least one of them (which one may depend on the model).
    log_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, learner: Any) -> None:
        self.learner = learner

    @property
    def config(self) -> Any:
        return self.learner.config

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        """This method's own fields per preset ({preset: {field: value}}), merged over the
        learner's preset by `merge_presets`; a field not in `Config` is refused there."""
        return {}

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes this method keeps."""
        return 0.0

    def num_parameters(self) -> int:
        """Parameters of the networks this method adds (a generator, a dynamics model)."""
        return 0

    # hooks, in the order one task and one update call them (the learner's own hooks of the same
    # names, in `LearnerCore`, have the same signatures and call these)
    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        """Task i starts (not when its data is handed back after a resume)."""

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        """Task i's data is handed back after `load_state_dict`."""

    def before_update(self) -> None:
        """First thing in every update, before the batch is drawn."""

    def batch_source(self) -> tuple[int, OfflineDataset] | None:
        """Where this step's whole batch comes from instead of the current task's data: (task,
        data the learner samples with that task's condition and normalizer), or None."""
        return None

    def penalty(self) -> torch.Tensor | None:
        """A term added to the step's training loss (None: none)."""
        return None

    def after_backward(self) -> dict[str, float]:
        """Between `backward()` and the optimizer step: may change `.grad`; returns extra logs."""
        return {}

    def after_step(self) -> dict[str, float] | None:
        """Right after the optimizer step (a generative replay trains its generator here); may
        return extra logs."""

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        """Task i ends, with its data, before the learner releases it."""

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass


# ------------------------------------------------------------------------ configs and presets
def _copy_field(f: dataclasses.Field) -> tuple[str, Any, dataclasses.Field]:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        new = dataclasses.field(default_factory=f.default_factory, metadata=f.metadata)  # type: ignore[misc]
    else:
        new = dataclasses.field(default=f.default, metadata=f.metadata)
    return f.name, f.type, new


def compose_config(name: str, base: type, parts: Sequence[type], *, module: str,
                   owners: Sequence[str] = (), base_owner: str = "the learner") -> type:
    """One frozen dataclass: `base` (a learner's config, which it subclasses) with every field of
    each of `parts` (the plugins' own configs) after its own, checked by every part when made: the
    base's `__post_init__`, then each part built from its fields (so a value a part refuses alone
    is refused in the composition, with the same message). Two parts with one field are refused,
    naming their `owners` (one per part; `base_owner` for the base's fields)."""
    seen = {f.name: base_owner for f in dataclasses.fields(base)}
    fields = []
    for k, part in enumerate(parts):
        owner = owners[k] if k < len(owners) else part.__name__
        for f in dataclasses.fields(part):
            if f.name in seen:
                raise CompositionError(f"{name}: {seen[f.name]} and {owner} both have the setting {f.name!r} "
                                       "(two methods of the same kind)")
            seen[f.name] = owner
            fields.append(_copy_field(f))
    base_check = getattr(base, "__post_init__", None)
    own = [(part, [f.name for f in dataclasses.fields(part)]) for part in parts]

    def __post_init__(self: Any) -> None:
        if base_check is not None:
            base_check(self)
        for part, names in own:
            part(**{n: getattr(self, n) for n in names})

    return dataclasses.make_dataclass(name, fields, bases=(base,), frozen=True,
                                      namespace={"__module__": module, "__post_init__": __post_init__,
                                                 "__doc__": base.__doc__})


def merge_presets(config: type, learner: dict[str, dict[str, Any]], plugins: Sequence[type[Plugin]],
                  learner_name: str = "the learner") -> dict[str, Any]:
    """The named presets of a learner running `plugins`, as instances of `config`: each preset of
    the learner (its field values over the config's defaults), then each plugin's values for that
    preset in order. The one way every model's presets are made; a value for a field its part does
    not own is refused (never dropped)."""
    names = {f.name for f in dataclasses.fields(config)}
    out = {}
    for preset, values in learner.items():
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"{learner_name}'s preset {preset!r} sets {unknown}, not fields of {config.__name__}")
        merged = dict(values)
        for plugin in plugins:
            kw = plugin.preset_overrides().get(preset, {})
            own = {f.name for f in dataclasses.fields(plugin.Config)} if plugin.Config is not None else set()
            foreign = sorted(set(kw) - own)
            if foreign:
                raise ValueError(f"{plugin.__name__}.preset_overrides sets {foreign} in preset {preset!r}: a plugin's "
                                 f"presets set only its own fields ({sorted(own)})")
            merged.update(kw)
        out[preset] = config(**merged)
    return out


# ------------------------------------------------------------------------------- composition
#: The refusal of a learner that trains on every task at once (a joint learner's default).
JOINT_REFUSAL = "trains on every task at once: there is nothing earlier to protect"
#: The refusal of a learner that changes itself rather than going through the plugin hooks.
OWN_WAY_REFUSAL = "changes the learner itself (its network or its training), not through the plugin hooks"


def refusal(spec: AlgorithmSpec) -> str | None:
    """Why the registry entry `spec` cannot be the learner of an `a+b` composition (None: it can):
    what its class declares (`PluginHost.refusal_reason`)."""
    c = spec.load()
    if not (isinstance(c, type) and issubclass(c, PluginHost)):
        return "is not built on the learner core's plugin hooks"
    return c.refusal_reason


def what_composes() -> str:
    """The registry's learners that take plugins and its plugins (with the models they fit), for
    a refusal's message: derived from the registry, never written by hand."""
    plugins = list_plugins()
    learners = []
    for n in list_algorithms():
        if n in plugins:
            continue
        try:
            if refusal(get_algorithm(n)) is None:
                learners.append(f"{n} ({get_algorithm(n).load().model})")
        except (ImportError, AttributeError, CompositionError):
            continue
    described = []
    for n in plugins:
        try:
            models = get_plugin(n).load().models
        except (ImportError, AttributeError):
            continue
        described.append(n if set(models) >= {"bc", "diffusion"} else f"{n} ({', '.join(models)} only)")
    return f"one learner of {', '.join(learners)} plus any plugins of {', '.join(described)}"


class PluginHost:
    """Mixin of a learner that runs `plugins` (a tuple of `Plugin` classes, in order).

    A learner class sets `model` (which plugins fit it) and `refusal_reason` (None: `compose` may
    give it plugins; else why not). `init_plugins()` at the end of the constructor makes the
    plugin objects; `run_plugins(hook)` calls a hook of each."""

    #: The plugins this learner runs, in order (`compose` sets them).
    plugins: ClassVar[tuple[type[Plugin], ...]] = ()
    #: Why this learner takes no plugins (None: it takes them), shown when a composition is refused.
    refusal_reason: ClassVar[str | None] = OWN_WAY_REFUSAL
    #: The model plugins see ("bc" or "diffusion"); `Plugin.models` must name it.
    model: ClassVar[str] = ""
    #: A class that trains on every task at once (there is nothing earlier to protect).
    joint: ClassVar[bool] = False
    #: Plugins the learner attaches itself, as its own config says (CoD's rehearsal), and why a
    #: composition may not add them again.
    builtin_plugins: ClassVar[tuple[type[Plugin], ...]] = ()
    builtin_why: ClassVar[str] = ""

    plugin_objects: list[Plugin]

    def init_plugins(self) -> None:
        self.plugin_objects = [p(self) for p in self.plugins]

    def plugin(self, name: str) -> Plugin:
        """The running plugin called `name` (e.g. `algo.plugin("ewc").importance`)."""
        for p in self.plugin_objects:
            if p.name == name:
                return p
        raise KeyError(f"{type(self).__name__} runs no plugin {name!r}; it runs "
                       f"{[p.name for p in self.plugin_objects] or 'none'}")

    def run_plugins(self, hook: str, *args: Any) -> None:
        for p in self.plugin_objects:
            getattr(p, hook)(*args)

    def plugin_penalty(self) -> torch.Tensor | None:
        """The sum of the plugins' penalties (None when none adds one)."""
        total = None
        for p in self.plugin_objects:
            term = p.penalty()
            if term is not None:
                total = term if total is None else total + term
        return total

    def plugin_batch_source(self) -> tuple[int, OfflineDataset] | None:
        """The first plugin's `batch_source` that names one (at most one plugin replays)."""
        for p in self.plugin_objects:
            source = p.batch_source()
            if source is not None:
                return source
        return None

    def plugin_after_backward(self) -> dict[str, float]:
        logs: dict[str, float] = {}
        for p in self.plugin_objects:
            logs.update(p.after_backward())
        return logs

    def plugin_after_step(self) -> dict[str, float]:
        logs: dict[str, float] = {}
        for p in self.plugin_objects:
            logs.update(p.after_step() or {})
        return logs

    def plugins_state(self) -> dict[str, Any]:
        return {p.name: p.extra_state() for p in self.plugin_objects}

    def load_plugins_state(self, state: dict[str, Any]) -> None:
        for p in self.plugin_objects:
            key = next((k for k in (p.name, *p.former_names) if k in state), p.name)
            p.load_extra_state(state[key])

    def plugins_kept_fraction(self) -> float:
        return float(sum(p.kept_data_fraction for p in self.plugin_objects))

    @classmethod
    def compose(cls, name: str, parts: Sequence[AlgorithmSpec | PluginSpec]) -> AlgorithmSpec:
        """The registry entry of `name` = "a+b+...": the one learner among `parts` (registry
        entries; `get_algorithm` puts a plugin's learner first when none is named) running the
        plugins of the other parts, in order, with one config holding every part's fields
        (`compose_config`). Refused with the reason when the learner declares one, two learners
        are named, a part is not a plugin, a plugin does not fit the learner, two parts both choose
        the replayed rows, or two parts share a setting."""
        learners = [p for p in parts if isinstance(p, AlgorithmSpec)]
        for spec in learners:
            why = refusal(spec)
            if why:
                raise CompositionError(f"{name}: {spec.name} {why}; what composes: {what_composes()}")
        if len(learners) > 1:
            raise CompositionError(f"{name}: {' and '.join(s.name for s in learners)} are two learners; "
                                   "name one learner and plugin methods")
        base_spec = learners[0]
        base = base_spec.load()
        plugins: list[type[Plugin]] = list(base.plugins)
        part_of = {p: base_spec.name for p in plugins}  # plugin -> the registry part naming it
        for part in parts:
            if part is base_spec:
                continue
            p = part.load()
            if not (isinstance(p, type) and issubclass(p, Plugin)):
                raise CompositionError(f"{name}: {part.name} is not a plugin of the learner core")
            if p in base.builtin_plugins:
                raise CompositionError(f"{name}: {part.name} does not fit the {base.model} learner: {base.builtin_why}")
            if p in plugins:
                raise CompositionError(f"{name}: {part.name} is named twice")
            if base.model not in p.models:
                raise CompositionError(f"{name}: {part.name} does not fit the {base.model} learner"
                                       f"{': ' + p.models_why if p.models_why else ''}")
            plugins.append(p)
            part_of[p] = part.name
        replayers = [part_of[p] for p in plugins if p.replays]
        if len(replayers) > 1:
            raise CompositionError(f"{name}: {' and '.join(replayers)} both choose the replayed rows of a step; "
                                   "combine at most one replay method with others")
        added = [p for p in plugins if p not in base.plugins and p.Config is not None]
        title = "".join(part.title().replace("-", "") for part in name.split("+"))
        config = compose_config(f"{title}Config", base.Config, [p.Config for p in added], module=base.__module__,
                                owners=[part_of[p] for p in added], base_owner=base_spec.name)
        described = " + ".join(part_of[p] for p in plugins) or "nothing"
        learner = type(title, (base,), {"plugins": tuple(plugins), "Config": config, "__module__": base.__module__,
                                        "__doc__": f"{base.__name__} + {described} (composed)"})
        named = [p.strip() for p in name.split("+")]
        alone = [p for p in parts if not isinstance(p, AlgorithmSpec)]
        if base_spec.name not in named and len(alone) == 1:   # a plugin named alone: its own description
            description = f"{alone[0].describe().rstrip('.')} (a plugin, on {base_spec.name})"
        else:
            description = f"{base_spec.name} + {described}"
        return AlgorithmSpec(name, learner, dict(base_spec.overrides), description)


# -------------------------------------------------------------------------------- the core
#: The layout of `LearnerCore.state_dict` (1 to 3 were the planner's own layouts before the one
#: skeleton; the BC learner's had no format key; each model's `upgrade_state` still reads them).
STATE_FORMAT = 4


def _tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in sd.items()}


class LearnerCore(PluginHost, Algorithm):
    """The learner core both models inherit: the plugin host, the per-task I/O (`io`), the task
    book (`book`), the random streams (`init_rngs`: `np_rng`, `train_gen`), the one `begin_task`
    / `end_task`, the one `update()`, the one checkpoint skeleton (`state_dict`) and the one way
    presets are made (`presets`). A model builds `network` and `optimizer` in its constructor,
    ends it with `init_plugins()`, and implements `backward(source)`; its small hooks are
    `check_task_data`, `fit_task`, `after_task`, `learner_presets`, `learning_rate`,
    `after_optimizer_step`, `finish_update`, `torch_generators`, `own_state` / `load_own_state`,
    `check_state` and `upgrade_state`."""

    network: torch.nn.Module
    optimizer: torch.optim.Optimizer
    np_rng: np.random.Generator
    train_gen: torch.Generator

    def __init__(self, info: StreamInfo, config: Any, *, device: str = "cpu", seed: int = 0) -> None:
        super().__init__(info, config, device=device, seed=seed)
        self.torch_device = torch.device(device)
        self.io = TaskIO(info)
        self.normalizers = self.io.normalizers
        self.book = TaskBook(joint=self.joint)

    def init_rngs(self, np_seed: int, train_seed: int) -> None:
        """The learner's data-order generator `np_rng` and training-noise generator `train_gen`
        (both saved with every checkpoint, with any others `torch_generators` names)."""
        self.np_rng = np.random.default_rng(int(np_seed))
        self.train_gen = torch.Generator(device=self.torch_device).manual_seed(int(train_seed))

    def torch_generators(self) -> dict[str, torch.Generator]:
        """The torch generators a checkpoint keeps, by name (a model adds its own, e.g. sampling)."""
        return {"train_gen": self.train_gen}

    # ---------------------------------------------------------------------- presets
    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        """This model's field values per preset (`smoke`, `cpu`, `paper`, ...) over its config's
        defaults; the plugins' values are merged over them (`presets`)."""
        return {"smoke": {}, "cpu": {}, "paper": {}}

    @classmethod
    def presets(cls) -> dict[str, Any]:
        return merge_presets(cls.Config, cls.learner_presets(), cls.plugins, cls.__name__)

    @property
    def trains_jointly(self) -> bool:
        return type(self).joint

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes kept for later tasks (the memory budget):
        1.0 for a joint learner, which holds all data; else the sum of its plugins' memories."""
        if self.trains_jointly:
            return 1.0
        return float(min(1.0, self.plugins_kept_fraction()))

    # ---------------------------------------------------------------------- tasks
    def begin_task(self, i: int, task: TaskSpec | None, data: OfflineDataset) -> None:
        """Attach task `i`'s data; when it starts now, fit what the model keeps per task
        (`fit_task`) and run the plugins' `on_begin_task`; for a task in progress (a resume,
        before or after `load_state_dict`) only re-attach the data (`TaskBook`)."""
        self.io.check_data(i, data)
        self.check_task_data(i, data)
        if not self.book.begin(i, data):
            self.on_resume_task(i, data)
            return
        self.fit_task(i, data)
        self.on_begin_task(i, data)

    def end_task(self, i: int, task: TaskSpec | None, data: OfflineDataset) -> None:
        """The plugins' `on_end_task` (anchors, importances, memories), the model's `after_task`,
        then task `i`'s data is released."""
        self.on_end_task(i, data)
        self.after_task(i)
        self.book.end(i)

    def check_task_data(self, i: int, data: OfflineDataset) -> None:
        """Refuse data this model cannot train on (the planner: no episode as long as its window)."""

    def fit_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i` starts: fit its normalizer (and whatever else the model keeps per task)."""
        self.io.fit(i, data.normalizer())

    def after_task(self, i: int) -> None:
        """After the plugins' end of task `i` (the planner's EMA copies)."""

    # ---------------------------------------------------------------- hooks (a method may override)
    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i` starts (not when it is re-attached after a resume): the plugins' hook."""
        self.run_plugins("on_begin_task", i, data)

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i`'s data is handed back after `load_state_dict`: the plugins' hook."""
        self.run_plugins("on_resume_task", i, data)

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i` ends, with its data, before it is released: the plugins' hook."""
        self.run_plugins("on_end_task", i, data)

    def before_update(self) -> None:
        """The start of every update, before the batch is drawn (PackNet prunes here)."""
        self.run_plugins("before_update")

    def penalty(self) -> torch.Tensor | None:
        """The term `backward` adds to the step's loss: the plugins' penalties (VCL: its KL)."""
        return self.plugin_penalty()

    def after_backward(self) -> dict[str, float]:
        """Between backward and the optimizer step: may change `.grad` (A-GEM projects, PackNet
        masks); returns extra logs."""
        return self.plugin_after_backward()

    def after_step(self) -> dict[str, float] | None:
        """Right after the optimizer step (a generative replay trains its generator here)."""
        return self.plugin_after_step()

    # ---------------------------------------------------------------------------- the update
    def update(self) -> dict[str, float]:
        """One optimizer step, in the one order every model and plugin sees:

            before_update()                   # plugins, PackNet's pruning
            source = plugin_batch_source()    # rehearsal: the whole batch from an earlier task
            zero_grad; logs, step = backward(source)   # the model: batch, loss + penalty(), backward
            after_backward()                  # A-GEM's projection, PackNet's masks
            learning rate; optimizer.step(); after_step()
            book.step(); after_optimizer_step()        # the counters, then the EMA
        """
        self.book.check_ready()
        self.before_update()
        source = self.plugin_batch_source()
        self.optimizer.zero_grad(set_to_none=True)
        logs, step = self.backward(source)
        extra = dict(self.after_backward())
        lr = self.learning_rate()
        if lr is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        self.optimizer.step()
        extra.update(self.after_step() or {})
        self.book.step()
        self.after_optimizer_step()
        logs.update({k: float(v) for k, v in extra.items()})
        return self.finish_update(step, logs)

    def backward(self, source: tuple[int, OfflineDataset] | None) -> tuple[dict[str, float], Any]:
        """Draw this step's batch (from `source` when a plugin names one, else the task in
        progress), add `penalty()` to the loss and backpropagate; returns the step's logs and
        what `finish_update` gets (the BC batch, the planner's windows)."""
        raise NotImplementedError(f"{type(self).__name__} implements no backward()")

    def learning_rate(self) -> float | None:
        """This step's learning rate (None: leave the optimizer's as it is)."""
        return None

    def after_optimizer_step(self) -> None:
        """After the step counters advance (the planner's EMA)."""

    def finish_update(self, step: Any, logs: dict[str, float]) -> dict[str, float]:
        """The step's logs, after anything the model trains beside its network (DD's inverse dynamics)."""
        return logs

    # ---------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The one checkpoint skeleton: network, optimizer, random streams, per-task I/O, task
        book, each plugin's state under its name, and the model's own (`own_state`); tensors,
        arrays and plain values only."""
        return {
            "format": STATE_FORMAT,
            "network": _tensors(self.network.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "np_rng": copy.deepcopy(self.np_rng.bit_generator.state),
            "generators": {n: g.get_state().clone() for n, g in self.torch_generators().items()},
            **self.io.state_dict(),
            **self.book.state_dict(),
            "plugins": self.plugins_state(),
            "own": self.own_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()` (or an older layout, through `upgrade_state`); data handed over
        by `begin_task` before this call is kept, and the tasks in progress are resumed."""
        state = self.upgrade_state(state)
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"unknown {type(self).__name__} state format {state.get('format')!r}")
        self.check_state(state)
        self.network.load_state_dict(state["network"])
        self.load_own_state(state["own"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))  # never alias the caller's tensors
        self.np_rng.bit_generator.state = copy.deepcopy(state["np_rng"])
        for n, g in self.torch_generators().items():
            g.set_state(state["generators"][n].cpu())
        self.io.load_state_dict(state)
        self.book.load_state_dict(state)
        self.load_plugins_state(state["plugins"])
        for i in sorted(self.data):
            self.on_resume_task(i, self.data[i])

    def own_state(self) -> dict[str, Any]:
        """What this model keeps beside the skeleton (an EMA, per-task values, a second network)."""
        return {}

    def load_own_state(self, state: dict[str, Any]) -> None:
        """Restore `own_state()`; runs after the network and before the optimizer is loaded."""

    def check_state(self, state: dict[str, Any]) -> None:
        """Refuse a checkpoint this learner cannot continue (another variant's), before loading."""

    def upgrade_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """A checkpoint of an older layout in the current one (the current: unchanged)."""
        return state

    # ---------------------------------------------------------------------- counters
    @property
    def task(self) -> int:
        """The task being trained (the last one begun)."""
        return self.book.task

    @property
    def step_in_task(self) -> int:
        """Updates since that task began."""
        return self.book.step_in_task

    @property
    def total_steps(self) -> int:
        """Updates since the stream began (CoD's EMA warm-up counts these)."""
        return self.book.total_steps

    @property
    def data(self) -> dict[int, OfflineDataset]:
        """The data of the tasks in progress (every begun task's for a joint learner)."""
        return self.book.data
