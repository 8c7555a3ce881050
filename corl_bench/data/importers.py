"""Importers for data people already have: D4RL-style HDF5 files and the CoD authors' pickles.

Both produce an `OfflineDataset` (and, with `out=`, a corl-bench file). Pickles can run code
when loaded, so `import_cod_pickle` refuses unless the caller passes `trusted=True`.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from corl_bench.data.checks import check_declared_sizes, nonfinite_counts, real_array, refuse_nonfinite
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import NAME_OK, write_dataset


def _finish(ds: OfflineDataset, out: str | os.PathLike | None) -> OfflineDataset:
    if out is not None:
        write_dataset(ds, out)
    return ds


def import_d4rl_hdf5(path: str | os.PathLike, *, task: str | None = None, quality: str | None = None,
                     out: str | os.PathLike | None = None, allow_nonfinite: bool = False) -> OfflineDataset:
    """Read a D4RL-style HDF5 (`observations, actions, rewards, terminals|dones, timeouts`,
    optional `next_observations`, `infos/*`). Episodes end at terminals or timeouts; when
    `next_observations` exist, each episode's last one becomes its final observation. The checks
    of every reader (corl_bench.data.checks) run first: declared sizes before any array is read,
    real numbers only, array names the format can hold, non-finite values refused unless
    `allow_nonfinite` (their counts then go in the metadata)."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path} is not a readable HDF5 file ({' '.join(str(exc).split())[:100]})") from None
    with f:
        check_declared_sizes(f, path, path.stat().st_size)

        def get(k: str, dtype: Any = np.float32) -> np.ndarray | None:
            if k not in f:
                return None
            if not isinstance(f[k], h5py.Dataset):
                raise ValueError(f"{path}: {k} is not an array")
            return real_array(f[k][()], f"{path}: {k}", dtype)

        obs, act, rew = get("observations"), get("actions"), get("rewards")
        if obs is None or act is None or rew is None:
            raise ValueError(f"{path} lacks observations/actions/rewards; found {sorted(f.keys())}")
        n = len(obs)
        terminals = get("terminals", bool)
        if terminals is None:
            terminals = get("dones", bool)
        terminals = np.zeros(n, bool) if terminals is None else terminals.reshape(n)
        timeouts = get("timeouts", bool)
        timeouts = np.zeros(n, bool) if timeouts is None else timeouts.reshape(n)
        nxt = get("next_observations")
        infos = {}
        if "infos" in f:
            for k in f["infos"]:
                if not NAME_OK.fullmatch(str(k)):
                    raise ValueError(f"{path}: infos/{ascii(str(k))[:60]} is not a valid array name (letters, digits, "
                                     "'_', '.', '-'); nothing was written")
                infos[f"infos/{k}"] = real_array(f["infos"][k][()], f"{path}: infos/{k}", f["infos"][k].dtype
                                                 if f["infos"][k].dtype.kind in "biuf" else np.float32)
    bad = nonfinite_counts({"observations": obs, "actions": act, "rewards": rew,
                            **({"next_observations": nxt} if nxt is not None else {})})
    refuse_nonfinite(bad, path, allow_nonfinite)
    arrays = {"observations": obs, "actions": act, "rewards": rew, "terminals": terminals, "timeouts": timeouts,
              **infos}
    meta: dict[str, Any] = {"task": task, "quality": quality, "imported_from": str(path), "importer": "d4rl-hdf5"}
    if bad:
        meta["nonfinite"] = bad
    ds = OfflineDataset(arrays, metadata=meta)
    if nxt is not None:
        ep = dict(ds.episode_index)
        ep["final_observations"] = nxt[ep["start"] + ep["length"] - 1]
        ds = OfflineDataset(arrays, ep, ds.metadata)
    return _finish(ds, out)


def episodes_to_dataset(episodes: Sequence[dict[str, Any]], metadata: dict[str, Any] | None = None) -> OfflineDataset:
    """Concatenate per-episode dicts (observations, actions, rewards, optional terminals,
    timeouts, next_observations, success/infos) into one `OfflineDataset`."""
    if not episodes:
        raise ValueError("no episodes to import")
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("observations", "actions", "rewards", "terminals",
                                                         "timeouts", "infos/success")}
    finals, lengths, seeds = [], [], []
    for i, ep in enumerate(episodes):
        obs = np.asarray(ep["observations"], np.float32)
        act = np.asarray(ep["actions"], np.float32)
        rew = np.asarray(ep["rewards"], np.float32).reshape(-1)
        t = len(act)
        if len(obs) == t + 1:  # Minari style: T+1 observations
            finals.append(obs[-1])
            obs = obs[:-1]
        elif "next_observations" in ep:
            finals.append(np.asarray(ep["next_observations"], np.float32)[-1])
        else:
            finals.append(obs[-1])
        if len(obs) != t or len(rew) != t:
            raise ValueError(f"episode {i}: {len(obs)} observations, {t} actions, {len(rew)} rewards")
        term = np.asarray(ep.get("terminals", ep.get("dones", np.zeros(t, bool))), bool).reshape(-1)[:t]
        tout = np.asarray(ep.get("timeouts", np.zeros(t, bool)), bool).reshape(-1)[:t].copy()
        if not term[-1] and not tout[-1]:
            tout[-1] = True  # the episode ended without a terminal: it was cut off
        succ = ep.get("success", ep.get("infos/success", (ep.get("infos") or {}).get("success")))
        succ = np.zeros(t, bool) if succ is None else np.broadcast_to(np.asarray(succ, bool).reshape(-1), (t,))
        for k, v in (("observations", obs), ("actions", act), ("rewards", rew), ("terminals", term),
                     ("timeouts", tout), ("infos/success", succ)):
            cols[k].append(v)
        lengths.append(t)
        seeds.append(int(ep.get("seed", -1)))
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    lengths_a = np.asarray(lengths, np.int64)
    index = {"start": np.concatenate([[0], np.cumsum(lengths_a)[:-1]]), "length": lengths_a,
             "seed": np.asarray(seeds, np.int64), "final_observations": np.stack(finals)}
    return OfflineDataset(arrays, index, metadata)


def import_cod_pickle(path: str | os.PathLike, *, trusted: bool = False, task: str | None = None,
                      quality: str | None = None, out: str | os.PathLike | None = None) -> OfflineDataset:
    """Read the CoD authors' pickled list of episode dicts. Unpickling can execute code, so this
    refuses unless `trusted=True` (only for files whose origin you trust)."""
    if not trusted:
        raise PermissionError(f"refusing to unpickle {path}: pickle files can run arbitrary code. "
                              "Pass trusted=True to import_cod_pickle only for a file whose origin you trust.")
    with open(path, "rb") as f:
        obj = pickle.load(f)  # noqa: S301 - guarded by `trusted`
    if isinstance(obj, dict) and "observations" in obj:
        obj = [obj]
    if not isinstance(obj, (list, tuple)):
        raise ValueError(f"{path}: expected a list of episode dicts, got {type(obj).__name__}")
    ds = episodes_to_dataset(list(obj), {"task": task, "quality": quality, "imported_from": str(path),
                                         "importer": "cod-pickle"})
    return _finish(ds, out)
