"""Generative replay on the BC learner: DGR, t-DGR and CRIL.

Papers:
- DGR: Shin, Lee, Kim, Kim, "Continual Learning with Deep Generative Replay", NeurIPS 2017; in
  decision making as in t-DGR's DGR baseline (a diffusion model over windows of states).
- t-DGR: Yue, Liu, Stone, "t-DGR: A Trajectory-Based Deep Generative Replay Method for Continual
  Learning in Decision Making", CoLLAs 2024 (arXiv:2401.02576).
- CRIL: Gao, Gao, Guo, Zhang, Chen, "CRIL: Continual Robot Imitation Learning via Generative
  and Prediction Model", IROS 2021 (arXiv:2106.09422): a generative model of start states (a GAN
  there) plus a dynamics-aware prediction model that rolls the previous policy forward. (The
  issue that asked for this module cites CRIL as "Gai et al. 2023"; the CRIL that the CoD paper
  and t-DGR compare against is this one.)
Reference implementation of all three (the recipes, not the code): t-DGR's repository,
github.com/WilliamYue37/t-DGR, `methods/{dgr,t-dgr,cril}/train_*.py`. Written for this project;
no code was copied.

Every method here is `corl_bench_baselines.bc.BCLearner` plus generators; the BC training loop,
normalizers, conditions and checkpoints are the learner's. The generators are CoD's pieces:
`corl_bench.nn.unet.TemporalUnet` as the noise network and `corl_bench.nn.diffusion.GaussianDiffusion` (cosine
schedule, epsilon MSE, DDIM/DDPM samplers), used over states only and unconditionally on any
observed state: a `GaussianDiffusion` with `obs_dim=0` has no inpainted channel, so every channel
of the window is generated (`StateGenerator`).

Units: the generator of task k models states normalized with task k's normalizer (the learner's
`TaskNormalizers`), conditioned on task k's condition vector, so generated rows are already in
the units a `Batch` needs and carry their own task index. Each x0 estimate is clipped to the
task's normalized data range (`gen_clip`), as CoD clips its plans.

DGR (`dgr`). The generator is a diffusion model over windows of `gen_horizon` states, conditioned
on the task. Each `update()` is one BC step (a fraction `replay_ratio` of the batch replayed once
there are previous tasks) followed by one generator step on a batch of windows of the current
task mixed, at the same ratio, with generated windows of previous tasks (the generator's own
replay). At `end_task(i)` a replay pool is generated once (`pool_windows_per_task` windows per
task 0..i, with the generator as it is then) and labelled with the learner as it is then (the
"previous learner"; labels are computed once, so no copy of its weights is kept); that pool is
the replay of task i + 1 for the learner (its states and labels) and for the generator (its
windows). Replay rows are drawn uniformly from the pool, which holds the same number of rows of
every previous task.

t-DGR (`tdgr`). As DGR, with the generator also conditioned on the trajectory timestep of the
window's first state (a sinusoidal embedding, `corl_bench.nn.unet.SinusoidalPosEmb`, concatenated with the
task vector before the U-Net's condition MLP). The pool's windows start at timesteps spread
evenly over 0..(longest episode - gen_horizon), so every part of the task's trajectories is
replayed (t-DGR generates one window per start time). Replay ratio 0.9.

CRIL (`cril`). A diffusion model of start states (windows of one state: `TemporalUnet` with one
level) and a dynamics model (an MLP of [s | a | task condition] -> s' - s, in normalized units),
both conditioned on the task and both trained continually with their own replay. At
`end_task(i)`, for every task 0..i, `rollouts_per_task` start states are generated and the
learner is rolled through the dynamics model for `rollout_horizon` steps (states clipped to the
task's normalized data range); the (s, a) pairs are the learner's replay, the (s, a, s') triples
the dynamics model's, the start states the generator's. Replay ratio 0.85.

Generation cost: nothing is sampled during training steps; each `end_task` samples the pool in
chunks of `GENERATION_CHUNK` windows (DGR/t-DGR: (i + 1) * pool_windows_per_task windows with
`gen_sampling_steps` denoising steps each; CRIL: (i + 1) * rollouts_per_task start states plus
rollout_horizon batched learner and dynamics forwards per task).

Deliberate deviations from t-DGR's code:
- The replay ratio is exact per batch (`replay_rows = round(replay_ratio * batch_size)`); t-DGR
  appends ratio / (1 - ratio) times the dataset size of generated rows to the dataset, which
  gives the same fraction in expectation. The pool is smaller (a diversity budget, not the
  ratio) and is regenerated after every task.
- One generator step per learner step inside the task's own budget (t-DGR trains the generator
  for 10k steps per task plus a 50k-step warm-up on the first task, in a thread beside the
  learner's 250-300 epochs).
- The diffusion loss is CoD's MSE on epsilon (t-DGR: L1); the cosine schedule with
  `gen_diffusion_steps` steps (t-DGR: 1000) and DDIM sampling by default (t-DGR: ancestral DDPM;
  `gen_sampler="ddpm"` samples that way). States are normalized per task.
- CRIL's generator is a one-level temporal U-Net over single states (t-DGR's CRIL: an MLP noise
  network), its dynamics model predicts the normalized state difference, and rolled-out states
  are clipped to the task's data range (model rollouts otherwise drift out of it).
- The BC learner's own deviations (per-task action normalization, condition vectors) apply.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import Batch, ReplayPlugin

from .bc import MLP, BCLearner, BCPlugin
from .state_generator import StateGenerator

GENERATION_CHUNK = 512  # windows per sampling call when a pool is generated


def _seed_list(seed: int, salt: int, n: int) -> list[int]:
    return [int(s) for s in np.random.SeedSequence([seed, salt]).generate_state(n)]


# --------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class GenerativeReplayConfig:
    """A diffusion generator of previous tasks' states (the settings DGR, t-DGR and CRIL share)."""

    replay_ratio: float = doc_field(0.85, "Fraction of each learner (and generator) batch that is replay once "
                                          "there are previous tasks.")
    gen_dim: int = doc_field(32, "Generator U-Net base width (corl_bench.nn.unet.TemporalUnet dim).")
    gen_dim_mults: tuple[int, ...] = doc_field((1,), "Generator U-Net width multipliers per level (cpu: one "
                                                    "level, no temporal downsampling).")
    gen_diffusion_steps: int = doc_field(100, "Diffusion steps K of the generator (cosine schedule).")
    gen_sampler: str = doc_field("ddim", "Generator sampler: ddim (strided grid) or ddpm (all K steps).")
    gen_sampling_steps: int = doc_field(10, "DDIM steps per generated sample.")
    gen_eta: float = doc_field(1.0, "DDIM eta of the generator (0 deterministic).")
    gen_lr: float = doc_field(3e-4, "Adam learning rate of the generator.")
    gen_batch_size: int = doc_field(32, "Windows per generator step.")
    gen_ema_decay: float = doc_field(0.995, "EMA decay of the generator weights that generate.")
    gen_ema_start: int = doc_field(500, "Generator steps during which the EMA copies the live weights.")
    gen_clip: bool = doc_field(True, "Clip generated x0 estimates to the task's normalized data range.")

    def __post_init__(self) -> None:
        if not 0 <= self.replay_ratio < 1:
            raise ValueError(f"replay_ratio must be in [0, 1), got {self.replay_ratio}")
        if self.gen_sampler not in ("ddim", "ddpm"):
            raise ValueError(f"gen_sampler must be ddim or ddpm, got {self.gen_sampler!r}")
        if not 1 <= self.gen_sampling_steps <= self.gen_diffusion_steps:
            raise ValueError("gen_sampling_steps must be in [1, gen_diffusion_steps]")
        if self.gen_batch_size < 1 or not self.gen_dim_mults:
            raise ValueError("gen_batch_size must be >= 1 and gen_dim_mults non-empty")


