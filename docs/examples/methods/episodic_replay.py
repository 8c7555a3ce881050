"""Episodic replay: a replay method that mixes kept rows of earlier tasks into every batch.

After each task it keeps `replay_memory` of the task's episodes (the project's shared memory,
`RehearsalBuffer`); from the second task on, `replay_share` of every batch's rows are drawn
uniformly from everything kept, each row with its own task's condition and normalizer. It is a
`ReplayPlugin` that mixes rows (`replay_rows` / `replay_batches`) built with the BC learner's
`make_batch`, so it runs on the BC learner and is refused on the planner, which takes whole
batches only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import Batch, ReplayPlugin
from corl_bench.rehearsal import MEMORY_FRACTION, RehearsalBuffer


@dataclass(frozen=True)
class EpisodicReplayConfig:
    """Episodic replay's own settings (the learner's come from the learner)."""

    replay_memory: float = doc_field(MEMORY_FRACTION, "Fraction of each finished task's episodes kept.")
    replay_share: float = doc_field(0.5, "Fraction of each batch's rows replayed once there is a memory.")

    def __post_init__(self) -> None:
        if not 0 < self.replay_memory <= 1 or not 0 <= self.replay_share < 1:
            raise ValueError("replay_memory must be in (0, 1] and replay_share in [0, 1)")


class EpisodicReplayPlugin(ReplayPlugin):
    """Kept rows of earlier tasks mixed into every batch (an example replay method)."""

    name = "episodic-replay"
    Config = EpisodicReplayConfig
    learner = "finetune"              # named alone: the BC learner with this method
    models = ("bc",)                  # it uses the BC learner's make_batch
    models_why = "it mixes rows built with the BC learner's make_batch into the batch"
    memory_field = "replay_memory"    # what it keeps, recorded in config.json as kept_data_fraction
    log_keys = ("replayed",)          # in every update's logs from the second task on

    def __init__(self, learner: Any) -> None:
        super().__init__(learner)
        self.memory = RehearsalBuffer(self.config.replay_memory, "random", seed=learner.seed)
        self.rows = 0

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        self.memory.add(i, data)

    def replay_rows(self) -> int:
        ready = any(t < self.learner.task for t in self.memory.tasks)
        self.rows = round(self.config.replay_share * self.config.batch_size) if ready else 0
        return self.rows

    def replay_batches(self, n: int) -> list[Batch]:
        s = self.memory.sample_uniform(n, self.learner.np_rng)
        return [self.learner.make_batch(s["observations"], s["actions"], s["task"])]

    def after_backward(self) -> dict[str, float]:
        return {"replayed": float(self.rows)} if self.learner.task > 0 else {}

    def extra_state(self) -> dict[str, Any]:
        return {"memory": self.memory.state_dict()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.memory.load_state_dict(state["memory"])
