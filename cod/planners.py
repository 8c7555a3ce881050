"""Diffusion planners compared with CoD: Decision Diffuser without rehearsal, and MTDiff.

Papers:
- Decision Diffuser: Ajay, Du, Gupta, Tenenbaum, Jaakkola, Agrawal, "Is Conditional Generative
  Modeling all you need for Decision-Making?", ICLR 2023. Reference implementation:
  github.com/anuragajay/decision-diffuser.
- MTDiff: He, Bai, Xu, Yang, Zhang, Wang, Zhao, Li, "Diffusion Model is an Effective Planner and
  Data Synthesizer for Multi-Task Reinforcement Learning", NeurIPS 2023. Reference
  implementation: github.com/tinnerhrhe/MTDiff.
Both appear in the Continual Diffuser paper (Hu et al. 2024) as "DD-w/o rehearsal" and "MTDIFF".
Written for this project from the papers; no code was copied.

Both are the CoD agent (`cod.agent.CoD`; MTDiff on its multitask variant,
`cod.variants.CoDMultitask`) with a different network input and condition: the
U-Net (`corl_bench.nn.unet.TemporalUnet`), the diffusion process, DDIM/DDPM sampling, classifier-free
guidance, inpainting of the observed first state, EMA, per-task normalizers, x0 clipping to the
task's data range and the optional rehearsal (the core's rehearsal plugin) are CoD's own. Each
uses the planner's public hooks (documented in `cod.agent.CoD`): `network_widths` (CoD's
constructor builds the U-Net with the right input and condition widths), `training_batch` and
`eval_condition` (MTDiff's prompts),
`diffused`, `x0_bounds`, `plan_actions` and `auxiliary_step` (DD's states-only windows and its
inverse dynamics, trained on the windows of each step).

DecisionDiffuser (`dd-norehearsal`). Diffusion over windows of *states only* [s_t..s_{t+H-1}],
conditioned on the return-to-go of the window start (CoD-RCR's condition: divided by the largest
|return-to-go| of the task's data; at evaluation `return_target` times the best episode return),
condition dropout and classifier-free guidance `w`. An inverse dynamics MLP (s_t, s_{t+1}) -> a_t
(normalized units) is trained on every consecutive pair of the same windows, one Adam step per
update beside the diffusion step. `act` samples a plan from the observation and returns
`inverse_dynamics(s_0, s_1)`. Trained on each task in turn with no rehearsal (the paper's
"DD-w/o rehearsal"; `--set rehearsal=true` adds CoD's rehearsal).

MTDiff (`mtdiff`). Diffusion over [obs | act] windows trained on all tasks at once
(`trains_jointly`), conditioned on a task *prompt* instead of the task vector: a few short
segments of the task's best (highest-return) episodes, normalized with the task's normalizer and
flattened, embedded by the U-Net's condition MLP; with `condition="return"` (default) the scaled
return-to-go is appended, as MTDiff conditions on both. Each task has `prompts_per_task` prompts
(`prompt_segments` segments of `prompt_length` steps, cut from its `prompt_episodes` best
episodes); each training row gets a random prompt of its task, evaluation uses the task's first
prompt. The first action of the plan is executed.

Deliberate deviations:
- Both use CoD's temporal U-Net; MTDiff's backbone is a transformer that takes prompt tokens
  (here the prompt is flattened into the condition MLP's input). DD's own code uses Diffuser's
  U-Net too, with a different embedding width.
- DD's return condition is CoD-RCR's (scaled by the task's largest |return-to-go|, evaluation
  target a fraction of the best episode return), since `act()` sees no rewards. DD has no task
  input; a row's task still picks its normalizer and its return scale.
- DD: the inverse dynamics model is not averaged (EMA covers the U-Net only) and has its own
  Adam optimizer; the reported `loss` is diffusion + inverse dynamics.
- MTDiff's prompts come from the training data of the task (its best episodes), not from a
  separate set of demonstrations.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from cod.agent import CoD, CoDConfig, DiffuserConfig
from cod.variants import CoDMultitask
from corl_bench.algorithms import StreamInfo
from corl_bench.config import doc_field
from corl_bench.learner import OWN_WAY_REFUSAL
from corl_bench.nn.mlp import MLP

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset
    from corl_bench.tasks import TaskSpec


# Smoke planners act once per env step of every evaluation: one U-Net level and a one-step
# diffusion (K = 1: alpha_bar 1e-3, one denoising pass from pure noise). `corl_bench.nn.diffusion.ddim_grid`
# starts at K - K // n, so a coarse grid over a small K would start far from pure noise
# (K = 20, n = 2: t = 10, alpha_bar 0.42; n = 1: t = 0 only, alpha_bar 0.99).
SMOKE_PLANNER: dict[str, Any] = {"dim_mults": (1,), "horizon": 4, "diffusion_steps": 1, "sampling_steps": 1}


def _planner_presets(**fixed: Any) -> dict[str, dict[str, Any]]:
    """CoD's smoke / cpu / paper presets (field values over the defaults) with `fixed` fields set."""
    base = CoD.learner_presets()
    return {name: {**base[name], **fixed} for name in ("smoke", "cpu", "paper")}


