"""`load_dataset`: a task's dataset from the local cache (or a Hub repo), verified."""

from __future__ import annotations

import os
from pathlib import Path

from corl_bench.data.cache import dataset_path
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import DatasetNotFoundError, read_dataset
from corl_bench.data.versions import get_data_version, version_root
from corl_bench.tasks import get_task


def load_dataset(task: str, quality: str = "expert", *, root: str | os.PathLike | None = None,
                 source: str | None = None, path: str | os.PathLike | None = None,
                 verify: bool = True, data_version: str | None = None) -> OfflineDataset:
    """Load the `quality` dataset of `task` (aliases accepted).

    `path` reads one file directly; `source="hf://org/repo"` downloads from the Hugging Face Hub
    into the cache first (checksum-verified); otherwise the local cache (`CORL_BENCH_HOME`) is used:
    the folder of `data_version` ("paper": what plain `corl-collect` makes for Meta-World) if given.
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
    if data_version is not None:
        root = version_root(data_version, root)
    file = dataset_path(name, quality, root)
    if not Path(file).exists():
        paper = dataset_path(name, quality, get_data_version("paper").root())
        if root is None and paper.exists():  # plain corl-collect of Meta-World writes the paper version
            raise DatasetNotFoundError(
                f"no {quality} dataset of {name} in {file.parent.parent} (the small data version); the paper "
                f"data version has one: load_dataset({name!r}, {quality!r}, data_version=\"paper\")")
        if data_version is not None:
            how = f" --data-version {data_version}"
        elif root is not None:
            how = f" --out {root}"
        else:  # the default cache: plain collection of Meta-World would fill the paper version instead
            how = " --data-version small" if get_task(name).suite == "metaworld" else ""
        raise DatasetNotFoundError(
            f"no {quality} dataset of {name} in {file.parent.parent}. Make it with:\n"
            f"    corl-collect --env {name} --quality {quality}{how}\n"
            f"(or, if you published it to a Hub repository: corl-data pull hf://YOUR-ORG/YOUR-REPO "
            f"--env {name} --quality {quality})")
    return read_dataset(file, verify=verify, task=name, quality=quality)
