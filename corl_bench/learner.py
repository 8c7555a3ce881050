"""The learner core: what every trainable model of the project shares, and its plugin hooks.

Two models stand on it: the behaviour-cloning policy (`corl_bench_baselines.bc.BCLearner`) and
the diffusion planner (`cod.agent.CoD`). Both take from here
- `derive_seeds`: the one way a run's seed becomes the learner's independent streams;
- `TaskBook`: which tasks are in progress, the step counters and the one resume protocol;
- `TaskIO`: the stream's per-task input and output (per-task normalizers, condition vectors, the
  action box, each task's normalized data range) and the one act path: check the observations,
  normalize them, and turn the model's normalized actions into clipped actions;
- `LearnerCore`: what both models inherit: the plugin host with the task book's counters, the
  default task and update hooks, and the one `update()`: the order in which every model draws its
  batch, steps its optimizer and calls the plugins (a model supplies only `backward`);
- `corl_bench.nn.ema.WarmupEMA`: the evaluated weights of a model that keeps an EMA (the planner,
  the generative replays' generators);
- `PluginHost`: continual-learning methods as `Plugin`s that see the learner's hooks, keep their
  own state under their name in the checkpoint, and compose on the command line (`ewc+agem`,
  `cod+ewc`) through `PluginHost.compose`, which refuses an invalid composition with its reason.

A plugin reaches the learner only through the names of the `Learner` protocol below, so one
plugin (rehearsal, EWC, L2, MAS, A-GEM) runs on either model: `cod` is the planner with the
rehearsal plugin (`corl_bench.rehearsal.RehearsalPlugin`), `il-rehearsal` the BC policy with the
same plugin. A plugin that needs one model's batches or policy (the generative replays' labelled
BC rows) says so in `Plugin.models`.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import torch

from corl_bench.algorithms import AlgorithmSpec, CompositionError, StreamInfo
from corl_bench.data.dataset import GaussianNormalizer, TaskNormalizers

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset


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
    np_rng: np.random.Generator   # the learner's data-order generator (batches, rehearsal choices)

    @property
    def network(self) -> torch.nn.Module:
        """The trained network (its parameters are what regularizers hold and A-GEM projects)."""
        ...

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
    """A continual-learning method as a plugin of a learner (`PluginHost`).

    It sees the learner's hooks, keeps its own state (`extra_state`, saved under `name`), and
    reads its settings from the learner's config, whose extra fields it declares in `Config`
    (a dataclass; with `config_base` set, only the fields beyond that base are the plugin's)."""

    #: Registry-facing name of the method (the key of its state in the checkpoint).
    name: ClassVar[str] = ""
    #: Keys its state had in older checkpoints (still read).
    former_names: ClassVar[tuple[str, ...]] = ()
    #: A dataclass holding this method's fields (plus those of `config_base`, if set).
    Config: ClassVar[type | None] = None
    #: The learner config `Config` extends, whose fields are not this plugin's own.
    config_base: ClassVar[type | None] = None
    #: The models (`PluginHost.model`) this plugin can ride on.
    models: ClassVar[tuple[str, ...]] = ("bc", "diffusion")
    #: Why not on the other models (shown when a composition is refused).
    models_why: ClassVar[str] = ""
    #: True for a method that decides which rows of a step are replayed (at most one per learner):
    #: through `batch_source` (rehearsal) or the BC learner's `replay_rows` (generative replays).
    replays: ClassVar[bool] = False

    def __init__(self, learner: Any) -> None:
        self.learner = learner

    @property
    def config(self) -> Any:
        return self.learner.config

    @classmethod
    def own_fields(cls) -> list[dataclasses.Field]:
        if cls.Config is None:
            return []
        base = {f.name for f in dataclasses.fields(cls.config_base)} if cls.config_base else set()
        return [f for f in dataclasses.fields(cls.Config) if f.name not in base]

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        """This method's field overrides per preset, merged over the learner's."""
        return {}

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes this method keeps."""
        return 0.0

    def num_parameters(self) -> int:
        """Parameters of the networks this method adds (a generator, a dynamics model)."""
        return 0

    # hooks, in the order one task and one update call them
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


def _copy_field(f: dataclasses.Field) -> tuple[str, Any, dataclasses.Field]:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        new = dataclasses.field(default_factory=f.default_factory, metadata=f.metadata)  # type: ignore[misc]
    else:
        new = dataclasses.field(default=f.default, metadata=f.metadata)
    return f.name, f.type, new


def _checked_by_every_part(base: type, plugins: list[type[Plugin]]) -> Any:
    """The `__post_init__` of a composed config: the learner's own checks, then each plugin's
    config built from its own fields (so `--set retrain_fraction=2` is refused in packnet+ewc as
    in packnet)."""
    learner_check = getattr(base.Config, "__post_init__", None)

    def __post_init__(self: Any) -> None:
        if learner_check is not None:
            learner_check(self)
        for p in plugins:
            if p.Config is not None:
                p.Config(**{f.name: getattr(self, f.name) for f in p.own_fields()})

    return __post_init__


def refusal(spec: AlgorithmSpec) -> str | None:
    """Why the registry entry `spec` cannot be a part of an `a+b` composition (None: it can)."""
    c = spec.load()
    if not (isinstance(c, type) and issubclass(c, PluginHost)):
        return "is not built on the learner core's plugin hooks"
    if c.joint or spec.overrides.get("multitask"):
        return "trains on every task at once: there is nothing earlier to protect"
    if spec.overrides.get("lora"):
        return "freezes the shared weights after task 0 and trains per-task adapters: nothing shared is left to protect"
    if not c.composable:
        return "changes the learner itself (its network or its training), not through the plugin hooks"
    return None


class PluginHost:
    """Mixin of a learner that runs `plugins` (a tuple of `Plugin` classes, in order).

    A learner class sets `model` (which plugins fit it), `composable` (whether `compose` may use
    it as a part) and, for a plugin-only method, `plugins`. `init_plugins()` at the end of the
    constructor makes the plugin objects; `run_plugins(hook)` calls a hook of each."""

    #: The plugins this learner runs, in order.
    plugins: ClassVar[tuple[type[Plugin], ...]] = ()
    #: Whether `compose` may combine this algorithm with others.
    composable: ClassVar[bool] = False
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
    def plugin_preset_overrides(cls) -> dict[str, dict[str, Any]]:
        """The plugins' preset overrides merged in order: {preset: {field: value}}."""
        out: dict[str, dict[str, Any]] = {}
        for plugin in cls.plugins:
            for preset, kw in plugin.preset_overrides().items():
                out[preset] = {**out.get(preset, {}), **kw}
        return out

    # ------------------------------------------------------------------ composition
    #: Shown in a refusal: which registry names compose.
    COMPOSABLE_NAMES: ClassVar[str] = ("a learner (finetune, cod, cod-norehearsal, cod-rcr) plus any of the "
                                       "plugin methods l2, ewc, mas, agem (and il-rehearsal, dgr, tdgr, cril "
                                       "on BC)")

    @classmethod
    def compose(cls, name: str, specs: list[AlgorithmSpec]) -> AlgorithmSpec:
        """The registry entry of `name` = "a+b+...": one learner (the part without plugins of its
        own; BC when every part is a plugin method) running the plugins of every other part, in
        order, with one config holding every part's fields. Refused with the reason when a part is
        not composable, trains on all tasks at once, two learners are named, a plugin does not fit
        the learner, two parts both choose the replayed rows, or two parts share a setting."""
        classes = [spec.load() for spec in specs]
        for spec in specs:
            why = refusal(spec)
            if why:
                raise CompositionError(f"{name}: {spec.name} {why}; what composes: {cls.COMPOSABLE_NAMES}")
        learners = [(s, c) for s, c in zip(specs, classes) if not c.plugins]
        if len(learners) > 1:
            raise CompositionError(f"{name}: {' and '.join(s.name for s, _ in learners)} are two learners; "
                                   "name one learner and plugin methods")
        if learners:
            base_spec, base = learners[0]
        else:  # only plugin methods: they ride on the BC learner they were written for
            base_spec, base = None, classes[0].plugin_root()
        plugins: list[type[Plugin]] = list(base.plugins)
        part_of = {p: base_spec.name if base_spec else p.name for p in plugins}  # plugin -> the part naming it
        for spec, c in zip(specs, classes):
            for p in c.plugins:
                if p in base.builtin_plugins:
                    raise CompositionError(f"{name}: {spec.name} does not fit the {base.model} learner: "
                                           f"{base.builtin_why}")
                if p in plugins:
                    raise CompositionError(f"{name}: {spec.name} is named twice")
                if base.model not in p.models:
                    raise CompositionError(f"{name}: {spec.name} does not fit the {base.model} learner"
                                           f"{': ' + p.models_why if p.models_why else ''}")
                plugins.append(p)
                part_of[p] = spec.name
        replayers = [part_of[p] for p in plugins if p.replays]
        if len(replayers) > 1:
            raise CompositionError(f"{name}: {' and '.join(replayers)} both choose the replayed rows of a step; "
                                   "combine at most one replay method with others")
        base_fields = {f.name for f in dataclasses.fields(base.Config)}
        seen: dict[str, str] = {}
        fields = []
        for p in plugins:
            for f in p.own_fields():
                if f.name in seen or f.name in base_fields:
                    other = seen.get(f.name, base_spec.name if base_spec else "the learner")
                    raise CompositionError(f"{name}: {other} and {part_of[p]} both have the setting {f.name!r} "
                                           "(two methods of the same kind)")
                seen[f.name] = part_of[p]
                fields.append(_copy_field(f))
        title = "".join(part.title().replace("-", "") for part in name.split("+"))
        config = dataclasses.make_dataclass(f"{title}Config", fields, bases=(base.Config,), frozen=True,
                                            namespace={"__module__": base.__module__,
                                                       "__post_init__": _checked_by_every_part(base, plugins)})
        described = " + ".join(p.name for p in plugins) or "nothing"
        learner = type(title, (base,), {"plugins": tuple(plugins), "Config": config, "composable": True,
                                        "__module__": base.__module__,
                                        "__doc__": f"{base.__name__} + {described} (composed)"})
        overrides: dict[str, Any] = {}
        for spec in specs:
            overrides.update(spec.overrides)
        root = base_spec.name if base_spec else "BC"
        return AlgorithmSpec(name, learner, overrides, f"{root} + {described}")

    @classmethod
    def plugin_root(cls) -> type[PluginHost]:
        """The learner a plugin-only composition runs on (the BC learner overrides this)."""
        return cls


class LearnerCore(PluginHost):
    """The learner core both models inherit: the plugin host, the task book's counters (`book` is
    made in the model's constructor: `TaskBook(joint=...)`), the task and update hooks and the one
    `update()`. A model implements `backward(source)`; it may override `learning_rate`,
    `after_optimizer_step` (an EMA) and `finish_update`."""

    book: TaskBook
    optimizer: torch.optim.Optimizer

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

    def after_backward(self, step: Any) -> dict[str, float]:
        """Between backward and the optimizer step, with what `backward` returned for the step:
        may change `.grad` (A-GEM projects, PackNet masks); returns extra logs."""
        return self.plugin_after_backward()

    def after_step(self) -> dict[str, float] | None:
        """Right after the optimizer step (a generative replay trains its generator here)."""
        return self.plugin_after_step()

    # ---------------------------------------------------------------------------- the update
    def update(self) -> dict[str, float]:
        """One optimizer step, in the one order every model and plugin sees:

            before_update()                   # plugins, PackNet's pruning
            source = plugin_batch_source()    # rehearsal: the whole batch from an earlier task
            zero_grad; logs, step = backward(source)   # the model: batch, loss + penalty, backward
            after_backward(step)              # A-GEM's projection, PackNet's masks
            learning rate; optimizer.step(); after_step()
            book.step(); after_optimizer_step()        # the counters, then the EMA
        """
        self.book.check_ready()
        self.before_update()
        source = self.plugin_batch_source()
        self.optimizer.zero_grad(set_to_none=True)
        logs, step = self.backward(source)
        extra = dict(self.after_backward(step))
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
        progress), add the plugins' penalty to the loss and backpropagate; returns the step's logs
        and what `after_backward` and `finish_update` get (the BC batch, the planner's windows)."""
        raise NotImplementedError(f"{type(self).__name__} implements no backward()")

    def learning_rate(self) -> float | None:
        """This step's learning rate (None: leave the optimizer's as it is)."""
        return None

    def after_optimizer_step(self) -> None:
        """After the step counters advance (the planner's EMA)."""

    def finish_update(self, step: Any, logs: dict[str, float]) -> dict[str, float]:
        """The step's logs, after anything the model trains beside its network (DD's inverse dynamics)."""
        return logs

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
