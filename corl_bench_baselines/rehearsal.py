"""IL-rehearsal: behaviour cloning with the Continual Diffuser's experience rehearsal.

Paper: Hu et al., "Continual Diffuser (CoD): Mastering Continual Offline Reinforcement Learning
with Experience Rehearsal" (2024), where IL-rehearsal is the imitation-learning baseline that
shares CoD's rehearsal buffer. Reference implementation of the rehearsal: the authors' code,
github.com/JF-Hu/Continual_Diffuser; of the BC learner: t-DGR (see `bc.py`).

The buffer and the schedule are `corl_bench.rehearsal`'s, the very objects CoD uses: after task i
a fraction xi of its episodes is kept (`RehearsalBuffer`); while training task j > 0, every
upsilon-th step (`RehearsalSchedule`) draws its whole batch from the buffer of one previous task,
chosen uniformly. The rehearsal rows carry that task's index, hence its condition and its
normalizer (`TaskNormalizers`, fitted on the task's full dataset when it was trained).
Defaults are the paper's: upsilon = 2, xi = 10%, episodes drawn at random.

Deliberate deviations: none from the paper's description; the authors' code ships upsilon = 14
and xi = 1% taken from the tail of the episode list (`rehearsal_where="tail"` selects that).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.rehearsal import MEMORY_FRACTION, RehearsalBuffer, RehearsalSchedule

from .bc import Batch, BCConfig, BCLearner, BCPlugin


@dataclass(frozen=True)
class ILRehearsalConfig(BCConfig):
    rehearsal_every: int = doc_field(2, "upsilon: every upsilon-th step of a task after the first rehearses.")
    rehearsal_fraction: float = doc_field(MEMORY_FRACTION, "xi: fraction of each finished task's episodes kept "
                                                           "(the shared memory budget).")
    rehearsal_where: str = doc_field("random", "Which episodes are kept: random, head or tail of the list.")


class RehearsalPlugin(BCPlugin):
    """CoD's experience rehearsal on the BC learner: every upsilon-th step of a later task is a
    whole batch of one earlier task's kept episodes."""

    name = "il-rehearsal"
    Config = ILRehearsalConfig
    replays = True
    models = ("bc",)
    models_why = ("it replays transitions into the BC policy's batch; the planner rehearses with its own buffer "
                  "(cod, against cod-norehearsal)")

    def __init__(self, learner: BCLearner) -> None:
        super().__init__(learner)
        c = self.config
        self.buffer = RehearsalBuffer(c.rehearsal_fraction, c.rehearsal_where, seed=learner.seed)
        self.schedule = RehearsalSchedule(c.rehearsal_every)
        self.last_rehearsal_task = -1   # task of this step's rehearsal batch, -1 when not rehearsing

    @property
    def kept_data_fraction(self) -> float:
        return float(self.config.rehearsal_fraction)

    def replay_rows(self) -> int:
        self.last_rehearsal_task = -1
        learner = self.learner
        if self.schedule.is_rehearsal_step(learner.step_in_task, learner.task, self.buffer):
            return self.config.batch_size
        return 0

    def replay_batches(self, n: int) -> list[Batch]:
        learner = self.learner
        k = self.schedule.choose_task(learner.task, self.buffer, learner.np_rng)
        self.last_rehearsal_task = k
        s = self.buffer[k].sample_transitions(n, learner.np_rng)
        return [learner.make_batch(s["observations"], s["actions"], k)]

    def after_backward(self) -> dict[str, float]:
        return {"rehearsal_task": float(self.last_rehearsal_task)}

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        self.buffer.add(i, data)

    def extra_state(self) -> dict[str, Any]:
        return {"buffer": self.buffer.state_dict()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.buffer.load_state_dict(state["buffer"])


class ILRehearsal(BCLearner):
    """BC with CoD's rehearsal buffer and schedule."""

    Config = ILRehearsalConfig
    plugins = (RehearsalPlugin,)
    composable = True
