"""L2, EWC and MAS: quadratic penalties that hold the parameters near those of earlier tasks.

Papers: EWC, Kirkpatrick et al., "Overcoming catastrophic forgetting in neural networks",
PNAS 2017; MAS, Aljundi et al., "Memory Aware Synapses: Learning what (not) to forget",
ECCV 2018; the L2 baseline and the recipe (penalty, importances summed over tasks) as in
Wolczyk et al., "Continual World", NeurIPS 2021.
Reference implementation: github.com/awarelab/continual_world,
`continualworld/methods/{regularization,l2,ewc,mas}.py` (TensorFlow, SAC).

On task t > 0 the BC loss gets `lambda * sum_j w_j (theta_j - theta*_j)^2`, theta* the
parameters at the start of task t, w the importances accumulated (summed) over tasks 0..t-1,
each computed at the end of its task on `importance_samples` of that task's transitions:

- L2: w_j = 1 per task.
- EWC: the diagonal Fisher of the BC likelihood. The policy is read as a Gaussian with unit
  variance around the network output (normalized action units), so the per-sample negative
  log-likelihood is 0.5 * ||f(x) - a||^2 and the empirical Fisher is the mean over samples of its
  squared per-sample gradient (`fisher="empirical"`, the default). `fisher="exact"` takes the
  expectation over the model's own Gaussian instead: mean over samples of sum_d (df_d/dtheta)^2.
  Per-sample gradients come from `torch.func.vmap(grad(...))`.
- MAS: w_j = mean over samples of |d ||f(x)||^2 / d theta_j| (per-sample absolute values).

Every parameter is shared (one output head, the task condition appended to the input), so every
parameter is regularized.

The plugins are model-agnostic (registered in the `corl_bench.plugins` entry-point group; named
alone, each runs on the BC learner, so `ewc` is BC with `EWCPlugin`): theta is the learner's
`network` and the importances come from its `importance(kind, ...)`, so on the diffusion planner
(`cod+ewc`, `cod+mas`, `cod+l2`) theta is the U-Net, EWC's Fisher is the empirical Fisher of the
denoising loss over `importance_samples` windows (each noised at a random step), and MAS's
sensitivity is that of the U-Net's output at those noised windows (see
`cod.agent.CoD.importance`). The lambdas are the BC defaults there too.

Deliberate deviations from Continual World: a BC learner instead of SAC, so there is no critic
to leave unregularized; lambda defaults re-chosen for a per-element MSE loss in normalized
action units (CW's 1e5 / 1e4 / 1e4 were tuned for SAC's actor loss): L2 1e-2, EWC 400 (t-DGR's
value for its BC learner), MAS 1. On a small Meta-World check, larger lambdas cost L2 its
plasticity and made EWC and MAS forget more, not less (Adam makes a stiff penalty oscillate);
docs/baselines.md has the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import RegularizerPlugin
from corl_bench.nn.importance import fisher_diagonal, mas_importance

from .bc import BC_LEARNER


# ---------------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class L2Config:
    """L2's own setting."""

    reg_lambda: float = doc_field(1e-2, "Penalty weight lambda on sum_j w_j (theta_j - theta*_j)^2 "
                                        "(w_j = number of earlier tasks).")

    def __post_init__(self) -> None:
        if self.reg_lambda < 0:
            raise ValueError(f"reg_lambda must be >= 0, got {self.reg_lambda}")


@dataclass(frozen=True)
class ImportanceConfig:
    """The settings of a regularizer whose importances are per-sample gradients of a finished task."""

    reg_lambda: float = doc_field(1.0, "Penalty weight lambda on sum_j w_j (theta_j - theta*_j)^2.")
    importance_samples: int = doc_field(1024, "Rows of the finished task used for its importances (transitions for "
                                                  "the BC policy, windows for the planner).")
    importance_chunk: int = doc_field(64, "Per-sample gradients computed this many rows at a time (memory).")

    def __post_init__(self) -> None:
        if self.reg_lambda < 0 or self.importance_samples < 1 or self.importance_chunk < 1:
            raise ValueError("reg_lambda must be >= 0, importance_samples and importance_chunk >= 1")


@dataclass(frozen=True)
class EWCConfig(ImportanceConfig):
    """EWC's own settings."""

    reg_lambda: float = doc_field(400.0, "Penalty weight lambda on sum_j F_j (theta_j - theta*_j)^2 "
                                         "(t-DGR's value; CW used 1e4 for SAC).")
    fisher: str = doc_field("empirical", "Fisher diagonal: 'empirical' (squared per-sample gradient of the "
                                         "training loss read as a Gaussian NLL with the data's targets) or "
                                         "'exact' (BC only: expectation under the policy's unit-variance "
                                         "Gaussian).")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fisher not in ("empirical", "exact"):
            raise ValueError(f"fisher must be 'empirical' or 'exact', got {self.fisher!r}")


