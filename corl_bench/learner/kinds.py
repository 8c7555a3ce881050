"""The kinds of method, by what they change in a step, each a base class of the core: a
`RegularizerPlugin` adds a term to the loss; a `ReplayPlugin` chooses rows the step trains on,
either whole batches of kept data (`batch_source`, every model) or replayed rows mixed into the
batch (`replay_rows` / `replay_batches` as `Batch`es, on a learner that mixes rows: the BC
policy). Generative replay is a `ReplayPlugin` whose rows come from a generator; its shared base,
which labels generated states with the BC policy, is
`corl_bench_baselines.generative.GenerativeReplayPlugin`. The class decides: no flag."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from corl_bench.learner.plugin import Plugin, overrides

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset


@dataclass
class Batch:
    """Training rows in normalized units, each carrying its own task index (so each gets its own
    condition and normalizer): what a row-mixing replay returns and the BC learner trains on."""

    obs: torch.Tensor   # [B, obs_dim], normalized with the row's task normalizer
    act: torch.Tensor   # [B, act_dim], target in normalized action units
    task: torch.Tensor  # [B] long, index into the stream's tasks

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @staticmethod
    def cat(batches: list[Batch]) -> Batch:
        """One batch of the rows of `batches`, in order."""
        if len(batches) == 1:
            return batches[0]
        return Batch(torch.cat([b.obs for b in batches]), torch.cat([b.act for b in batches]),
                     torch.cat([b.task for b in batches]))


class RegularizerPlugin(Plugin):
    """A method that adds a term to the step's loss (`penalty`, required): L2, EWC, MAS, SI. It
    usually keeps an anchor and importances at `on_end_task`; it keeps no data."""

    def penalty(self) -> torch.Tensor | None:
        raise NotImplementedError(f"{type(self).__name__} is a regularizer without a penalty()")


class ReplayPlugin(Plugin):
    """A method that chooses rows of a step (at most one per learner; `compose` refuses two).
    Implement one of:
    - `batch_source()`: (task, data) for a step whose whole batch comes from kept data (CoD's
      rehearsal), on any model;
    - `replay_rows()` and `replay_batches(n)`: how many of the step's rows are replayed and those
      rows as `Batch`es, mixed with the current task's rows; only on a learner that mixes rows
      (`PluginHost.mixes_replay_rows`, the BC policy), else the composition is refused.
    A subclass that implements neither is refused when it is defined. Kept data is declared with
    `memory_field`, so the run records it."""

    def replay_rows(self) -> int:
        """How many of this step's `batch_size` rows come from `replay_batches` (0: none)."""
        return 0

    def replay_batches(self, n: int) -> list[Batch]:
        """`n` replayed rows for this step, as one or more `Batch`es in normalized units."""
        raise NotImplementedError(f"{type(self).__name__} replays no rows")

    @classmethod
    def mixes_rows(cls) -> bool:
        """True for a replay that mixes rows into the batch (`replay_rows`), not whole batches."""
        return overrides(cls, ReplayPlugin, "replay_rows")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.name and not (overrides(cls, Plugin, "batch_source") or cls.mixes_rows()):
            raise TypeError(f"{cls.__name__} is a ReplayPlugin that replays nothing: implement batch_source() "
                            "(whole batches of kept data) or replay_rows() and replay_batches(n) (mixed rows)")
        if cls.mixes_rows() and not overrides(cls, ReplayPlugin, "replay_batches"):
            raise TypeError(f"{cls.__name__}.replay_rows() names rows that no replay_batches(n) provides")


def is_replay(plugin: type[Plugin]) -> bool:
    """True for a plugin class that chooses rows of a step."""
    return issubclass(plugin, ReplayPlugin)


def batch_source_of(source: tuple[int, OfflineDataset] | None) -> int:
    """The task a step's batch came from, -1 for the task being trained (the logs' value)."""
    return -1 if source is None else int(source[0])
