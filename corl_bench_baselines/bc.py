"""Behaviour cloning: the one learner every continual-learning baseline of this package is built on.

Paper: the base learner of t-DGR (Yue, Liu, Stone, "t-DGR: A Trajectory-Based Deep Generative
Replay Method for Continual Learning in Decision Making", CoLLAs 2024): a deterministic MLP policy
trained with MSE on the dataset's actions, the task one-hot appended to the observation.
Reference implementation: github.com/WilliamYue37/t-DGR (PyTorch).

`BCLearner` owns the only training loop of the baselines. One `update()` is:

    before_update()                         # e.g. PackNet prunes when the retrain phase starts
    batch = compose_batch()                 # current-task rows + replay_batches(replay_rows())
    loss = MSE(policy(batch)) + penalty()   # L2 / EWC / MAS / VCL add their term here
    loss.backward(); after_backward()       # A-GEM projects, PackNet masks gradients
    optimizer.step(); after_step()          # PackNet restores frozen weights bit for bit

A method is a subclass that overrides a few of these hooks, plus `on_begin_task` /
`on_end_task` (anchors, importances, memories, pruning) and `extra_state` / `load_extra_state`
for what it adds to the checkpoint. Replay methods (IL-rehearsal here; DGR, t-DGR and CRIL in
`generative.py`) override `replay_rows()` (how many rows of this step's batch are replayed) and
`replay_batches(n)` (those rows, as `Batch`es in normalized units, each row carrying its own task
index so it gets its own condition); `predict_normalized` and `frozen_copy` let a replay method
label generated states with the previous learner.

Units: observations are normalized with the per-task Gaussian normalizer of the row's task
(`TaskNormalizers`), the task's condition vector (`StreamInfo.conditions`) is appended, and the
network predicts the normalized action (per-task normalizer too, unless `normalize_actions` is
off). `act` unnormalizes with the row's task and clips to the action box.

Deliberate deviations from t-DGR: actions are normalized per task (t-DGR regresses raw actions);
the condition is the stream's condition vector (a one-hot for Meta-World, as in t-DGR, but the
goal direction for Ant-dir/Cheetah-dir); one Adam optimizer persists across tasks; the `cpu`
preset is a smaller, faster recipe (4x256, lr 1e-3, batch 64, 2k steps per task) than the
paper's (`paper` preset: 4x512 ReLU, Adam 1e-4, batch 32).

Resuming: datasets are not part of `state_dict()`; the task(s) in progress get their data back
through `begin_task(i, task, data)`, in either order. The harness calls `begin_task` on a fresh
learner and then `load_state_dict`, which overwrites everything `begin_task` set up and keeps the
data. Called after `load_state_dict` instead, `begin_task` recognizes a task that was in progress,
only re-attaches its data and leaves the progress (anchors, step counters, masks) untouched.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from corl_bench.algorithms import Algorithm, AlgorithmSpec, CompositionError, StreamInfo
from corl_bench.config import doc_field
from corl_bench.data.dataset import GaussianNormalizer, OfflineDataset, TaskNormalizers

if TYPE_CHECKING:
    from corl_bench.tasks import TaskSpec

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": F.relu, "tanh": torch.tanh, "elu": F.elu, "mish": F.mish, "gelu": F.gelu,
}


# ----------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class BCConfig:
    """The shared behaviour-cloning learner (Finetune, Multitask and the base of every baseline)."""

    steps_per_task: int = doc_field(2000, "Gradient steps on each task (Multitask: steps per task x tasks).")
    batch_size: int = doc_field(64, "Transitions per gradient step.")
    hidden_sizes: tuple[int, ...] = doc_field((256, 256, 256, 256), "Widths of the MLP's hidden layers.")
    activation: str = doc_field("relu", "Hidden activation: relu, tanh, elu, mish or gelu.")
    layer_norm: bool = doc_field(False, "LayerNorm + tanh after the first layer (Continual World's MLP).")
    lr: float = doc_field(1e-3, "Adam learning rate (one optimizer across all tasks).")
    normalize_actions: bool = doc_field(True, "Regress actions normalized with the task's Gaussian "
                                              "normalizer (False: raw actions).")

    def __post_init__(self) -> None:
        if self.steps_per_task < 1 or self.batch_size < 1:
            raise ValueError("steps_per_task and batch_size must be >= 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not self.hidden_sizes:
            raise ValueError("hidden_sizes needs at least one layer")


# ------------------------------------------------------------------------------------------ model
def init_linear_(weight: torch.Tensor, bias: torch.Tensor | None, generator: torch.Generator) -> None:
    """PyTorch's default Linear initialization, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn from
    `generator` instead of the global RNG."""
    bound = 1.0 / float(np.sqrt(weight.shape[1]))
    with torch.no_grad():
        weight.uniform_(-bound, bound, generator=generator)
        if bias is not None:
            bias.uniform_(-bound, bound, generator=generator)


def make_linear(in_dim: int, out_dim: int, generator: torch.Generator) -> nn.Linear:
    layer = torch.nn.utils.skip_init(nn.Linear, in_dim, out_dim)
    init_linear_(layer.weight, layer.bias, generator)
    return layer


class MLP(nn.Module):
    """in -> hidden... -> out; optional LayerNorm + tanh after the first layer.

    `layer_factory(in_dim, out_dim, generator)` builds each linear layer (VCL passes its
    mean-field Gaussian layer); keyword arguments of `forward` are handed to every layer.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden_sizes: tuple[int, ...], activation: str,
                 layer_norm: bool, generator: torch.Generator,
                 layer_factory: Callable[[int, int, torch.Generator], nn.Module] = make_linear) -> None:
        super().__init__()
        sizes = (in_dim, *hidden_sizes, out_dim)
        self.linears = nn.ModuleList(layer_factory(a, b, generator) for a, b in zip(sizes[:-1], sizes[1:]))
        self.norm = nn.LayerNorm(sizes[1]) if layer_norm else None
        self.activation_name = activation

    def forward(self, x: torch.Tensor, **layer_kwargs: Any) -> torch.Tensor:
        act = ACTIVATIONS[self.activation_name]
        last = len(self.linears) - 1
        for k, lin in enumerate(self.linears):
            x = lin(x, **layer_kwargs) if layer_kwargs else lin(x)
            if k < last:
                x = torch.tanh(self.norm(x)) if (k == 0 and self.norm is not None) else act(x)
        return x


