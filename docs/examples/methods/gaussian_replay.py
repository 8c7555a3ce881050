"""Gaussian state replay: a generative replay with the smallest generator there is.

At the end of each task it fits a diagonal Gaussian to the task's normalized states and keeps a
frozen copy of the policy; from the second task on, `gauss_share` of every batch's rows are
states drawn from an earlier task's Gaussian, labelled with the frozen policy's actions (DGR's
recipe with a Gaussian in place of a diffusion model). It keeps no data (`memory_field` unset:
a generator is not data) and needs the BC policy to label its states (`models`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import Batch, ReplayPlugin


@dataclass(frozen=True)
class GaussianReplayConfig:
    """Gaussian replay's own setting."""

    gauss_share: float = doc_field(0.5, "Fraction of each batch's rows generated once a task is over.")

    def __post_init__(self) -> None:
        if not 0 <= self.gauss_share < 1:
            raise ValueError(f"gauss_share must be in [0, 1), got {self.gauss_share}")


class GaussianReplayPlugin(ReplayPlugin):
    """States drawn from per-task Gaussians, labelled by the previous policy (an example)."""

    name = "gaussian-replay"
    Config = GaussianReplayConfig
    learner = "finetune"
    models = ("bc",)
    models_why = "it labels its generated states with the BC policy's actions"
    log_keys = ("generated",)

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.mean: dict[int, np.ndarray] = {}
        self.std: dict[int, np.ndarray] = {}
        self.teacher: torch.nn.Module | None = None
        self.rows = 0

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        obs = self.learner.make_batch(data.observations, data.actions, i).obs.cpu().numpy()
        self.mean[i], self.std[i] = obs.mean(0), obs.std(0) + 1e-6
        self.teacher = self.learner.frozen_copy()   # the policy that finished task i labels from now on

    def replay_rows(self) -> int:
        ready = self.teacher is not None and any(t < self.learner.task for t in self.mean)
        self.rows = round(self.config.gauss_share * self.config.batch_size) if ready else 0
        return self.rows

    def replay_batches(self, n: int) -> list[Batch]:
        learner, rng = self.learner, self.learner.np_rng
        earlier = [t for t in sorted(self.mean) if t < learner.task]
        tasks = np.asarray(earlier)[rng.integers(len(earlier), size=n)]
        obs = np.stack([self.mean[t] + self.std[t] * rng.standard_normal(len(self.mean[t])) for t in tasks])
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=learner.torch_device)
        task_t = torch.as_tensor(tasks, device=learner.torch_device)
        with torch.no_grad():
            act = self.teacher(learner.policy_input(obs_t, task_t))
        return [Batch(obs_t, act, task_t)]

    def after_backward(self) -> dict[str, float]:
        return {"generated": float(self.rows)} if self.learner.task > 0 else {}

    def extra_state(self) -> dict[str, Any]:
        return {"mean": dict(self.mean), "std": dict(self.std),
                "teacher": None if self.teacher is None else self.teacher.state_dict()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.mean = {int(k): np.asarray(v) for k, v in state["mean"].items()}
        self.std = {int(k): np.asarray(v) for k, v in state["std"].items()}
        self.teacher = None
        if state["teacher"] is not None:
            self.teacher = self.learner.frozen_copy()
            self.teacher.load_state_dict(state["teacher"])
