"""CoD's experience rehearsal as a plugin of the learner core (the paper's Section 4): after each
task the shared buffer (`corl_bench.rehearsal.RehearsalBuffer`) keeps a fraction xi of its
episodes; every upsilon-th step of a later task draws its whole batch from the kept episodes of
one earlier task. `cod` is the planner with it; the baselines' `il-rehearsal` is the BC policy
with the same plugin, named by its registry entry (no import between the packages)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import ReplayPlugin
from corl_bench.rehearsal import MEMORY_FRACTION, RehearsalBuffer, RehearsalSchedule


def check_rehearsal_settings(every: int, fraction: float, where: str) -> None:
    """Refuse rehearsal settings no buffer or schedule could use (every config that has them calls this)."""
    if every < 1:
        raise ValueError(f"rehearsal_every (upsilon) must be >= 1, got {every}")
    if not 0 < fraction <= 1:
        raise ValueError(f"rehearsal_fraction (xi) must be in (0, 1], got {fraction}")
    if where not in ("random", "head", "tail"):
        raise ValueError(f"rehearsal_where must be random, head or tail, got {where!r}")


@dataclass(frozen=True)
class RehearsalConfig:
    """The rehearsal plugin's settings (the paper's defaults: upsilon 2, xi 10%, random episodes)."""

    rehearsal_every: int = doc_field(2, "upsilon: every upsilon-th step of a task after the first rehearses.")
    rehearsal_fraction: float = doc_field(MEMORY_FRACTION, "xi: fraction of each finished task's episodes kept "
                                                           "(the shared memory budget).")
    rehearsal_where: str = doc_field("random", "Which episodes are kept: random, head or tail of the list.")

    def __post_init__(self) -> None:
        check_rehearsal_settings(self.rehearsal_every, self.rehearsal_fraction, self.rehearsal_where)


class RehearsalPlugin(ReplayPlugin):
    """The Continual Diffuser's experience rehearsal, on any learner of the core: after each task
    the buffer keeps a fraction xi of its episodes; every upsilon-th step of a later task draws
    its whole batch from the kept episodes of one earlier task, chosen uniformly
    (`batch_source`), with that task's condition and normalizer."""

    name = "rehearsal"
    former_names = ("il-rehearsal",)   # the key of its state in checkpoints written before it was shared
    Config = RehearsalConfig
    memory_field = "rehearsal_fraction"
    log_keys = ("rehearsal_task", "rehearsal")   # the BC learner's and the planner's (as before it was shared)

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        c = self.config
        self.buffer = RehearsalBuffer(c.rehearsal_fraction, c.rehearsal_where, seed=learner.seed)
        self.schedule = RehearsalSchedule(c.rehearsal_every)
        self.last_task = -1   # the task this step rehearses, -1 when it does not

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