@dataclass(frozen=True)
class DGRConfig(GenerativeReplayConfig):
    """DGR: a diffusion model over windows of states replays previous tasks."""

    gen_horizon: int = doc_field(8, "States per generated window (t-DGR: 16).")
    pool_windows_per_task: int = doc_field(256, "Windows of each previous task generated at the end of a task.")
    time_conditioned: bool = doc_field(False, "Condition the generator on the window's first timestep (t-DGR).")
    time_embed_dim: int = doc_field(16, "Width of the sinusoidal timestep embedding (time_conditioned only).")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.gen_horizon < 1 or self.pool_windows_per_task < 1:
            raise ValueError("gen_horizon and pool_windows_per_task must be >= 1")
        if self.time_conditioned and (self.time_embed_dim < 2 or self.time_embed_dim % 2):
            raise ValueError("time_embed_dim must be even and >= 2")


@dataclass(frozen=True)
class TDGRConfig(DGRConfig):
    """t-DGR: DGR with the generator conditioned on the trajectory timestep; replay ratio 0.9."""

    replay_ratio: float = doc_field(0.9, "Fraction of each learner (and generator) batch that is replay once "
                                         "there are previous tasks.")
    time_conditioned: bool = doc_field(True, "Condition the generator on the window's first timestep (t-DGR).")


