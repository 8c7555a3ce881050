"""Task I/O and seeds: the stream's per-task input and output of a learner (`TaskIO`), its task
bookkeeping and one resume protocol (`TaskBook`), and the one way a run's seed becomes the
learner's independent random streams (`derive_seeds`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from corl_bench.algorithms import (
    StreamInfo,
)
from corl_bench.data.dataset import GaussianNormalizer, TaskNormalizers

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset



def derive_seeds(seed: int, n: int) -> list[int]:
    """`n` independent 32-bit seeds from a run's seed (numpy's `SeedSequence`), one per stream of
    randomness a learner keeps (initialization, training noise, sampling, data order)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


# ------------------------------------------------------------------------------------ task I/O
class TaskIO:
    """Per-task input/output of a stream: normalizers, conditions, action box, data ranges.

    `fit(i, normalizer, data)` at the start of task i; `observations(obs, task_index)` checks
    what `act` receives, `normalize_obs` / `normalize_act` put rows in their task's units, and
    `actions(normalized, task_index)` unnormalizes with each row's task and clips to the action
    box. The data range (each channel of `[obs | act]` in the task's normalized units) is what the
    planner clips its x0 estimates to."""

    def __init__(self, info: StreamInfo) -> None:
        self.num_tasks, self.obs_dim, self.act_dim = info.num_tasks, info.obs_dim, info.act_dim
        self.normalizers = TaskNormalizers(info.num_tasks, info.obs_dim, info.act_dim)
        self.conditions = np.asarray(info.conditions, np.float32)
        self.action_low = np.asarray(info.action_low, np.float32)
        self.action_high = np.asarray(info.action_high, np.float32)
        width = info.obs_dim + info.act_dim
        self.data_low = np.full((info.num_tasks, width), -np.inf, np.float32)
        self.data_high = np.full((info.num_tasks, width), np.inf, np.float32)

    def check_data(self, i: int, data: OfflineDataset) -> None:
        """Refuse task data that does not belong to task `i` of this stream (index, widths)."""
        if not 0 <= i < self.num_tasks:
            raise IndexError(f"task index {i} outside the stream's {self.num_tasks} tasks")
        if data.obs_dim != self.obs_dim or data.act_dim != self.act_dim:
            raise ValueError(f"task {i}'s data has obs/act dims {data.obs_dim}/{data.act_dim}, the stream "
                             f"{self.obs_dim}/{self.act_dim}")

    def fit(self, i: int, normalizer: GaussianNormalizer, data: OfflineDataset | None = None) -> None:
        """Task `i`'s normalizer, and with `data` its per-channel range in normalized units."""
        self.normalizers.set(i, normalizer)
        if data is None:
            return
        idx = np.array([i])
        for fn, out in ((np.min, self.data_low), (np.max, self.data_high)):
            out[i] = np.concatenate([self.normalizers.normalize_obs(fn(data.observations, 0)[None], idx),
                                     self.normalizers.normalize_act(fn(data.actions, 0)[None], idx)], -1)[0]

    def normalize_obs(self, obs: np.ndarray, task: np.ndarray) -> np.ndarray:
        return self.normalizers.normalize_obs(obs, task)

    def normalize_act(self, act: np.ndarray, task: np.ndarray) -> np.ndarray:
        return self.normalizers.normalize_act(act, task)

    def observations(self, obs: np.ndarray, task_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obs as float32 [B, obs_dim], task index int64 [B]) checked: one task per row (a
        single index is broadcast), every index a task of the stream."""
        obs = np.asarray(obs, np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"act expects observations [B, {self.obs_dim}], got {obs.shape}")
        ti = np.asarray(task_index, np.int64).reshape(-1)
        if len(ti) == 1 and len(obs) != 1:
            ti = np.repeat(ti, len(obs))
        if len(ti) != len(obs):
            raise ValueError(f"task_index has {len(ti)} entries for {len(obs)} observations")
        if len(ti) and (ti.min() < 0 or ti.max() >= self.num_tasks):
            raise IndexError(f"task_index outside 0..{self.num_tasks - 1}")
        return obs, np.ascontiguousarray(ti)

    def actions(self, normalized: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        """Normalized actions [B, act] of rows of tasks `task_index` [B] -> clipped actions."""
        act = self.normalizers.unnormalize_act(np.asarray(normalized, np.float32), np.asarray(task_index))
        return np.clip(act, self.action_low, self.action_high).astype(np.float32)

    def state_dict(self, ranges: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {"normalizers": self.normalizers.state_dict()}
        if ranges:
            out.update(data_low=self.data_low.copy(), data_high=self.data_high.copy())
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.normalizers.load_state_dict(state["normalizers"])
        if "data_low" in state:
            self.data_low = np.asarray(state["data_low"], np.float32).copy()
            self.data_high = np.asarray(state["data_high"], np.float32).copy()


# -------------------------------------------------------------------------------- task book
class TaskBook:
    """A learner's task bookkeeping and its one resume protocol.

    `begin(i, data)` returns True when task i starts now (the learner then fits its normalizer
    and runs `on_begin_task`), False when task i is in progress and only gets its data back (a
    resume; the learner then runs `on_resume_task`). Both orders of a resume work: the harness's
    (`begin_task` on a fresh learner, then `load_state_dict`, which overwrites everything the
    begin set up and keeps the data) and the reverse (`load_state_dict`, then `begin_task` of the
    tasks in progress, which `awaiting` lists until their data is back). A sequential learner
    holds one task's data at a time; a joint one (`joint`) every begun task's."""

    def __init__(self, joint: bool) -> None:
        self.joint = joint
        self.task = -1             # the task being trained (the last one begun)
        self.step_in_task = 0      # updates since it began
        self.total_steps = 0       # updates since the stream began
        self.active: list[int] = []                    # begun and not yet ended
        self.data: dict[int, OfflineDataset] = {}     # the data of active tasks, handed in by begin
        self.awaiting: set[int] = set()                # active tasks whose data a resume still needs

    def begin(self, i: int, data: OfflineDataset) -> bool:
        if i in self.awaiting:
            self.awaiting.discard(i)
            self.data[i] = data
            return False
        if not self.joint:
            self.data.clear()
            self.active = []
        self.data[i] = data
        self.task, self.step_in_task = i, 0
        if i not in self.active:
            self.active.append(i)
        return True

    def end(self, i: int) -> None:
        if i in self.active:
            self.active.remove(i)
        self.data.pop(i, None)

    def check_ready(self) -> None:
        """Refuse an update before every task in progress has its data."""
        if not self.data or self.awaiting:
            raise RuntimeError("update() before begin_task() handed this task's data to the learner")

    def step(self) -> None:
        self.step_in_task += 1
        self.total_steps += 1

    def state_dict(self) -> dict[str, Any]:
        return {"task": self.task, "step_in_task": self.step_in_task, "total_steps": self.total_steps,
                "active_tasks": list(self.active)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the counters; data handed over by `begin` before this call is kept for tasks
        still in progress, the others' is awaited."""
        self.task, self.step_in_task = int(state["task"]), int(state["step_in_task"])
        self.total_steps = int(state["total_steps"])
        self.active = [int(t) for t in state["active_tasks"]]
        self.data = {i: d for i, d in self.data.items() if i in self.active}
        self.awaiting = set(self.active) - set(self.data)


