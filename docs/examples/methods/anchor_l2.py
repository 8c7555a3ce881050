"""Anchor pull: a regularizer that holds the weights near those the previous task ended with.

From the second task on, the loss gets `anchor_lambda * sum_j (theta_j - theta*_j)^2`, theta* the
network's parameters when the task began. It uses only the learner protocol's `network` and
`task`, so it runs on every model (the BC policy and the diffusion planner).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import RegularizerPlugin


@dataclass(frozen=True)
class AnchorConfig:
    """The anchor pull's own setting."""

    anchor_lambda: float = doc_field(1e-2, "Penalty weight on sum_j (theta_j - theta*_j)^2.")

    def __post_init__(self) -> None:
        if self.anchor_lambda < 0:
            raise ValueError(f"anchor_lambda must be >= 0, got {self.anchor_lambda}")


class AnchorPlugin(RegularizerPlugin):
    """A quadratic pull towards the parameters at the start of each task (an example)."""

    name = "anchor"
    Config = AnchorConfig
    learner = "finetune"
    log_keys = ("anchor",)

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.anchor: dict[str, torch.Tensor] = {}
        self.last = 0.0

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        self.anchor = {n: p.detach().clone() for n, p in self.learner.network.named_parameters()} if i > 0 else {}

    def penalty(self) -> torch.Tensor | None:
        if not self.anchor:
            return None
        dist = sum(((p - self.anchor[n]) ** 2).sum() for n, p in self.learner.network.named_parameters())
        self.last = float(dist.detach())
        return self.config.anchor_lambda * dist

    def after_backward(self) -> dict[str, float]:
        return {"anchor": self.last} if self.anchor else {}

    def extra_state(self) -> dict[str, Any]:
        return {"anchor": {n: v.clone() for n, v in self.anchor.items()}}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.anchor = {n: v.to(self.learner.torch_device).clone() for n, v in state["anchor"].items()}
