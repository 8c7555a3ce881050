"""Gaussian diffusion over `[obs | act]` windows for Continual Diffuser (Hu et al. 2024).

Cosine noise schedule (Nichol & Dhariwal, s = 0.008, betas clipped at 0.999), K steps,
epsilon-prediction trained with MSE, the first state of each window inpainted (replaced by the
observed state) in the noisy training input and after every denoising step, classifier-free
guidance `eps_u + w (eps_c - eps_u)` with the conditional and unconditional passes stacked into
one batched forward, and two samplers: ancestral DDPM over all K steps, and DDIM on a strided
grid (t = K - stride, ..., stride, 0) with configurable eta (eta = 1 in the authors' code).

Two parameterizations of the network's output (`prediction`): "eps" (the paper's: the network
predicts the noise, the loss is the MSE on the noise) and "x0" (the network predicts the clean
window, the loss is the MSE on the window; Diffuser's `predict_epsilon=False`). Both samplers work
from the pair (x0 estimate, eps estimate), derived from either output by the identity
`x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps`, so the two modes share one sampler. Guidance combines
the raw outputs, `out_u + w (out_c - out_u)`: the identity is affine in the output with weights
summing to one, so guiding x0 and guiding eps give the same update.

Written for this project from the paper and the authors' code's description; no code was copied.
Deviations from the authors' code:
- No clamping of every channel to the normalized action range after each step (a defect there).
  Instead (optional, `x0_low`/`x0_high`) each channel of the x0 estimate is clipped to that
  channel's own range in the task's normalized data, as Diffuser does with its limits normalizer.
  Without some such bound the cosine schedule's first step (beta clipped at 0.999, so
  sqrt(alpha_bar) = 2.5e-4 at t = 199 for K = 200) multiplies any error of eps by ~4000 in the x0
  estimate and by ~30 in the DDPM mean; after clipping, eps is recomputed from the clipped x0 so
  DDPM and DDIM stay the same update. The action is clipped to the action box after unnormalizing.
- The loss averages over the entries that carry noise: the inpainted first-state entries (no
  noise in the input, so no target) are left out of the mean. Everything else is plain MSE,
  with the entries of the first action (the one executed) weighted `action_weight` times (1 in
  the paper; Diffuser's `action_weight` option).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn


def cosine_betas(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """Betas of the cosine schedule: alpha_bar(t) = cos^2(((t/K) + s) / (1 + s) * pi/2)."""
    x = np.linspace(0, num_steps, num_steps + 1, dtype=np.float64)
    ab = np.cos(((x / num_steps) + s) / (1 + s) * math.pi / 2) ** 2
    ab = ab / ab[0]
    return np.clip(1 - ab[1:] / ab[:-1], 0, max_beta)


GRIDS = ("leading", "trailing")


def ddim_grid(num_steps: int, sampling_steps: int, spacing: str = "leading") -> np.ndarray:
    """Descending timesteps of a strided grid of `sampling_steps` points, stride K // n.

    "leading" (the paper's and the authors' code): (n - 1) * stride down to 0, e.g. 180, 160, ..., 0
    for K = 200, n = 10; its first step is not the last timestep, so sampling starts from pure
    noise at a step whose input still carries signal (sqrt(alpha_bar) = 0.28 at t = 160 of 200).
    "trailing": K - 1 down by the stride, e.g. 199, 179, ..., 19: the first step sees the noise
    level it was trained on (Lin et al. 2024, "Common diffusion noise schedules and sample steps
    are flawed"), which matters most when n is small.
    """
    if not 1 <= sampling_steps <= num_steps:
        raise ValueError(f"sampling steps must be in [1, {num_steps}], got {sampling_steps}")
    if spacing not in GRIDS:
        raise ValueError(f"grid spacing must be one of {GRIDS}, got {spacing!r}")
    stride = num_steps // sampling_steps
    if spacing == "trailing":
        return np.arange(num_steps - 1, -1, -stride)[:sampling_steps].copy()
    return np.arange(0, stride * sampling_steps, stride)[::-1].copy()


def inpaint(x: torch.Tensor, first_obs: torch.Tensor) -> torch.Tensor:
    """`x` with the state part of its first step replaced by `first_obs` ([B, obs_dim])."""
    x = x.clone()
    x[:, 0, : first_obs.shape[-1]] = first_obs.to(x.dtype)
    return x


PREDICTIONS = ("eps", "x0")


class GaussianDiffusion(nn.Module):
    """Schedule buffers, the training loss and the samplers around a `model` that predicts the
    noise (`prediction="eps"`) or the clean window (`prediction="x0"`)."""

    def __init__(self, model: nn.Module, obs_dim: int, act_dim: int, num_steps: int = 200,
                 prediction: str = "eps", action_weight: float = 1.0) -> None:
        super().__init__()
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        self.model = model
        self.prediction = prediction
        self.action_weight = float(action_weight)
        self.obs_dim, self.act_dim, self.num_steps = obs_dim, act_dim, num_steps
        betas = cosine_betas(num_steps)
        alphas = 1.0 - betas
        ab = np.cumprod(alphas)
        ab_prev = np.concatenate([[1.0], ab[:-1]])
        post_var = betas * (1.0 - ab_prev) / (1.0 - ab)

        def buf(name: str, v: np.ndarray) -> None:
            self.register_buffer(name, torch.tensor(v, dtype=torch.float32), persistent=False)

        buf("betas", betas)
        buf("alphas_cumprod", ab)
        buf("alphas_cumprod_prev", ab_prev)
        buf("sqrt_ab", np.sqrt(ab))
        buf("sqrt_1m_ab", np.sqrt(1.0 - ab))
        buf("post_mean_c0", betas * np.sqrt(ab_prev) / (1.0 - ab))
        buf("post_mean_ct", (1.0 - ab_prev) * np.sqrt(alphas) / (1.0 - ab))
        buf("post_log_var", np.log(np.maximum(post_var, 1e-20)))

    # ------------------------------------------------------------- training
    def loss(self, x0: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor,
             generator: torch.Generator, slots: torch.Tensor | None = None) -> torch.Tensor:
        """MSE between the prediction and its target (the noise, or x0 itself) at random timesteps."""
        b = x0.shape[0]
        t = torch.randint(0, self.num_steps, (b,), device=x0.device, generator=generator)
        noise = torch.randn(x0.shape, device=x0.device, generator=generator, dtype=x0.dtype)
        return self.loss_at(x0, cond, cond_mask, t, noise, slots)

    def noised(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t of the forward process at steps `t` with `noise`, the observed first state inpainted."""
        xt = self.sqrt_ab[t][:, None, None] * x0 + self.sqrt_1m_ab[t][:, None, None] * noise
        return inpaint(xt, x0[:, 0, : self.obs_dim])

    def loss_at(self, x0: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor, t: torch.Tensor,
                noise: torch.Tensor, slots: torch.Tensor | None = None, model: Any = None) -> torch.Tensor:
        """`loss` at given timesteps and noise; `model` replaces the network (a functional call,
        for per-sample gradients)."""
        b = x0.shape[0]
        xt = self.noised(x0, t, noise)
        out = (model or self.model)(xt, t, cond, cond_mask, slots).float()
        target = noise if self.prediction == "eps" else x0
        weight = torch.ones_like(x0[0])
        weight[0, : self.obs_dim] = 0.0
        weight[0, self.obs_dim:] = self.action_weight
        return ((out - target) ** 2 * weight).sum() / (weight.sum() * b)

    # ------------------------------------------------------------- sampling
    def guided_output(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, guidance: float,
                      slots: torch.Tensor | None = None) -> torch.Tensor:
        """out_u + w (out_c - out_u) of the network (eps or x0), both passes in one 2B forward;
        w = 1 (conditional only) and w = 0 (unconditional only) need one pass and make one."""
        b = x.shape[0]
        ones = torch.ones(b, device=x.device)
        if guidance in (0.0, 1.0):
            return self.model(x, t, cond, ones * guidance, slots).float()
        out = self.model(torch.cat([x, x]), torch.cat([t, t]), torch.cat([cond, cond]),
                         torch.cat([ones, torch.zeros_like(ones)]),
                         None if slots is None else torch.cat([slots, slots])).float()
        out_c, out_u = out[:b], out[b:]
        return out_u + guidance * (out_c - out_u)

    def x0_eps(self, x: torch.Tensor, t: int, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x0 estimate, eps estimate) of x_t at step `t` from the network output `out`."""
        if self.prediction == "eps":
            return (x - self.sqrt_1m_ab[t] * out) / self.sqrt_ab[t], out
        return out, self.eps_from_x0(x, t, out)

    def eps_from_x0(self, x: torch.Tensor, t: int, x0: torch.Tensor) -> torch.Tensor:
        """The noise that takes `x0` to `x` at step `t` (the forward process solved for eps)."""
        return (x - self.sqrt_ab[t] * x0) / self.sqrt_1m_ab[t]

    @torch.no_grad()
    def sample(self, first_obs: torch.Tensor, cond: torch.Tensor, horizon: int, generator: torch.Generator,
               *, guidance: float = 1.2, sampler: str = "ddim", steps: int = 10, eta: float = 1.0,
               slots: torch.Tensor | None = None, autocast: bool = False, grid: str = "leading",
               temperature: float = 1.0,
               x0_low: torch.Tensor | None = None, x0_high: torch.Tensor | None = None) -> torch.Tensor:
        """Windows [B, H, obs+act] whose first state is `first_obs` (normalized).

        `x0_low`/`x0_high` ([B, obs+act], optional) bound each channel of the x0 estimates.
        `temperature` scales every noise draw (1: the model's distribution; below 1 samples nearer
        its mode, 0: deterministic from the mean).
        """
        b = first_obs.shape[0]
        dev = first_obs.device
        shape = (b, horizon, self.obs_dim + self.act_dim)
        if sampler == "ddpm":
            timesteps = np.arange(self.num_steps)[::-1]
        elif sampler == "ddim":
            timesteps = ddim_grid(self.num_steps, steps, grid)
        else:
            raise ValueError(f"sampler must be 'ddpm' or 'ddim', got {sampler!r}")
        x = inpaint(temperature * torch.randn(shape, device=dev, generator=generator), first_obs)
        dev_type = torch.device(dev).type
        for k, t in enumerate(timesteps):
            t = int(t)
            tt = torch.full((b,), t, device=dev, dtype=torch.long)
            with torch.autocast(dev_type, dtype=torch.bfloat16, enabled=autocast):
                out = self.guided_output(x, tt, cond, guidance, slots)
            x0, eps = self.x0_eps(x, t, out)
            if x0_low is not None and x0_high is not None:
                x0 = torch.maximum(torch.minimum(x0, x0_high[:, None, :]), x0_low[:, None, :])
                eps = self.eps_from_x0(x, t, x0)
            if sampler == "ddpm":
                mean = self.post_mean_c0[t] * x0 + self.post_mean_ct[t] * x
                if t > 0:
                    z = torch.randn(shape, device=dev, generator=generator)
                    x = mean + temperature * torch.exp(0.5 * self.post_log_var[t]) * z
                else:
                    x = mean
            else:
                t_prev = int(timesteps[k + 1]) if k + 1 < len(timesteps) else -1
                ab = self.alphas_cumprod[t]
                ab_prev = self.alphas_cumprod[t_prev] if t_prev >= 0 else torch.ones((), device=dev)
                sigma = eta * torch.sqrt((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev))
                dir_coef = torch.sqrt(torch.clamp(1 - ab_prev - sigma ** 2, min=0.0))
                x = torch.sqrt(ab_prev) * x0 + dir_coef * eps
                if t_prev >= 0 and eta > 0:
                    x = x + temperature * sigma * torch.randn(shape, device=dev, generator=generator)
            x = inpaint(x, first_obs)
        return x
