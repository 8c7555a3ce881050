"""SI: Synaptic Intelligence, a quadratic penalty whose importances are the path integral of training.

Paper: Zenke, Poole, Ganguli, "Continual Learning Through Synaptic Intelligence", ICML 2017.
Reference implementation: github.com/ganguli-lab/pathint (TensorFlow). Written for this project
from the paper; no code was copied.

While task t trains, every parameter k accumulates its contribution to the drop of the loss
along the path the optimizer takes: omega_k = sum over steps of -g_k * delta_k, g the gradient
the step applied and delta the change of the parameter it made. When task t ends,
Omega_k += omega_k / ((theta_k(end) - theta_k(start))^2 + xi), xi the damping (`damping`) that keeps
the ratio finite for parameters that barely moved. From the second task on the loss gets
`reg_lambda * sum_k Omega_k (theta_k - theta*_k)^2`, theta* the parameters at the start of the task
(the end of the previous one): the penalty of `ParameterRegularizerPlugin`, with SI's importances.

Model-agnostic like L2, EWC and MAS: theta is the learner's `network`, g its `.grad` after
backward, so `si` (on the BC learner), `cod+si` (the planner's U-Net) and `si+agem` are one method.

Deliberate deviations: g is the gradient of the step's whole loss as the optimizer receives it
(penalty included, after A-GEM's projection in `si+agem`), and the path is Adam's, not plain
gradient descent's; each task's omega / (delta^2 + xi) is clipped at 0 before it is added (a
parameter whose steps raised the loss on balance would otherwise get a negative weight, a penalty
that pushes it away from theta*). The defaults (c = 1, xi = 0.1) were not tuned here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset

from .regularizers import ParameterRegularizerPlugin


@dataclass(frozen=True)
class SIConfig:
    """SI's own settings."""

    reg_lambda: float = doc_field(1.0, "c: penalty weight on sum_k Omega_k (theta_k - theta*_k)^2.")
    damping: float = doc_field(0.1, "xi: added to each parameter's squared change over a task before it divides "
                                    "the path integral.")

    def __post_init__(self) -> None:
        if self.reg_lambda < 0 or self.damping <= 0:
            raise ValueError(f"reg_lambda must be >= 0 and damping > 0, got {self.reg_lambda} and {self.damping}")


class SIPlugin(ParameterRegularizerPlugin):
    """Synaptic intelligence (per-parameter path integral of the loss drop, damped by xi)."""

    name = "si"
    Config = SIConfig

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.omega = {n: torch.zeros_like(v) for n, v in self.anchor.items()}   # this task's path integral
        self._grad: dict[str, torch.Tensor] = {}
        self._before: dict[str, torch.Tensor] = {}

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        super().on_begin_task(i, data)
        self.omega = {n: torch.zeros_like(v) for n, v in self.anchor.items()}

    def after_backward(self) -> dict[str, float]:
        """The gradient this step applies and the parameters before it (the path's next segment)."""
        params = self.learner.network.named_parameters()
        self._grad, self._before = {}, {}
        for n, p in params:
            if p.grad is not None:
                self._grad[n] = p.grad.detach().clone()
                self._before[n] = p.detach().clone()
        return {}

    @torch.no_grad()
    def after_step(self) -> None:
        for n, p in self.learner.network.named_parameters():
            if n in self._grad:
                self.omega[n] -= self._grad[n] * (p - self._before[n])
        self._grad, self._before = {}, {}

    def compute_importance(self, i: int, data: OfflineDataset) -> dict[str, torch.Tensor]:
        """omega / ((theta(end) - theta(start))^2 + xi), clipped at 0."""
        xi = self.config.damping
        return {n: (self.omega[n] / ((p.detach() - self.anchor[n]) ** 2 + xi)).clamp_min(0.0)
                for n, p in self.learner.network.named_parameters()}

    def extra_state(self) -> dict[str, Any]:
        return {**super().extra_state(), "omega": {n: v.clone() for n, v in self.omega.items()}}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        super().load_extra_state(state)
        dev = self.learner.torch_device
        self.omega = {n: torch.as_tensor(v, device=dev).clone() for n, v in state["omega"].items()}
