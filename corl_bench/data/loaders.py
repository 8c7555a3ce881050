"""`load_dataset`: a task's dataset from the local cache (or a Hub repo), verified."""

from __future__ import annotations

import os
from pathlib import Path

from corl_bench.data.cache import dataset_path
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import DatasetNotFoundError, read_dataset
from corl_bench.tasks import get_task


def load_dataset(task: str, quality: str = "expert", *, root: str | os.PathLike | None = None,
                 source: str | None = None, path: str | os.PathLike | None = None,
                 verify: bool = True) -> OfflineDataset:
    """Load the `quality` dataset of `task` (aliases accepted).

    `path` reads one file directly; `source="hf://org/repo"` downloads from the Hugging Face Hub
    into the cache first (checksum-verified); otherwise the local cache (`CORL_BENCH_HOME`) is used.
    A missing dataset raises an error naming the `corl-collect` command that makes it; a file whose
    metadata names another task (or, from the cache or a Hub, quality) is refused (`DatasetError`).
    """
    name = get_task(task).name
    if path is not None:
        return read_dataset(path, verify=verify, task=name)  # quality has a default: not checked for a path
    if source is not None:
        from corl_bench.data.hub import pull_dataset

        file = pull_dataset(source, name, quality, root=root)
        return read_dataset(file, verify=verify, task=name, quality=quality)
    file = dataset_path(name, quality, root)
    if not Path(file).exists():
        root_opt = f" --out {root}" if root is not None else ""
        raise DatasetNotFoundError(
            f"no {quality} dataset of {name} in {file.parent.parent}. Make it with:\n"
            f"    corl-collect --env {name} --quality {quality}{root_opt}\n"
            f"(or, if you published it to a Hub repository: corl-data pull hf://YOUR-ORG/YOUR-REPO "
            f"--env {name} --quality {quality})")
    return read_dataset(file, verify=verify, task=name, quality=quality)
