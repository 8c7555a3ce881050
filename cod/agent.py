"""Continual Diffuser (CoD) agent and its variants, as options of one `Algorithm`.

Paper: Jifeng Hu, Li Shen, Sili Huang, Zhejian Yang, Hechang Chen, Lichao Sun, Yi Chang,
Dacheng Tao, "Continual Diffuser (CoD): Mastering Continual Offline Reinforcement Learning with
Experience Rehearsal", 2024 (arXiv:2409.02512). Reference implementation: the authors' public
code (a Diffuser/Decision-Diffuser derived code base with one training script per variant).
Written for this project from the paper and the description of the authors' code; no code was copied.

What it does: a task-conditioned diffusion planner (`corl_bench.nn.unet.TemporalUnet`, `corl_bench.nn.diffusion`)
over `[obs | act]` windows, trained on each task's offline data in turn, with experience
rehearsal: the learner core's rehearsal plugin (`corl_bench.rehearsal.RehearsalPlugin`, the one
IL-rehearsal runs too) keeps a fraction xi of each finished task's episodes, and while training
task j > 0 every upsilon-th optimizer step draws its batch from one previous task chosen
uniformly, with that task's condition and normalizer. The core's `update()` orders each step;
this model supplies the denoising loss (`backward`). EMA weights (`corl_bench.nn.ema.WarmupEMA`)
are evaluated. `act()` replans at every call: it samples a window whose first state is the
observation and returns its first action.

Variants: `cod`; `cod-norehearsal` (rehearsal=False: the planner without the rehearsal plugin,
Diffuser trained sequentially); `cod-rcr` (condition="return": the condition embedding sees the
scaled return-to-go of the window start instead of the task vector); and, as subclasses in
`cod/variants.py` (as DD and MTDiff in `cod/planners.py`), `cod-multitask` (`CoDMultitask`: every
update samples all tasks' data, each row with its own condition; `trains_jointly`) and `cod-lora`
(`CoDLoRA`: the base is frozen after task 0, task j >= 1 trains only its own rank-`lora_rank`
adapters in the down, middle and up blocks). Each variant changes the planner through its hooks
(`build_unet`, `build_optimizer`, `training_batch`, `adapter_slots`, `fit_task`, `after_task`, ...),
never through flags read across this module.

Deliberate deviations from the authors' code:
- Task conditions are the stream's distinct condition vectors (`StreamInfo.conditions`), also on
  Meta-World, where the authors' code feeds 0 for every task.
- No clamping of all channels to the normalized action range during sampling (a defect there).
  With `clip_denoised` (default) each channel of the x0 estimate is clipped to that channel's own
  min/max in the task's normalized data (what Diffuser's limits normalizer and clipping amount
  to); the action is clipped to the action box after unnormalizing.
- The diffusion loss leaves the inpainted first-state entries (which carry no noise) out of the
  mean; see `corl_bench.nn.diffusion`.
- Rehearsal keeps a random fraction of episodes by default (`rehearsal_where="random"`); the
  `authors` preset keeps the tail of the episode list, every 14 steps, 1%, as their code ships.
- LoRA adapters are this package's own module (`corl_bench.nn.unet.ConvLoRA`), not `peft`, so one batched
  forward can route rows of different tasks through different adapters. In CoD-LoRA the rehearsal
  schedule is off: after task 0 only the current task's adapters train, so a batch of an old
  task would have nothing to update. When the base freezes (and at the end of every LoRA task),
  the live weights take the EMA weights, so what was evaluated stays fixed bit for bit.
- CoD-RCR divides the return-to-go by the largest absolute return-to-go of the task's data and
  conditions evaluation on `return_target` times the best episode return (a constant target, as
  in Decision Diffuser), since `act()` receives no rewards.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from corl_bench.algorithms import StreamInfo
from corl_bench.config import doc_field, from_dict, to_dict
from corl_bench.learner import STATE_FORMAT, LearnerCore, compose_config, derive_seeds
from corl_bench.nn import precision
from corl_bench.nn.diffusion import GRIDS, PREDICTIONS, GaussianDiffusion
from corl_bench.nn.ema import WarmupEMA
from corl_bench.nn.importance import mean_squared_grads
from corl_bench.nn.precision import CHOICES as PRECISIONS
from corl_bench.nn.unet import TemporalUnet
from corl_bench.rehearsal import RehearsalBuffer

from .rehearsal import RehearsalConfig, RehearsalPlugin

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset

#: The planner's own checkpoint layouts before the learner core's skeleton (`upgrade_state` reads
#: them): 3 the rehearsal buffer in the plugins' state; 2 the task book's counters; 1 neither.
OLD_FORMATS = (1, 2, 3)


@dataclass(frozen=True)
class DiffuserConfig:
    """Configuration of Continual Diffuser and its variants: the planner's own fields (`CoDConfig`
    adds its rehearsal plugin's)."""

    steps_per_task: int = doc_field(500_000, "optimizer steps per task (update() calls)")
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
    rehearsal: bool = doc_field(True, "run the rehearsal plugin (ignored by cod-multitask and cod-lora)")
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