@dataclass(frozen=True)
class CRILConfig(GenerativeReplayConfig):
    """CRIL: generated start states rolled through a learned dynamics model with the previous learner."""

    gen_dim_mults: tuple[int, ...] = doc_field((1,), "Start-state generator U-Net width multipliers (one "
                                                     "level: windows of one state).")
    dyn_hidden_sizes: tuple[int, ...] = doc_field((256, 256), "Widths of the dynamics MLP's hidden layers.")
    dyn_lr: float = doc_field(1e-3, "Adam learning rate of the dynamics model.")
    dyn_batch_size: int = doc_field(64, "Transitions per dynamics step.")
    rollout_horizon: int = doc_field(200, "Steps of each replay rollout through the dynamics model (paper 200; "
                                          "cpu preset 50).")
    rollouts_per_task: int = doc_field(32, "Replay rollouts (generated start states) per previous task.")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rollout_horizon < 1 or self.rollouts_per_task < 1 or self.dyn_batch_size < 1:
            raise ValueError("rollout_horizon, rollouts_per_task and dyn_batch_size must be >= 1")
        if len(self.gen_dim_mults) != 1:
            raise ValueError("CRIL's start-state generator sees windows of one state: gen_dim_mults needs one level")


# -------------------------------------------------------------------------------------- learner
class GenerativeReplayPlugin(ReplayPlugin, BCPlugin):
    """What DGR, t-DGR and CRIL share, as a plugin of the BC learner: a state generator trained
    beside the learner (one step after each learner step), a replay pool of labelled generated
    states (previous tasks only) mixed into the BC batches, and the generator's own replay pool.
    Subclasses say what the generator sees (`generator_windows`) and how the pools are made
    (`build_pools`)."""

    Config = GenerativeReplayConfig
    models_why = "it labels its generated states with the BC policy's actions"
    log_keys = ("gen_loss",)
    gen_horizon: int = 1

    def _previous_rows(self, pool_task: np.ndarray, n: int) -> np.ndarray:
        """`n` pool rows drawn uniformly among those of tasks before the current one."""
        prev = np.flatnonzero(pool_task < self.learner.task)
        return prev[self.learner.np_rng.integers(0, len(prev), size=n)]

    def __init__(self, learner: BCLearner) -> None:
        super().__init__(learner)
        c = self.config
        d, a, n = self.learner.info.obs_dim, self.learner.info.act_dim, self.learner.info.num_tasks
        init_seed, train_seed, sample_seed = _seed_list(self.learner.seed, 17, 3)
        self.generator = StateGenerator(
            d, self.learner.info.cond_dim, horizon=self.gen_horizon, dim=c.gen_dim, dim_mults=tuple(c.gen_dim_mults),
            diffusion_steps=c.gen_diffusion_steps, time_embed_dim=self.time_embed_dim(),
            ema_decay=c.gen_ema_decay, ema_start=c.gen_ema_start, init_seed=init_seed, device=self.learner.torch_device)
        self.gen_optimizer = torch.optim.Adam(self.generator.parameters(), lr=c.gen_lr)
        self.gen_train_gen = torch.Generator(device=self.learner.torch_device).manual_seed(train_seed)
        self.gen_sample_gen = torch.Generator(device=self.learner.torch_device).manual_seed(sample_seed)
        # normalized data range of each task's states (generator clipping, rollout clipping)
        self.state_low = np.full((n, d), -np.inf, np.float32)
        self.state_high = np.full((n, d), np.inf, np.float32)
        self.max_episode_length = np.zeros(n, np.int64)
        # the learner's replay: normalized states, the previous learner's normalized actions, task
        self.replay_obs = np.zeros((0, d), np.float32)
        self.replay_act = np.zeros((0, a), np.float32)
        self.replay_task = np.zeros(0, np.int64)
        # the generator's replay: generated windows, their task and first timestep
        self.gen_pool = np.zeros((0, self.gen_horizon, d), np.float32)
        self.gen_pool_task = np.zeros(0, np.int64)
        self.gen_pool_time = np.zeros(0, np.int64)
        self.last_replay_tasks = np.zeros(0, np.int64)
        self.last_gen_batch_tasks = np.zeros(0, np.int64)

    # --------------------------------------------------------------- what subclasses choose
    def time_embed_dim(self) -> int:
        return 0

    def generator_windows(self, data: OfflineDataset, n: int) -> tuple[np.ndarray, np.ndarray]:
        """`n` raw state windows [n, gen_horizon, d] of the current task and their first timesteps."""
        raise NotImplementedError

    def build_pools(self, i: int) -> None:
        """Regenerate the replay pools for tasks 0..i at the end of task i."""
        raise NotImplementedError

    # ---------------------------------------------------------------------------- helpers
    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), device=self.learner.torch_device)

    def _replay_count(self, batch: int, pool_tasks: np.ndarray) -> int:
        if len(pool_tasks) == 0 or not np.any(pool_tasks < self.learner.task):
            return 0
        return int(min(batch, round(self.config.replay_ratio * batch)))

    def generate_normalized(self, task: int, n: int, timesteps: np.ndarray | None = None) -> np.ndarray:
        """`n` generated windows [n, gen_horizon, d] of task `task`, in its normalized units."""
        c = self.config
        out = []
        for s in range(0, n, GENERATION_CHUNK):
            m = min(GENERATION_CHUNK, n - s)
            rows = np.full(m, task, np.int64)
            t = None if timesteps is None else self._tensor(np.asarray(timesteps[s:s + m], np.int64))
            cond = self.generator.condition(self.learner.conditions[self._tensor(rows)], t)
            bounds = {}
            if c.gen_clip and np.isfinite(self.state_low[task]).all():
                bounds = {"low": self._tensor(self.state_low[rows]), "high": self._tensor(self.state_high[rows])}
            x = self.generator.sample(cond, self.gen_sample_gen, sampler=c.gen_sampler, steps=c.gen_sampling_steps,
                                      eta=c.gen_eta, **bounds)
            out.append(x.float().cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, self.gen_horizon, self.learner.info.obs_dim), np.float32)

    def generate_states(self, task: int, n: int, timesteps: np.ndarray | None = None) -> np.ndarray:
        """`n` generated windows [n, gen_horizon, d] of task `task` in raw (unnormalized) units."""
        x = self.generate_normalized(task, n, timesteps)
        nz = self.learner.normalizers.get(task)
        return (x * nz.obs_std + nz.obs_mean).astype(np.float32)

    def label(self, states: np.ndarray, task: int) -> np.ndarray:
        """The learner's normalized actions for normalized states [n, d] of task `task`."""
        if len(states) == 0:
            return np.zeros((0, self.learner.info.act_dim), np.float32)
        t = self._tensor(np.full(len(states), task, np.int64))
        return self.learner.predict_normalized(self._tensor(states.astype(np.float32)), t).cpu().numpy()

    # ------------------------------------------------------------------------ BC hooks
    def replay_rows(self) -> int:
        return self._replay_count(self.config.batch_size, self.replay_task)

    def replay_batches(self, n: int) -> list[Batch]:
        idx = self._previous_rows(self.replay_task, n)
        self.last_replay_tasks = self.replay_task[idx]
        return [Batch(self._tensor(self.replay_obs[idx]), self._tensor(self.replay_act[idx]),
                      self._tensor(self.replay_task[idx]))]

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        self.last_replay_tasks = np.zeros(0, np.int64)
        norm = self.learner.normalizers.get(i)
        self.state_low[i] = (data.observations.min(0) - norm.obs_mean) / norm.obs_std
        self.state_high[i] = (data.observations.max(0) - norm.obs_mean) / norm.obs_std
        self.max_episode_length[i] = int(data.episode_index["length"].max())

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        self.build_pools(i)

    def before_update(self) -> None:
        self.last_replay_tasks = np.zeros(0, np.int64)

    def after_step(self) -> dict[str, float]:
        """After the learner's step: one step of each replay model, and the step's replayed rows."""
        return {**self.train_models(), "replay_rows": float(len(self.last_replay_tasks))}

    def train_models(self) -> dict[str, float]:
        """One step of each replay model (here the generator); returns their logs."""
        return {"gen_loss": self.generator_step()}

    def generator_step(self) -> float:
        c = self.config
        b = c.gen_batch_size
        n_rep = self._replay_count(b, self.gen_pool_task)
        parts_x, parts_task, parts_time = [], [], []
        if n_rep < b:
            raw, t0 = self.generator_windows(self.learner.data[self.learner.task], b - n_rep)
            rows = np.full(len(raw), self.learner.task, np.int64)
            parts_x.append(self.learner.normalizers.normalize_obs(raw, rows))
            parts_task.append(rows)
            parts_time.append(np.asarray(t0, np.int64))
        if n_rep:
            idx = self._previous_rows(self.gen_pool_task, n_rep)
            parts_x.append(self.gen_pool[idx])
            parts_task.append(self.gen_pool_task[idx])
            parts_time.append(self.gen_pool_time[idx])
        tasks = np.concatenate(parts_task)
        self.last_gen_batch_tasks = tasks
        x0 = self._tensor(np.concatenate(parts_x).astype(np.float32))
        times = self._tensor(np.concatenate(parts_time))
        cond = self.generator.condition(self.learner.conditions[self._tensor(tasks)], times)
        self.gen_optimizer.zero_grad(set_to_none=True)
        loss = self.generator.loss(x0, cond, self.gen_train_gen)
        loss.backward()
        self.gen_optimizer.step()
        self.generator.after_step()
        return float(loss.detach())

    # ---------------------------------------------------------------------- checkpoints
    def extra_state(self) -> dict[str, Any]:
        return {
            "generator": self.generator.state_dict(),
            "gen_optimizer": copy.deepcopy(self.gen_optimizer.state_dict()),
            "gen_train_gen": self.gen_train_gen.get_state().clone(),
            "gen_sample_gen": self.gen_sample_gen.get_state().clone(),
            "state_low": self.state_low.copy(), "state_high": self.state_high.copy(),
            "max_episode_length": self.max_episode_length.copy(),
            "replay_obs": self.replay_obs.copy(), "replay_act": self.replay_act.copy(),
            "replay_task": self.replay_task.copy(),
            "gen_pool": self.gen_pool.copy(), "gen_pool_task": self.gen_pool_task.copy(),
            "gen_pool_time": self.gen_pool_time.copy(),
        }

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.generator.load_state_dict(state["generator"])
        self.gen_optimizer.load_state_dict(copy.deepcopy(state["gen_optimizer"]))
        self.gen_train_gen.set_state(state["gen_train_gen"].clone())
        self.gen_sample_gen.set_state(state["gen_sample_gen"].clone())
        for k in ("state_low", "state_high", "replay_obs", "replay_act", "gen_pool"):
            setattr(self, k, np.asarray(state[k], np.float32).copy())
        for k in ("max_episode_length", "replay_task", "gen_pool_task", "gen_pool_time"):
            setattr(self, k, np.asarray(state[k], np.int64).copy())

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.generator.parameters())


