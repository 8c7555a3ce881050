"""Checkpoints: `torch.save` of plain containers, loaded with `weights_only=True` (no pickled
objects). NumPy arrays are stored as tensors with a marker and come back as arrays."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from corl_bench.fsutil import atomic_path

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


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write `payload` atomically and durably (temporary file, fsync, rename, fsync of the folder):
    resume depends on it surviving a crash or a power cut, not only a kill."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(to_storable(payload), tmp)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint` (weights_only: no code runs on load)."""
    return from_storable(torch.load(path, map_location="cpu", weights_only=True))
