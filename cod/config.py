"""The planner's settings: `DiffuserConfig` (the planner's own fields, the paper's defaults),
`CoDConfig` (with the rehearsal plugin's, merged by the core's `compose_config`), the learning-rate
schedule (`lr_at`), the one Adam (`make_adam`) and the width check (`check_width`)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from corl_bench.config import doc_field
from corl_bench.learner import compose_config
from corl_bench.nn.diffusion import GRIDS, PREDICTIONS
from corl_bench.nn.precision import CHOICES as PRECISIONS

from .rehearsal import RehearsalConfig


@dataclass(frozen=True)
class DiffuserConfig:
    """Configuration of Continual Diffuser and its variants: the planner's own fields (`CoDConfig`
    adds its rehearsal plugin's)."""

    steps_per_task: int = doc_field(250_000, "optimizer steps per task (update() calls); the authors' loop runs "
                                    "500,000 micro-batches of 32 per task, 2 accumulated per step")
    batch_size: int = doc_field(32, "windows per micro-batch")
    grad_accum: int = doc_field(2, "micro-batches accumulated into one optimizer step")
    lr: float = doc_field(3e-4, "Adam learning rate (one optimizer across tasks)")
    lr_warmup: int = doc_field(0, "steps of linear learning-rate warm-up at the start of every task (0: none)")
    lr_decay: str = doc_field("constant", "learning rate over each task's steps: 'constant' (the paper's) or "
                              "'cosine' (from lr down to lr_final * lr at the task's last step)")
    lr_final: float = doc_field(0.1, "with lr_decay 'cosine': the last step's learning rate, as a fraction of lr")
    horizon: int = doc_field(48, "window length T_e; divisible by 2**(len(dim_mults)-1)")
    dim: int = doc_field(128, "U-Net base width and embedding size")
    dim_mults: tuple[int, ...] = doc_field((1, 4, 8), "U-Net width multipliers per level")
    diffusion_steps: int = doc_field(200, "K, the number of diffusion steps (cosine schedule)")
    prediction: str = doc_field("eps", "what the U-Net predicts: 'eps' (the noise, the paper's) or 'x0' (the "
                                "clean window, Diffuser's predict_epsilon=False); loss and samplers follow it")
    action_weight: float = doc_field(1.0, "loss weight of the first action's entries, relative to the rest of the "
                                     "window (1: plain MSE, the paper's; Diffuser's action_weight)")
    state_condition: bool = doc_field(False, "also feed the window's observed first state (normalized) to the "
                                      "condition embedding, beside inpainting it (a deviation; off in the paper)")
    cond_dropout: float = doc_field(0.25, "probability of dropping the condition in training")
    guidance: float = doc_field(1.2, "classifier-free guidance weight w at sampling")
    sampler: str = doc_field("ddim", "'ddim' (strided grid) or 'ddpm' (all K steps)")
    sampling_steps: int = doc_field(10, "DDIM steps per plan (stride K // sampling_steps)")
    sampling_grid: str = doc_field("leading", "DDIM timesteps: 'leading' ((n-1)*stride down to 0, the paper's) or "
                                   "'trailing' (K-1 down by the stride: the first step at the trained noise level)")
    eta: float = doc_field(1.0, "DDIM eta (0 deterministic, 1 as in the authors' code)")
    temperature: float = doc_field(1.0, "scale of the sampling noise at evaluation (1: sample the model; "
                                   "below 1: nearer its mode; 0: deterministic plans)")
    actions_per_plan: int = doc_field(1, "actions of each plan executed before replanning in evaluation (1: the "
                                      "paper's replanning at every step; more is a deviation, and faster)")
    clip_denoised: bool = doc_field(True, "clip each channel of the x0 estimate to its own range in the "
                                    "task's normalized data (never states to the action range)")
    ema_decay: float = doc_field(0.995, "EMA decay of the evaluated weights")
    ema_every: int = doc_field(10, "optimizer steps between EMA updates")
    ema_start: int = doc_field(2000, "global step before which the EMA copies the live weights")
    condition: str = doc_field("task", "'task' (condition vector) or 'return' (CoD-RCR)")
    return_target: float = doc_field(1.0, "CoD-RCR: evaluation target as a fraction of the best return")
    precision: str = doc_field("auto", "'auto' (bf16 autocast where a one-time measurement on this machine finds "
                               "it faster, per phase; cached), 'fp32' or 'bf16' (training and sampling)")
    narrow_ok: bool = doc_field(False, "allow a U-Net narrower than the window's channels without a "
                                       "NarrowNetworkWarning (the smoke preset: seconds-long runs not meant to fit)")

    def __post_init__(self) -> None:
        """Refuse an inconsistent config when it is made (every config of the project checks here)."""
        if self.condition not in ("task", "return"):
            raise ValueError(f"condition must be 'task' or 'return', got {self.condition!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.sampling_grid not in GRIDS:
            raise ValueError(f"sampling_grid must be one of {GRIDS}, got {self.sampling_grid!r}")
        if self.lr_decay not in LR_DECAYS:
            raise ValueError(f"lr_decay must be one of {LR_DECAYS}, got {self.lr_decay!r}")
        if self.lr_warmup < 0 or not 0 <= self.lr_final <= 1:
            raise ValueError("lr_warmup must be >= 0 and lr_final in [0, 1]")
        if self.sampler not in ("ddim", "ddpm"):
            raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {self.sampler!r}")
        if self.horizon % (2 ** (len(self.dim_mults) - 1)):
            raise ValueError(f"horizon {self.horizon} must be divisible by {2 ** (len(self.dim_mults) - 1)}")
        if not 1 <= self.actions_per_plan <= self.horizon:
            raise ValueError(f"actions_per_plan must be in [1, horizon={self.horizon}], got {self.actions_per_plan}")
        if not 1 <= self.sampling_steps <= self.diffusion_steps:
            raise ValueError("sampling_steps must be in [1, diffusion_steps]")
        if self.batch_size < 1 or self.grad_accum < 1 or self.ema_every < 1:
            raise ValueError("batch_size, grad_accum and ema_every must be >= 1")
        if not 0 <= self.cond_dropout < 1:
            raise ValueError("cond_dropout must be in [0, 1)")


@dataclass(frozen=True)
class RehearsalSwitch:
    """The sequential planner's switch for its rehearsal plugin (a planner trained on every task at
    once, or one whose shared weights freeze, has neither the switch nor the plugin's fields)."""

    rehearsal: bool = doc_field(True, "run the rehearsal plugin (cod-norehearsal: False)")


#: The sequential planner's fields: the planner's, its rehearsal switch, then its rehearsal plugin's
#: (`cod.rehearsal.RehearsalConfig`: upsilon, xi, which episodes), merged by the core's one config
#: composition. cod-multitask and cod-lora take `DiffuserConfig` (and LoRA's rank) alone.
CoDConfig = compose_config("CoDConfig", DiffuserConfig, [RehearsalSwitch, RehearsalConfig], module="cod.agent",
                           owners=["the planner", "the rehearsal plugin"], base_owner="the planner")


LR_DECAYS = ("constant", "cosine")


def lr_at(cfg: DiffuserConfig, step: int) -> float:
    """The learning rate of a task's `step`-th update (0-based): warm-up, then constant or cosine.

    A pure function of the step within the task, so a resumed run continues the same schedule
    without any scheduler state; every task restarts it (each task has its own budget)."""
    scale = min(1.0, (step + 1) / cfg.lr_warmup) if cfg.lr_warmup else 1.0
    if cfg.lr_decay == "cosine":
        frac = min(step, cfg.steps_per_task - 1) / max(cfg.steps_per_task - 1, 1)
        scale *= cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * frac))
    return cfg.lr * scale


PROBE_SAMPLE_BATCH = 100  # rows of the timed sampling forward: a typical batched evaluation


def make_adam(params: list[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel where this torch has it for the parameters' device (one kernel
    for all tensors; on CPU the default is a Python loop over the ~100 tensors of a U-Net, measured
    at a fifth of a small U-Net's training step), else the multi-tensor one."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


class NarrowNetworkWarning(UserWarning):
    """The U-Net's base width is below the window's channel count (a floor on the loss)."""


def check_width(dim: int, transition_dim: int) -> None:
    """Warn when the U-Net is narrower than the transition: its full-resolution path is `dim`
    channels wide and the first level has no skip around it, so `transition_dim` channels of noise
    must pass through `dim`, a hard floor on the loss (measured: dim 32 on Meta-World's 43)."""
    if dim < transition_dim:
        warnings.warn(f"CoD U-Net width dim={dim} is below the window's {transition_dim} channels "
                      f"(observation + action): the network cannot fit the data; set dim >= {transition_dim} "
                      "(e.g. --set dim=64)", NarrowNetworkWarning, stacklevel=3)