#: The planner's fields, then its rehearsal plugin's (`corl_bench.rehearsal.RehearsalConfig`:
#: upsilon, xi, which episodes), merged by the core's one config composition.
CoDConfig = compose_config("CoDConfig", DiffuserConfig, [RehearsalConfig], module=__name__,
                           owners=["the rehearsal plugin"], base_owner="the planner")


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


#: What a legacy checkpoint (formats 1 to 3) held at its top level for the skeleton; the rest of
#: its keys were the planner's own (`own_state`).
_LEGACY_SKELETON = ("format", "model", "optimizer", "rng", "train_gen", "sample_gen", "normalizers", "data_low",
                    "data_high", "task", "step_in_task", "total_steps", "active_tasks", "plugins", "buffer",
                    "task_open", "global_step")


def config_record_without_variant_flags(record: dict[str, Any], joint: bool, lora: bool,
                                        fields: set[str]) -> dict[str, Any]:
    """A config record of a checkpoint written while `multitask` and `lora` were flags of one
    config (formats 1 to 3), as the variant classes' configs have it now: the flags dropped once
    they agree with this planner (`joint`, `lora`), `lora_rank` kept only where the config has it.
    A checkpoint of another variant is refused."""
    record = dict(record)
    saved_joint, saved_lora = bool(record.pop("multitask", joint)), bool(record.pop("lora", lora))
    if (saved_joint, saved_lora) != (joint, lora):
        raise ValueError(f"checkpoint of another variant (multitask={saved_joint}, lora={saved_lora}) than this "
                         f"planner's (multitask={joint}, lora={lora})")
    if "lora_rank" not in fields:
        record.pop("lora_rank", None)
    return record


