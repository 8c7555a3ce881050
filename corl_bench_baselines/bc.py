"""Behaviour cloning: the one learner every continual-learning baseline of this package is built on.

Paper: the base learner of t-DGR (Yue, Liu, Stone, "t-DGR: A Trajectory-Based Deep Generative
Replay Method for Continual Learning in Decision Making", CoLLAs 2024): a deterministic MLP policy
trained with MSE on the dataset's actions, the task one-hot appended to the observation.
Reference implementation: github.com/WilliamYue37/t-DGR (PyTorch).

`BCLearner` is the BC model on the learner core (`corl_bench.learner.LearnerCore`), whose one
`update()` orders every step and whose skeleton holds the task hooks, the random streams and the
checkpoint; this model supplies the network (`network`, the policy), the batch and the loss
(`backward`), and is `finetune` in the registry:

    before_update()                           # e.g. PackNet prunes when the retrain phase starts
    source = plugin_batch_source()            # rehearsal: the whole batch from an earlier task
    batch = compose_batch(source)             # else current-task rows + replay_batches(replay_rows())
    loss = MSE(network(batch)) + penalty()    # L2 / EWC / MAS / SI / VCL add their term here
    loss.backward(); after_backward()         # A-GEM projects, PackNet masks gradients
    optimizer.step(); after_step()            # PackNet restores frozen weights bit for bit

A method is a plugin (the core's `Plugin` when it fits the planner too, `BCPlugin` when it needs
this learner's own hooks) registered in the `corl_bench.plugins` entry-point group; named alone it
runs on this learner (`BC_LEARNER`), so the registry's `ewc` is BC with the EWC plugin and no class
of its own. Only VCL, whose network is another one, and Multitask, which trains on every task at
once, are subclasses. IL-rehearsal is this model with the core's rehearsal plugin
(`cod.rehearsal.RehearsalPlugin`, CoD's own, a `ReplayPlugin` of the core), which names the step's
batch source. Generative replays (DGR, t-DGR and CRIL in `generative.py`) are `ReplayPlugin`s that
mix rows into the batch: `replay_rows()` (how many rows of this step's batch are replayed) and
`replay_batches(n)` (those rows, as the core's `Batch`es in normalized units, each row carrying
its own task index so it gets its own condition); `predict_normalized`
and `frozen_copy` let a replay method label generated states with the previous learner.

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
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from corl_bench.algorithms import StreamInfo
from corl_bench.config import doc_field
from corl_bench.data.dataset import GaussianNormalizer, OfflineDataset
from corl_bench.learner import (
    JOINT_REFUSAL,
    Batch,
    LearnerCore,
    Plugin,
    ReplayPlugin,
    derive_seeds,
    overrides,
)
from corl_bench.nn.importance import fisher_diagonal, mas_importance
from corl_bench.nn.mlp import ACTIVATIONS, MLP, init_linear_, make_linear

from .compat import upgrade_bc_state
from .registry import FINETUNE

__all__ = ["ACTIVATIONS", "MLP", "init_linear_", "make_linear", "BC_LEARNER", "BCConfig", "BCLearner", "BCPlugin",
           "Batch", "Multitask"]

#: The registry name of this learner: the plugins of this package run on it when named alone.
BC_LEARNER = FINETUNE.name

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


# ---------------------------------------------------------------------------------------- plugins
class BCPlugin(Plugin):
    """A plugin of the BC learner alone: besides the core's hooks (`Plugin`) it may implement this
    learner's own `forward_eval` (PackNet), and use its batches (`make_batch`, `policy_input`,
    `predict_normalized`, `frozen_copy`). A replay derives from the core's `ReplayPlugin` too."""

    learner = BC_LEARNER
    models = ("bc",)

    def forward_eval(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor | None:
        """The policy's output for acting, when this method changes it (PackNet's per-task weight
        views); None: the plain forward pass."""
        return None


# ---------------------------------------------------------------------------------------- learner
class BCLearner(LearnerCore):
    """Deterministic MLP behaviour cloning with hooks for continual-learning methods (`finetune`:
    each task in turn, nothing against forgetting, the lower bound)."""

    Config = BCConfig
    model = "bc"
    refusal_reason = None   # it takes plugins
    mixes_replay_rows = True

    def __init__(self, info: StreamInfo, config: BCConfig, *, device: str = "cpu", seed: int = 0) -> None:
        super().__init__(info, config, device=device, seed=seed)
        init_seed, noise_seed, np_seed = derive_seeds(seed, 3)
        self.init_rngs(np_seed, noise_seed)
        self.conditions = torch.as_tensor(self.io.conditions, device=self.torch_device)
        init_gen = torch.Generator().manual_seed(init_seed)
        with torch.device("cpu"):  # initialized on the CPU from the run's seed (the same on every device), then moved
            policy = self.build_policy(info.obs_dim + info.cond_dim, info.act_dim, init_gen)
        self.network = policy.to(self.torch_device)
        self.optimizer = self.build_optimizer()
        self.last_batch: Batch | None = None
        self.init_plugins()
        replays = [p for p in self.plugin_objects if isinstance(p, ReplayPlugin)]   # at most one (`compose`)
        #: the replay that mixes rows into the batch (a generative replay), if any
        self.replayer = next((p for p in replays if p.mixes_rows()), None)
        #: the replay that names whole batches of kept data (rehearsal), if any
        self.rehearser = next((p for p in replays if overrides(type(p), Plugin, "batch_source")), None)
        #: the plugins that may change the policy's output at `act` (PackNet), found once, not per call
        self.eval_views = [p for p in self.plugin_objects
                           if isinstance(p, BCPlugin) and type(p).forward_eval is not BCPlugin.forward_eval]

    # ------------------------------------------------------------ construction hooks
    def build_policy(self, in_dim: int, out_dim: int, generator: torch.Generator) -> nn.Module:
        c = self.config
        return MLP(in_dim, out_dim, tuple(c.hidden_sizes), c.activation, c.layer_norm, generator)

    def build_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.network.parameters(), lr=self.config.lr)

    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        """Field values of each preset over the Config defaults (the defaults are `cpu`)."""
        return {
            "smoke": {"steps_per_task": 20, "batch_size": 16, "hidden_sizes": (32, 32)},
            "cpu": {},
            "paper": {"steps_per_task": 100_000, "batch_size": 32, "hidden_sizes": (512, 512, 512, 512),
                      "lr": 1e-4},
        }

    # ------------------------------------------------------------------- update hooks
    # (the task hooks, penalty, before_update, after_backward and after_step are the core's: LearnerCore)
    def replay_rows(self) -> int:
        """How many of this step's `batch_size` rows come from `replay_batches` (default none)."""
        return 0 if self.replayer is None else self.replayer.replay_rows()

    def replay_batches(self, n: int) -> list[Batch]:
        """`n` replayed rows (as one or more `Batch`es) for this step."""
        if self.replayer is not None:
            return self.replayer.replay_batches(n)
        raise NotImplementedError(f"{type(self).__name__} asked for {n} replay rows but replays nothing")

    def forward_train(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """The policy's output during training (VCL samples weights here)."""
        return self.network(x)

    def forward_eval(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """The policy's output for acting (VCL: posterior mean; the PackNet plugin: the row's task
        view of the weights)."""
        for p in self.eval_views:
            out = p.forward_eval(x, task)
            if out is not None:
                return out
        return self.network(x)

    # ------------------------------------------------------------------- the plugins' view
    def importance(self, kind: str, i: int, data: OfflineDataset, samples: int,
                   chunk: int) -> dict[str, torch.Tensor]:
        """EWC's and MAS's importances of the policy on `samples` transitions of task i: the
        Fisher of the unit-variance Gaussian policy (empirical or exact), or MAS's sensitivity."""
        s = data.sample_transitions(samples, self.np_rng)
        b = self.make_batch(s["observations"], s["actions"], i)
        x = self.policy_input(b.obs, b.task)
        if kind == "mas":
            return mas_importance(self.network, x, chunk=chunk)
        if kind not in ("fisher", "fisher-exact"):
            raise ValueError(f"unknown importance {kind!r}: fisher, fisher-exact or mas")
        return fisher_diagonal(self.network, x, b.act, kind="empirical" if kind == "fisher" else "exact", chunk=chunk)

    def memory_loss(self, memory: Any, n: int) -> tuple[torch.Tensor, Batch]:
        """The BC loss of the current policy on `n` transitions drawn uniformly from `memory`."""
        s = memory.sample_uniform(n, self.np_rng)
        mb = self.make_batch(s["observations"], s["actions"], s["task"])
        return self.bc_loss(self.forward_train(self.policy_input(mb.obs, mb.task), mb.task), mb), mb

    # ------------------------------------------------------------------- helpers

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
        teacher = copy.deepcopy(self.network)
        for p in teacher.parameters():
            p.requires_grad_(False)
        return teacher

    def sample_current(self, n: int) -> Batch:
        """`n` rows of the task being trained."""
        s = self.data[self.task].sample_transitions(n, self.np_rng)
        return self.make_batch(s["observations"], s["actions"], self.task)

    def compose_batch(self, source: tuple[int, OfflineDataset] | None = None) -> Batch:
        """This step's batch: all of it from `source` (task, data) when the rehearsal plugin names
        one, else current-task rows plus the replay method's rows."""
        b = self.config.batch_size
        if source is not None:
            task, data = source
            s = data.sample_transitions(b, self.np_rng)
            return self.make_batch(s["observations"], s["actions"], task)
        n_rep = int(min(max(self.replay_rows(), 0), b))
        parts = []
        if n_rep < b:
            parts.append(self.sample_current(b - n_rep))
        if n_rep > 0:
            parts.extend(self.replay_batches(n_rep))
            self.replayed_rows += n_rep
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
    def fit_task(self, i: int, data: OfflineDataset) -> None:
        self.io.fit(i, self.task_normalizer(data))

    def backward(self, source: tuple[int, OfflineDataset] | None) -> tuple[dict[str, float], Batch]:
        """The BC loss (plus the penalty) on this step's batch, backpropagated."""
        batch = self.compose_batch(source)
        self.last_batch = batch
        pred = self.forward_train(self.policy_input(batch.obs, batch.task), batch.task)
        bc = self.bc_loss(pred, batch)
        pen = self.penalty()
        loss = bc if pen is None else bc + pen
        loss.backward()
        out = {"loss": float(loss.detach()), "bc_loss": float(bc.detach())}
        if pen is not None:
            out["penalty"] = float(pen.detach())
        if self.rehearser is not None:   # which earlier task the batch came from, -1 for none
            out["rehearsal_task"] = float(source[0] if source is not None else -1)
        return out, batch

    def act(self, obs: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        obs, ti = self.io.observations(obs, task_index)
        on = torch.as_tensor(self.io.normalize_obs(obs, ti), device=self.torch_device)
        t = torch.as_tensor(ti, device=self.torch_device)
        return self.io.actions(self.predict_normalized(on, t).cpu().numpy(), ti)

    def num_parameters(self) -> int:
        own = sum(p.numel() for p in self.network.parameters() if p.requires_grad)
        return int(own + sum(p.num_parameters() for p in self.plugin_objects))

    # ------------------------------------------------------------------ checkpoints
    def upgrade_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """A checkpoint written before the core's skeleton in today's layout (`compat`)."""
        return upgrade_bc_state(state, [p.name for p in self.plugin_objects])


class Multitask(BCLearner):
    """BC trained on all tasks at once, every row's task drawn uniformly (the upper bound)."""

    joint = True
    refusal_reason = JOINT_REFUSAL

    def sample_current(self, n: int) -> Batch:
        tasks = np.asarray(sorted(self.data), np.int64)
        counts = np.bincount(self.np_rng.integers(len(tasks), size=n), minlength=len(tasks))
        parts = []
        for t, c in zip(tasks, counts):
            if c:
                s = self.data[int(t)].sample_transitions(int(c), self.np_rng)
                parts.append(self.make_batch(s["observations"], s["actions"], int(t)))
        return Batch.cat(parts)
