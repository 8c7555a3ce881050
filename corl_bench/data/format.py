"""The on-disk dataset format: one HDF5 file per dataset, flat D4RL arrays, an episode index,
JSON metadata, a sha256 of the data and a sha256 of the metadata.

Layout (format version 1):
  /observations (N, d) float32, /actions (N, a) float32, /rewards (N,) float32,
  /terminals (N,) bool, /timeouts (N,) bool, /infos/<key> (N, ...),
  /episodes/{start,length,return,success,seed} (E,), /episodes/final_observations (E, d)
  attrs: format, format_version, sha256 (the arrays), metadata (JSON), metadata_sha256 (its text)
Arrays are stored contiguous and uncompressed: a full load is one read per array and random
row access stays fast (gzip made loads about 20x slower). Writers write a temporary file, fsync
it, then rename. The metadata checksum came after the first files were written: a file without
it still loads, its metadata then checked only against the data (sha256, dims, counts).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from corl_bench.data.cache import QUALITIES, datasets_dir
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.errors import DatasetError, DatasetNotFoundError
from corl_bench.fsutil import atomic_path
from corl_bench.jsonutil import json_default, loads

FORMAT_VERSION = 1
FORMAT_NAME = "corl-bench-hdf5"
METADATA_CHECKSUM_ATTR = "metadata_sha256"

# what h5py and numpy raise on a damaged file (h5py raises RuntimeError for some header damage)
_READ_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError, AttributeError, IndexError,
                UnicodeError, OverflowError)


def _known_task(name: Any) -> bool:
    from corl_bench.tasks import list_tasks

    return isinstance(name, str) and name in set(list_tasks())


def rebuild_hint(metadata: dict[str, Any] | None, path: str | os.PathLike | None = None) -> str:
    """The `corl-collect` command that rebuilds a dataset, from its metadata when readable, else from
    its place in the cache layout; `--out` names where it is when that is not the default cache."""
    meta = metadata if isinstance(metadata, dict) else {}
    p = Path(path) if path is not None else None
    task, quality = meta.get("task"), meta.get("quality")
    if not (_known_task(task) and quality in QUALITIES):
        task = quality = None
        if p is not None and _known_task(p.parent.name) and p.stem in QUALITIES:
            task, quality = p.parent.name, p.stem
    parts = ["corl-collect", "--env", task or "TASK", "--quality", quality or "QUALITY"]
    for key in ("episodes", "seed"):
        if task is not None and isinstance(meta.get(key), int) and not isinstance(meta.get(key), bool):
            parts += [f"--{key}", str(meta[key])]
    if p is not None:
        if task is not None and p.parent.name == task and p.name == f"{quality}.hdf5":
            root = p.parent.parent
            try:
                in_cache = root.resolve() == datasets_dir().resolve()
            except OSError:
                in_cache = False
            if not in_cache:
                parts += ["--out", str(root)]
        else:
            parts += ["--out", str(p)]
    return " ".join(parts + ["--force"])


def _digest_update(h: Any, name: str, arr: np.ndarray) -> None:
    arr = np.ascontiguousarray(arr)
    h.update(f"{name}|{arr.dtype.str}|{arr.shape}".encode())
    h.update(memoryview(arr).cast("B") if arr.size else b"")  # a zero in the shape: no bytes, not a cast error


def data_checksum(arrays: dict[str, np.ndarray], episodes: dict[str, np.ndarray]) -> str:
    """sha256 over every array (name, dtype, shape, bytes) in a fixed order."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        _digest_update(h, k, arrays[k])
    for k in sorted(episodes):
        _digest_update(h, f"episodes/{k}", episodes[k])
    return h.hexdigest()