class CoD(LearnerCore):
    """Continual Diffuser: task-conditioned diffusion planning with experience rehearsal."""

    Config = CoDConfig
    model = "diffusion"
    refusal_reason = None   # it takes plugins
    builtin_plugins = (RehearsalPlugin,)
    builtin_why = ("the planner runs the rehearsal plugin itself, as its config says: cod is the planner with it, "
                   "cod-norehearsal without (set rehearsal_every, rehearsal_fraction, rehearsal_where on cod)")
    #: Whether this planner may run its built-in rehearsal plugin (the config's `rehearsal` says if it does).
    rehearses: ClassVar[bool] = True
    #: Whether its U-Net carries per-task LoRA adapters (`CoDLoRA`).
    uses_lora: ClassVar[bool] = False
    #: Config fields a checkpoint must share with this planner (the network's shape and inputs).
    arch_fields: ClassVar[tuple[str, ...]] = ("horizon", "dim", "dim_mults", "diffusion_steps", "condition",
                                              "state_condition", "prediction")

    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        """The planner's presets (`paper`, `authors`, `cpu`, `smoke`) over `CoDConfig`'s defaults,
        which are the paper's."""
        return {
            "paper": {},
            "authors": {"rehearsal_every": 14, "rehearsal_fraction": 0.01, "rehearsal_where": "tail"},
            # calibrated on one 2-core CPU (docs/cod.md, benchmarks/calibrate_cod.py): x0-prediction,
            # a U-Net wider than Meta-World's 43-channel transition, two levels, short windows in
            # large batches (more first-action targets per step), the first state in the condition
            # and no condition dropout (w = 1 never uses an unconditional model; inpainting alone
            # left the first action bimodal), a cosine-decayed lr, deterministic DDIM (eta 0), and
            # an EMA window (~200 steps) shorter than a task, so the evaluated weights are its own
            "cpu": dict(steps_per_task=3000, batch_size=256, grad_accum=1, lr=2e-3, lr_warmup=100,
                        lr_decay="cosine", lr_final=0.05, horizon=8, dim=64, dim_mults=(1, 2),
                        prediction="x0", state_condition=True, cond_dropout=0.0, guidance=1.0, eta=0.0,
                        sampling_steps=5, ema_every=1, ema_start=500,
                        # leaderboard numbers must not depend on which CPU a run (or its resume) lands on
                        precision="fp32"),
            "smoke": dict(steps_per_task=20, batch_size=8, grad_accum=1, horizon=8, dim=8, precision="fp32",
                          narrow_ok=True, dim_mults=(1, 2), diffusion_steps=20, sampling_steps=2, ema_every=2,
                          ema_start=0),
        }

    def __init__(self, info: StreamInfo, config: Any = None, *, device: str = "cpu", seed: int = 0) -> None:
        config = config if config is not None else self.Config()
        super().__init__(info, config, device=device, seed=seed)
        self.obs_dim, self.act_dim, self.num_tasks = info.obs_dim, info.act_dim, info.num_tasks
        transition_dim, diffusion_obs, diffusion_act, self.cond_in = self.network_widths()
        if config.state_condition:
            self.cond_in += self.obs_dim
        if not config.narrow_ok:
            check_width(config.dim, transition_dim)
        s_np, s_train, s_sample, s_init = derive_seeds(seed, 4)
        self.init_rngs(s_np, s_train)
        self.sample_gen = torch.Generator(device=self.torch_device).manual_seed(int(s_sample))

        # weights initialized on the CPU from the run's seed (the same on every device), then moved
        with torch.random.fork_rng(devices=[]), torch.device("cpu"):
            torch.manual_seed(int(s_init))
            net = self.build_unet(transition_dim)
        self.network = net.to(self.torch_device)
        self.ema = WarmupEMA(self.network, config.ema_decay, every=config.ema_every, copy_below=config.ema_start)
        with torch.device(self.torch_device):  # the noise schedule's buffers
            self.diffusion = GaussianDiffusion(self.network, diffusion_obs, diffusion_act, config.diffusion_steps,
                                               config.prediction, config.action_weight)
            self.ema_diffusion = GaussianDiffusion(self.ema.module, diffusion_obs, diffusion_act,
                                                   config.diffusion_steps, config.prediction, config.action_weight)

        self._transition_dim = transition_dim
        self._autocast: dict[tuple[str, str], dict[str, bool]] = {}  # (precision, shapes key) -> choice
        self.autocast  # noqa: B018 -- choose (and for 'auto' measure) now, not in the first update

        self.conditions = self.io.conditions
        self.return_scale = np.ones(self.num_tasks, np.float32)
        self.return_best = np.ones(self.num_tasks, np.float32)
        self.uses_rehearsal = bool(config.rehearsal) and self.rehearses

        self._queue: np.ndarray | None = None  # per evaluation episode: queued plan actions (actions_per_plan > 1)
        self._queue_pos = np.zeros(0, np.int64)
        self.optimizer = self.build_optimizer()
        self.init_plugins()

    def init_plugins(self) -> None:
        """The composed plugins, then the rehearsal plugin where this variant rehearses (`cod` is
        the planner with it; `cod-norehearsal`, multitask and LoRA run without)."""
        super().init_plugins()
        self.rehearsal = RehearsalPlugin(self) if self.uses_rehearsal else None
        if self.rehearsal is not None:
            self.plugin_objects.append(self.rehearsal)

    # ------------------------------------------------ construction hooks (variants and planners)
    def network_widths(self) -> tuple[int, int, int, int]:
        """(U-Net channels, observed-state channels, action channels, condition width) of the
        network the constructor builds (a planner hook: DD and MTDiff change the widths)."""
        cond_in = 1 if self.config.condition == "return" else self.info.cond_dim
        return self.obs_dim + self.act_dim, self.obs_dim, self.act_dim, cond_in

    def build_unet(self, transition_dim: int) -> TemporalUnet:
        """The U-Net, built under the initialization seed (CoD-LoRA adds its adapters here)."""
        c = self.config
        return TemporalUnet(transition_dim, self.cond_in, c.dim, c.dim_mults)

    def build_optimizer(self) -> torch.optim.Optimizer:
        """Adam over every weight of the U-Net (CoD-LoRA: over the part the task trains)."""
        return make_adam(list(self.network.parameters()), self.config.lr)

    @property
    def autocast(self) -> dict[str, bool]:
        """{'train': bool, 'sample': bool} under the current `config.precision`: 'fp32'/'bf16' force
        it either way, 'auto' the machine's measured choice. Chosen on first use per setting, so a
        planner built at one precision can be evaluated at another, 'auto' included."""
        p, key = self.config.precision, self._autocast_key(self._transition_dim)
        if (p, key) not in self._autocast:  # the key holds the shapes the choice was measured for
            self._autocast[(p, key)] = precision.choose(p, self.torch_device, key,
                                                        lambda: self._probe_autocast(self._transition_dim))
        return self._autocast[(p, key)]

    def _bf16(self, phase: str) -> bool:
        """bf16 autocast for `phase` under the current config (see `autocast`)."""
        return bool(self.autocast[phase])

    def _autocast_key(self, transition_dim: int) -> str:
        c = self.config
        return (f"{type(self).__name__} unet transition {transition_dim} cond {self.cond_in} dim {c.dim} "
                f"mults {list(c.dim_mults)} horizon {c.horizon} batch {c.batch_size} lora {self.uses_lora} "
                f"guided {c.guidance not in (0.0, 1.0)} sample-batch {PROBE_SAMPLE_BATCH}")

    def _probe_autocast(self, transition_dim: int) -> dict[str, float]:
        """Time a training and a sampling forward of a copy of this U-Net, fp32 against bf16."""
        c, dev = self.config, self.torch_device
        g = torch.Generator(device=dev).manual_seed(0)
        rows = PROBE_SAMPLE_BATCH * (1 if c.guidance in (0.0, 1.0) else 2)

        def inputs(b: int) -> tuple[torch.Tensor, ...]:
            return (torch.randn(b, c.horizon, transition_dim, device=dev, generator=g),
                    torch.randint(0, c.diffusion_steps, (b,), device=dev, generator=g),
                    torch.randn(b, self.cond_in, device=dev, generator=g), torch.ones(b, device=dev))

        train_in, sample_in = inputs(c.batch_size), inputs(rows)
        return precision.probe_network(self.network, lambda net: net(*train_in).float().square().mean(),
                                       lambda net: net(*sample_in))

    # ------------------------------------------------------------ contract
    def torch_generators(self) -> dict[str, torch.Generator]:
        return {**super().torch_generators(), "sample_gen": self.sample_gen}

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.network.parameters())

    def run_details(self) -> dict[str, Any]:
        """The bf16 autocast in force: with `precision = 'auto'` the machine chooses it (bf16 on a
        CPU where it measured faster), so the config alone does not say which numerics trained."""
        return {"precision": self.config.precision, "bf16_autocast": dict(self.autocast)}

    def check_task_data(self, i: int, data: OfflineDataset) -> None:
        data.window_starts(self.config.horizon)  # fails early when no episode is long enough

    def fit_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i`'s normalizer and data range, and its return scale and best return (CoD-RCR)."""
        self.io.fit(i, data.normalizer(), data)
        self.return_scale[i] = max(float(np.abs(data.returns_to_go).max()), 1e-8)
        self.return_best[i] = float(data.episode_index["return"].max())

    def after_task(self, i: int) -> None:
        """After the plugins' end of task (the rehearsal plugin, last, has kept xi of its episodes)."""
        if self.total_steps < self.config.ema_start:
            self.ema.copy_live_to_ema()

    def backward(self, source: tuple[int, OfflineDataset] | None) -> tuple[dict[str, float], list[torch.Tensor]]:
        """`grad_accum` micro-batches of the denoising loss (of `source`'s data when the rehearsal
        plugin names it, else the current task's), then the penalty, each backpropagated."""
        cfg = self.config
        rehearse = source is not None
        task, data = source if source is not None else (self.task, self.data[self.task])
        total = 0.0
        windows = []
        for _ in range(cfg.grad_accum):
            full, cond, tasks = self.training_batch(task, data)
            windows.append(full)
            x0 = self.diffused(full)
            if cfg.state_condition:
                cond = torch.cat([cond, x0[:, 0, : self.obs_dim]], dim=-1)
            keep = (torch.rand(x0.shape[0], device=self.torch_device, generator=self.train_gen)
                    >= cfg.cond_dropout).float()
            with torch.autocast(self.torch_device.type, dtype=torch.bfloat16, enabled=self._bf16("train")):
                loss = self.diffusion.loss(x0, cond, keep, self.train_gen, self.adapter_slots(tasks))
            (loss / cfg.grad_accum).backward()
            total += float(loss.detach())
        pen = self.penalty()  # once per optimizer step, beside the accumulated diffusion loss
        if pen is not None:
            pen.backward()
        kept = self.rehearsal.buffer.num_transitions if self.rehearsal is not None else 0
        out = {"loss": total / cfg.grad_accum, "rehearsal": float(rehearse),
               "batch_task": float(-1 if self.trains_jointly else task), "rehearsal_transitions": float(kept)}
        if pen is not None:
            out["penalty"] = float(pen.detach())
        return out, windows

    def learning_rate(self) -> float:
        return lr_at(self.config, self.step_in_task)

    def after_optimizer_step(self) -> None:
        self.ema.step(self.total_steps)

    def finish_update(self, step: list[torch.Tensor], logs: dict[str, float]) -> dict[str, float]:
        return self.auxiliary_step(step, logs)

    def act(self, obs: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        """The first action of a fresh plan for every row (the paper's replanning at every step)."""
        return self.plan(obs, task_index, 1)[:, 0]

    @torch.no_grad()
    def plan(self, obs: np.ndarray, task_index: np.ndarray, k: int) -> np.ndarray:
        """The first `k` actions [B, k, act] of a plan made from each row's observation,
        unnormalized and clipped to the action box."""
        obs, ti = self.io.observations(obs, task_index)
        cfg = self.config
        first = torch.from_numpy(self.io.normalize_obs(obs, ti)).to(self.torch_device)
        cond = self.eval_condition(ti)
        if cfg.state_condition:
            cond = torch.cat([cond, first], dim=-1)
        plan = self.ema_diffusion.sample(first, cond, cfg.horizon, self.sample_gen, guidance=cfg.guidance,
                                         sampler=cfg.sampler, steps=cfg.sampling_steps, eta=cfg.eta,
                                         grid=cfg.sampling_grid, temperature=cfg.temperature,
                                         slots=self.adapter_slots(ti),
                                         autocast=self._bf16("sample"), **self.x0_bounds(ti))
        act_n = self.plan_actions(plan, k).float().cpu().numpy()
        return self.io.actions(act_n.reshape(-1, self.act_dim), np.repeat(ti, k)).reshape(len(ti), k, -1)

    def act_episodes(self, obs: np.ndarray, task_index: np.ndarray, episodes: np.ndarray) -> np.ndarray:
        """With `actions_per_plan` k > 1, each evaluation episode executes k actions of a plan
        before it replans (a deviation from the paper, which replans every step)."""
        k = self.config.actions_per_plan
        if k == 1:
            return self.act(obs, task_index)
        episodes = np.asarray(episodes, np.int64)
        if self._queue is None or self._queue.shape[1] != k or episodes.max(initial=-1) >= len(self._queue_pos):
            self.reset_episodes(np.ones(int(episodes.max(initial=-1)) + 1, bool))
        need = self._queue_pos[episodes] >= k
        if need.any():
            self._queue[episodes[need]] = self.plan(obs[need], np.asarray(task_index)[need], k)
            self._queue_pos[episodes[need]] = 0
        out = self._queue[episodes, self._queue_pos[episodes]]
        self._queue_pos[episodes] += 1
        return out

    def plan_actions(self, plan: torch.Tensor, k: int) -> torch.Tensor:
        """The normalized actions [B, k, act] to execute from a plan [B, H, D]: its first k actions
        (planners that diffuse states only override this, e.g. with inverse dynamics)."""
        return plan[:, :k, self.obs_dim:]

    def reset_episodes(self, mask: np.ndarray) -> None:
        """Episodes in `mask` start afresh: their queued plan actions (if any) are dropped."""
        mask = np.asarray(mask, bool)
        k = self.config.actions_per_plan
        if self._queue is None or self._queue.shape[:2] != (len(mask), k):
            self._queue = np.zeros((len(mask), k, self.act_dim), np.float32)
            self._queue_pos = np.full(len(mask), k, np.int64)
        self._queue_pos[mask] = k

    # ------------------------------------------------------------- helpers
    # ------------------------------------------- hooks of planners built on this one (cod/planners.py)
    def training_batch(self, task: int, data: OfflineDataset) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """One micro-batch of `data` (task `task`'s, or its kept episodes when rehearsing):
        normalized [obs | act] windows [B, H, D], conditions [B, c], task of each row (CoD-Multitask
        draws every task in progress; a planner with another condition, e.g. MTDiff's prompts,
        overrides this)."""
        cfg = self.config
        return self._window_batch([(task, data.sample_sequences(cfg.batch_size, cfg.horizon, self.np_rng))])

    def diffused(self, windows: torch.Tensor) -> torch.Tensor:
        """What the U-Net diffuses of normalized [obs | act] windows (all of it; DD: the states)."""
        return windows

    def auxiliary_step(self, windows: list[torch.Tensor], logs: dict[str, float]) -> dict[str, float]:
        """After the optimizer step, with the step's [obs | act] windows: train whatever else the
        planner has (DD's inverse dynamics) and return the step's logs."""
        return logs

    def _window_batch(self, parts: list[tuple[int, dict[str, np.ndarray]]]) -> tuple[torch.Tensor, torch.Tensor,
                                                                               np.ndarray]:
        """Sampled windows of (task, sequences) parts -> normalized windows, conditions, row tasks."""
        cfg = self.config
        tasks = np.concatenate([np.full(len(p["observations"]), t, np.int64) for t, p in parts])
        obs = np.concatenate([p["observations"] for _, p in parts])
        act = np.concatenate([p["actions"] for _, p in parts])
        x0 = np.concatenate([self.normalizers.normalize_obs(obs, tasks),
                             self.normalizers.normalize_act(act, tasks)], axis=-1)
        if cfg.condition == "return":
            rtg = np.concatenate([p["returns_to_go"][:, 0] for _, p in parts])
            cond = (rtg / self.return_scale[tasks])[:, None].astype(np.float32)
        else:
            cond = self.conditions[tasks]
        dev = self.torch_device
        return torch.from_numpy(x0).to(dev), torch.from_numpy(np.ascontiguousarray(cond)).to(dev), tasks

    def eval_condition(self, ti: np.ndarray) -> torch.Tensor:
        if self.config.condition == "return":
            c = (self.config.return_target * self.return_best[ti] / self.return_scale[ti])[:, None]
        else:
            c = self.conditions[ti]
        return torch.from_numpy(np.ascontiguousarray(c, dtype=np.float32)).to(self.torch_device)

    def x0_bounds(self, ti: np.ndarray) -> dict[str, torch.Tensor]:
        """Per-row bounds of the x0 estimates (the task's normalized data range), if enabled."""
        if not self.config.clip_denoised:
            return {}
        return {"x0_low": torch.from_numpy(self.io.data_low[ti]).to(self.torch_device),
                "x0_high": torch.from_numpy(self.io.data_high[ti]).to(self.torch_device)}

    def adapter_slots(self, tasks: np.ndarray) -> torch.Tensor | None:
        """The adapter slot of each row, for a U-Net with per-task adapters (CoD-LoRA); None: none."""
        return None

    def _loss_rows(self, parts: list[tuple[int, dict[str, np.ndarray]]]) -> tuple[torch.Tensor, ...]:
        """(x0, cond, t, noise) of sampled windows, the condition as the training step builds it
        (never dropped), the timesteps and noise drawn from the training generator."""
        full, cond, tasks = self._window_batch(parts)
        x0 = self.diffused(full)
        if self.config.state_condition:
            cond = torch.cat([cond, x0[:, 0, : self.obs_dim]], dim=-1)
        dev, gen = self.torch_device, self.train_gen
        t = torch.randint(0, self.config.diffusion_steps, (x0.shape[0],), device=dev, generator=gen)
        noise = torch.randn(x0.shape, device=dev, generator=gen, dtype=x0.dtype)
        return x0, cond, t, noise, tasks

    def importance(self, kind: str, i: int, data: OfflineDataset, samples: int,
                   chunk: int) -> dict[str, torch.Tensor]:
        """EWC's and MAS's importances of the U-Net on `samples` windows of task i, each noised at
        a random step: 'fisher', the empirical diagonal Fisher of the denoising loss (the training
        objective read as a Gaussian likelihood, mean of squared per-window gradients), or 'mas',
        the sensitivity of the squared norm of the network's output. 'fisher-exact' needs a
        policy with a Gaussian output and is refused here."""
        if kind not in ("fisher", "mas"):
            raise ValueError(f"importance {kind!r} is not defined for the diffusion planner: 'fisher' (empirical, "
                             "of the denoising loss) or 'mas'; set fisher=empirical")
        x0, cond, t, noise, _ = self._loss_rows([(i, data.sample_sequences(samples, self.config.horizon, self.np_rng))])
        net, diffusion = self.network, self.diffusion

        def row_value(params, buffers, x0_i, cond_i, t_i, noise_i):
            def model(*args):
                return torch.func.functional_call(net, (params, buffers), args)
            one = torch.ones(1, device=x0_i.device)
            if kind == "fisher":
                return diffusion.loss_at(x0_i[None], cond_i[None], one, t_i[None], noise_i[None], model=model)
            xt = diffusion.noised(x0_i[None], t_i[None], noise_i[None])
            return (model(xt, t_i[None], cond_i[None], one, None).float() ** 2).sum()

        return mean_squared_grads(row_value, net, (x0, cond, t, noise), chunk=chunk, absolute=kind == "mas")

    def memory_loss(self, memory: RehearsalBuffer, n: int) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """The denoising loss of the live U-Net on `n` windows drawn from `memory`, each row's task
        chosen uniformly among the memory's tasks (A-GEM's reference gradient)."""
        tasks = memory.tasks
        counts = self.np_rng.multinomial(n, np.full(len(tasks), 1 / len(tasks)))
        parts = [(t, memory[t].sample_sequences(int(c), self.config.horizon, self.np_rng))
                 for t, c in zip(tasks, counts, strict=True) if c > 0]
        x0, cond, t, noise, rows = self._loss_rows(parts)
        with torch.autocast(self.torch_device.type, dtype=torch.bfloat16, enabled=self._bf16("train")):
            loss = self.diffusion.loss_at(x0, cond, torch.ones(len(x0), device=self.torch_device), t, noise,
                                          self.adapter_slots(rows))
        return loss, (x0, cond, rows)

    # --------------------------------------------------------- checkpoints
    def own_state(self) -> dict[str, Any]:
        """The config (a checkpoint of another variant or shape is refused), the EMA weights and
        the per-task return scales."""
        return {"config": to_dict(self.config), "ema": self.ema.state_dict(), "return_scale": self.return_scale.copy(),
                "return_best": self.return_best.copy()}

    def load_own_state(self, state: dict[str, Any]) -> None:
        self.ema.load_state_dict(state["ema"])
        self.return_scale = np.asarray(state["return_scale"], np.float32).copy()
        self.return_best = np.asarray(state["return_best"], np.float32).copy()

    def check_state(self, state: dict[str, Any]) -> None:
        saved = from_dict(type(self.config), state["own"]["config"])  # a checkpoint of another variant is refused
        diff = [k for k in self.arch_fields if getattr(saved, k) != getattr(self.config, k)]
        if diff:
            raise ValueError(f"checkpoint config differs from this agent's in {diff}")

    def upgrade_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """A checkpoint of the planner's own layouts before the core's skeleton (formats 1 to 3) in
        today's: format 1 had no task book (task, task_open, global_step), formats 1 and 2 kept the
        rehearsal buffer at the top level, and all three kept `multitask` and `lora` in the config."""
        fmt = state.get("format")
        if fmt not in OLD_FORMATS:
            return state
        plugins = dict(state.get("plugins", {}))
        book = {k: state[k] for k in ("task", "step_in_task", "total_steps", "active_tasks") if k in state}
        if fmt == 1:  # before the task book: one open task, or every begun one (multitask)
            task = int(state["task"])
            open_tasks = list(range(task + 1)) if self.joint else [task]
            book.update(total_steps=state["global_step"], active_tasks=open_tasks if state["task_open"] else [])
        if fmt in (1, 2) and self.rehearsal is not None:  # the buffer was the planner's own
            plugins[self.rehearsal.name] = {"buffer": state["buffer"]}
        own = {k: v for k, v in state.items() if k not in _LEGACY_SKELETON}
        own["config"] = config_record_without_variant_flags(
            own["config"], self.joint, self.uses_lora, {f.name for f in dataclasses.fields(self.config)})
        io = {k: state[k] for k in ("normalizers", "data_low", "data_high") if k in state}
        generators = {"train_gen": state["train_gen"], "sample_gen": state["sample_gen"]}
        return {"format": STATE_FORMAT, "network": state["model"], "optimizer": state["optimizer"],
                "np_rng": state["rng"], "generators": generators, **io, **book, "plugins": plugins, "own": own}
