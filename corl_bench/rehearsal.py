"""The one episodic memory of every method that keeps old data (CoD's rehearsal, IL-rehearsal,
A-GEM, DER++): a buffer of per-task episode subsets and the rehearsal schedule. The methods
themselves live with their packages (CoD's rehearsal plugin: `cod.rehearsal.RehearsalPlugin`).

After task i, a fraction xi of task i's episodes is kept (memory really bounded: only those
rows are copied). The schedule: while training task j > 0, every upsilon-th gradient step draws
its batch from the buffer of one previous task, chosen uniformly.

`MEMORY_FRACTION` (the paper's xi = 10% of each task's episodes) is the one default memory
budget of every method that keeps old data, so that methods are compared at equal memory; each
method declares the config field that holds its fraction (`Plugin.memory_field`), and the
learner's `kept_data_fraction` is recorded in every run's config.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from corl_bench.data.dataset import EPISODE_KEYS, OfflineDataset

#: The shared memory budget: the fraction of each finished task's episodes a method may keep (xi).
MEMORY_FRACTION = 0.1

class RehearsalBuffer:
    """Per-task subsets of past datasets, each holding a fraction `fraction` of its episodes."""

    def __init__(self, fraction: float = MEMORY_FRACTION, where: str = "random", seed: int = 0) -> None:
        if not 0 < fraction <= 1:
            raise ValueError(f"rehearsal fraction xi must be in (0, 1], got {fraction}")
        self.fraction = fraction
        self.where = where
        self.seed = seed
        self.buffers: dict[int, OfflineDataset] = {}
        self._flat: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, task_index: int, data: OfflineDataset) -> OfflineDataset:
        """Keep `fraction` of `data`'s episodes as the buffer of `task_index` (replacing any)."""
        rng = np.random.default_rng([self.seed, task_index])
        subset = data.select_episodes(fraction=self.fraction, where=self.where, rng=rng)
        self.buffers[task_index] = subset
        self._flat = None
        return subset

    def sample_uniform(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`n` transitions drawn uniformly, with replacement, from all buffers pooled (A-GEM's
        memory batch): `observations`, `actions` and the `task` of each row."""
        if self._flat is None:
            tasks = self.tasks
            if not tasks:
                raise ValueError("the rehearsal buffer is empty")
            self._flat = (np.concatenate([self.buffers[t].observations for t in tasks]),
                          np.concatenate([self.buffers[t].actions for t in tasks]),
                          np.concatenate([np.full(self.buffers[t].num_transitions, t, np.int64) for t in tasks]))
        obs, act, task = self._flat
        idx = rng.integers(0, len(task), size=n)
        return {"observations": obs[idx], "actions": act[idx], "task": task[idx]}

    @property
    def tasks(self) -> list[int]:
        return sorted(self.buffers)

    def __contains__(self, task_index: int) -> bool:
        return task_index in self.buffers

    def __getitem__(self, task_index: int) -> OfflineDataset:
        return self.buffers[task_index]

    @property
    def num_transitions(self) -> int:
        return sum(b.num_transitions for b in self.buffers.values())

    @property
    def nbytes(self) -> int:
        return sum(b.observations.nbytes + b.actions.nbytes + b.rewards.nbytes for b in self.buffers.values())

    def sizes(self) -> dict[int, int]:
        return {i: b.num_transitions for i, b in self.buffers.items()}

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"fraction": self.fraction, "where": self.where, "seed": self.seed, "tasks": {}}
        for i, b in self.buffers.items():
            arrays = {k: np.ascontiguousarray(v) for k, v in b.get_dataset().items()}
            eps = {k: b.episode_index[k] for k in EPISODE_KEYS}
            if "final_observations" in b.episode_index:
                eps["final_observations"] = b.episode_index["final_observations"]
            out["tasks"][int(i)] = {"arrays": arrays, "episodes": eps}
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.fraction, self.where, self.seed = state["fraction"], state["where"], state["seed"]
        self.buffers = {int(i): OfflineDataset(t["arrays"], t["episodes"]) for i, t in state["tasks"].items()}
        self._flat = None


@dataclass(frozen=True)
class RehearsalSchedule:
    """Which gradient steps rehearse: every `every`-th step of task j > 0 (the paper's upsilon)."""

    every: int = 2

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"rehearsal interval upsilon must be >= 1, got {self.every}")

    def is_rehearsal_step(self, step_in_task: int, task_index: int, buffer: RehearsalBuffer) -> bool:
        """True when step `step_in_task` (0-based) of task `task_index` draws from the buffer."""
        has_previous = any(t < task_index for t in buffer.tasks)
        return task_index > 0 and has_previous and (step_in_task + 1) % self.every == 0

    def choose_task(self, task_index: int, buffer: RehearsalBuffer, rng: np.random.Generator) -> int:
        """A previous task, uniformly among those with a buffer."""
        prev = [t for t in buffer.tasks if t < task_index]
        if not prev:
            raise ValueError(f"no rehearsal buffer before task {task_index}")
        return int(prev[rng.integers(len(prev))])


def check_memory_settings(fraction: float, batch: int, fraction_field: str, batch_field: str) -> None:
    """Refuse an episodic memory's settings no buffer could use (A-GEM's, DER++'s): a kept fraction
    outside (0, 1] or a memory batch below one row, naming the config's fields."""
    if not 0 < fraction <= 1 or batch < 1:
        raise ValueError(f"{fraction_field} must be in (0, 1] and {batch_field} >= 1, got {fraction} and {batch}")