def metadata_checksum(text: str) -> str:
    """sha256 of the stored metadata JSON text; the metadata holds the data sha256, so this binds
    task, quality, dims, seeds and counts to the arrays."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _canonical_arrays(ds: OfflineDataset) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    arrays = {"observations": ds.observations.astype(np.float32), "actions": ds.actions.astype(np.float32),
              "rewards": ds.rewards.astype(np.float32), "terminals": ds.terminals.astype(bool),
              "timeouts": ds.timeouts.astype(bool)}
    arrays.update({f"infos/{k}": np.asarray(v) for k, v in ds.infos.items()})
    ep = ds.episode_index
    episodes = {"start": ep["start"].astype(np.int64), "length": ep["length"].astype(np.int64),
                "return": ep["return"].astype(np.float64), "success": ep["success"].astype(bool),
                "seed": ep["seed"].astype(np.int64)}
    if "final_observations" in ep:
        episodes["final_observations"] = ep["final_observations"].astype(np.float32)
    return arrays, episodes


def _differing_rows(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Indices of the rows whose bytes differ, as the checksum sees them (NaN equals the same NaN,
    -0.0 differs from 0.0)."""
    if len(u) == 0:
        return np.zeros(0, np.int64)
    bu = np.ascontiguousarray(u).reshape(len(u), -1).view(np.uint8)
    bv = np.ascontiguousarray(v).reshape(len(v), -1).view(np.uint8)
    return np.flatnonzero(np.any(bu != bv, axis=1))


def first_difference(a: OfflineDataset, b: OfflineDataset) -> str | None:
    """Where two datasets' checksummed arrays first differ (array, episode, step in it), or None
    when every array is equal: what a sha256 mismatch alone cannot tell."""
    arrays_a, episodes_a = _canonical_arrays(a)
    arrays_b, episodes_b = _canonical_arrays(b)
    starts = episodes_a["start"]
    for group, xa, xb in (("", arrays_a, arrays_b), ("episodes/", episodes_a, episodes_b)):
        for k in sorted(set(xa) | set(xb)):
            name = group + k
            if k not in xa or k not in xb:
                return f"{name} exists in only one of them"
            u, v = xa[k], xb[k]
            if u.dtype != v.dtype or u.shape != v.shape:
                return f"{name}: {u.dtype}{list(u.shape)} against {v.dtype}{list(v.shape)}"
            rows = _differing_rows(u, v)
            if len(rows) == 0:
                continue
            r = int(rows[0])
            if group:
                return f"{name} first differs at episode {r} ({len(rows)} of {len(u)} episodes differ)"
            ep = int(np.searchsorted(starts, r, side="right") - 1)
            return (f"{name} first differs at episode {ep}, step {r - int(starts[ep])} (row {r}; "
                    f"{len(rows)} of {len(u)} rows differ)")
    return None