@dataclass(frozen=True)
class MASConfig(ImportanceConfig):
    """MAS's own settings."""

    reg_lambda: float = doc_field(1.0, "Penalty weight lambda on sum_j Omega_j (theta_j - theta*_j)^2 "
                                       "(CW used 1e4 for SAC).")


# ---------------------------------------------------------------------------------------- plugins
class ParameterRegularizerPlugin(RegularizerPlugin):
    """lambda * sum_j w_j (theta_j - theta*_j)^2 from the second task on; subclasses say what w is
    (`compute_importance`, at the end of each task; summed over tasks) and set a `Config` with a
    `reg_lambda` field.

    Model-agnostic: theta is the learner's `network` (the BC policy or the planner's U-Net) and
    the importances come from the learner (its `importance`, or the updates it makes), so
    `cod+ewc` is the same method."""

    learner = BC_LEARNER
    log_keys = ("penalty",)

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        network = learner.network
        self.anchor = {n: p.detach().clone() for n, p in network.named_parameters()}
        self.importance = {n: torch.zeros_like(p) for n, p in network.named_parameters()}
        self.consolidated = 0   # tasks whose importances are in `self.importance`

    def compute_importance(self, i: int, data: OfflineDataset) -> dict[str, torch.Tensor]:
        """Task i's importances w, keyed like `network.named_parameters()` (added to the sum)."""
        raise NotImplementedError

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        self.anchor = {n: p.detach().clone() for n, p in self.learner.network.named_parameters()}

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        new = self.compute_importance(i, data)
        for n in self.importance:
            self.importance[n] += new[n].detach()
        self.consolidated += 1

    def regularization(self) -> torch.Tensor:
        """sum_j w_j (theta_j - theta*_j)^2 (without lambda)."""
        terms = [(self.importance[n] * (p - self.anchor[n]) ** 2).sum()
                 for n, p in self.learner.network.named_parameters()]
        return torch.stack(terms).sum()

    def penalty(self) -> torch.Tensor | None:
        if self.consolidated == 0:
            return None
        return self.config.reg_lambda * self.regularization()

    def extra_state(self) -> dict[str, Any]:
        return {"anchor": {n: v.clone() for n, v in self.anchor.items()},
                "importance": {n: v.clone() for n, v in self.importance.items()},
                "consolidated": self.consolidated}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        dev = self.learner.torch_device
        self.anchor = {n: torch.as_tensor(v, device=dev).clone() for n, v in state["anchor"].items()}
        self.importance = {n: torch.as_tensor(v, device=dev).clone() for n, v in state["importance"].items()}
        self.consolidated = int(state["consolidated"])


class L2Plugin(ParameterRegularizerPlugin):
    """L2 pull towards the parameters at the start of the task (w = 1 per earlier task)."""

    name = "l2"
    Config = L2Config

    def compute_importance(self, i: int, data: OfflineDataset) -> dict[str, torch.Tensor]:
        return {n: torch.ones_like(p) for n, p in self.learner.network.named_parameters()}


class ImportancePlugin(ParameterRegularizerPlugin):
    """A regularizer whose w is the learner's `importance(kind, ...)` on samples of the finished task."""

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        return {"smoke": {"importance_samples": 64, "importance_chunk": 32}, "paper": {"importance_samples": 10_000}}

    def importance_kind(self) -> str:
        """Which importance of the learner (`Learner.importance`): 'fisher', 'fisher-exact' or 'mas'."""
        raise NotImplementedError

    def compute_importance(self, i: int, data: OfflineDataset) -> dict[str, torch.Tensor]:
        c = self.config
        return self.learner.importance(self.importance_kind(), i, data, c.importance_samples, c.importance_chunk)


class EWCPlugin(ImportancePlugin):
    """Elastic weight consolidation (diagonal Fisher of the learner's training likelihood)."""

    name = "ewc"
    Config = EWCConfig

    def importance_kind(self) -> str:
        return "fisher" if self.config.fisher == "empirical" else "fisher-exact"


class MASPlugin(ImportancePlugin):
    """Memory aware synapses (sensitivity of the squared output norm)."""

    name = "mas"
    Config = MASConfig

    def importance_kind(self) -> str:
        return "mas"


__all__ = ["L2Config", "EWCConfig", "MASConfig", "ImportanceConfig", "fisher_diagonal", "mas_importance",
           "ParameterRegularizerPlugin", "ImportancePlugin", "L2Plugin", "EWCPlugin", "MASPlugin"]
