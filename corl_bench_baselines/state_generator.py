"""The generative replays' state generator: a task-conditioned diffusion model over windows of
normalized states (optionally conditioned on the window's first timestep, t-DGR), with its EMA,
built on the shared U-Net and diffusion of `corl_bench.nn`."""

from __future__ import annotations

from typing import Any

import torch

from corl_bench.nn.diffusion import GaussianDiffusion
from corl_bench.nn.ema import WarmupEMA
from corl_bench.nn.unet import SinusoidalPosEmb, TemporalUnet


class StateGenerator:
    """A conditional diffusion model of windows of (normalized) states, built from CoD's pieces.

    `corl_bench.nn.unet.TemporalUnet(state_dim, cond_dim + time_embed_dim)` predicts the noise;
    `corl_bench.nn.diffusion.GaussianDiffusion(net, obs_dim=0, act_dim=state_dim)` (no inpainted channel)
    gives the loss and the samplers. The condition is the task vector, with a sinusoidal
    embedding of the window's first trajectory timestep appended when `time_embed_dim > 0`.
    An EMA copy of the network (`ema_decay`; the live weights are copied until `ema_start`
    steps) generates.
    """

    def __init__(self, state_dim: int, cond_dim: int, *, horizon: int, dim: int, dim_mults: tuple[int, ...],
                 diffusion_steps: int, time_embed_dim: int = 0, ema_decay: float = 0.995, ema_start: int = 0,
                 init_seed: int = 0, device: torch.device | str = "cpu") -> None:
        levels = len(dim_mults)
        if horizon % (2 ** (levels - 1)):
            raise ValueError(f"generator horizon {horizon} must be divisible by 2**(len(gen_dim_mults) - 1) = "
                             f"{2 ** (levels - 1)}")
        if any((dim * m) % 8 for m in dim_mults):
            raise ValueError(f"generator widths dim * mult must be multiples of 8 (GroupNorm), got dim {dim}")
        self.state_dim, self.cond_dim, self.horizon = state_dim, cond_dim, horizon
        self.time_embed_dim = time_embed_dim
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]), torch.device("cpu"):
            torch.manual_seed(init_seed)
            net = TemporalUnet(state_dim, cond_dim + time_embed_dim, dim, tuple(dim_mults))
        self.net = net.to(self.device)
        self.ema = WarmupEMA(self.net, ema_decay, copy_below=ema_start + 1)  # steps 1..ema_start copy
        with torch.device(self.device):
            self.diffusion = GaussianDiffusion(self.net, 0, state_dim, diffusion_steps)
            self.ema_diffusion = GaussianDiffusion(self.ema.module, 0, state_dim, diffusion_steps)
        self.time_emb = SinusoidalPosEmb(time_embed_dim) if time_embed_dim else None
        self.steps = 0

    def parameters(self) -> list[torch.nn.Parameter]:
        return list(self.net.parameters())

    def condition(self, task_cond: torch.Tensor, timestep: torch.Tensor | None = None) -> torch.Tensor:
        """[task vector | sinusoidal(timestep)] (the second part only for a time-conditioned model)."""
        if self.time_emb is None:
            return task_cond
        if timestep is None:
            raise ValueError("this generator is conditioned on the trajectory timestep; pass it")
        return torch.cat([task_cond, self.time_emb(timestep.to(task_cond.device))], dim=-1)

    def loss(self, x0: torch.Tensor, cond: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Epsilon MSE on windows x0 [B, horizon, state_dim] (the condition is never dropped)."""
        keep = torch.ones(x0.shape[0], device=x0.device)
        return self.diffusion.loss(x0, cond, keep, generator)

    def after_step(self) -> None:
        self.steps += 1
        self.ema.step(self.steps)

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, generator: torch.Generator, *, sampler: str = "ddim", steps: int = 10,
               eta: float = 1.0, low: torch.Tensor | None = None, high: torch.Tensor | None = None) -> torch.Tensor:
        """Windows [B, horizon, state_dim] for conditions [B, c] (EMA weights); `low`/`high` [B, d]
        bound each channel of the x0 estimates."""
        b = cond.shape[0]
        empty = torch.zeros((b, 0), device=cond.device)
        bounds = {} if low is None else {"x0_low": low, "x0_high": high}
        return self.ema_diffusion.sample(empty, cond, self.horizon, generator, guidance=1.0, sampler=sampler,
                                         steps=steps, eta=eta, **bounds)

    def state_dict(self) -> dict[str, Any]:
        return {"net": {k: v.detach().clone() for k, v in self.net.state_dict().items()},
                "ema": self.ema.state_dict(),
                "steps": self.steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.net.load_state_dict(state["net"])
        self.ema.load_state_dict(state["ema"])
        self.steps = int(state["steps"])