def write_dataset(ds: OfflineDataset, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> str:
    """Write `ds` to `path` atomically (temporary file, fsync, rename); returns the data sha256.

    An `OSError` (full disk, read-only directory) names `path` and leaves an existing file there
    untouched.
    """
    from corl_bench import __version__

    path = Path(path)
    arrays, episodes = _canonical_arrays(ds)
    for name in [*arrays, *(f"episodes/{k}" for k in episodes)]:  # what the reader would refuse is never written
        if not NAME_OK.fullmatch(name.split("/", 1)[-1]):
            raise DatasetError(f"{ascii(name)[:80]} is not a valid array name (letters, digits, '_', '.', '-'): "
                               f"nothing was written to {path}")
    digest = data_checksum(arrays, episodes)
    meta = dict(ds.metadata)
    meta.update(metadata or {})
    meta.update({"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "package_version": __version__,
                 "episodes": ds.num_episodes, "transitions": ds.num_transitions,
                 "obs_dim": ds.obs_dim, "act_dim": ds.act_dim, "sha256": digest})
    meta.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    text = json.dumps(meta, default=json_default)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for k, v in arrays.items():
                f.create_dataset(k, data=v)
            g = f.create_group("episodes")
            for k, v in episodes.items():
                g.create_dataset(k, data=v)
            f.attrs["format"] = FORMAT_NAME
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["sha256"] = digest
            f.attrs["metadata"] = text
            f.attrs[METADATA_CHECKSUM_ATTR] = metadata_checksum(text)
    return digest


_REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")
#: Array names a file may use (infos/<key> and episodes/<key> included): printable ASCII words.
NAME_OK = re.compile(r"[A-Za-z0-9_.-]{1,64}")
#: numpy dtype kinds the format holds: bool, signed and unsigned integers, floats (never complex,
#: strings or objects, which a foreign writer could plant).
_KINDS = "biuf"


def _check_layout(f: h5py.File, path: Path) -> None:
    """Every array the reader would load, checked before one byte is allocated: a plain dataset
    under a valid name, a bool/int/float dtype, at most 3 dimensions, and a declared size that
    fits in the file (the format is uncompressed, so a (2^40, 39) header in a small file is a lie)."""
    size = path.stat().st_size
    declared = [0]  # bytes of every array together: many small lies add up as well as one big one

    def check(node: Any, name: str) -> None:
        if not isinstance(node, h5py.Dataset):
            raise ValueError(f"{name} is not an array")
        dt = node.dtype
        if dt.kind not in _KINDS or dt.fields is not None or dt.subdtype is not None:
            raise ValueError(f"{name} has dtype {dt} (the format holds bool, integer and float arrays)")
        if node.ndim > 3 or node.compression is not None:
            raise ValueError(f"{name} has {node.ndim} dimensions{' and is compressed' if node.compression else ''}")
        nbytes = int(np.prod(node.shape, dtype=object)) * dt.itemsize
        if nbytes > size:
            raise ValueError(f"{name} declares shape {node.shape} ({nbytes:,} bytes), more than the whole file "
                             f"({size:,} bytes)")
        if node.id.get_storage_size() < nbytes:  # contiguous and uncompressed: every declared byte is stored
            raise ValueError(f"{name} declares {nbytes:,} bytes but the file stores {node.id.get_storage_size():,} "
                             "of them")
        declared[0] += nbytes
        if declared[0] > size:
            raise ValueError(f"the arrays up to {name} declare {declared[0]:,} bytes in all, more than the whole file "
                             f"({size:,} bytes)")

    def names(group: Any, prefix: str) -> list[str]:
        out = []
        for raw in group:
            key = raw.decode("utf-8", "surrogateescape") if isinstance(raw, bytes) else str(raw)
            if not NAME_OK.fullmatch(key):
                shown = repr(key.encode("utf-8", "surrogateescape"))[2:-1][:80]  # the raw bytes, escaped
                raise ValueError(f"{prefix}{shown} is not a valid array name (letters, digits, '_', '.', '-')")
            out.append(key)
        return out

    for k in _REQUIRED:
        if k not in f:
            raise ValueError(f"the array {k} is missing")
        check(f[k], k)
    if "episodes" not in f or not isinstance(f["episodes"], h5py.Group):
        raise ValueError("the episode index is missing")
    for group in ("infos", "episodes"):
        if group in f:
            if not isinstance(f[group], h5py.Group):
                raise ValueError(f"{group} is not a group")
            for k in names(f[group], f"{group}/"):
                check(f[group][k], f"{group}/{k}")
    n = f["observations"].shape[0] if f["observations"].ndim else -1
    for k in _REQUIRED[1:]:
        if not f[k].shape or f[k].shape[0] != n:
            raise ValueError(f"{k} has {f[k].shape[0] if f[k].shape else 0} rows, observations {n}")


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _header(f: h5py.File) -> tuple[dict[str, Any] | None, str | None, bool | None]:
    """(metadata, its text, whether its checksum matches: None when the file has no metadata checksum)."""
    if "metadata" not in f.attrs:
        return None, None, None
    text = _text(f.attrs["metadata"])
    meta = loads(text, "the metadata")
    if not isinstance(meta, dict):
        raise ValueError("the metadata is not a JSON object")
    if METADATA_CHECKSUM_ATTR not in f.attrs:
        return meta, text, None
    return meta, text, _text(f.attrs[METADATA_CHECKSUM_ATTR]) == metadata_checksum(text)


def _metadata_problem(meta: dict[str, Any] | None, meta_ok: bool | None, stored: str) -> str | None:
    """Why the metadata cannot be trusted, or None."""
    if meta is None:
        return "it has no metadata"
    if meta_ok is False:
        return "its metadata fails its checksum (the metadata block was altered or damaged)"
    if meta.get("sha256") != stored:
        return (f"its metadata names data sha256 {str(meta.get('sha256'))[:12]}..., the file's is {stored[:12]}... "
                "(the metadata block was altered or damaged)")
    return None


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a dataset file, without reading its arrays (its checksum is checked)."""
    path = Path(path)
    if not path.exists():
        raise DatasetNotFoundError(f"no dataset file at {path}")
    meta = None
    try:
        with h5py.File(path, "r") as f:
            meta, _text_unused, meta_ok = _header(f)
            stored = _text(f.attrs["sha256"]) if "sha256" in f.attrs else ""
    except _READ_ERRORS as exc:
        raise DatasetError(f"{path} is not a readable corl-bench dataset ({exc}); rebuild it with: "
                           f"{rebuild_hint(meta, path)}") from exc
    problem = _metadata_problem(meta, meta_ok, stored)
    if problem:
        raise DatasetError(f"{path}: {problem}; rebuild it with: {rebuild_hint(None, path)}")
    assert meta is not None
    return meta


def _counts_problem(meta: dict[str, Any], ds: OfflineDataset) -> str | None:
    for key, actual in (("episodes", ds.num_episodes), ("transitions", ds.num_transitions),
                        ("obs_dim", ds.obs_dim), ("act_dim", ds.act_dim)):
        if key in meta and meta[key] != actual:
            return f"its metadata says {key} {meta[key]!r}, the data has {actual}"
    return None


def check_identity(ds: OfflineDataset, task: str | None, quality: str | None) -> None:
    """Refuse a dataset whose metadata names another task or quality than the one asked for."""
    meta = ds.metadata
    have_t, have_q = meta.get("task"), meta.get("quality")
    if (task is not None and have_t not in (None, task)) or (quality is not None and have_q not in (None, quality)):
        raise DatasetError(f"{ds.path} holds {have_t}/{have_q}, not {task or have_t}/{quality or have_q} (by its "
                           f"metadata): it is in the wrong place. Rebuild it with: "
                           f"{rebuild_hint({'task': task, 'quality': quality}, ds.path)}")


def read_dataset(path: str | os.PathLike, verify: bool = True, *, task: str | None = None,
                 quality: str | None = None) -> OfflineDataset:
    """Load a dataset file; checks the format version and (with `verify`) the data and metadata
    checksums and that the metadata's counts and dims are the data's. `task`/`quality`, when given,
    must be the ones the metadata names.

    A truncated, altered or foreign file raises `DatasetError` naming the file and the command
    that rebuilds it; nothing partially read is returned.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetNotFoundError(f"no dataset file at {path}")
    meta: dict[str, Any] | None = None
    try:
        with h5py.File(path, "r") as f:
            meta, _text_unused, meta_ok = _header(f)
            fmt, version = f.attrs.get("format"), f.attrs.get("format_version")
            if fmt != FORMAT_NAME:
                raise DatasetError(f"{path} is not a corl-bench dataset (format {fmt!r}); import foreign "
                                   "files with corl_bench.data.importers")
            if int(version) != FORMAT_VERSION:
                raise DatasetError(f"{path} has format version {version}, this corl-bench reads version "
                                   f"{FORMAT_VERSION}; rebuild it with: {rebuild_hint(meta, path)}")
            stored = _text(f.attrs["sha256"])
            _check_layout(f, path)
            arrays = {k: f[k][()] for k in _REQUIRED}
            if "infos" in f:
                arrays.update({f"infos/{k}": f["infos"][k][()] for k in f["infos"]})
            episodes = {k: f["episodes"][k][()] for k in f["episodes"]}
    except DatasetError:
        raise
    except MemoryError:  # a good file larger than this machine's memory is not a damaged one
        raise DatasetError(f"{path}: not enough memory to load its {path.stat().st_size:,} bytes (the file itself "
                           "is not known to be damaged); free memory or use a machine with more") from None
    except _READ_ERRORS as exc:
        raise DatasetError(f"{path} is corrupted or truncated ({exc}); rebuild it with: "
                           f"{rebuild_hint(meta, path)}") from exc
    if verify:
        actual = data_checksum(arrays, episodes)
        if actual != stored:
            raise DatasetError(f"{path} failed its checksum (stored sha256 {stored[:12]}..., data {actual[:12]}...): "
                               f"the file was altered or damaged. Rebuild it with: {rebuild_hint(meta, path)}")
        problem = _metadata_problem(meta, meta_ok, stored)
        if problem:
            raise DatasetError(f"{path}: {problem}. Rebuild it with: {rebuild_hint(None, path)}")
    try:
        ds = OfflineDataset(arrays, episodes, meta, path=str(path))
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise DatasetError(f"{path} is inconsistent ({exc}); rebuild it with: {rebuild_hint(meta, path)}") from exc
    if verify:
        problem = _counts_problem(ds.metadata, ds)
        if problem:
            raise DatasetError(f"{path}: {problem}. Rebuild it with: {rebuild_hint(None, path)}")
    ds.metadata_checksummed = bool(meta_ok)
    check_identity(ds, task, quality)
    return ds


def verify_dataset(path: str | os.PathLike) -> dict[str, Any]:
    """Check a file fully; returns its metadata or raises `DatasetError`."""
    ds = read_dataset(path, verify=True)
    return ds.metadata
