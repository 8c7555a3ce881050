"""The evaluated weights of a model that keeps an exponential moving average of its live weights.

One helper for every EMA of the project (the diffusion planner's U-Net, the generative replays'
generators), on `torch.optim.swa_utils.AveragedModel`, the well-kept implementation in torch
itself: this file adds only the schedule (every how many steps, and a warm-up during which the
average is the live weights, as Diffuser's `step_start_ema`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn


class WarmupEMA:
    """EMA of `net` with decay `decay`, updated at every `every`-th step; steps numbered below
    `copy_below` copy the live weights instead (numbering counts the steps taken, from 1)."""

    def __init__(self, net: torch.nn.Module, decay: float, *, every: int = 1, copy_below: int = 0) -> None:
        if every < 1:
            raise ValueError(f"EMA interval must be >= 1, got {every}")
        self.net, self.every, self.copy_below = net, every, copy_below
        device = next(net.parameters()).device
        with torch.device(device):  # its update counter lives with the weights it averages
            self.averaged = AveragedModel(net, device=device, multi_avg_fn=get_ema_multi_avg_fn(decay))

    @property
    def module(self) -> torch.nn.Module:
        """The averaged network (what is evaluated)."""
        return self.averaged.module

    def step(self, steps_taken: int) -> None:
        """After optimizer step number `steps_taken`: average, copy, or (between intervals) nothing."""
        if steps_taken % self.every:
            return
        if steps_taken < self.copy_below:
            self.copy_live_to_ema()
        else:
            self.averaged.update_parameters(self.net)

    @torch.no_grad()
    def copy_live_to_ema(self) -> None:
        for pe, p in zip(self.module.parameters(), self.net.parameters(), strict=True):
            pe.copy_(p)

    @torch.no_grad()
    def copy_ema_to_live(self) -> None:
        for pe, p in zip(self.module.parameters(), self.net.parameters(), strict=True):
            p.copy_(pe)

    def state_dict(self) -> dict[str, Any]:
        """The averaged model's tensors (detached copies) and its update count."""
        return {k: v.detach().clone() for k, v in self.averaged.state_dict().items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.averaged.load_state_dict(state)