# ------------------------------------------------------------------------------------ DGR, t-DGR
class DGRPlugin(GenerativeReplayPlugin):
    """Deep generative replay: a task-conditioned diffusion model of state windows, labelled by the
    previous learner."""

    name = "dgr"
    Config = DGRConfig

    def __init__(self, learner: BCLearner) -> None:
        self.gen_horizon = int(learner.config.gen_horizon)
        super().__init__(learner)

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        out["smoke"] = {"gen_horizon": 4, "gen_dim": 8, "gen_dim_mults": (1,),
                        "gen_diffusion_steps": 2, "gen_sampling_steps": 2, "gen_batch_size": 8,
                        "gen_ema_start": 0, "pool_windows_per_task": 8, "time_embed_dim": 4}
        out["paper"] = {"gen_horizon": 16, "gen_dim": 128, "gen_dim_mults": (1, 2, 4, 8),
                        "gen_diffusion_steps": 1000, "gen_sampler": "ddpm", "gen_lr": 1e-4,
                        "gen_ema_start": 2000, "pool_windows_per_task": 1024}
        return out

    def time_embed_dim(self) -> int:
        return int(self.config.time_embed_dim) if self.config.time_conditioned else 0

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        data.window_starts(self.gen_horizon)  # fails early when no episode is gen_horizon steps long
        super().on_begin_task(i, data)

    def generator_windows(self, data: OfflineDataset, n: int) -> tuple[np.ndarray, np.ndarray]:
        s = data.sample_sequences(n, self.gen_horizon, self.learner.np_rng)
        return s["observations"], s["timesteps"][:, 0]

    def pool_timesteps(self, task: int, n: int) -> np.ndarray:
        """First timesteps of the pool's windows of `task`: evenly spaced from 0 to the last start
        time of its longest episode (every start time once n exceeds that)."""
        last_start = max(int(self.max_episode_length[task]) - self.gen_horizon, 0)
        return np.rint(np.linspace(0, last_start, n)).astype(np.int64)

    def build_pools(self, i: int) -> None:
        n = self.config.pool_windows_per_task
        windows, tasks, times, labels = [], [], [], []
        for k in range(i + 1):
            t0 = self.pool_timesteps(k, n)
            w = self.generate_normalized(k, n, t0 if self.config.time_conditioned else None)
            windows.append(w)
            tasks.append(np.full(n, k, np.int64))
            times.append(t0)
            labels.append(self.label(w.reshape(-1, w.shape[-1]), k))
        self.gen_pool = np.concatenate(windows).astype(np.float32)
        self.gen_pool_task = np.concatenate(tasks)
        self.gen_pool_time = np.concatenate(times)
        self.replay_obs = self.gen_pool.reshape(-1, self.learner.info.obs_dim).copy()
        self.replay_act = np.concatenate(labels).astype(np.float32)
        self.replay_task = np.repeat(self.gen_pool_task, self.gen_horizon)


