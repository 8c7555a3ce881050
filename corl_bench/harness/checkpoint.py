"""Checkpoints: `torch.save` of plain containers, loaded with `weights_only=True` (no pickled
objects). NumPy arrays are stored as tensors with a marker and come back as arrays. A run's
checkpoints carry sha256s that are verified before a load (`CheckpointStore`)."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch

from corl_bench.fsutil import atomic_write_bytes, atomic_write_text, install_file, remove_stale_temporaries, temp_path

_ND = "__ndarray__"


def to_storable(obj: Any) -> Any:
    """Replace numpy arrays/scalars by tensors (marked) and tuples by lists, recursively."""
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError("object arrays cannot be checkpointed safely")
        return {_ND: torch.from_numpy(np.ascontiguousarray(obj).copy()), "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_storable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_storable(v) for v in obj]
    return obj


def from_storable(obj: Any) -> Any:
    """Inverse of `to_storable`."""
    if isinstance(obj, dict):
        if _ND in obj:
            return obj[_ND].numpy().reshape(obj["shape"])
        return {k: from_storable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [from_storable(v) for v in obj]
    return obj


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: damaged (its sha256 differs from the one recorded when it
    was written), truncated, or not a corl-bench checkpoint. The message is one line with the way out."""


def serialize(payload: dict[str, Any]) -> bytes:
    """The bytes `save_checkpoint` writes for `payload`."""
    buf = io.BytesIO()
    torch.save(to_storable(payload), buf)
    return buf.getvalue()