# ------------------------------------------------------------------------------------------ batch
@dataclass
class Batch:
    """A training batch in normalized units; each row carries its own task index."""

    obs: torch.Tensor   # [B, obs_dim], normalized with the row's task normalizer
    act: torch.Tensor   # [B, act_dim], target in normalized action units
    task: torch.Tensor  # [B] long, index into the stream's tasks

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @staticmethod
    def cat(batches: list[Batch]) -> Batch:
        if len(batches) == 1:
            return batches[0]
        return Batch(torch.cat([b.obs for b in batches]), torch.cat([b.act for b in batches]),
                     torch.cat([b.task for b in batches]))


def _seeds(seed: int, n: int) -> list[int]:
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


# ---------------------------------------------------------------------------------------- plugins
class BCPlugin:
    """A continual-learning method as a plugin of the BC learner: it sees the learner's hooks
    (the same names as `BCLearner`'s), keeps its own state, and reads its settings from the
    learner's config, whose extra fields it declares with `Config` (a `BCConfig` subclass).
    Plugins compose: `ewc+agem` is the BC learner running both, in that order."""

    #: Registry-facing name of the method (the key of its state in the checkpoint).
    name: ClassVar[str] = ""
    #: `BCConfig` plus this method's own fields.
    Config: ClassVar[type] = BCConfig
    #: True for a method that decides which rows of a step are replayed (at most one per learner).
    replays: ClassVar[bool] = False

    def __init__(self, learner: BCLearner) -> None:
        self.learner = learner

    @property
    def config(self) -> Any:
        return self.learner.config

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        """This method's field overrides per preset, merged over the learner's."""
        return {}

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes this method keeps."""
        return 0.0

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        pass

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        pass

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        pass

    def before_update(self) -> None:
        pass

    def replay_rows(self) -> int:
        return 0

    def replay_batches(self, n: int) -> list[Batch]:
        raise NotImplementedError(f"{type(self).__name__} replays nothing")

    def penalty(self, batch: Batch, pred: torch.Tensor) -> torch.Tensor | None:
        return None

    def after_backward(self, batch: Batch) -> dict[str, float]:
        return {}

    def after_step(self) -> None:
        pass

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass


def _own_fields(config_cls: type) -> list[dataclasses.Field]:
    base = {f.name for f in dataclasses.fields(BCConfig)}
    return [f for f in dataclasses.fields(config_cls) if f.name not in base]


def _copy_field(f: dataclasses.Field) -> tuple[str, Any, dataclasses.Field]:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        new = dataclasses.field(default_factory=f.default_factory, metadata=f.metadata)  # type: ignore[misc]
    else:
        new = dataclasses.field(default=f.default, metadata=f.metadata)
    return f.name, f.type, new


# ---------------------------------------------------------------------------------------- learner
class BCLearner(Algorithm):
    """Deterministic MLP behaviour cloning with hooks for continual-learning methods."""

    Config = BCConfig
    #: The plugins this learner runs, in order (see `BCPlugin`); a plugin-only method is just this.
    plugins: ClassVar[tuple[type[BCPlugin], ...]] = ()
    #: Whether `compose` may combine this algorithm with others: plain BC and plugin-only methods.
    composable: ClassVar[bool] = False

    def __init__(self, info: StreamInfo, config: BCConfig, *, device: str = "cpu", seed: int = 0) -> None:
        super().__init__(info, config, device=device, seed=seed)
        init_seed, noise_seed, np_seed = _seeds(seed, 3)
        self.torch_device = torch.device(device)
        self.np_rng = np.random.default_rng(np_seed)
        self.torch_gen = torch.Generator(device=self.torch_device)
        self.torch_gen.manual_seed(noise_seed)
        self.normalizers = TaskNormalizers(info.num_tasks, info.obs_dim, info.act_dim)
        self.conditions = torch.as_tensor(np.asarray(info.conditions, np.float32), device=self.torch_device)
        self.action_low = np.asarray(info.action_low, np.float32)
        self.action_high = np.asarray(info.action_high, np.float32)
        init_gen = torch.Generator().manual_seed(init_seed)
        self.policy = self.build_policy(info.obs_dim + info.cond_dim, info.act_dim, init_gen).to(self.torch_device)
        self.optimizer = self.build_optimizer()
        self.task = -1                 # index of the task being trained (the last one begun)
        self.step_in_task = 0          # updates since that task began
        self.total_steps = 0
        self.active_tasks: list[int] = []       # begun and not yet ended
        self.data: dict[int, OfflineDataset] = {}
        self._resume_tasks: set[int] = set()
        self.last_batch: Batch | None = None
        self.plugin_objects = [p(self) for p in self.plugins]
        #: the one plugin that chooses replayed rows, if any (`compose` allows at most one)
        self.replayer = next((p for p in self.plugin_objects if p.replays), None)

    # ------------------------------------------------------------ construction hooks
    def build_policy(self, in_dim: int, out_dim: int, generator: torch.Generator) -> nn.Module:
        c = self.config
        return MLP(in_dim, out_dim, tuple(c.hidden_sizes), c.activation, c.layer_norm, generator)

    def build_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.policy.parameters(), lr=self.config.lr)

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        """Field overrides of each preset over the Config defaults (the defaults are `cpu`)."""
        out: dict[str, dict[str, Any]] = {
            "smoke": {"steps_per_task": 20, "batch_size": 16, "hidden_sizes": (32, 32)},
            "cpu": {},
            "paper": {"steps_per_task": 100_000, "batch_size": 32, "hidden_sizes": (512, 512, 512, 512),
                      "lr": 1e-4},
        }
        for plugin in cls.plugins:
            for preset, kw in plugin.preset_overrides().items():
                out[preset] = {**out.get(preset, {}), **kw}
        return out

    @classmethod
    def presets(cls) -> dict[str, Any]:
        names = {f.name for f in dataclasses.fields(cls.Config)}
        return {p: cls.Config(**{k: v for k, v in kw.items() if k in names})
                for p, kw in cls.preset_overrides().items()}

    # --------------------------------------------------------------------- task hooks
    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        """Called when task `i` starts (not when it is re-attached after a resume)."""
        for p in self.plugin_objects:
            p.on_begin_task(i, data)

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        """Called when task `i` ends, with its data, before the data is released."""
        for p in self.plugin_objects:
            p.on_end_task(i, data)

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        """Called when task `i`'s data is handed back after `load_state_dict`."""
        for p in self.plugin_objects:
            p.on_resume_task(i, data)

    # ------------------------------------------------------------------- update hooks
    def before_update(self) -> None:
        """Called at the start of every update, before the batch is drawn."""
        for p in self.plugin_objects:
            p.before_update()

    def replay_rows(self) -> int:
        """How many of this step's `batch_size` rows come from `replay_batches` (default none)."""
        return 0 if self.replayer is None else self.replayer.replay_rows()

    def replay_batches(self, n: int) -> list[Batch]:
        """`n` replayed rows (as one or more `Batch`es) for this step."""
        if self.replayer is not None:
            return self.replayer.replay_batches(n)
        raise NotImplementedError(f"{type(self).__name__} asked for {n} replay rows but replays nothing")

    def penalty(self, batch: Batch, pred: torch.Tensor) -> torch.Tensor | None:
        """A term added to the BC loss (regularizers, VCL's KL); None for none."""
        total = None
        for p in self.plugin_objects:
            term = p.penalty(batch, pred)
            if term is not None:
                total = term if total is None else total + term
        return total

    def after_backward(self, batch: Batch) -> dict[str, float]:
        """Adjust `.grad` of the parameters before the optimizer step; returns extra logs."""
        logs: dict[str, float] = {}
        for p in self.plugin_objects:
            logs.update(p.after_backward(batch))
        return logs

    def after_step(self) -> None:
        """Called right after the optimizer step."""
        for p in self.plugin_objects:
            p.after_step()

    def forward_train(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """The policy's output during training (VCL samples weights here)."""
        return self.policy(x)

    def forward_eval(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """The policy's output for acting (VCL: posterior mean; PackNet: the row's task mask)."""
        return self.policy(x)

    def extra_state(self) -> dict[str, Any]:
        """What a subclass adds to `state_dict()` (tensors, arrays and plain values only); the
        plugins' states, each under its name."""
        return {"plugins": {p.name: p.extra_state() for p in self.plugin_objects}} if self.plugin_objects else {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        """Restore what `extra_state` returned."""
        if self.plugin_objects and "plugins" not in state and len(self.plugin_objects) == 1:
            state = {"plugins": {self.plugin_objects[0].name: state}}  # a checkpoint from before plugins
        for p in self.plugin_objects:
            p.load_extra_state(state["plugins"][p.name])

    # ------------------------------------------------------------------- helpers
    def plugin(self, name: str) -> BCPlugin:
        """The running plugin called `name` (e.g. `algo.plugin("ewc").importance`)."""
        for p in self.plugin_objects:
            if p.name == name:
                return p
        raise KeyError(f"{type(self).__name__} runs no plugin {name!r}; it runs "
                       f"{[p.name for p in self.plugin_objects] or 'none'}")

    def make_batch(self, observations: np.ndarray, actions: np.ndarray, task: np.ndarray | int) -> Batch:
        """A `Batch` from raw observations and actions of the given task(s)."""
        task = np.array(np.broadcast_to(np.asarray(task, np.int64), (len(observations),)))
        obs = self.normalizers.normalize_obs(np.asarray(observations, np.float32), task)
        act = self.normalizers.normalize_act(np.asarray(actions, np.float32), task)
        dev = self.torch_device
        return Batch(torch.as_tensor(obs, device=dev), torch.as_tensor(act, device=dev),
                     torch.as_tensor(task, device=dev))

    def policy_input(self, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Normalized observation with the row's task condition appended."""
        return torch.cat([obs, self.conditions[task]], dim=-1)

    def predict_normalized(self, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """Normalized actions for normalized observations (no gradient), as `act` computes them."""
        with torch.no_grad():
            return self.forward_eval(self.policy_input(obs, task), task)

    def frozen_copy(self) -> nn.Module:
        """A detached copy of the current policy (a teacher for generative replay)."""
        teacher = copy.deepcopy(self.policy)
        for p in teacher.parameters():
            p.requires_grad_(False)
        return teacher

    def sample_current(self, n: int) -> Batch:
        """`n` rows of the task being trained."""
        s = self.data[self.task].sample_transitions(n, self.np_rng)
        return self.make_batch(s["observations"], s["actions"], self.task)

    def compose_batch(self) -> Batch:
        b = self.config.batch_size
        n_rep = int(min(max(self.replay_rows(), 0), b))
        parts = []
        if n_rep < b:
            parts.append(self.sample_current(b - n_rep))
        if n_rep > 0:
            parts.extend(self.replay_batches(n_rep))
        return Batch.cat(parts)

    def bc_loss(self, pred: torch.Tensor, batch: Batch) -> torch.Tensor:
        """Mean squared error over rows and action dimensions."""
        return F.mse_loss(pred, batch.act)

    def task_normalizer(self, data: OfflineDataset) -> GaussianNormalizer:
        norm = data.normalizer()
        if self.config.normalize_actions:
            return norm
        return GaussianNormalizer(norm.obs_mean, norm.obs_std, np.zeros_like(norm.act_mean),
                                  np.ones_like(norm.act_std))

    # ------------------------------------------------------------------ Algorithm
    def begin_task(self, i: int, task: TaskSpec | None, data: OfflineDataset) -> None:
        if not 0 <= i < self.info.num_tasks:
            raise IndexError(f"task index {i} outside the stream's {self.info.num_tasks} tasks")
        if data.obs_dim != self.info.obs_dim or data.act_dim != self.info.act_dim:
            raise ValueError(f"task {i}'s data has obs/act dims {data.obs_dim}/{data.act_dim}, the stream "
                             f"{self.info.obs_dim}/{self.info.act_dim}")
        if i in self._resume_tasks:
            self._resume_tasks.discard(i)
            self.data[i] = data
            self.on_resume_task(i, data)
            return
        if not self.trains_jointly:
            self.data.clear()
            self.active_tasks = []
        self.data[i] = data
        self.normalizers.set(i, self.task_normalizer(data))
        self.task = i
        self.step_in_task = 0
        if i not in self.active_tasks:
            self.active_tasks.append(i)
        self.on_begin_task(i, data)

    def update(self) -> dict[str, float]:
        if not self.data or self._resume_tasks:
            raise RuntimeError("update() before begin_task() handed this task's data to the learner")
        self.before_update()
        batch = self.compose_batch()
        self.last_batch = batch
        self.optimizer.zero_grad(set_to_none=True)
        pred = self.forward_train(self.policy_input(batch.obs, batch.task), batch.task)
        bc = self.bc_loss(pred, batch)
        pen = self.penalty(batch, pred)
        loss = bc if pen is None else bc + pen
        loss.backward()
        logs = dict(self.after_backward(batch))
        self.optimizer.step()
        self.after_step()
        self.step_in_task += 1
        self.total_steps += 1
        out = {"loss": float(loss.detach()), "bc_loss": float(bc.detach())}
        if pen is not None:
            out["penalty"] = float(pen.detach())
        out.update({k: float(v) for k, v in logs.items()})
        return out

    def end_task(self, i: int, task: TaskSpec | None, data: OfflineDataset) -> None:
        self.on_end_task(i, data)
        if i in self.active_tasks:
            self.active_tasks.remove(i)
        self.data.pop(i, None)

    def act(self, obs: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.info.obs_dim:
            raise ValueError(f"act expects observations [B, {self.info.obs_dim}], got {obs.shape}")
        ti = np.array(np.broadcast_to(np.asarray(task_index, np.int64).reshape(-1), (len(obs),)))
        if len(ti) and (ti.min() < 0 or ti.max() >= self.info.num_tasks):
            raise IndexError(f"task_index outside 0..{self.info.num_tasks - 1}")
        on = torch.as_tensor(self.normalizers.normalize_obs(obs, ti), device=self.torch_device)
        t = torch.as_tensor(ti, device=self.torch_device)
        pred = self.predict_normalized(on, t).cpu().numpy()
        actions = self.normalizers.unnormalize_act(pred, ti)
        return np.clip(actions, self.action_low, self.action_high).astype(np.float32)

    def num_parameters(self) -> int:
        return int(sum(p.numel() for p in self.policy.parameters() if p.requires_grad))

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes kept for later tasks (the memory budget):
        none for plain BC and the regularizers; 1.0 for a joint learner, which holds all data; the
        sum of its plugins' memories otherwise."""
        if self.trains_jointly:
            return 1.0
        return float(min(1.0, sum(p.kept_data_fraction for p in self.plugin_objects)))

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "policy": {k: v.detach().clone() for k, v in self.policy.state_dict().items()},
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "np_rng": copy.deepcopy(self.np_rng.bit_generator.state),
            "torch_gen": self.torch_gen.get_state().clone(),
            "normalizers": self.normalizers.state_dict(),
            "task": self.task,
            "step_in_task": self.step_in_task,
            "total_steps": self.total_steps,
            "active_tasks": list(self.active_tasks),
            "extra": self.extra_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self.np_rng.bit_generator.state = copy.deepcopy(state["np_rng"])
        self.torch_gen.set_state(state["torch_gen"].clone())
        self.normalizers.load_state_dict(state["normalizers"])
        self.task = int(state["task"])
        self.step_in_task = int(state["step_in_task"])
        self.total_steps = int(state["total_steps"])
        self.active_tasks = [int(t) for t in state["active_tasks"]]
        # data handed over by begin_task before this call (the harness's resume order) is kept
        self.data = {i: d for i, d in self.data.items() if i in self.active_tasks}
        self._resume_tasks = set(self.active_tasks) - set(self.data)
        self.load_extra_state(state["extra"])
        for i in sorted(self.data):
            self.on_resume_task(i, self.data[i])


    # ------------------------------------------------------------------ composition
    @classmethod
    def compose(cls, name: str, specs: list[AlgorithmSpec]) -> AlgorithmSpec:
        """The registry entry of `name` = "a+b+...": the BC learner running the plugins of every
        part, in order, with one config holding every part's fields. Refused with the reason when a
        part is not a plugin-only BC method, two parts both choose the replayed rows, or two parts
        declare the same config field."""
        classes = [spec.load() for spec in specs]
        composable = "finetune and the plugin methods (l2, ewc, mas, agem, il-rehearsal)"
        for spec, c in zip(specs, classes):
            if not (isinstance(c, type) and issubclass(c, BCLearner)):
                why = ("is not a behaviour-cloning method: the continual-learning plugins ride on the BC learner "
                       "only, for now")
            elif issubclass(c, Multitask):
                why = "trains on every task at once: there is nothing earlier to protect"
            elif not c.composable:
                why = "changes the learner itself (its network or its training), not through the plugin hooks"
            else:
                continue
            raise CompositionError(f"{name}: {spec.name} {why}; what composes: {composable}")
        plugins: list[type[BCPlugin]] = []
        for spec, c in zip(specs, classes):
            for p in c.plugins:
                if p in plugins:
                    raise CompositionError(f"{name}: {spec.name} is named twice")
                plugins.append(p)
        replayers = [p.name for p in plugins if p.replays]
        if len(replayers) > 1:
            raise CompositionError(f"{name}: {' and '.join(replayers)} both choose the replayed rows of a step; "
                                   "combine at most one replay method with others")
        seen: dict[str, str] = {}
        fields = []
        for p in plugins:
            for f in _own_fields(p.Config):
                if f.name in seen:
                    raise CompositionError(f"{name}: {seen[f.name]} and {p.name} both have the setting {f.name!r} "
                                           "(two methods of the same kind)")
                seen[f.name] = p.name
                fields.append(_copy_field(f))
        title = "".join(part.title().replace("-", "") for part in name.split("+"))
        config = dataclasses.make_dataclass(f"{title}Config", fields, bases=(BCConfig,), frozen=True,
                                            namespace={"__module__": __name__})
        learner = type(title, (BCLearner,), {"plugins": tuple(plugins), "Config": config, "composable": True,
                                             "__module__": __name__,
                                             "__doc__": f"BC + {' + '.join(p.name for p in plugins)} (composed)"})
        overrides: dict[str, Any] = {}
        for spec in specs:
            overrides.update(spec.overrides)
        return AlgorithmSpec(name, learner, overrides, f"BC + {' + '.join(p.name for p in plugins) or 'nothing'}")


class Finetune(BCLearner):
    """BC trained on each task in turn, nothing against forgetting (the lower bound)."""

    composable = True


class Multitask(BCLearner):
    """BC trained on all tasks at once, every row's task drawn uniformly (the upper bound)."""

    @property
    def trains_jointly(self) -> bool:
        return True

    def sample_current(self, n: int) -> Batch:
        tasks = np.asarray(sorted(self.data), np.int64)
        counts = np.bincount(self.np_rng.integers(len(tasks), size=n), minlength=len(tasks))
        parts = []
        for t, c in zip(tasks, counts):
            if c:
                s = self.data[int(t)].sample_transitions(int(c), self.np_rng)
                parts.append(self.make_batch(s["observations"], s["actions"], int(t)))
        return Batch.cat(parts)