class TDGRPlugin(DGRPlugin):
    """t-DGR: DGR whose generator is conditioned on the trajectory timestep."""

    name = "tdgr"
    Config = TDGRConfig


# ----------------------------------------------------------------------------------------- CRIL
class CRILPlugin(GenerativeReplayPlugin):
    """Generated start states rolled out by the previous learner through a learned dynamics model."""

    name = "cril"
    Config = CRILConfig
    gen_horizon = 1
    log_keys = ("dyn_loss",)

    def __init__(self, learner: BCLearner) -> None:
        super().__init__(learner)
        c = self.config
        d, a = self.learner.info.obs_dim, self.learner.info.act_dim
        (dyn_seed,) = _seed_list(self.learner.seed, 23, 1)
        gen = torch.Generator().manual_seed(dyn_seed)
        with torch.device("cpu"):  # initialized on the CPU from its seed, then moved
            mlp = MLP(d + a + self.learner.info.cond_dim, d, tuple(c.dyn_hidden_sizes), "relu", False, gen)
        self.dynamics = mlp.to(self.learner.torch_device)
        self.dyn_optimizer = torch.optim.Adam(self.dynamics.parameters(), lr=c.dyn_lr)
        # the dynamics model's replay is the learner's (s, a) pool plus the next state of each row
        self.replay_next = np.zeros((0, d), np.float32)
        self.last_dyn_batch_tasks = np.zeros(0, np.int64)
        self._has_next: dict[int, np.ndarray] = {}

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        out["smoke"] = {"gen_dim": 8, "gen_diffusion_steps": 2, "gen_sampling_steps": 2,
                        "gen_batch_size": 8, "gen_ema_start": 0, "dyn_hidden_sizes": (32,), "dyn_batch_size": 16,
                        "rollout_horizon": 5, "rollouts_per_task": 4}
        out["cpu"] = {"rollout_horizon": 50}
        out["paper"] = {"gen_dim": 128, "gen_diffusion_steps": 1000, "gen_sampler": "ddpm",
                        "gen_lr": 1e-4, "gen_ema_start": 2000, "dyn_hidden_sizes": (512, 512, 512, 512),
                        "dyn_lr": 1e-4, "dyn_batch_size": 32, "rollouts_per_task": 64}
        return out

    # ------------------------------------------------------------------ start states
    def generator_windows(self, data: OfflineDataset, n: int) -> tuple[np.ndarray, np.ndarray]:
        starts = data.episode_index["start"]
        rows = starts[self.learner.np_rng.integers(0, len(starts), size=n)]
        return data.observations[rows][:, None, :], np.zeros(n, np.int64)

    # ---------------------------------------------------------------------- dynamics
    def dynamics_input(self, obs: torch.Tensor, act: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, act, self.learner.conditions[task]], dim=-1)

    def predict_next_normalized(self, obs: torch.Tensor, act: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """s' (normalized) = s + dynamics([s | a | condition]) for normalized s, a."""
        return obs + self.dynamics(self.dynamics_input(obs, act, task))

    @torch.no_grad()
    def predict_next(self, observations: np.ndarray, actions: np.ndarray, task: int) -> np.ndarray:
        """Raw next states predicted for raw states and actions of task `task`."""
        b = self.learner.make_batch(observations, actions, task)
        nxt = self.predict_next_normalized(b.obs, b.act, b.task).cpu().numpy()
        nz = self.learner.normalizers.get(task)
        return (nxt * nz.obs_std + nz.obs_mean).astype(np.float32)

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        super().on_begin_task(i, data)
        self._attach(i, data)

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        self._attach(i, data)

    def _attach(self, i: int, data: OfflineDataset) -> None:
        """Rows whose s' is known (an episode's last row only with a stored final observation)."""
        ok = np.ones(data.num_transitions, bool)
        if "final_observations" not in data.episode_index:
            ep = data.episode_index
            ok[ep["start"] + ep["length"] - 1] = False
        self._has_next = {i: ok}

    def train_models(self) -> dict[str, float]:
        logs = super().train_models()
        logs["dyn_loss"] = self.dynamics_step()
        return logs

    def dynamics_step(self) -> float:
        c = self.config
        b = c.dyn_batch_size
        n_rep = self._replay_count(b, self.replay_task)
        obs, act, nxt, tasks = [], [], [], []
        if n_rep < b:
            s = self.learner.data[self.learner.task].sample_transitions(b - n_rep, self.learner.np_rng)
            keep = self._has_next[self.learner.task][s["rows"]]
            rows = np.full(int(keep.sum()), self.learner.task, np.int64)
            obs.append(self.learner.normalizers.normalize_obs(s["observations"][keep], rows))
            nxt.append(self.learner.normalizers.normalize_obs(s["next_observations"][keep], rows))
            act.append(self.learner.normalizers.normalize_act(s["actions"][keep], rows))
            tasks.append(rows)
        if n_rep:
            idx = self._previous_rows(self.replay_task, n_rep)
            obs.append(self.replay_obs[idx])
            act.append(self.replay_act[idx])
            nxt.append(self.replay_next[idx])
            tasks.append(self.replay_task[idx])
        self.last_dyn_batch_tasks = np.concatenate(tasks)
        t = self._tensor(self.last_dyn_batch_tasks)
        if len(t) == 0:
            return 0.0
        o, a, n = (self._tensor(np.concatenate(x).astype(np.float32)) for x in (obs, act, nxt))
        self.dyn_optimizer.zero_grad(set_to_none=True)
        loss = F.mse_loss(self.predict_next_normalized(o, a, t), n)
        loss.backward()
        self.dyn_optimizer.step()
        return float(loss.detach())

    # -------------------------------------------------------------------------- pools
    @torch.no_grad()
    def rollout(self, task: int, start: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Roll the learner through the dynamics model from normalized start states [n, d]:
        states [n, H, d], actions [n, H, a], next states [n, H, d] (normalized)."""
        h = self.config.rollout_horizon
        rows = np.full(len(start), task, np.int64)
        t = self._tensor(rows)
        low, high = self._tensor(self.state_low[rows]), self._tensor(self.state_high[rows])
        s = self._tensor(start.astype(np.float32))
        states, actions, nexts = [], [], []
        for _ in range(h):
            a = self.learner.predict_normalized(s, t)
            s_next = torch.maximum(torch.minimum(self.predict_next_normalized(s, a, t), high), low)
            states.append(s)
            actions.append(a)
            nexts.append(s_next)
            s = s_next
        s_all, a_all, n_all = (torch.stack(x, 1).cpu().numpy() for x in (states, actions, nexts))
        return s_all, a_all, n_all

    def build_pools(self, i: int) -> None:
        n = self.config.rollouts_per_task
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("s", "a", "n", "task", "start")}
        for k in range(i + 1):
            start = self.generate_normalized(k, n)[:, 0, :]
            s, a, nxt = self.rollout(k, start)
            parts["s"].append(s.reshape(-1, s.shape[-1]))
            parts["a"].append(a.reshape(-1, a.shape[-1]))
            parts["n"].append(nxt.reshape(-1, nxt.shape[-1]))
            parts["task"].append(np.full(s.shape[0] * s.shape[1], k, np.int64))
            parts["start"].append(start)
        self.replay_obs = np.concatenate(parts["s"]).astype(np.float32)
        self.replay_act = np.concatenate(parts["a"]).astype(np.float32)
        self.replay_task = np.concatenate(parts["task"])
        self.replay_next = np.concatenate(parts["n"]).astype(np.float32)
        self.gen_pool = np.concatenate(parts["start"])[:, None, :].astype(np.float32)
        self.gen_pool_task = np.repeat(np.arange(i + 1, dtype=np.int64), n)
        self.gen_pool_time = np.zeros(len(self.gen_pool_task), np.int64)

    # ---------------------------------------------------------------------- checkpoints
    def extra_state(self) -> dict[str, Any]:
        out = super().extra_state()
        out.update({"dynamics": {k: v.detach().clone() for k, v in self.dynamics.state_dict().items()},
                    "dyn_optimizer": copy.deepcopy(self.dyn_optimizer.state_dict()),
                    "replay_next": self.replay_next.copy()})
        return out

    def load_extra_state(self, state: dict[str, Any]) -> None:
        super().load_extra_state(state)
        self.dynamics.load_state_dict(state["dynamics"])
        self.dyn_optimizer.load_state_dict(copy.deepcopy(state["dyn_optimizer"]))
        self.replay_next = np.asarray(state["replay_next"], np.float32).copy()

    def num_parameters(self) -> int:
        return super().num_parameters() + sum(p.numel() for p in self.dynamics.parameters())