def deserialize(data: bytes, name: str | os.PathLike) -> dict[str, Any]:
    """Checkpoint bytes back to the payload (weights_only: no code runs); CheckpointError naming
    `name` for anything that is not a checkpoint of plain containers and tensors."""
    try:
        return from_storable(torch.load(io.BytesIO(data), map_location="cpu", weights_only=True))
    except pickle.UnpicklingError:
        raise CheckpointError(f"{name} holds objects other than tensors and plain containers (a pickle); corl-bench "
                              "never writes those and will not load it") from None
    except (RuntimeError, EOFError, ValueError, OSError, KeyError, TypeError, AttributeError, IndexError) as exc:
        raise CheckpointError(f"{name} is not a readable checkpoint ({' '.join(str(exc).split())[:120]})") from None


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write `payload` atomically and durably (temporary file, fsync, rename, fsync of the folder):
    resume depends on it surviving a crash or a power cut, not only a kill."""
    path = Path(path)
    atomic_write_bytes(path, serialize(payload))
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint` (weights_only: no code runs on load)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: {exc.strerror or exc}") from None
    return deserialize(data, path)


class CheckpointStore:
    """The checkpoints of one run: `latest.pt`, the one before it (`previous.pt`, kept until a newer
    one is written and verified), the task-boundary ones (`taskNN.pt`), and `latest.json`, which
    records what the latest holds and the sha256 of every file.

    A save writes a temporary, fsyncs it and reads it back against its sha256; only then does the
    old latest become `previous.pt` and the new one `latest.pt`, and `latest.json` is replaced last.
    A kill at any point leaves `latest.json` describing a file that verifies (the latest, or in the
    window between the renames the previous one). A load verifies the bytes before unpickling them.
    """

    MARKER = "latest.json"
    LATEST = "latest.pt"
    PREVIOUS = "previous.pt"

    def __init__(self, directory: str | os.PathLike) -> None:
        self.dir = Path(directory)
        #: (sha256, file) of the checkpoint last verified here (saved or loaded): which file holds
        #: the marker's checkpoint, without reading it again
        self._good: tuple[str, str] | None = None

    @property
    def run_dir(self) -> Path:
        return self.dir.parent

    def marker(self) -> dict[str, Any] | None:
        """latest.json, or None when absent or unreadable."""
        try:
            m = json.loads((self.dir / self.MARKER).read_text())
        except (OSError, ValueError, RecursionError):
            return None
        return m if isinstance(m, dict) else None

    def _holder(self, digest: str) -> str | None:
        """The file (latest.pt, or previous.pt after a kill between a save's two renames) whose
        bytes hash to `digest`, None when neither does."""
        if self._good is not None and self._good[0] == digest and (self.dir / self._good[1]).exists():
            return self._good[1]
        for name in (self.LATEST, self.PREVIOUS):
            if self._verified(name, digest) is not None:
                return name
        return None

    def exists(self) -> bool:
        return (self.dir / self.LATEST).exists() or (self.dir / self.PREVIOUS).exists()

    def _write_verified(self, data: bytes, name: str) -> tuple[Path, str]:
        """A temporary beside `name` holding `data`, fsynced and read back; (its path, sha256)."""
        digest = sha256_hex(data)
        tmp = temp_path(self.dir / name)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            if sha256_hex(tmp.read_bytes()) != digest:
                raise OSError(errno.EIO, "the checkpoint read back differs from what was written", str(tmp))
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise OSError(exc.errno, exc.strerror or str(exc), str(self.dir / name)) from exc
        return tmp, digest

    def save(self, payload: dict[str, Any], info: dict[str, Any], task_file: str | None = None) -> Path:
        """Write `payload` as the latest checkpoint (and as `task_file` too, if given); `info` (tag,
        task, steps, phase) goes into latest.json beside the sha256s."""
        data = serialize(payload)
        old = self.marker()
        tasks = dict(old.get("tasks", {})) if old and isinstance(old.get("tasks"), dict) else {}
        if task_file is not None:
            tmp, digest = self._write_verified(data, task_file)
            install_file(tmp, self.dir / task_file)
            tasks[task_file] = digest
        tmp, digest = self._write_verified(data, self.LATEST)
        latest, previous = self.dir / self.LATEST, None
        try:
            if old is not None and isinstance(old.get("sha256"), str):
                # the checkpoint the marker names becomes the previous one: it is latest.pt, or, after a
                # kill between a save's renames, already previous.pt (then latest.pt is the unrecorded
                # newer file, simply overwritten); a file that verifies is never replaced by one that does not
                holder = self._holder(old["sha256"])
                if holder == self.LATEST:
                    os.replace(latest, self.dir / self.PREVIOUS)
                if holder is not None:
                    previous = {k: v for k, v in old.items() if k not in ("previous", "tasks", "file")}
            os.replace(tmp, latest)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise OSError(exc.errno, exc.strerror or str(exc), str(latest)) from exc
        record = {**info, "file": self.LATEST, "sha256": digest, "previous": previous, "tasks": tasks}
        atomic_write_text(self.dir / self.MARKER, json.dumps(record))
        self._good = (digest, self.LATEST)
        return latest

    def _verified(self, name: str, digest: str) -> bytes | None:
        """The bytes of `name` if they hash to `digest`, else None."""
        try:
            data = (self.dir / name).read_bytes()
        except OSError:
            return None
        return data if sha256_hex(data) == digest else None

    def load(self, trust: bool = False) -> dict[str, Any]:
        """The payload latest.json describes, verified; CheckpointError (one line, with the way
        back to the previous checkpoint where one verifies) otherwise. A latest.pt that no marker
        describes (removed, emptied, or written before markers existed) cannot be verified and is
        loaded only with `trust`: the user's word for it, given by name."""
        remove_stale_temporaries(self.dir)
        m = self.marker()
        latest = self.dir / self.LATEST
        if m is None and (self.dir / self.MARKER).exists() and not trust:
            raise CheckpointError(f"{self.dir / self.MARKER} is damaged, so no checkpoint can be verified; start the "
                                  f"run again (move {self.run_dir} away first)")
        if m is None or not isinstance(m.get("sha256"), str):
            if not latest.exists():
                raise CheckpointError(f"{self.dir} holds no checkpoint to resume from (expected {self.LATEST})")
            if not trust:
                what = "is missing" if not (self.dir / self.MARKER).exists() else "records no sha256"
                raise CheckpointError(f"{self.dir / self.MARKER} {what}, so {latest} cannot be verified and was not "
                                      f"loaded; if you know it is this run's, resume with corl-run --resume "
                                      f"{self.run_dir} --trust-checkpoint")
            return load_checkpoint(latest)
        for name in (self.LATEST, self.PREVIOUS):  # previous: a kill between its two renames
            data = self._verified(name, m["sha256"])
            if data is not None:
                self._good = (m["sha256"], name)
                return deserialize(data, self.dir / name)
        prev = m.get("previous") if isinstance(m.get("previous"), dict) else None
        what = "is missing" if not latest.exists() else "is damaged: its sha256 is not the one recorded when it was " \
                                                        "written"
        if prev and isinstance(prev.get("sha256"), str) and self._verified(self.PREVIOUS, prev["sha256"]):
            fix = (f"the previous checkpoint (global step {prev.get('global_step')}) verifies: go back to it with "
                   f"corl-run --resume {self.run_dir} --previous-checkpoint")
        else:
            fix = f"no intact checkpoint is left: start the run again (move {self.run_dir} away first)"
        raise CheckpointError(f"{latest} {what}; {fix}")

    def load_task_file(self, name: str) -> dict[str, Any]:
        """The task-boundary checkpoint `name` (e.g. `task03.pt`), verified against the sha256
        latest.json recorded when it was written; CheckpointError (one line) otherwise."""
        m = self.marker() or {}
        digest = (m.get("tasks") or {}).get(name) if isinstance(m.get("tasks"), dict) else None
        if not isinstance(digest, str):
            raise CheckpointError(f"{self.dir / self.MARKER} records no {name}: this run kept no checkpoint of "
                                  "that task boundary")
        data = self._verified(name, digest)
        if data is None:
            what = "is missing" if not (self.dir / name).exists() else "is damaged (its sha256 is not the one recorded)"
            raise CheckpointError(f"{self.dir / name} {what}; it was not used")
        return deserialize(data, self.dir / name)

    def restore_previous(self) -> dict[str, Any]:
        """Make the verified previous checkpoint the latest again (the damaged latest is kept as
        `latest.pt.damaged`); returns the marker now in force."""
        m = self.marker() or {}
        if isinstance(m.get("sha256"), str) and self._verified(self.LATEST, m["sha256"]) is not None:
            raise CheckpointError(f"{self.dir / self.LATEST} verifies: there is nothing to go back from (resume "
                                  "without --previous-checkpoint)")
        prev = m.get("previous") if isinstance(m.get("previous"), dict) else None
        if not prev or not isinstance(prev.get("sha256"), str):
            raise CheckpointError(f"{self.dir} records no previous checkpoint to go back to")
        data = self._verified(self.PREVIOUS, prev["sha256"])
        if data is None:
            raise CheckpointError(f"{self.dir / self.PREVIOUS} does not verify either: no intact checkpoint is left; "
                                  f"start the run again (move {self.run_dir} away first)")
        latest = self.dir / self.LATEST
        if latest.exists():
            os.replace(latest, self.dir / f"{self.LATEST}.damaged")
        tmp, digest = self._write_verified(data, self.LATEST)
        install_file(tmp, latest)
        atomic_write_text(self.dir / self.MARKER, json.dumps(
            {**prev, "file": self.LATEST, "sha256": digest, "previous": None, "tasks": m.get("tasks", {})}))
        self._good = (digest, self.LATEST)
        return self.marker() or {}
