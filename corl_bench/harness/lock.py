"""One run directory, one process: an OS-level lock held for the whole of a run or a resume.

Two `corl-run`s writing into one directory interleave their logs and overwrite each other's
checkpoints and metrics under one config. The lock (`.corl-run.lock`, released by the OS even when
the holder is killed) makes the second one stop at once, naming the first; `.corl-run.owner.json`
beside it says who holds it (the lock file itself is truncated by every process that tries it).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from corl_bench.fsutil import atomic_write_text

LOCK_FILE = ".corl-run.lock"
OWNER_FILE = ".corl-run.owner.json"


class RunDirectoryBusy(RuntimeError):
    """Another process holds the run directory's lock."""


def _owner_text(run_dir: Path) -> str:
    try:
        o = json.loads((run_dir / OWNER_FILE).read_text())
        return (f"pid {int(o['pid'])} on {str(o.get('host', '?'))[:64]}, since {str(o.get('since', '?'))[:32]}: "
                f"{' '.join(str(o.get('command', '')).split())[:200]}")
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return "a process that has not said who it is yet"


def _acquire(run_dir: Path) -> Any:
    """`run_dir`'s lock, held now; RunDirectoryBusy (naming the owner) if another process has it."""
    from filelock import FileLock, Timeout

    lock = FileLock(str(run_dir / LOCK_FILE), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise RunDirectoryBusy(
            f"{run_dir} is in use by another corl-run ({_owner_text(run_dir)}); wait for it to stop, or give this "
            f"run another --out or --tag. Once it has stopped, the same run continues with: corl-run --resume "
            f"{run_dir}") from None
    return lock


def check_free(run_dir: str | os.PathLike) -> None:
    """RunDirectoryBusy now if another process holds `run_dir`'s lock (nothing is created: a
    directory that does not exist yet is free). A run calls this before it loads its data, so a
    second run into a busy directory stops at once, not after minutes of loading."""
    run_dir = Path(run_dir)
    if not (run_dir / LOCK_FILE).exists():
        return
    lock = _acquire(run_dir)
    lock.release()


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike, doing: str = "run") -> Iterator[None]:
    """Hold `run_dir`'s lock (creating the directory); RunDirectoryBusy at once if another process has it."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = _acquire(run_dir)
    try:
        atomic_write_text(run_dir / OWNER_FILE, json.dumps(
            {"pid": os.getpid(), "host": socket.gethostname(), "doing": doing,
             "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": " ".join(sys.argv)}))
        yield
    finally:
        with contextlib.suppress(OSError):
            (run_dir / OWNER_FILE).unlink()
        lock.release()