# ----------------------------------------------------------------------------- Decision Diffuser
@dataclass(frozen=True)
class DecisionDiffuserConfig(CoDConfig):
    """Decision Diffuser: states-only diffusion conditioned on returns, plus inverse dynamics."""

    rehearsal: bool = doc_field(False, "experience rehearsal as in CoD (off: the paper's DD-w/o rehearsal)")
    condition: str = doc_field("return", "always 'return': the scaled return-to-go of the window start")
    inv_hidden_sizes: tuple[int, ...] = doc_field((256, 256), "widths of the inverse dynamics MLP's hidden layers")
    inv_lr: float = doc_field(3e-4, "Adam learning rate of the inverse dynamics model")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.condition != "return":
            raise ValueError("the Decision Diffuser is conditioned on returns (condition='return')")
        if self.horizon < 2:
            raise ValueError("the inverse dynamics model needs windows of at least 2 states (horizon >= 2)")
        if self.actions_per_plan >= self.horizon:
            raise ValueError(f"actions_per_plan must be below horizon={self.horizon}: action j needs planned "
                             "states j and j+1")


class DecisionDiffuser(CoD):
    """Decision Diffuser trained on each task in turn (DD-w/o rehearsal)."""

    Config = DecisionDiffuserConfig
    refusal_reason = OWN_WAY_REFUSAL  # a second network (inverse dynamics) beside the U-Net: no plugin sees it yet

    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        out = _planner_presets(rehearsal=False, condition="return")
        out["smoke"].update(inv_hidden_sizes=(32,), **SMOKE_PLANNER)
        out["cpu"].update(inv_hidden_sizes=(128, 128), inv_lr=1e-3)
        return out

    def __init__(self, info: StreamInfo, config: DecisionDiffuserConfig | None = None, *, device: str = "cpu",
                 seed: int = 0) -> None:
        super().__init__(info, config, device=device, seed=seed)
        (inv_seed,) = np.random.SeedSequence([seed, 31]).generate_state(1)
        gen = torch.Generator().manual_seed(int(inv_seed))
        with torch.device("cpu"):  # initialized on the CPU from its seed, then moved
            mlp = MLP(2 * self.obs_dim, self.act_dim, tuple(self.config.inv_hidden_sizes), "relu", False, gen)
        self.inverse_dynamics = mlp.to(self.torch_device)
        self.inv_optimizer = torch.optim.Adam(self.inverse_dynamics.parameters(), lr=self.config.inv_lr)

    def network_widths(self) -> tuple[int, int, int, int]:
        """States only (every channel inpaintable, no action channels), a scalar return condition."""
        return self.obs_dim, self.obs_dim, 0, 1

    def num_parameters(self) -> int:
        return super().num_parameters() + sum(p.numel() for p in self.inverse_dynamics.parameters())

    # ------------------------------------------------------------------ training
    def diffused(self, windows: torch.Tensor) -> torch.Tensor:
        """The states of the window: DD diffuses no actions."""
        return windows[..., : self.obs_dim].contiguous()

    def inverse_dynamics_loss(self, windows: torch.Tensor) -> torch.Tensor:
        """MSE of a_t predicted from (s_t, s_{t+1}) over every consecutive pair of normalized
        [obs | act] windows [B, H, obs + act]."""
        o = self.obs_dim
        pairs = torch.cat([windows[:, :-1, :o], windows[:, 1:, :o]], dim=-1).reshape(-1, 2 * o)
        target = windows[:, :-1, o:].reshape(-1, self.act_dim)
        return F.mse_loss(self.inverse_dynamics(pairs), target)

    def auxiliary_step(self, windows: list[torch.Tensor], logs: dict[str, float]) -> dict[str, float]:
        """One Adam step of the inverse dynamics on every consecutive pair of the step's windows."""
        self.inv_optimizer.zero_grad(set_to_none=True)
        inv_loss = self.inverse_dynamics_loss(torch.cat(windows))
        inv_loss.backward()
        self.inv_optimizer.step()
        logs["diffusion_loss"] = logs["loss"]
        logs["inv_loss"] = float(inv_loss.detach())
        logs["loss"] = logs["diffusion_loss"] + logs["inv_loss"]
        return logs

    # ------------------------------------------------------------------ acting
    def x0_bounds(self, ti: np.ndarray) -> dict[str, torch.Tensor]:
        return {k: v[:, : self.obs_dim].contiguous() for k, v in super().x0_bounds(ti).items()}

    @torch.no_grad()
    def predict_actions_normalized(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """Inverse dynamics on normalized states [B, obs] -> normalized actions [B, act]."""
        return self.inverse_dynamics(torch.cat([s, s_next], dim=-1))

    def plan_actions(self, plan: torch.Tensor, k: int) -> torch.Tensor:
        """The plan holds states only: action j comes from inverse dynamics on (s_j, s_j+1)."""
        s = plan.float()
        b = s.shape[0]
        acts = self.predict_actions_normalized(s[:, :k].reshape(b * k, -1), s[:, 1:k + 1].reshape(b * k, -1))
        return acts.reshape(b, k, -1)

    # ------------------------------------------------------------------ checkpoints
    def own_state(self) -> dict[str, Any]:
        return {**super().own_state(),
                "inverse_dynamics": {k: v.detach().clone() for k, v in self.inverse_dynamics.state_dict().items()},
                "inv_optimizer": copy.deepcopy(self.inv_optimizer.state_dict())}

    def load_own_state(self, state: dict[str, Any]) -> None:
        super().load_own_state(state)
        self.inverse_dynamics.load_state_dict(state["inverse_dynamics"])
        self.inv_optimizer.load_state_dict(copy.deepcopy(state["inv_optimizer"]))


# ----------------------------------------------------------------------------------------- MTDiff
@dataclass(frozen=True)
class MTDiffConfig(DiffuserConfig):
    """MTDiff: a multi-task diffusion planner conditioned on task prompts (trained on all tasks)."""

    condition: str = doc_field("return", "'return': prompt + scaled return-to-go; 'task': the prompt alone")
    prompt_segments: int = doc_field(2, "trajectory segments in one prompt")
    prompt_length: int = doc_field(4, "steps of each prompt segment")
    prompts_per_task: int = doc_field(8, "prompts kept per task (one drawn per training row)")
    prompt_episodes: int = doc_field(10, "the task's highest-return episodes the prompts are cut from")

    def __post_init__(self) -> None:
        super().__post_init__()
        if min(self.prompt_segments, self.prompt_length, self.prompts_per_task, self.prompt_episodes) < 1:
            raise ValueError("prompt_segments, prompt_length, prompts_per_task and prompt_episodes must be >= 1")


class MTDiff(CoDMultitask):
    """Multi-task diffusion planner with task prompts (MTDIFF in the CoD paper)."""

    Config = MTDiffConfig

    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        out = _planner_presets(condition="return")
        out["smoke"].update(**SMOKE_PLANNER, prompt_segments=1, prompt_length=2, prompts_per_task=2, prompt_episodes=2)
        return out

    def __init__(self, info: StreamInfo, config: MTDiffConfig | None = None, *, device: str = "cpu",
                 seed: int = 0) -> None:
        super().__init__(info, config, device=device, seed=seed)
        c = self.config
        self.prompts = np.zeros((self.num_tasks, c.prompts_per_task, self.prompt_dim), np.float32)
        self.has_prompt = np.zeros(self.num_tasks, bool)

    @property
    def prompt_dim(self) -> int:
        """Width of one flattened prompt: segments x length x (obs + act)."""
        c = self.config
        return c.prompt_segments * c.prompt_length * (self.obs_dim + self.act_dim)

    def network_widths(self) -> tuple[int, int, int, int]:
        """CoD's [obs | act] windows; the condition is the prompt (plus the return when conditioned on it)."""
        transition, observed, actions, _ = super().network_widths()
        return transition, observed, actions, self.prompt_dim + (1 if self.config.condition == "return" else 0)

    # ------------------------------------------------------------------ prompts
    def make_prompts(self, i: int, data: OfflineDataset) -> np.ndarray:
        """Task i's prompts [prompts_per_task, prompt_dim]: segments of its best episodes, in its
        normalized units (deterministic in the seed and the task index)."""
        c = self.config
        rng = np.random.default_rng([self.seed, 41, i])
        ep = data.episode_index
        long_enough = np.flatnonzero(ep["length"] >= c.prompt_length)
        if len(long_enough) == 0:
            raise ValueError(f"task {i}: no episode has the {c.prompt_length} steps a prompt segment needs")
        best = long_enough[np.argsort(-ep["return"][long_enough], kind="stable")[: c.prompt_episodes]]
        n = c.prompts_per_task * c.prompt_segments
        chosen = best[rng.integers(0, len(best), size=n)]
        offset = rng.integers(0, ep["length"][chosen] - c.prompt_length + 1)
        rows = (ep["start"][chosen] + offset)[:, None] + np.arange(c.prompt_length)[None, :]
        idx = np.full(n, i, np.int64)
        seg = np.concatenate([self.normalizers.normalize_obs(data.observations[rows], idx),
                              self.normalizers.normalize_act(data.actions[rows], idx)], axis=-1)
        return seg.reshape(c.prompts_per_task, self.prompt_dim).astype(np.float32)

    def begin_task(self, i: int, task: TaskSpec, data: OfflineDataset) -> None:
        super().begin_task(i, task, data)
        if not self.has_prompt[i]:  # after load_state_dict (a resume) the checkpoint's prompts stay
            self.prompts[i] = self.make_prompts(i, data)
            self.has_prompt[i] = True

    def prompt_condition(self, tasks: np.ndarray, cond: torch.Tensor, *, random: bool) -> torch.Tensor:
        """[prompt of each row's task | CoD's condition if return-conditioned]."""
        tasks = np.asarray(tasks, np.int64)  # a task not begun yet has the zero prompt (evaluation before training)
        n = self.config.prompts_per_task
        k = self.np_rng.integers(0, n, size=len(tasks)) if random else np.zeros(len(tasks), int)
        p = torch.from_numpy(np.ascontiguousarray(self.prompts[tasks, k])).to(self.torch_device)
        return torch.cat([p, cond], dim=-1) if self.config.condition == "return" else p

    def training_batch(self, task: int, data: OfflineDataset) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        x0, cond, tasks = super().training_batch(task, data)
        return x0, self.prompt_condition(tasks, cond, random=True), tasks

    def eval_condition(self, ti: np.ndarray) -> torch.Tensor:
        return self.prompt_condition(ti, super().eval_condition(ti), random=False)

    # ------------------------------------------------------------------ checkpoints
    def own_state(self) -> dict[str, Any]:
        return {**super().own_state(), "prompts": self.prompts.copy(), "has_prompt": self.has_prompt.copy()}

    def check_state(self, state: dict[str, Any]) -> None:
        prompts = np.asarray(state["own"]["prompts"])
        if prompts.shape != self.prompts.shape:
            raise ValueError(f"checkpoint prompts have shape {prompts.shape}, this agent {self.prompts.shape}")
        super().check_state(state)

    def load_own_state(self, state: dict[str, Any]) -> None:
        super().load_own_state(state)
        self.prompts = np.asarray(state["prompts"], np.float32).copy()
        self.has_prompt = np.asarray(state["has_prompt"], bool).copy()
