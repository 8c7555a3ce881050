"""A-GEM: averaged gradient episodic memory, a plugin of either learner (named alone: on BC).

Paper: Chaudhry, Ranzato, Rohrbach, Elhoseiny, "Efficient Lifelong Learning with A-GEM",
ICLR 2019; recipe as in Wolczyk et al., "Continual World", NeurIPS 2021.
Reference implementation: github.com/awarelab/continual_world, `continualworld/methods/agem.py`.

At the end of every task, a fraction `memory_fraction` of its episodes (default: the shared
budget `corl_bench.rehearsal.MEMORY_FRACTION`, 10%, the same as IL-rehearsal's and CoD's) joins
the episodic memory, kept by the shared `RehearsalBuffer`, with its task index (so its rows are
normalized with their own task's normalizer and carry their own condition). On every step of a later task, the
reference gradient g_ref is the BC-loss gradient on `memory_batch_size` rows drawn uniformly from
the whole memory; if the current gradient g has g . g_ref < 0 it is replaced by
g - (g . g_ref / |g_ref|^2) g_ref (all parameters flattened into one vector), which removes the
component that would increase the memory loss to first order.

Deliberate deviations from Continual World: a BC learner instead of SAC (the memory holds
observations and actions only, and only the policy gradient is projected); the memory keeps 10%
of each task's episodes instead of 10,000 transitions per task (all of a 50-episode dataset), so
that every method that keeps old data has the same memory budget.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import Plugin
from corl_bench.rehearsal import MEMORY_FRACTION, RehearsalBuffer, check_memory_settings

from .bc import BC_LEARNER


def project_gradient(g: torch.Tensor, g_ref: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """A-GEM's projection: g if g . g_ref >= 0, else g - (g . g_ref / |g_ref|^2) g_ref."""
    dot = torch.dot(g, g_ref)
    if dot >= 0:
        return g, False
    return g - (dot / torch.dot(g_ref, g_ref)) * g_ref, True


@dataclass(frozen=True)
class AGEMConfig:
    """A-GEM's own settings."""

    memory_fraction: float = doc_field(MEMORY_FRACTION, "Fraction of each finished task's episodes kept in "
                                                        "episodic memory (the shared budget xi).")
    memory_batch_size: int = doc_field(128, "Memory rows for each reference gradient (CW: 128).")

    def __post_init__(self) -> None:
        check_memory_settings(self.memory_fraction, self.memory_batch_size, "memory_fraction", "memory_batch_size")


class AGEMPlugin(Plugin):
    """Averaged gradient episodic memory: the gradient never points against the memory's gradient."""

    name = "agem"
    Config = AGEMConfig
    learner = BC_LEARNER
    log_keys = ("agem_dot",)
    memory_field = "memory_fraction"

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.memory = RehearsalBuffer(self.config.memory_fraction, "random", seed=learner.seed)
        self.last_memory_batch: Any = None   # the rows of the last reference gradient (tests read it)

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        return {"smoke": {"memory_batch_size": 16}}

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        self.memory.add(i, data)

    def after_backward(self) -> dict[str, float]:
        if not self.memory.tasks:
            return {}
        learner = self.learner
        params = [p for p in learner.network.parameters() if p.grad is not None]
        g = torch.cat([p.grad.reshape(-1) for p in params])
        ref_loss, self.last_memory_batch = learner.memory_loss(self.memory, self.config.memory_batch_size)
        g_ref = torch.cat([x.reshape(-1) for x in torch.autograd.grad(ref_loss, params)])
        dot = float(torch.dot(g, g_ref))
        g_new, projected = project_gradient(g, g_ref)
        if projected:
            offset = 0
            for p in params:
                k = p.numel()
                p.grad.copy_(g_new[offset:offset + k].view_as(p))
                offset += k
        return {"agem_dot": dot, "agem_projected": float(projected)}

    def extra_state(self) -> dict[str, Any]:
        return {"memory": self.memory.state_dict()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.memory.load_state_dict(state["memory"])
