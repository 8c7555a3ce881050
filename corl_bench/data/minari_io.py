"""Minari interop: write a corl-bench dataset as a Minari dataset, read a Minari dataset back.

Minari (the Farama Foundation's successor of D4RL's datasets; optional extra:
`pip install "corl-bench[minari]"`) stores one group per episode with T+1 observations (the
last is the observation after the final step), T actions, rewards, terminations and
truncations, per-step infos and the episode's reset seed. The mapping:

- observations: the episode's T observations, then its final observation;
- terminations / truncations: corl-bench's `terminals` / `timeouts`;
- infos["success"]: False at the reset, then `infos/success` of each step (T+1 entries, Minari's
  convention: the reset's info comes first);
- the episode seed: Minari's per-episode `seed` (corl-bench -1, unknown, is left out);
- the episode return and success: per-episode metadata (`return`, `success`), so the round trip
  gives back the same bytes (and the same data sha256);
- the corl-bench metadata (task, quality, policy, settings, ...): the JSON text under the Minari
  dataset's `corl_bench_metadata` key; its environment spec builds the task's env through
  `corl_bench.data.minari_io:make_env`, so `MinariDataset.recover_environment()` works where
  corl-bench is installed.

Minari datasets from elsewhere import as well when their observations and actions are flat
arrays (Box spaces): episode boundaries, seeds (when recorded) and `infos["success"]` (when
present) are kept.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench.data.checks import check_declared_sizes, real_array, refuse_nonfinite
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import read_dataset, write_dataset
from corl_bench.jsonutil import json_default, loads

METADATA_KEY = "corl_bench_metadata"
MINARI_MISSING = 'Minari interop needs Minari, which is not installed: pip install "corl-bench[minari]"'


def import_minari_module() -> Any:
    """The `minari` module, or an ImportError saying how to install it."""
    try:
        import minari
    except ImportError as exc:
        raise ImportError(MINARI_MISSING) from exc
    return minari


def default_dataset_id(task: str, quality: str, version: int = 0) -> str:
    """`corl-bench/<task>/<quality>-v<version>`: Minari's `namespace/name-vN` form (like `D4RL/door/human-v2`)."""
    return f"corl-bench/{task}/{quality}-v{version}"


def make_env(task: str, seed: int = 0, **kwargs: Any) -> Any:
    """The task's Gymnasium env: the entry point of the environment spec stored with an export."""
    from corl_bench.tasks import get_task

    return get_task(task).make_env(seed=seed, **kwargs)


