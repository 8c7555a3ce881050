"""Return normalization: the mean return of the data a run trained on, found and checked by sha256."""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

from corl_bench.results.read import RunResult
from corl_bench.results.store import RunFormatError


@functools.lru_cache(maxsize=256)
def _dataset_return(path: str, mtime_ns: int, size: int) -> tuple[str, float]:
    """(sha256, mean episode return) of a dataset file, checksum verified; cached per file version,
    since every seed of a group trained on the same files."""
    from corl_bench.data.format import read_dataset

    ds = read_dataset(path, verify=True)
    return str(ds.metadata.get("sha256")), float(ds.statistics()["mean_return"])


def data_return_range(run: RunResult,
                      data_root: str | os.PathLike[str] | None = None) -> tuple[list[float], list[float]]:
    """(low, high) per stream position for normalizing a return-metric run: low 0 and high the mean
    episode return of the dataset the run trained on, so 1.0 means "as good as its data".

    The dataset is the file recorded in config.json's `train_data` (or `data_root/<task>/<quality>.hdf5`),
    read with its checksum verified and required to be the recorded version (same sha256)."""
    from corl_bench.data.format import DatasetError

    entries = sorted(run.config.get("train_data") or [], key=lambda e: int(e["position"]))
    if len(entries) != run.n_tasks:
        raise RunFormatError(f"{run.path}: config.json records {len(entries)} training datasets for "
                             f"{run.n_tasks} tasks; cannot normalize its returns")
    highs = []
    for e in entries:
        if data_root is not None:
            path = Path(data_root) / e["task"] / f"{e['quality']}.hdf5"
        else:  # a published config records the path relative to the datasets root
            from corl_bench.data.cache import datasets_dir

            path = Path(e["path"]) if os.path.isabs(e["path"]) else datasets_dir() / e["path"]
        try:
            stat = path.stat()
            sha, high = _dataset_return(str(path.resolve()), stat.st_mtime_ns, stat.st_size)
        except (DatasetError, FileNotFoundError) as exc:
            raise RunFormatError(f"{run.path}: normalizing returns needs the training data of {e['task']}: "
                                 f"{exc} (or point --data-root at a copy of the run's datasets)") from exc
        if e.get("sha256") and sha != e["sha256"]:
            raise RunFormatError(f"{run.path}: {path} is not the dataset the run trained on (sha256 "
                                 f"{sha[:12]}..., recorded {e['sha256'][:12]}...)")
        if not math.isfinite(high) or high <= 0:
            raise RunFormatError(f"{run.path}: the mean episode return of {path} is {high}; "
                                 "normalizing by it is undefined (pass no --normalize-returns)")
        highs.append(high)
    return [0.0] * len(highs), highs
