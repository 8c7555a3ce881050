"""The checks every dataset reader shares: the corl-bench HDF5 loader and the Minari and D4RL
importers run the same ones, before anything is written.

- `check_structure`: what `OfflineDataset` holds fits together (rows, 2-D observations and actions,
  an episode index whose every field has one entry per episode and whose lengths are positive).
- `check_declared_sizes`: an HDF5 file's arrays, by their declared shapes, before any is read: an
  uncompressed array may not declare more than the file holds, a compressed one not more than
  this machine's memory (a gzip header of (2^31, 39) is refused, not allocated).
- `real_array` and `nonfinite_counts`/`refuse_nonfinite`: numbers only (complex, string, object
  data refused), and non-finite values refused unless asked for.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

#: A compressed array may declare at most this many times the bytes its file stores; gzip of
#: real observation data gains 2-10x, so 1,000x is a lie, not data.
MAX_COMPRESSION_RATIO = 1000


def available_memory() -> int:
    """Bytes of physical memory (the whole machine's: a bound, not a promise)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 1 << 40


def check_structure(n: int, observations: np.ndarray, actions: np.ndarray, episodes: Mapping[str, np.ndarray],
                    task_dims: tuple[int, int] | None = None) -> None:
    """ValueError (one line) unless the arrays and the episode index fit together."""
    if n == 0:
        raise ValueError("the dataset holds no transitions (0 rows)")
    for name, arr in (("observations", observations), ("actions", actions)):
        if arr.ndim != 2:
            raise ValueError(f"{name} have shape {arr.shape}; corl-bench reads flat vectors, (rows, dim)")
    if task_dims is not None and (observations.shape[1], actions.shape[1]) != tuple(task_dims):
        raise ValueError(f"observations of {observations.shape[1]} and actions of {actions.shape[1]}, the task "
                         f"declares {task_dims[0]} and {task_dims[1]}")
    starts, lengths = np.asarray(episodes["start"]), np.asarray(episodes["length"])
    count = len(starts)
    if len(lengths) != count:
        raise ValueError(f"the episode index has {count} starts and {len(lengths)} lengths")
    if count == 0:
        raise ValueError("the episode index is empty")
    if np.any(lengths < 1):
        bad = int(np.flatnonzero(lengths < 1)[0])
        raise ValueError(f"episode {bad} has length {int(lengths[bad])} (every episode has at least one step)")
    for key, arr in episodes.items():
        if key in ("start", "length"):
            continue
        if len(np.asarray(arr)) != count:
            raise ValueError(f"episodes/{key} has {len(np.asarray(arr))} entries for {count} episodes")
    final = episodes.get("final_observations")
    if final is not None and np.asarray(final).shape[1:] != observations.shape[1:]:
        raise ValueError(f"episodes/final_observations have shape {np.asarray(final).shape}, observations "
                         f"{observations.shape}")


def check_declared_sizes(f: Any, source: Any, file_size: int) -> None:
    """Every array of an open HDF5 file `f`, by its declared shape: uncompressed ones within the
    file's size (all of them together too), compressed ones within MAX_COMPRESSION_RATIO times it
    and within this machine's memory. ValueError naming the array otherwise."""
    import h5py

    total, plain = [0], [0]
    memory = available_memory()

    def visit(name: str, node: Any) -> None:
        if not isinstance(node, h5py.Dataset):
            return
        nbytes = int(np.prod(node.shape, dtype=object)) * node.dtype.itemsize
        total[0] += nbytes
        if node.compression is None:
            plain[0] += nbytes
            if nbytes > file_size or plain[0] > file_size:
                raise ValueError(f"{source}: {name} declares shape {node.shape} ({nbytes:,} bytes), more than its "
                                 f"data file holds ({file_size:,} bytes)")
        elif nbytes > max(MAX_COMPRESSION_RATIO * file_size, 1 << 20) or nbytes > memory:
            raise ValueError(f"{source}: {name} declares shape {node.shape} ({nbytes:,} bytes) compressed in a file of "
                             f"{file_size:,} bytes: not data this machine can hold ({memory:,} bytes of memory)")
        if total[0] > max(memory, file_size):
            raise ValueError(f"{source}: the arrays up to {name} declare {total[0]:,} bytes in all, more than this "
                             f"machine's memory ({memory:,} bytes)")

    f.visititems(visit)


def real_array(x: Any, what: str, dtype: Any) -> np.ndarray:
    """`x` as a real array of `dtype`; complex, string or object data is refused (a cast would drop
    the imaginary part silently)."""
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{what} has dtype {a.dtype}; corl-bench imports real numbers only")
    return a.astype(dtype)


def nonfinite_counts(arrays: Mapping[str, np.ndarray]) -> dict[str, int]:
    """How many NaN or infinite values each array holds (only those that hold some)."""
    out = {}
    for k, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind == "f":
            bad = int(a.size - np.count_nonzero(np.isfinite(a)))
            if bad:
                out[k] = bad
    return out


def refuse_nonfinite(bad: Mapping[str, int], source: Any, allow: bool) -> None:
    """The one non-finite rule of every importer: refused unless `allow` (the counts then go in the
    metadata and on the card)."""
    if bad and not allow:
        raise ValueError(f"{source} holds non-finite values ({', '.join(f'{v:,} in {k}' for k, v in bad.items())}); "
                         "nothing was written. Import it anyway with --allow-nonfinite (the counts go on its card)")
