"""DER++: dark experience replay, a rehearsal that also keeps the model's outputs and distills them.

Paper: Buzzega, Boschini, Porrello, Abati, Calderara, "Dark Experience for General Continual
Learning: a Strong, Simple Baseline", NeurIPS 2020 (DER and DER++). Reference implementation:
github.com/aimagelab/mammoth, `models/derpp.py` (PyTorch). Written for this project from the
paper; no code was copied.

The memory keeps rows x of earlier tasks with their targets y and the model's outputs z on them
(the "dark knowledge": logits there, here the BC policy's normalized actions). From the second
task on every step adds, beside the BC loss of the current batch,

    alpha * mean ||f(x') - z'||^2   (DER: distill the stored outputs, `der_alpha`)
  + beta  * mean ||f(x'') - y''||^2  (DER++: the BC loss on stored targets, `der_beta`)

over two independent batches (x', z') and (x'', y'') of `der_batch_size` rows, each drawn
uniformly from the whole memory with the learner's data-order generator, normalized and
conditioned as their own task. The sum is the step's `penalty`; its two terms are logged as
`der_distill` and `der_replay`.

Deliberate deviations from the paper: the memory is not a reservoir filled along the stream with
the outputs of the moment; at the end of task i a fraction `der_memory_fraction` of its episodes
joins it (the benchmark's shared memory budget, `corl_bench.rehearsal.MEMORY_FRACTION`, through the
shared `RehearsalBuffer`, as A-GEM's and IL-rehearsal's), with the outputs of the policy that has
just finished task i: the data of a task is offline and whole, and every method that keeps data is
compared at one budget. The paper's cross-entropy on labels is the BC loss (MSE on normalized
actions). It rides on the BC learner only: the planner's output is a denoising step whose target
depends on the noise drawn, so there is no fixed output of a stored row to distill.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import Batch
from corl_bench.rehearsal import MEMORY_FRACTION, RehearsalBuffer, check_memory_settings

from .bc import BCPlugin


@dataclass(frozen=True)
class DERConfig:
    """DER++'s own settings."""

    der_alpha: float = doc_field(0.5, "alpha: weight of the distillation of the stored outputs (DER).")
    der_beta: float = doc_field(0.5, "beta: weight of the BC loss on the stored actions (the ++ of DER++).")
    der_memory_fraction: float = doc_field(MEMORY_FRACTION, "Fraction of each finished task's episodes kept, "
                                                            "with the policy's outputs (the shared budget xi).")
    der_batch_size: int = doc_field(64, "Memory rows of each of the two terms per step.")

    def __post_init__(self) -> None:
        if self.der_alpha < 0 or self.der_beta < 0:
            raise ValueError(f"der_alpha and der_beta must be >= 0, got {self.der_alpha} and {self.der_beta}")
        check_memory_settings(self.der_memory_fraction, self.der_batch_size, "der_memory_fraction", "der_batch_size")


class DERPlugin(BCPlugin):
    """Dark experience replay++ (stored outputs distilled, stored actions replayed)."""

    name = "der"
    Config = DERConfig
    log_keys = ("der_distill",)
    memory_field = "der_memory_fraction"
    models_why = "it distills the BC policy's stored actions; the planner's output depends on the noise drawn"

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.memory = RehearsalBuffer(self.config.der_memory_fraction, "random", seed=learner.seed)
        self.outputs: dict[int, np.ndarray] = {}   # the policy's normalized actions on memory[t]'s rows
        self.last_rows: dict[str, Batch] = {}      # the memory rows of the last step's two terms (tests read them)
        self._logs: dict[str, float] = {}
        self._pool: tuple[np.ndarray, ...] | None = None

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        return {"smoke": {"der_batch_size": 16}}

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        """Keep a fraction of task i's episodes and what the policy that finished task i outputs on them."""
        kept = self.memory.add(i, data)
        b = self.learner.make_batch(kept.observations, kept.actions, i)
        self.outputs[i] = self.learner.predict_normalized(b.obs, b.task).cpu().numpy()
        self._pool = None

    def pool(self) -> tuple[np.ndarray, ...]:
        """Every memory row at once: (observations, actions, task, stored outputs), made once per memory."""
        if self._pool is None:
            tasks = self.memory.tasks
            self._pool = (np.concatenate([self.memory[t].observations for t in tasks]),
                          np.concatenate([self.memory[t].actions for t in tasks]),
                          np.concatenate([np.full(self.memory[t].num_transitions, t, np.int64) for t in tasks]),
                          np.concatenate([self.outputs[t] for t in tasks]))
        return self._pool

    def draw(self, n: int) -> tuple[Batch, torch.Tensor]:
        """`n` memory rows drawn uniformly (a `Batch`) and their stored outputs."""
        obs, act, task, out = self.pool()
        idx = self.learner.np_rng.integers(0, len(task), size=n)
        return (self.learner.make_batch(obs[idx], act[idx], task[idx]),
                torch.as_tensor(out[idx], device=self.learner.torch_device))

    def penalty(self) -> torch.Tensor | None:
        self._logs = {}
        if not self.memory.tasks:
            return None
        c, learner = self.config, self.learner
        x1, z1 = self.draw(c.der_batch_size)
        x2, _ = self.draw(c.der_batch_size)
        self.last_rows = {"distill": x1, "replay": x2}
        distill = F.mse_loss(learner.forward_train(learner.policy_input(x1.obs, x1.task), x1.task), z1)
        replay = learner.bc_loss(learner.forward_train(learner.policy_input(x2.obs, x2.task), x2.task), x2)
        self._logs = {"der_distill": float(distill.detach()), "der_replay": float(replay.detach())}
        return c.der_alpha * distill + c.der_beta * replay

    def after_backward(self) -> dict[str, float]:
        return dict(self._logs)

    def extra_state(self) -> dict[str, Any]:
        return {"memory": self.memory.state_dict(), "outputs": {int(t): o.copy() for t, o in self.outputs.items()}}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.memory.load_state_dict(state["memory"])
        self.outputs = {int(t): np.asarray(o, np.float32).copy() for t, o in state["outputs"].items()}
        self._pool = None
