"""The local dataset cache: `$CORL_BENCH_HOME` (default `~/.cache/corl-bench`), one file per
(task, quality) under `datasets/<task>/<quality>.hdf5`."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from corl_bench.data.errors import DatasetLockedError

QUALITIES = ("expert", "medium", "random")


def home() -> Path:
    """The corl-bench cache root."""
    env = os.environ.get("CORL_BENCH_HOME")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "corl-bench"


def datasets_dir(root: str | os.PathLike | None = None) -> Path:
    """The datasets root: `root`, else `$CORL_BENCH_HOME/datasets`."""
    return Path(root).expanduser() if root is not None else home() / "datasets"


def dataset_path(task: str, quality: str, root: str | os.PathLike | None = None) -> Path:
    """Where the dataset of canonical task `task` and `quality` lives in the cache."""
    if quality not in QUALITIES:
        from corl_bench.naming import unknown_name_error

        raise unknown_name_error("quality", quality, QUALITIES)
    return datasets_dir(root) / task / f"{quality}.hdf5"


def list_cached(root: str | os.PathLike | None = None) -> list[tuple[str, str, Path]]:
    """(task, quality, path) of every dataset file in the cache."""
    base = datasets_dir(root)
    if not base.exists():
        return []
    return [(p.parent.name, p.stem, p) for p in sorted(base.glob("*/*.hdf5"))]


def lock_path(target: str | os.PathLike) -> Path:
    """The lock file of a dataset file: `.<name>.lock` beside it."""
    target = Path(target)
    return target.with_name(f".{target.name}.lock")


@contextlib.contextmanager
def dataset_lock(target: str | os.PathLike, doing: str = "writing") -> Iterator[None]:
    """Hold the per-dataset lock of `target` (an OS-level file lock, released even if the process is
    killed) while writing it; raises `DatasetLockedError` at once if another process holds it."""
    from filelock import FileLock, Timeout

    target = Path(target)
    path = lock_path(target)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path.parent)) from exc
    lock = FileLock(str(path), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        msg = (f"another process is already {doing} {target} (it holds the lock {path}); wait for it to finish, "
               "then run this again (it will find the dataset or resume the work)")
        raise DatasetLockedError(msg) from None
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    try:
        yield
    finally:
        lock.release()
