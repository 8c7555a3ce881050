"""Collecting many datasets: one after another in this process (`local`) or spread over a Ray
cluster (`ray`, optional: `pip install "corl-bench[ray]"`).

With Ray every dataset is one remote task (`num_cpus` = its `workers`); the datasets root must be
a filesystem all nodes share. `ray.init(address)` joins a running cluster; without an address a
local one is started. A shared goal-conditioned SAC (`sac_tasks`) is trained once, as one task,
before the collections that use it.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from corl_bench.naming import unknown_name_error

log = logging.getLogger(__name__)

LAUNCHERS = ("local", "ray")
RAY_MISSING = 'the Ray launcher needs Ray, which is not installed: pip install "corl-bench[ray]"'


@dataclasses.dataclass(frozen=True)
class Job:
    """One dataset to collect."""

    task: str
    quality: str


def import_ray() -> Any:
    """The `ray` module, or a RuntimeError saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError(RAY_MISSING) from exc
    return ray


def _collect_one(job: Job, kwargs: dict[str, Any]) -> str:
    from corl_bench.collect.collector import collect_dataset

    return str(collect_dataset(job.task, job.quality, **kwargs))


def _train_shared(tasks: list[str], root: str | None, kwargs: dict[str, Any]) -> str:
    from corl_bench.collect.sac import DEFAULT_SAC_STEPS, train_sac
    from corl_bench.data.cache import datasets_dir

    return str(train_sac(tasks, datasets_dir(root), steps=int(kwargs.get("sac_steps", DEFAULT_SAC_STEPS)),
                         seed=int(kwargs.get("seed", 0)), checkpoint_every=kwargs.get("sac_checkpoint_every"),
                         save_buffer=bool(kwargs.get("sac_save_buffer", True)),
                         learning_starts=kwargs.get("sac_learning_starts"), progress=bool(kwargs.get("progress")),
                         hyperparameters=kwargs.get("sac_hyperparameters")))


def collect_many(jobs: Sequence[Job], *, launcher: str = "local", ray_address: str | None = None,
                 **kwargs: Any) -> list[Path]:
    """Collect every job with `collect_dataset(**kwargs)`; returns the files in job order."""
    if launcher not in LAUNCHERS:
        raise unknown_name_error("launcher", launcher, LAUNCHERS)
    root = kwargs.get("root")
    shared = bool(kwargs.get("sac_tasks")) and kwargs.get("policy") == "sac" and kwargs.get("sac_actors") is None
    if launcher == "local":
        if shared:  # one SAC for the group, trained once before its datasets (not with committed actors)
            _train_shared(list(kwargs["sac_tasks"]), root, kwargs)
        return [Path(_collect_one(j, kwargs)) for j in jobs]

    ray = import_ray()
    if not ray.is_initialized():
        ray.init(address=ray_address) if ray_address else ray.init()
    cpus = max(1, int(kwargs.get("workers", 1)))
    remote_kwargs = dict(kwargs, progress=False)
    if shared:
        train = ray.remote(num_cpus=1)(_train_shared)
        ray.get(train.remote(list(kwargs["sac_tasks"]), root, remote_kwargs))
    collect = ray.remote(num_cpus=cpus)(_collect_one)
    refs = [collect.remote(j, remote_kwargs) for j in jobs]
    out = []
    for job, ref in zip(jobs, refs):
        path = Path(ray.get(ref))
        log.info("collected %s/%s -> %s", job.task, job.quality, path)
        out.append(path)
    return out
