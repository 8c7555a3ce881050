"""Anchor-L1: an example continual-learning method (a regularizer) written as a corl-bench plugin, outside the project.

From the second task on, the training loss gets `l1_lambda * sum_j |theta_j - theta*_j|`, theta*
the network's parameters when the task began: a pull towards the previous task's solution that,
unlike L2's, keeps a constant strength however small the change. It is not from a paper; it
shows every part a plugin has:

- `AnchorL1Config`: the method's own settings, and only those (the learner's come from the core);
- `AnchorL1Plugin`: its registry-facing `name`, `Config`, the learner it runs on when named alone
  (`learner`), the hooks it uses (`on_begin_task`, `penalty`, `after_backward`), what it adds to a
  checkpoint (`extra_state` / `load_extra_state`), its per-preset values and the log keys that
  show it at work.

It uses only the learner names of `corl_bench.learner.Learner` (`network`, `task`,
`torch_device`), so it rides on the BC learner and on the diffusion planner alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from corl_bench.config import doc_field
from corl_bench.learner import RegularizerPlugin


@dataclass(frozen=True)
class AnchorL1Config:
    """Anchor-L1's own settings."""

    l1_lambda: float = doc_field(1e-3, "Penalty weight lambda on sum_j |theta_j - theta*_j|.")

    def __post_init__(self) -> None:
        if self.l1_lambda < 0:
            raise ValueError(f"l1_lambda must be >= 0, got {self.l1_lambda}")


class AnchorL1Plugin(RegularizerPlugin):
    """An L1 pull towards the parameters at the start of each task (an example plugin)."""

    name = "anchor-l1"
    Config = AnchorL1Config
    learner = "finetune"          # named alone, `anchor-l1` is the BC learner with this plugin
    log_keys = ("anchor_l1",)     # logged on every update from the second task on

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.anchor = {n: p.detach().clone() for n, p in learner.network.named_parameters()}
        self.active = False       # no pull on the first task: nothing earlier to hold
        self._distance = 0.0

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        return {"smoke": {"l1_lambda": 1e-2}}

    def on_begin_task(self, i: int, data: Any) -> None:
        self.anchor = {n: p.detach().clone() for n, p in self.learner.network.named_parameters()}
        self.active = i > 0

    def penalty(self) -> torch.Tensor | None:
        if not self.active:
            return None
        distance = sum((p - self.anchor[n]).abs().sum() for n, p in self.learner.network.named_parameters())
        self._distance = float(distance.detach())
        return self.config.l1_lambda * distance

    def after_backward(self) -> dict[str, float]:
        return {"anchor_l1": self._distance} if self.active else {}

    def extra_state(self) -> dict[str, Any]:
        return {"anchor": {n: v.clone() for n, v in self.anchor.items()}, "active": self.active}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        dev = self.learner.torch_device
        self.anchor = {n: torch.as_tensor(v, device=dev).clone() for n, v in state["anchor"].items()}
        self.active = bool(state["active"])