@contextlib.contextmanager
def _datasets_root(root: str | os.PathLike | None) -> Iterator[None]:
    """Minari finds datasets under `$MINARI_DATASETS_PATH` (default ~/.minari/datasets): point it at `root`."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).expanduser().resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def minari_dataset_dir(dataset_id: str, root: str | os.PathLike | None = None) -> Path:
    """Where Minari keeps `dataset_id` (under `root` or Minari's own datasets directory)."""
    minari = import_minari_module()
    del minari
    from minari.storage.datasets_root_dir import get_dataset_path

    with _datasets_root(root):
        return Path(get_dataset_path(dataset_id))


def export_minari(source: str | os.PathLike | OfflineDataset, dataset_id: str | None = None, *,
                  root: str | os.PathLike | None = None, author: str | None = None) -> Path:
    """Write a corl-bench dataset (a file, verified, or an `OfflineDataset`) as the Minari dataset
    `dataset_id` (default `corl-bench/<task>/<quality>-v0`) under `root` (default Minari's
    datasets directory); returns the Minari dataset's directory. An existing id is an error
    (Minari never overwrites a dataset): pick another version."""
    if dataset_id is not None:
        check_dataset_id(dataset_id)
    minari = import_minari_module()
    from gymnasium.envs.registration import EnvSpec
    from minari.data_collector.episode_buffer import EpisodeBuffer

    ds = source if isinstance(source, OfflineDataset) else read_dataset(source, verify=True)
    meta = dict(ds.metadata)
    task, quality = meta.get("task"), meta.get("quality")
    if dataset_id is None:
        if not task or not quality:
            raise ValueError("the dataset's metadata names no task/quality: give a Minari dataset id")
        dataset_id = check_dataset_id(default_dataset_id(str(task), str(quality)))  # the names come from the file
    ep = ds.episode_index
    if "final_observations" not in ep:
        raise ValueError("the dataset has no final observations per episode, which Minari's T+1 observations need")
    success = ds.infos.get("success", np.zeros(ds.num_transitions, bool)).astype(bool)
    buffers = []
    for k, (start, length) in enumerate(zip(ep["start"].tolist(), ep["length"].tolist())):
        sl = slice(start, start + length)
        seed = int(ep["seed"][k])
        buffers.append(EpisodeBuffer(
            id=k, seed=seed if seed >= 0 else None,
            observations=np.concatenate([ds.observations[sl], ep["final_observations"][k][None]]),
            actions=ds.actions[sl], rewards=ds.rewards[sl], terminations=ds.terminals[sl],
            truncations=ds.timeouts[sl], infos={"success": np.concatenate([[False], success[sl]])}))
    spec = None
    try:
        from corl_bench.tasks import get_task

        get_task(task)
        spec = EnvSpec(id=f"corl-bench/{task}", entry_point="corl_bench.data.minari_io:make_env",
                       kwargs={"task": task}, disable_env_checker=True)
    except (KeyError, TypeError):
        pass  # not a registered task: spaces only
    from gymnasium.spaces import Box

    kwargs: dict[str, Any] = {"env": spec} if spec is not None else {
        "observation_space": Box(-np.inf, np.inf, (ds.obs_dim,), np.float32),
        "action_space": Box(-1.0, 1.0, (ds.act_dim,), np.float32)}
    policy = meta.get("policy", {}).get("kind") if isinstance(meta.get("policy"), dict) else None
    desc = (f"corl-bench dataset {task}/{quality}: {ds.num_episodes} episodes, {ds.num_transitions} transitions"
            + (f", collected with: {meta['command']}" if meta.get("command") else "")
            + (f"; data sha256 {meta['sha256']}" if meta.get("sha256") else ""))
    where = minari_dataset_dir(dataset_id, root)
    if where.exists():
        from minari.dataset.minari_dataset import parse_dataset_id

        try:
            ns, name, version = parse_dataset_id(dataset_id)
            nxt = f"{ns + '/' if ns else ''}{name}-v{version + 1}"
        except (ValueError, TypeError):  # no -vN
            nxt = f"{dataset_id}-v1"
        raise ValueError(f"Minari dataset {dataset_id} already exists at {where} (Minari never overwrites one): "
                         f"pick another id, e.g. --dataset-id {nxt}")
    try:
        with _datasets_root(root), warnings.catch_warnings():
            # Minari recommends a code permalink, an author e-mail and an evaluation env: none is required
            warnings.filterwarnings("ignore", category=UserWarning, module=r"minari\.")
            mds = minari.create_dataset_from_buffers(
                dataset_id, buffers, algorithm_name=f"corl-bench {policy}" if policy else "corl-bench",
                author=author or "corl-bench", description=desc, requirements=["corl-bench"], **kwargs)
            mds.storage.update_episode_metadata(
                [{"return": float(r), "success": bool(s)} for r, s in zip(ep["return"], ep["success"])],
                range(ds.num_episodes))
            mds.storage.update_metadata({METADATA_KEY: json.dumps(meta, default=json_default)})
            return Path(mds.storage.data_path).parent
    except BaseException:  # a failed or interrupted export leaves nothing that would block the retry
        import shutil

        shutil.rmtree(where, ignore_errors=True)
        raise


def _open(source: str | os.PathLike, root: str | os.PathLike | None) -> Any:
    """A `MinariDataset` from a dataset directory (or its `data/` folder) or a local dataset id."""
    minari = import_minari_module()
    p = Path(source).expanduser()
    if p.is_dir():
        data = p / "data" if (p / "data").is_dir() else p
        _precheck(data, source)
        return minari.MinariDataset(data)
    check_dataset_id(str(source))
    with _datasets_root(root):
        try:
            where = minari_dataset_dir(str(source), root) / "data"
            if where.is_dir():
                _precheck(where, source)
            return minari.load_dataset(str(source))
        except FileNotFoundError:
            local = sorted(minari.list_local_datasets())
            from corl_bench.naming import unknown_name_error

            raise unknown_name_error("Minari dataset", str(source), local) from None


#: A Minari dataset id: an optional namespace path and a name ending in -v<N>; no '..', no absolute path.
_ID_RE = re.compile(r"(?:[A-Za-z0-9][A-Za-z0-9_.-]*/){0,4}[A-Za-z0-9][A-Za-z0-9_.-]*-v\d{1,6}")


def check_dataset_id(dataset_id: str) -> str:
    """`dataset_id` if it is a plain Minari id ('namespace/name-vN'); ValueError before anything
    touches the disk otherwise (a '../..' id would make directories outside the Minari root)."""
    if not isinstance(dataset_id, str) or not _ID_RE.fullmatch(dataset_id) or ".." in dataset_id.split("/"):
        raise ValueError(f"{str(dataset_id)[:80]!r} is not a Minari dataset id (namespace/name-vN: letters, digits, "
                         "'_', '.', '-', no '..')")
    return dataset_id


def _precheck(data_dir: Path, source: Any) -> int:
    """Before Minari reads a dataset folder: its metadata.json is a JSON object of sane depth, and
    the episode count it claims is the number of episode groups its data file really holds (a claim
    of 10^12 episodes is refused, not allocated). Returns that count."""
    try:
        meta = loads((data_dir / "metadata.json").read_text(encoding="utf-8"), f"{source}: its metadata.json")
    except OSError as exc:
        raise ValueError(f"{source}: its metadata.json cannot be read ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: its metadata.json is not JSON ({' '.join(str(exc).split())[:80]})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{source}: its metadata.json is not UTF-8 text") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{source}: its metadata.json holds a JSON {type(meta).__name__}, not an object")
    claimed = meta.get("total_episodes")
    if meta.get("data_format", "hdf5") == "arrow":  # one folder per episode, named by its id
        held = sum(1 for p in data_dir.iterdir() if p.is_dir() and p.name.isdigit())
    else:
        held = _hdf5_episodes(data_dir / "main_data.hdf5", source)
    if not isinstance(claimed, int) or isinstance(claimed, bool) or claimed != held:
        raise ValueError(f"{source}: its metadata says {str(claimed)[:40]} episodes, its data holds {held}")
    return held


def _hdf5_episodes(path: Path, source: Any) -> int:
    """The episode groups of a Minari HDF5 file, every array in them checked against the file before
    anything is read: declared sizes within what the file stores (a (2^40, 3) observation array
    in a small file is refused, not allocated)."""
    import h5py

    size = path.stat().st_size if path.exists() else 0
    try:
        with h5py.File(path, "r") as f:
            check_declared_sizes(f, source, size)
            return sum(1 for k in f if str(k).startswith("episode_"))
    except OSError as exc:
        raise ValueError(f"{source}: its data file {path} cannot be read ({exc})") from None


def _episode_count(mds: Any, source: Any) -> int:
    """The episode count of an opened dataset, checked again against its data file."""
    return _precheck(Path(mds.storage.data_path), source)


def import_minari(source: str | os.PathLike, *, task: str | None = None, quality: str | None = None,
                  root: str | os.PathLike | None = None, out: str | os.PathLike | None = None,
                  allow_nonfinite: bool = False) -> OfflineDataset:
    """Read a Minari dataset (a local id, looked up under `root` or Minari's datasets directory, or a
    dataset directory) into an `OfflineDataset`, keeping episode boundaries, seeds, per-step
    `infos["success"]` and, for a corl-bench export, the exact returns and metadata; with `out`,
    also write it as a corl-bench file. `task`/`quality` name what the data is where the Minari
    dataset does not say (they must agree with it where it does). Non-finite observations, actions,
    rewards or returns are refused unless `allow_nonfinite`, which records their counts in the
    metadata (`nonfinite`, shown on the data card)."""
    mds = _open(source, root)
    n_episodes = _episode_count(mds, source)
    from gymnasium.spaces import Box

    if not isinstance(mds.observation_space, Box) or not isinstance(mds.action_space, Box):
        raise ValueError(f"{source}: corl-bench reads flat observations and actions (Box spaces); this dataset has "
                         f"{type(mds.observation_space).__name__} observations, {type(mds.action_space).__name__} "
                         "actions")
    raw = mds.storage.metadata
    meta: dict[str, Any] = {}
    if isinstance(raw.get(METADATA_KEY), str):
        meta = loads(raw[METADATA_KEY], f"{source}: its corl-bench metadata")
        if not isinstance(meta, dict):
            raise ValueError(f"{source}: its corl-bench metadata is a JSON {type(meta).__name__}, not an object")
    for key, given in (("task", task), ("quality", quality)):
        if given is not None and meta.get(key) not in (None, given):
            raise ValueError(f"{source} holds {key} {meta[key]!r} by its corl-bench metadata, not {given!r}")
        if given is not None:
            meta[key] = given
    meta.update({"imported_from": f"minari:{mds.spec.dataset_id}", "importer": "minari",
                 "minari_version": str(raw.get("minari_version"))})
    indices = list(range(n_episodes))
    ep_meta = list(mds.storage.get_episode_metadata(indices))
    obs_l, act_l, rew_l, term_l, tout_l, succ_l = [], [], [], [], [], []
    finals, lengths, seeds, returns, successes = [], [], [], [], []
    nonfinite = {"observations": 0, "actions": 0, "rewards": 0, "returns": 0}
    for episode, em in zip(mds.iterate_episodes(indices), ep_meta):
        t = len(episode.rewards)
        where = f"{source}: episode {episode.id}"
        obs = real_array(episode.observations, f"{where}: its observations", np.float32)
        if len(obs) != t + 1:
            raise ValueError(f"{source}: episode {episode.id} has {len(obs)} observations for {t} steps (expected "
                             f"{t + 1})")
        succ = (episode.infos or {}).get("success")
        succ = np.zeros(t, bool) if succ is None else np.asarray(succ, bool).reshape(-1)
        succ = succ[1:] if len(succ) == t + 1 else succ
        obs_l.append(obs[:-1])
        finals.append(obs[-1])
        act_l.append(real_array(episode.actions, f"{where}: its actions", np.float32).reshape(t, -1))
        rew_l.append(real_array(episode.rewards, f"{where}: its rewards", np.float32).reshape(t))
        term_l.append(np.asarray(episode.terminations, bool).reshape(t))
        tout = np.asarray(episode.truncations, bool).reshape(t).copy()
        if t and not term_l[-1][-1] and not tout[-1]:
            tout[-1] = True  # an episode that ended without a terminal was cut off
        tout_l.append(tout)
        succ_l.append(succ)
        lengths.append(t)
        seed = em.get("seed")
        if seed is not None and (isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer))
                                 or not 0 <= int(seed) < 2**63):
            raise ValueError(f"{where}: seed {str(seed)[:40]} is not a seed (an integer in [0, 2^63))")
        seeds.append(int(seed) if seed is not None else -1)
        ret = em.get("return")
        if ret is not None and (isinstance(ret, (bool, np.bool_)) or not isinstance(ret, (int, float, np.number))
                                or np.iscomplexobj(ret)):
            raise ValueError(f"{where}: return {str(ret)[:40]} is not a number")
        returns.append(float(ret) if ret is not None else float(np.sum(rew_l[-1], dtype=np.float64)))
        for key, arr in (("observations", obs), ("actions", act_l[-1]), ("rewards", rew_l[-1]),
                         ("returns", np.asarray([returns[-1]]))):
            nonfinite[key] += int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        successes.append(bool(em["success"]) if "success" in em else bool(succ.any()))
    if not lengths:
        raise ValueError(f"{source} holds no episodes")
    bad = {k: v for k, v in nonfinite.items() if v}
    refuse_nonfinite(bad, source, allow_nonfinite)
    if bad:
        meta["nonfinite"] = bad
    arrays = {"observations": np.concatenate(obs_l), "actions": np.concatenate(act_l),
              "rewards": np.concatenate(rew_l), "terminals": np.concatenate(term_l),
              "timeouts": np.concatenate(tout_l), "infos/success": np.concatenate(succ_l)}
    lengths_a = np.asarray(lengths, np.int64)
    episodes = {"start": np.concatenate([[0], np.cumsum(lengths_a)[:-1]]).astype(np.int64), "length": lengths_a,
                "return": np.asarray(returns, np.float64), "success": np.asarray(successes, bool),
                "seed": np.asarray(seeds, np.int64), "final_observations": np.stack(finals)}
    ds = OfflineDataset(arrays, episodes, meta)
    if out is not None:
        write_dataset(ds, out)
    return ds
