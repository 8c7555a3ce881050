"""Experience rehearsal shared by CoD, IL-rehearsal and A-GEM: one buffer, one schedule, one budget,
and one plugin (`RehearsalPlugin`) that both models of the learner core run.

After task i, a fraction xi of task i's episodes is kept (memory really bounded: only those
rows are copied). While training task j > 0, every upsilon-th gradient step draws its batch
from the buffer of one previous task, chosen uniformly, carrying that task's condition.
`cod` is the diffusion planner with this plugin, `il-rehearsal` the BC policy with it (the registry
entry `corl_bench_baselines.registry.IL_REHEARSAL` names it on that learner).

`MEMORY_FRACTION` (the paper's xi = 10% of each task's episodes) is the one default memory
budget of every method that keeps old data, so that methods are compared at equal memory;
`kept_data_fraction` says what a built algorithm keeps (recorded in every run's config.json).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from corl_bench.config import doc_field
from corl_bench.data.dataset import EPISODE_KEYS, OfflineDataset
from corl_bench.learner import Plugin

if TYPE_CHECKING:
    from corl_bench.algorithms import Algorithm

#: The shared memory budget: the fraction of each finished task's episodes a method may keep (xi).
MEMORY_FRACTION = 0.1

#: Config fields that set the fraction of each finished task's episodes an algorithm keeps.
MEMORY_FIELDS = ("rehearsal_fraction", "memory_fraction")


def kept_data_fraction(algo: Algorithm) -> float:
    """The fraction of each task's episodes `algo` keeps once the task is over.

    1.0 for joint learners (they hold every task's data throughout); else the algorithm's own
    `kept_data_fraction` attribute when it has one; else its config's `rehearsal_fraction` or
    `memory_fraction` (0 when rehearsal is switched off); 0.0 for methods that keep no data
    (regularizers, generative replay: a generator is not data).
    """
    if algo.trains_jointly:
        return 1.0
    declared = getattr(algo, "kept_data_fraction", None)
    if declared is not None:
        return float(declared)
    config = getattr(algo, "config", None)
    if getattr(config, "rehearsal", True) is False or getattr(algo, "uses_rehearsal", True) is False:
        return 0.0
    for name in MEMORY_FIELDS:
        if hasattr(config, name):
            return float(getattr(config, name))
    return 0.0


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


def check_rehearsal_settings(every: int, fraction: float, where: str) -> None:
    """Refuse rehearsal settings no buffer or schedule could use (every config that has them calls this)."""
    if every < 1:
        raise ValueError(f"rehearsal_every (upsilon) must be >= 1, got {every}")
    if not 0 < fraction <= 1:
        raise ValueError(f"rehearsal_fraction (xi) must be in (0, 1], got {fraction}")
    if where not in ("random", "head", "tail"):
        raise ValueError(f"rehearsal_where must be random, head or tail, got {where!r}")


def check_memory_settings(fraction: float, batch: int, fraction_field: str, batch_field: str) -> None:
    """Refuse an episodic memory's settings no buffer could use (A-GEM's, DER++'s): a kept fraction
    outside (0, 1] or a memory batch below one row, naming the config's fields."""
    if not 0 < fraction <= 1 or batch < 1:
        raise ValueError(f"{fraction_field} must be in (0, 1] and {batch_field} >= 1, got {fraction} and {batch}")


@dataclass(frozen=True)
class RehearsalConfig:
    """The rehearsal plugin's settings (the paper's defaults: upsilon 2, xi 10%, random episodes)."""

    rehearsal_every: int = doc_field(2, "upsilon: every upsilon-th step of a task after the first rehearses.")
    rehearsal_fraction: float = doc_field(MEMORY_FRACTION, "xi: fraction of each finished task's episodes kept "
                                                           "(the shared memory budget).")
    rehearsal_where: str = doc_field("random", "Which episodes are kept: random, head or tail of the list.")

    def __post_init__(self) -> None:
        check_rehearsal_settings(self.rehearsal_every, self.rehearsal_fraction, self.rehearsal_where)


class RehearsalPlugin(Plugin):
    """The Continual Diffuser's experience rehearsal, on any learner of the core: after each task
    the buffer keeps a fraction xi of its episodes; every upsilon-th step of a later task draws
    its whole batch from the kept episodes of one earlier task, chosen uniformly
    (`batch_source`), with that task's condition and normalizer."""

    name = "rehearsal"
    former_names = ("il-rehearsal",)   # the key of its state in checkpoints written before it was shared
    Config = RehearsalConfig
    replays = True
    log_keys = ("rehearsal_task", "rehearsal")   # the BC learner's and the planner's (as before it was shared)

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        c = self.config
        self.buffer = RehearsalBuffer(c.rehearsal_fraction, c.rehearsal_where, seed=learner.seed)
        self.schedule = RehearsalSchedule(c.rehearsal_every)
        self.last_task = -1   # the task this step rehearses, -1 when it does not

    @property
    def kept_data_fraction(self) -> float:
        return float(self.config.rehearsal_fraction)

    def batch_source(self) -> tuple[int, OfflineDataset] | None:
        learner = self.learner
        self.last_task = -1
        if not self.schedule.is_rehearsal_step(learner.step_in_task, learner.task, self.buffer):
            return None
        self.last_task = self.schedule.choose_task(learner.task, self.buffer, learner.np_rng)
        return self.last_task, self.buffer[self.last_task]

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        self.buffer.add(i, data)

    def extra_state(self) -> dict[str, Any]:
        return {"buffer": self.buffer.state_dict()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.buffer.load_state_dict(state["buffer"])
