"""Continual Diffuser (CoD) agent and its variants, as options of one `Algorithm`.

Paper: Jifeng Hu, Li Shen, Sili Huang, Zhejian Yang, Hechang Chen, Lichao Sun, Yi Chang,
Dacheng Tao, "Continual Diffuser (CoD): Mastering Continual Offline Reinforcement Learning with
Experience Rehearsal", 2024 (arXiv:2409.02512). Reference implementation: the authors' public
code (a Diffuser/Decision-Diffuser derived code base with one training script per variant).
Written for this project from the paper and the description of the authors' code; no code was copied.

What it does: a task-conditioned diffusion planner (`corl_bench.nn.unet.TemporalUnet`, `corl_bench.nn.diffusion`)
over `[obs | act]` windows, trained on each task's offline data in turn, with experience
rehearsal: CoD's rehearsal plugin (`cod.rehearsal.RehearsalPlugin`, the one IL-rehearsal
runs too) keeps a fraction xi of each finished task's episodes, and while training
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
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from corl_bench.algorithms import StreamInfo
from corl_bench.config import from_dict, to_dict
from corl_bench.learner import LearnerCore, derive_seeds
from corl_bench.nn import precision
from corl_bench.nn.diffusion import GaussianDiffusion
from corl_bench.nn.ema import WarmupEMA
from corl_bench.nn.importance import mean_squared_grads
from corl_bench.nn.unet import TemporalUnet
from corl_bench.rehearsal import RehearsalBuffer

from .compat import current_config_record, upgrade_planner_state
from .config import PROBE_SAMPLE_BATCH, CoDConfig, DiffuserConfig, NarrowNetworkWarning, check_width, lr_at, make_adam
from .rehearsal import RehearsalPlugin

__all__ = ["CoD", "CoDConfig", "DiffuserConfig", "NarrowNetworkWarning", "check_width", "lr_at", "make_adam"]

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset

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
    #: Config fields only the sampler reads (`plan`, `act_episodes`): changeable in a re-evaluation.
    evaluation_fields: ClassVar[frozenset[str]] = frozenset({
        "guidance", "sampler", "sampling_steps", "sampling_grid", "eta", "temperature", "actions_per_plan",
        "clip_denoised", "return_target"})
    #: Config fields a checkpoint must share with this planner (the network's shape and inputs).
    arch_fields: ClassVar[tuple[str, ...]] = ("horizon", "dim", "dim_mults", "diffusion_steps", "condition",
                                              "state_condition", "prediction")

    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        """The planner's presets (`paper`, `authors`, `cpu`, `smoke`) over `CoDConfig`'s defaults,
        which are the paper's."""
        return {
            "paper": {},
            # the rehearsal the authors' code ships, for a planner that rehearses
            "authors": {"rehearsal_every": 14, "rehearsal_fraction": 0.01, "rehearsal_where": "tail"}
            if cls.rehearses else {},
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
        self.uses_rehearsal = self.rehearses and bool(config.rehearsal)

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
                f"mults {list(c.dim_mults)} horizon {c.horizon} batch {c.batch_size} "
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
        fields = {f.name for f in dataclasses.fields(self.config)}
        saved = from_dict(type(self.config), current_config_record(state["own"]["config"], fields))  # another
        # variant's checkpoint is refused
        diff = [k for k in self.arch_fields if getattr(saved, k) != getattr(self.config, k)]
        if diff:
            raise ValueError(f"checkpoint config differs from this agent's in {diff}")

    def upgrade_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """A checkpoint of the planner's layouts before the core's skeleton in today's (`cod.compat`)."""
        return upgrade_planner_state(state, joint=self.joint, fields={f.name for f in dataclasses.fields(self.config)},
                                     rehearsal_name=None if self.rehearsal is None else self.rehearsal.name)
