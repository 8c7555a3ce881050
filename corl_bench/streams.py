"""Continual-learning streams: ordered task sequences with their setting and lazy datasets.

Settings (after van de Ven et al., as in the paper): TICORL, different environments with the
same purpose; DICORL, different purposes; CICORL, one environment with different goals.
Continual World streams mix TICORL and DICORL ("mixed").
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from corl_bench.algorithms import StreamInfo
from corl_bench.data.dataset import OfflineDataset
from corl_bench.naming import unknown_name_error
from corl_bench.stream_defs import CW10, CW10_ORD2, CW10_ORD3, NAMED_STREAMS, SETTINGS  # noqa: F401 -- re-exported
from corl_bench.tasks import TaskSpec, get_task


@dataclass
class StreamTask:
    """One position of a stream: its index, task and quality; the dataset loads on first use."""

    index: int
    task: TaskSpec
    quality: str
    root: str | os.PathLike | None = None
    source: str | None = None
    #: (eta, rho, seed): the training data's observations perturbed as o + clip(eta N(0, I), -rho, rho)
    noise: tuple[float, float, int] | None = None
    _data: OfflineDataset | None = field(default=None, repr=False)

    def dataset(self) -> OfflineDataset:
        if self._data is None:
            from corl_bench.data.loaders import load_dataset

            data = load_dataset(self.task.name, self.quality, root=self.root, source=self.source)
            if self.noise is not None:
                data = data.with_observation_noise(*self.noise)
            self._data = data
        return self._data

    @property
    def name(self) -> str:
        return self.task.name


class Stream:
    """An ordered sequence of tasks with a setting; iterating yields `StreamTask`s in order."""

    def __init__(self, name: str, tasks: Sequence[TaskSpec], qualities: Sequence[str], setting: str,
                 description: str = "", root: str | os.PathLike | None = None, source: str | None = None) -> None:
        if setting not in SETTINGS:
            raise unknown_name_error("setting", setting, SETTINGS)
        if not tasks:
            raise ValueError("a stream needs at least one task")
        dims = {(t.obs_dim, t.act_dim, len(t.condition)) for t in tasks}
        if len(dims) > 1:
            raise ValueError(f"stream {name!r} mixes tasks of different dimensions {sorted(dims)}; "
                             "a stream's tasks must share observation/action spaces")
        self.name = name
        self.setting = setting
        self.description = description
        self.entries = [StreamTask(i, t, q, root, source) for i, (t, q) in enumerate(zip(tasks, qualities))]

    def __iter__(self) -> Iterator[StreamTask]:
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> StreamTask:
        return self.entries[i]

    @property
    def tasks(self) -> list[TaskSpec]:
        return [e.task for e in self.entries]

    @property
    def task_names(self) -> list[str]:
        return [e.task.name for e in self.entries]

    @property
    def qualities(self) -> list[str]:
        return [e.quality for e in self.entries]

    @property
    def metric(self) -> str:
        return self.entries[0].task.metric

    def info(self) -> StreamInfo:
        """Dims, per-position conditions and the action box, for building an algorithm."""
        t0 = self.entries[0].task
        return StreamInfo(obs_dim=t0.obs_dim, act_dim=t0.act_dim, num_tasks=len(self),
                          conditions=np.stack([e.task.condition_vector for e in self.entries]),
                          action_low=-np.ones(t0.act_dim, np.float32), action_high=np.ones(t0.act_dim, np.float32),
                          task_names=tuple(self.task_names), metric=self.metric)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "setting": self.setting, "description": self.description,
                "tasks": self.task_names, "qualities": self.qualities, "metric": self.metric}

    def __repr__(self) -> str:
        return f"Stream({self.name!r}, setting={self.setting}, tasks={self.task_names})"


def list_streams() -> list[str]:
    """Names of the predefined streams."""
    return list(NAMED_STREAMS)


def make_stream(spec: str | Sequence[str], *, quality: str | Sequence[str] | None = None,
                setting: str | None = None, order_seed: int | None = None, name: str | None = None,
                root: str | os.PathLike | None = None, source: str | None = None) -> Stream:
    """A named stream (`"cw10"`), one task (`"faucet-close-v3"`: a one-task stream, e.g. a single-task
    reference run), task names joined by commas, or a list of task names; `quality` (one or per
    task) overrides the stream's, `order_seed` shuffles the order reproducibly."""
    named = isinstance(spec, str) and spec in NAMED_STREAMS
    if named:
        names, q0, s0, desc = NAMED_STREAMS[spec]
        stream_name = name or spec
    else:
        names = _task_names(spec)
        q0, s0 = "expert", "mixed"
        desc = "single task" if len(names) == 1 else "custom stream"
        stream_name = name or (spec if isinstance(spec, str) else "custom")
    tasks = [get_task(n) for n in names]
    q = quality if quality is not None else q0
    qualities = [q] * len(tasks) if isinstance(q, str) else list(q)
    if len(qualities) != len(tasks):
        raise ValueError(f"{len(qualities)} qualities given for {len(tasks)} tasks")
    if named or setting is not None:
        s = setting or s0
    else:
        s = _guess_setting(tasks)
    if order_seed is not None:
        perm = np.random.default_rng(order_seed).permutation(len(tasks))
        tasks = [tasks[i] for i in perm]
        qualities = [qualities[i] for i in perm]
        stream_name = f"{stream_name}-seed{order_seed}"
    return Stream(stream_name, tasks, qualities, s, desc, root, source)


def _task_names(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Task names of a stream given as task names: a list, or one string of comma-joined names.
    A string naming neither a stream nor tasks raises the unknown-stream error (with suggestions
    among stream and task names)."""
    from corl_bench.tasks import list_tasks

    if not isinstance(spec, str):
        return tuple(spec)
    names = tuple(n.strip() for n in spec.split(",") if n.strip())
    for n in names:
        try:
            get_task(n)
        except KeyError:
            raise unknown_name_error("stream", spec if len(names) == 1 else n,
                                     [*NAMED_STREAMS, *list_tasks()]) from None
    if not names:
        raise unknown_name_error("stream", spec, NAMED_STREAMS)
    return names


def _guess_setting(tasks: Sequence[TaskSpec]) -> str:
    suites = {t.suite for t in tasks}
    if suites <= {"ant-dir"} or suites <= {"cheetah-dir"}:
        return "CICORL"
    return "mixed"
