"""CoD's variants that change how the planner trains: Multitask CoD and CoD-LoRA, as subclasses of
the agent (`cod.agent.CoD`), the way DD and MTDiff are (`cod/planners.py`).

Paper: Hu et al., "Continual Diffuser (CoD)", 2024 (arXiv:2409.02512), whose tables compare CoD
with both: "Multitask CoD" (the upper bound) and "CoD-LoRA" (parameter-efficient continual
fine-tuning). Reference implementation: the authors' code, one training script per variant.
Written for this project from the paper and the description of the authors' code; no code was copied.

- `CoDMultitask` (`cod-multitask`): every update samples all tasks' data, each row's task drawn
  uniformly among the tasks in progress (the harness hands a joint learner every task before step
  0), each row with its own condition. No rehearsal: all data is at hand.
- `CoDLoRA` (`cod-lora`): the U-Net carries one set of rank-`lora_rank` adapters per task after
  the first (`corl_bench.nn.unet.ConvLoRA` in the down, middle and up blocks); task 0 trains the
  base, task j >= 1 only its own adapters (the optimizer is rebuilt over them when the task
  begins), and each row of a batch goes through its task's adapters. No rehearsal: after task 0
  only the current task's adapters train, so a batch of an old task would have nothing to update.
  At the end of every task the live weights take the EMA weights, so what was evaluated stays
  fixed bit for bit.

Both refuse plugins, with their reasons (`refusal_reason`): the first has no earlier task to
protect, the second nothing shared left to protect.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from cod.agent import CoD, DiffuserConfig, make_adam
from corl_bench.config import doc_field
from corl_bench.learner import JOINT_REFUSAL
from corl_bench.nn.unet import TemporalUnet

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset


class CoDMultitask(CoD):
    """CoD trained on all tasks at once (the upper bound)."""

    Config = DiffuserConfig   # all data at hand: no rehearsal and no switch for it
    joint = True
    rehearses = False
    refusal_reason = JOINT_REFUSAL

    def training_batch(self, task: int, data: OfflineDataset) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """A micro-batch of every task in progress: each row's task drawn uniformly among them."""
        cfg = self.config
        tasks_avail = sorted(self.data)
        counts = self.np_rng.multinomial(cfg.batch_size, np.full(len(tasks_avail), 1 / len(tasks_avail)))
        parts = [(t, self.data[t].sample_sequences(int(n), cfg.horizon, self.np_rng))
                 for t, n in zip(tasks_avail, counts, strict=True) if n > 0]
        return self._window_batch(parts)


@dataclass(frozen=True)
class CoDLoRAConfig(DiffuserConfig):
    """CoD-LoRA: the planner's fields and the adapters' rank (no rehearsal: only the current
    task's adapters train)."""

    lora_rank: int = doc_field(64, "rank of each LoRA adapter")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lora_rank < 1:
            raise ValueError("lora_rank must be >= 1")


class CoDLoRA(CoD):
    """CoD base frozen after task 0, per-task LoRA adapters."""

    Config = CoDLoRAConfig
    rehearses = False
    refusal_reason = ("freezes the shared weights after task 0 and trains per-task adapters: nothing shared is "
                      "left to protect")
    arch_fields = (*CoD.arch_fields, "lora_rank")

    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        out = super().learner_presets()
        out["smoke"] = {**out["smoke"], "lora_rank": 4}
        return out

    def build_unet(self, transition_dim: int) -> TemporalUnet:
        """CoD's U-Net with one adapter slot per task after the first (under the same seed)."""
        net = super().build_unet(transition_dim)
        if self.num_tasks > 1:
            net.add_lora(self.num_tasks - 1, self.config.lora_rank)
        return net

    def build_optimizer(self) -> torch.optim.Optimizer:
        self.opt_scope = "all"  # "all", "base" or "slot:<s>"
        return self._make_optimizer(self.opt_scope)

    def _params_of_scope(self, scope: str) -> list[torch.nn.Parameter]:
        if scope == "all":
            return list(self.network.parameters())
        if scope == "base":
            return self.network.base_parameters()
        return self.network.lora_parameters(int(scope.split(":")[1]))

    def _make_optimizer(self, scope: str) -> torch.optim.Optimizer:
        trainable = {id(p) for p in self._params_of_scope(scope)}
        for p in self.network.parameters():
            p.requires_grad_(id(p) in trainable)
        return make_adam([p for p in self.network.parameters() if id(p) in trainable], self.config.lr)

    def _set_optimizer_scope(self, scope: str) -> None:
        if scope != self.opt_scope:
            self.opt_scope = scope
            self.optimizer = self._make_optimizer(scope)

    def fit_task(self, i: int, data: OfflineDataset) -> None:
        """CoD's per-task fit, then the part that trains: the base on task 0, task i's adapters after."""
        super().fit_task(i, data)
        self._set_optimizer_scope(f"slot:{i - 1}" if i >= 1 else "base")

    def after_task(self, i: int) -> None:
        """The live weights take the EMA's, so the evaluated task stays fixed."""
        super().after_task(i)
        self.ema.copy_ema_to_live()

    def adapter_slots(self, tasks: np.ndarray) -> torch.Tensor | None:
        """LoRA slot of each row: task j >= 1 uses slot j - 1, task 0 the base alone."""
        if not self.network.lora_slots:
            return None
        return torch.from_numpy(np.asarray(tasks, np.int64) - 1).to(self.torch_device)

    def importance(self, kind: str, i: int, data: OfflineDataset, samples: int,
                   chunk: int) -> dict[str, torch.Tensor]:
        raise ValueError("importances of a LoRA planner are not supported: its base is frozen after task 0")

    def own_state(self) -> dict[str, Any]:
        return {**super().own_state(), "opt_scope": self.opt_scope}

    def load_own_state(self, state: dict[str, Any]) -> None:
        """CoD's own state, then the optimizer rebuilt over the part the checkpoint was training."""
        super().load_own_state(state)
        self.opt_scope = state["opt_scope"]
        self.optimizer = self._make_optimizer(self.opt_scope)
