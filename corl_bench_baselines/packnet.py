"""PackNet: iterative magnitude pruning, so every task owns its own share of the weights.

Paper: Mallya and Lazebnik, "PackNet: Adding Multiple Tasks to a Single Network by Iterative
Pruning", CVPR 2018; recipe as in Wolczyk et al., "Continual World", NeurIPS 2021.
Reference implementation: github.com/awarelab/continual_world, `continualworld/methods/packnet.py`.

Every weight matrix carries an owner map (-1: free). When task t begins, the free weights become
task t's; only they receive gradient. At step `(1 - retrain_fraction) * steps_per_task` of
task t (t < N-1), each weight matrix keeps the largest-magnitude 1/(N - t) of task t's weights
(so every task ends with about 1/N of every matrix) and the rest are zeroed and freed; the
remaining steps retrain the kept weights only. The last task keeps everything left. Biases and
LayerNorm parameters train on task 0 only and are frozen afterwards. Frozen entries are masked
out of the gradient and, because Adam's momentum would still move them, restored bit for bit
after every optimizer step; Adam's moments are reset when a task begins and after pruning.
`act` evaluates each row with its task's view of the network: the weights owned by that task
and earlier ones (later tasks' weights are zeroed), one forward pass per task present in the
batch.

PackNet is a plugin of the BC learner (`PackNetPlugin`): the masks work through the core's hooks
(`before_update` prunes, `after_backward` masks gradients, `after_step` restores frozen entries)
and the BC learner's `forward_eval` hook (each row's task view at `act`), so it composes with the
other plugins (`packnet+ewc`, `packnet+agem`). It fits the BC policy only: the planner's act path
samples a diffusion chain, which no per-row weight view reaches.

Deliberate deviations from Continual World: a BC learner instead of SAC; the retrain phase is
the last `retrain_fraction` of the task's own step budget (CW retrains 100k extra steps); one
shared output head (the task condition is in the input), pruned like every other matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch.func import functional_call

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset

from .bc import BCLearner, BCPlugin


@dataclass(frozen=True)
class PackNetConfig:
    """PackNet's own setting."""

    retrain_fraction: float = doc_field(0.2, "Fraction of steps_per_task, at the end of each task but the "
                                             "last, spent retraining the kept weights after pruning.")

    def __post_init__(self) -> None:
        if not 0.0 <= self.retrain_fraction < 1.0:
            raise ValueError(f"retrain_fraction must be in [0, 1), got {self.retrain_fraction}")


class PackNetPlugin(BCPlugin):
    """Iterative magnitude pruning with per-task weight masks, on the BC policy."""

    name = "packnet"
    Config = PackNetConfig
    log_keys = ("retraining",)
    models_why = "its per-task weight views act in the BC policy's forward pass (forward_eval)"

    def __init__(self, learner: BCLearner) -> None:
        super().__init__(learner)
        self.policy = learner.network
        params = dict(self.policy.named_parameters())
        self.prunable = [n for n, p in params.items() if p.ndim == 2]
        self.owner = {n: torch.full(params[n].shape, -1, dtype=torch.int16, device=learner.torch_device)
                      for n in self.prunable}
        self.pruned = False
        self._masks: dict[str, torch.Tensor | bool] = {}
        self._snapshot: dict[str, torch.Tensor] = {}

    @property
    def prune_step(self) -> int:
        return int(round((1.0 - self.config.retrain_fraction) * self.config.steps_per_task))

    # ----------------------------------------------------------------- masks
    def _refresh_masks(self) -> None:
        """Which entries the task being trained may change, and the values every other entry must keep."""
        t = self.learner.task
        self._masks = {n: (self.owner[n] == t) if n in self.prunable else (t == 0)
                       for n, _ in self.policy.named_parameters()}
        self._snapshot = {n: p.detach().clone() for n, p in self.policy.named_parameters()}

    def _reset_optimizer_moments(self) -> None:
        self.learner.optimizer.state.clear()

    def prune(self) -> None:
        """Keep the largest 1/(N - t) of task t's weights in each matrix; free and zero the rest."""
        t, n_tasks = self.learner.task, self.learner.info.num_tasks
        keep_fraction = 1.0 / (n_tasks - t)
        params = dict(self.policy.named_parameters())
        with torch.no_grad():
            for n in self.prunable:
                mine = self.owner[n] == t
                count = int(mine.sum())
                keep = int(round(keep_fraction * count))
                if count == 0 or keep >= count:
                    continue
                p = params[n]
                idx = torch.nonzero(mine.flatten()).squeeze(1)
                mags = p.detach().flatten()[idx].abs()
                kept = torch.topk(mags, keep, largest=True, sorted=False).indices if keep else idx[:0]
                release = torch.ones_like(idx, dtype=torch.bool)
                release[kept] = False
                flat_owner = self.owner[n].view(-1)
                flat_owner[idx[release]] = -1
                p.view(-1)[idx[release]] = 0.0
        self.pruned = True
        self._reset_optimizer_moments()
        self._refresh_masks()

    def task_view(self, t: int) -> dict[str, torch.Tensor]:
        """The parameters as task t sees them: weights of later tasks (and free ones) zeroed."""
        out = {}
        for n, p in self.policy.named_parameters():
            if n in self.prunable:
                o = self.owner[n]
                out[n] = p * ((o >= 0) & (o <= t)).to(p.dtype)
            else:
                out[n] = p
        return out

    # ----------------------------------------------------------------- hooks
    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        for n in self.prunable:
            self.owner[n][self.owner[n] == -1] = i
        self.pruned = False
        self._reset_optimizer_moments()
        self._refresh_masks()

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        self._refresh_masks()

    def before_update(self) -> None:
        learner = self.learner
        if not self.pruned and learner.task < learner.info.num_tasks - 1 and learner.step_in_task >= self.prune_step:
            self.prune()

    def after_backward(self) -> dict[str, float]:
        for n, p in self.policy.named_parameters():
            m = self._masks[n]
            if m is False:
                p.grad = None
            elif m is not True and p.grad is not None:
                p.grad.mul_(m.to(p.grad.dtype))
        return {"retraining": float(self.pruned)}

    @torch.no_grad()
    def after_step(self) -> None:
        for n, p in self.policy.named_parameters():
            m = self._masks[n]
            if m is False:
                p.copy_(self._snapshot[n])
            elif m is not True:
                p.copy_(torch.where(m, p, self._snapshot[n]))

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        if not self.pruned and i < self.learner.info.num_tasks - 1:
            self.prune()   # retrain_fraction 0 or a shorter run than steps_per_task: prune, no retrain

    def forward_eval(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        buffers = dict(self.policy.named_buffers())
        out = torch.empty(x.shape[0], self.learner.info.act_dim, dtype=x.dtype, device=x.device)
        for t in torch.unique(task).tolist():
            rows = task == t
            out[rows] = functional_call(self.policy, (self.task_view(int(t)), buffers), (x[rows],))
        return out

    # ----------------------------------------------------------------- state
    def extra_state(self) -> dict[str, Any]:
        return {"owner": {n: o.clone() for n, o in self.owner.items()}, "pruned": self.pruned}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.owner = {n: torch.as_tensor(o, device=self.learner.torch_device).clone().to(torch.int16)
                      for n, o in state["owner"].items()}
        self.pruned = bool(state["pruned"])
        if self.learner.task >= 0:
            self._refresh_masks()   # frozen entries equal their snapshot, so the current values are it

