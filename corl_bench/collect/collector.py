"""`collect_dataset`: roll out a behaviour policy and write a verified dataset into the cache.

Work is done in chunks of `chunk_size` episodes. Each finished chunk is saved atomically to
`<task>/.partial-<quality>/chunk-<first>-<last>.npz` beside the target, with `config.json`
recording what is being collected (and the medium calibration, so a resumed run does not redo
it); every chunk also carries the sha256 of that config. A killed run, restarted with the same
settings, keeps the saved chunks whose settings digest, episode indices and episode seeds are
this collection's, and computes the others. The dataset file is written once, atomically, when
every chunk exists (each checked again), and the partial directory is then removed. Episode k
always uses `episode_seed(seed, k)`, so neither the worker count nor an interruption changes the
data. One process at a time writes a dataset: it holds `<task>/.<quality>.hdf5.lock` (an OS file
lock, released when the process dies), and removes temporaries a killed run left.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import queue
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench.collect.medium import (
    BAND_EPISODES,
    CALIBRATION_EPISODES,
    DEFAULT_BAND,
    band_checkpoints,
    calibrate_strength,
)
from corl_bench.collect.policies import POLICY_KINDS, PolicySpec, has_scripted_policy, make_policy
from corl_bench.collect.rollout import CHUNK_KEYS, SETTINGS_KEY, load_chunk, rollout_chunk, save_chunk
from corl_bench.data.cache import QUALITIES, dataset_lock, dataset_path, datasets_dir
from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import DatasetError, read_dataset, write_dataset
from corl_bench.envs import episode_seed
from corl_bench.fsutil import atomic_write_text, describe_os_error, remove_stale_temporaries
from corl_bench.jsonutil import loads
from corl_bench.machine import git_revision
from corl_bench.naming import unknown_name_error
from corl_bench.suites import get_suite
from corl_bench.tasks import TaskSpec, get_task

log = logging.getLogger(__name__)

DEFAULT_CHUNK_SIZE = 25
# --successful-only rolls out at most this many episodes per episode asked
MAX_TRIES_PER_EPISODE = 20
COLLECTOR_VERSION = 1


def default_episodes(task: str | TaskSpec, quality: str) -> int:
    """The paper's episode counts: a locomotion task's own where the paper's datasets give it
    (Ant-dir goal 19 and Cheetah-dir: 999), else the suite's: expert 5000 (Meta-World) or 1000
    (Ant-dir, Cheetah-dir); medium 2000; random 1000 (not in the paper)."""
    from corl_bench.data.cards import paper_reference

    spec = task if isinstance(task, TaskSpec) else get_task(task)
    if quality not in QUALITIES:
        raise unknown_name_error("quality", quality, QUALITIES)
    if spec.suite != "metaworld":
        own = paper_reference(spec.name, quality).get("locomotion", {}).get("episodes")
        if isinstance(own, int) and own > 0:
            return own
    return get_suite(spec.suite).default_episodes(quality)


def default_policy(task: str | TaskSpec, quality: str) -> str:
    """random for random data; Meta-World's scripted expert where one exists; SAC otherwise."""
    if quality == "random":
        return "random"
    return "scripted" if has_scripted_policy(task) else "sac"


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("corl-bench", "metaworld", "mujoco", "gymnasium", "numpy", "stable-baselines3", "torch"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    rev = git_revision()  # the code that made the bytes, where a checkout tells it
    if rev:
        out["corl-bench-revision"] = rev
    return out


def _command(task: str, quality: str, episodes: int, policy: str, seed: int, extra: dict[str, Any]) -> str:
    """The corl-collect command line that makes this dataset again, shell-quoted; a dict value
    (`sac_hp`) becomes one `--sac-hp KEY=JSON` per key."""
    parts = ["corl-collect", "--env", task, "--quality", quality, "--episodes", str(episodes),
             "--policy", policy, "--seed", str(seed)]
    for k, v in extra.items():
        if v is None or v is False:
            continue
        flag = "--" + k.replace("_", "-")
        if isinstance(v, dict):
            for key in sorted(v):
                parts += [flag, f"{key}={json.dumps(v[key], sort_keys=True)}"]
        else:
            parts += [flag] if v is True else [flag, str(v)]
    return shlex.join(parts)


def _resolve_target(task: str, quality: str, root: Any, out: Any) -> tuple[Path, Path]:
    """(dataset file, datasets root): `out` may be a file (*.hdf5) or a root directory."""
    if out is not None:
        out = Path(out).expanduser()
        if out.suffix in (".hdf5", ".h5"):
            return out, out.parent
        root = out
    base = datasets_dir(root)
    return dataset_path(task, quality, base), base


# --------------------------------------------------------------------------- workers
_WORKER: dict[str, Any] = {}


def _init_worker(task: str, spec: PolicySpec, seed: int, digest: str, q: Any) -> None:
    import torch

    torch.set_num_threads(1)
    env = get_task(task).make_env(seed)
    _WORKER.update(env=env, policy=make_policy(spec, env.action_space.low, env.action_space.high), seed=seed,
                   digest=digest, q=q)


def _work_chunk(first: int, last: int, path: str) -> tuple[int, int, int]:
    w = _WORKER
    q = w["q"]

    def report(ep: Any) -> None:
        if q is not None:
            q.put((ep.length, int(ep.succeeded)))

    chunk = rollout_chunk(w["env"], w["policy"], w["seed"], range(first, last), report)
    save_chunk(chunk, Path(path), settings=w["digest"])
    return first, last, int(chunk["ep_success"].sum())


class _Progress:
    """tqdm over episodes with steps/s and success so far."""

    def __init__(self, total: int, done: int, successes: int, desc: str, enabled: bool, suite: str) -> None:
        self.bar = None
        self.done, self.successes, self.steps, self.t0 = done, successes, 0, time.time()
        self.show_success = suite == "metaworld"
        if enabled:
            from corl_bench.cliutil import progress_bar

            self.bar = progress_bar(total, initial=done, unit="ep", desc=desc)

    def episode(self, length: int, success: int) -> None:
        self.done += 1
        self.successes += success
        self.steps += length
        if self.bar is not None:
            post = {"steps/s": f"{self.steps / max(time.time() - self.t0, 1e-9):.0f}"}
            if self.show_success:
                post["success"] = f"{self.successes / max(self.done, 1):.2f}"
            self.bar.set_postfix(post, refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- errors, settings
class CollectionError(RuntimeError):
    """A collection that cannot go on (a full or read-only disk, other settings, a damaged chunk)."""


class SettingsMismatchError(CollectionError):
    """The dataset exists, collected with other settings than the ones asked for."""


def _requested_settings(task: TaskSpec, quality: str, episodes: int, policy: str, seed: int,
                        opts: dict[str, Any]) -> dict[str, Any]:
    """What decides a dataset's content (not workers, chunk size or progress), defaults filled in,
    as it reads back from JSON: compared with an existing file's and with a partial run's."""
    s: dict[str, Any] = {"task": task.name, "quality": quality, "episodes": episodes, "policy": policy,
                         "seed": seed}
    if opts.get("successful_only"):
        s["successful_only"] = True
    if opts.get("scripted_expert", "metaworld") != "metaworld":  # only when given: older cards' settings stay equal
        s["scripted_expert"] = str(opts["scripted_expert"])
    if policy == "scripted" and quality != "expert":
        if opts.get("strength") is not None:
            s["strength"] = float(opts["strength"])
        else:
            s["calibration_episodes"] = int(opts.get("calibration_episodes", CALIBRATION_EPISODES))
            s["band"] = [float(x) for x in opts.get("band", DEFAULT_BAND)]
    elif policy == "sac":
        from corl_bench.collect.sac import DEFAULT_SAC_STEPS

        s.update(sac_steps=int(opts.get("sac_steps", DEFAULT_SAC_STEPS)),
                 sac_tasks=[get_task(t).name for t in (opts.get("sac_tasks") or [task.name])],
                 sac_deterministic=bool(opts.get("sac_deterministic", quality == "expert")),
                 sac_learning_starts=opts.get("sac_learning_starts"),
                 sac_checkpoint_every=opts.get("sac_checkpoint_every"),
                 sac_hyperparameters=opts.get("sac_hyperparameters"))
        if opts.get("sac_actors") is not None:
            s["sac_actors"] = str(opts["sac_actors"])
        if opts.get("sac_medium_pool") is not None:  # only when given: older cards' settings stay equal
            s["sac_medium_pool"] = [float(x) for x in opts["sac_medium_pool"]]
        if opts.get("sac_medium_band") is not None:
            s["sac_medium_band"] = [float(x) for x in opts["sac_medium_band"]]
            s["sac_band_episodes"] = int(opts.get("sac_band_episodes", BAND_EPISODES))
    return json.loads(json.dumps(s))


def _settings_diff(meta: dict[str, Any], settings: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """(name, existing, asked) of every setting in which an existing dataset differs from `settings`."""
    old = meta.get("settings")
    if isinstance(old, dict):
        return [(k, old.get(k), settings.get(k)) for k in sorted(set(old) | set(settings))
                if old.get(k) != settings.get(k)]
    # a file from before the settings were recorded: what its metadata tells
    pol = meta.get("policy") if isinstance(meta.get("policy"), dict) else {}
    cal = meta.get("calibration") if isinstance(meta.get("calibration"), dict) else {}
    legacy = {"seed": meta.get("seed"), "episodes": meta.get("episodes"), "policy": pol.get("kind")}
    if "strength" in settings:
        legacy["strength"] = cal.get("strength")
    return [(k, v, settings[k]) for k, v in legacy.items() if v != settings[k]]


def describe_diffs(diffs: list[tuple[str, Any, Any]]) -> str:
    """`episodes 20 (asked 5); seed 0 (asked 1)`: how an existing dataset's settings differ from a request's."""
    return "; ".join(f"{k} {json.dumps(old)} (asked {json.dumps(new)})" for k, old, new in diffs)


def _keep_existing(target: Path, name: str, quality: str, settings: dict[str, Any], mismatch: str) -> bool:
    """True if `target` holds a valid dataset to return as it is; with other settings than asked,
    `mismatch="error"` raises `SettingsMismatchError` and `"warn"` keeps it with a warning."""
    try:
        meta = read_dataset(target, verify=True, task=name, quality=quality).metadata
    except DatasetError as exc:
        log.warning("existing %s is unusable (%s): collecting it again", target, exc)
        return False
    diffs = _settings_diff(meta, settings)
    if not diffs:
        log.debug("%s exists with these settings and verifies: kept (--force rebuilds it)", target)  # the CLI says so
        return True
    what = describe_diffs(diffs)
    msg = (f"{target} already holds {name}/{quality} collected with other settings: {what}. "
           f"{'It was left as it is' if mismatch == 'error' else 'Keeping it'}: pass --force (force=True) to "
           "replace it, or --out DIR (out=) to collect the new one elsewhere")
    if mismatch == "error":
        raise SettingsMismatchError(msg)
    log.warning(msg)
    return True


def _settings_digest(config: dict[str, Any]) -> str:
    """sha256 of a collection's config (without the calibration record): stored in every chunk."""
    body = {k: v for k, v in config.items() if k != "calibration"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _read_config(path: Path) -> dict[str, Any] | None:
    """A partial collection's config.json, or None when it is missing or unreadable."""
    try:
        cfg = loads(path.read_text(), str(path))
    except (OSError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) else None


def _chunk_problem(chunk: dict[str, Any] | None, bounds: tuple[int, int], seed: int, digest: str) -> str | None:
    """Why a saved chunk is not episodes `bounds` of this collection, or None when it is."""
    if chunk is None:
        return "it cannot be read"
    if chunk.get(SETTINGS_KEY) != digest:
        return ("it was saved by a collection with other settings" if chunk.get(SETTINGS_KEY) is not None
                else "it carries no settings record")
    first, last = bounds
    if not np.array_equal(chunk["ep_index"], np.arange(first, last)):
        return f"it holds episodes {chunk['ep_index'].tolist()[:3]}..., not {first}-{last - 1}"
    if not np.array_equal(chunk["ep_seed"], [episode_seed(seed, k) for k in range(first, last)]):
        return f"its episode seeds are not those of seed {seed}"
    return None


def _identity(path: Path) -> tuple[int, int] | None:
    """(inode, mtime) of a file, or None if there is none: tells whether it was replaced."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


def _os_error_message(exc: OSError, name: str, quality: str, target: Path, partial: Path) -> str:
    """One line: the path, the cause, what was kept and how to go on."""
    try:
        saved = len(list(partial.glob("chunk-*.npz"))) if partial.is_dir() else 0
    except OSError:
        saved = 0
    kept = f"the {saved} saved chunks in {partial} are kept" if saved else "no chunk was saved yet"
    old = f", {target} is untouched" if target.exists() else ""
    return (f"collecting {name}/{quality} failed: {describe_os_error(exc)}; {kept}{old}. Fix the cause (free space, "
            "permissions) and run the same command again to resume")


# --------------------------------------------------------------------------- main entry
def _request(task: str, quality: str, episodes: int | None, policy: str | None, seed: int,
             root: str | os.PathLike | None, out: str | os.PathLike | None, policy_options: dict[str, Any]) -> tuple:
    """A collection request checked and resolved: (task spec, policy, episodes, policy options,
    chunk size, the settings recorded with the data, target file, datasets root)."""
    spec_task = get_task(task)
    name = spec_task.name
    if quality not in QUALITIES:
        raise unknown_name_error("quality", quality, QUALITIES)
    policy = policy or default_policy(spec_task, quality)
    if policy not in POLICY_KINDS:
        raise unknown_name_error("policy", policy, POLICY_KINDS)
    if (quality == "random") != (policy == "random"):
        raise ValueError("random data comes from the random policy and only from it: use --quality random "
                         f"(got quality {quality!r} with policy {policy!r})")
    episodes = int(episodes if episodes is not None else default_episodes(spec_task, quality))
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    opts = dict(policy_options)
    chunk_size = int(opts.pop("chunk_size", DEFAULT_CHUNK_SIZE))
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    if opts.get("successful_only") and (quality != "expert" or spec_task.metric != "success"):
        raise ValueError("successful_only keeps the expert episodes that succeeded: it needs --quality expert and "
                         f"a task with a success signal (Meta-World), got {name} {quality}")
    settings = _requested_settings(spec_task, quality, episodes, policy, seed, opts)
    target, base_root = _resolve_target(name, quality, root, out)
    return spec_task, policy, episodes, opts, chunk_size, settings, target, base_root


def existing_conflict(task: str, quality: str = "expert", *, episodes: int | None = None, policy: str | None = None,
                      seed: int = 0, root: str | os.PathLike | None = None, out: str | os.PathLike | None = None,
                      **policy_options: Any) -> str | None:
    """What an existing valid dataset at the request's target differs in from the request (e.g.
    `episodes 20 (asked 5)`), None when there is none or it matches: what `collect_dataset` would
    refuse, known before any work (corl-collect plans every dataset of a request with it)."""
    spec_task, _policy, _n, _opts, _chunk, settings, target, _root = _request(
        task, quality, episodes, policy, seed, root, out, policy_options)
    if _identity(target) is None:
        return None
    try:
        meta = read_dataset(target, verify=True, task=spec_task.name, quality=quality).metadata
    except DatasetError:
        return None  # unusable: collected again
    diffs = _settings_diff(meta, settings)
    return describe_diffs(diffs) or None


def collect_dataset(task: str, quality: str = "expert", *, episodes: int | None = None, policy: str | None = None,
                    seed: int = 0, workers: int = 1, root: str | os.PathLike | None = None,
                    out: str | os.PathLike | None = None, force: bool = False, progress: bool = True,
                    mismatch: str = "error", **policy_options: Any) -> Path:
    """Collect the `quality` dataset of `task` into the cache and return the file path.

    quality: expert | medium | random. policy: scripted | sac | random (default: random for
    random data, Meta-World's scripted expert where one exists, else SAC). episodes: default
    `default_episodes(task, quality)`. Episode k is seeded `episode_seed(seed, k)`.
    workers: processes (spawn) rolling out chunks. root: the datasets root (default the cache,
    `$CORL_BENCH_HOME/datasets`); out: a file (*.hdf5) or a root directory instead. An existing
    valid file is kept unless `force` (which also drops partial work of other settings; partial
    work of the same settings is resumed, being the same data); if it was collected with other settings (seed, episodes,
    policy, ...) `mismatch="error"` (the default, as corl-collect) raises `SettingsMismatchError`
    naming them and `"warn"` keeps it with a warning. One process at a time writes a dataset (a
    per-dataset lock; a second one gets `DatasetLockedError`). OS errors (full or read-only disk)
    raise `CollectionError` in one line, keeping the saved chunks.

    policy_options: chunk_size (25); successful_only (expert Meta-World data of the first `episodes`
    episodes that succeeded, rolled out in order); scripted_expert ("metaworld", the default, or
    "corrected": corl-bench's fixed experts for push-back, box-close, peg-insert-side and
    stick-pull);
    calibration_episodes (30), band ((0.3, 0.8)) and strength
    (skip calibration) for scripted medium data; sac_steps (1M), sac_checkpoint_every,
    sac_save_buffer (True), sac_learning_starts, sac_medium_pool ((start, end) fractions of training whose
    checkpoints make medium data; default (0.5, 1.0)), sac_medium_band ((lo, hi) fractions of the paper's
    expert return: the pool is the checkpoints whose own return lies there, over all of training unless
    sac_medium_pool) with sac_band_episodes (5), sac_tasks (train one goal-conditioned SAC over
    these tasks), sac_deterministic (True for expert), sac_hyperparameters (dict) for SAC.
    """
    if mismatch not in ("warn", "error"):
        raise ValueError(f"mismatch is 'warn' or 'error', got {mismatch!r}")
    spec_task, policy, episodes, opts, chunk_size, settings, target, base_root = _request(
        task, quality, episodes, policy, seed, root, out, policy_options)
    name = spec_task.name
    partial = target.parent / f".partial-{target.stem}"

    before = _identity(target)
    if before is not None and not force and _keep_existing(target, name, quality, settings, mismatch):
        return target
    try:
        with dataset_lock(target, "collecting"):
            now = _identity(target)
            if now is not None and now != before and not force and \
                    _keep_existing(target, name, quality, settings, mismatch):
                return target  # another process finished it meanwhile
            return _collect_locked(spec_task, quality, policy, seed, episodes, workers, chunk_size, settings, target,
                                   base_root, partial, force, progress, opts)
    except OSError as exc:
        raise CollectionError(_os_error_message(exc, name, quality, target, partial)) from exc


def _other_partial(partial: Path, what: str, force: bool) -> None:
    """A partial collection of other settings: discarded with `force`, else an error saying how to go on."""
    if not force:
        raise CollectionError(f"{partial} holds a partial collection with {what}; rerun with the same options to "
                              "resume it, or pass --force to discard it")
    log.info("discarding the partial collection in %s (%s)", partial, what)
    shutil.rmtree(partial)
    return None


def _collect_locked(spec_task: TaskSpec, quality: str, policy: str, seed: int, episodes: int, workers: int,
                    chunk_size: int, settings: dict[str, Any], target: Path, base_root: Path, partial: Path,
                    force: bool, progress: bool, opts: dict[str, Any]) -> Path:
    """The collection proper, run while holding the dataset's lock (nobody else writes here): the
    partial work checked, the policy built, every missing chunk rolled out, the chunks verified
    and assembled, the dataset written."""
    name = spec_task.name
    resume_settings = {k: v for k, v in settings.items() if k != "episodes"}  # a resume may change the count
    old_cfg = _partial_config(target, partial, resume_settings, force)
    successful_only = bool(opts.pop("successful_only", False))
    t_start = time.time()
    env = spec_task.make_env(seed)
    try:
        metadata: dict[str, Any] = {}
        spec, extra_cmd = _build_spec(spec_task, quality, policy, seed, episodes, base_root, target, opts, env,
                                      metadata, progress, old_cfg)
        config = json.loads(json.dumps({"collector_version": COLLECTOR_VERSION, "task": name, "quality": quality,
                                        "seed": seed, "chunk_size": chunk_size, "policy": spec.describe(),
                                        "spec": _spec_json(spec), "settings": resume_settings}))
        if old_cfg is not None and {k: v for k, v in old_cfg.items() if k != "calibration"} != config:
            old_cfg = _other_partial(partial, "another configuration (chunk size, policy or collector version)",
                                     force)
        digest = _settings_digest(config)
        partial.mkdir(parents=True, exist_ok=True)
        if "calibration" in metadata:
            config["calibration"] = metadata["calibration"]
        atomic_write_text(partial / "config.json", json.dumps(config, indent=1))

        def chunk_path(b: tuple[int, int]) -> Path:
            return partial / f"chunk-{b[0]:07d}-{b[1]:07d}.npz"

        t_roll = time.time()
        bounds, steps = _roll_until_done(spec_task, quality, spec, env, seed, digest, episodes, chunk_size, workers,
                                         progress, successful_only, chunk_path)
    finally:
        env.close()
    roll_seconds = time.time() - t_roll
    ds = _assemble(_saved_chunks(bounds, chunk_path, seed, digest))
    if successful_only:
        ds = _keep_successes(ds, episodes, metadata)
        extra_cmd["successful_only"] = True
    metadata.update({
        "task": name, "quality": quality, "suite": spec_task.suite, "metric": spec_task.metric,
        "seed": seed, "episode_seeds": f"corl_bench.envs.episode_seed({seed}, k) for episode k",
        "episode_steps": spec_task.max_episode_steps, "policy": spec.describe(),
        "command": _command(name, quality, episodes, policy, seed, extra_cmd), "settings": settings,
        "statistics": episode_statistics(ds), "versions": _versions(),
        "success_definition": "info['success'] was 1 at some step of the episode" if spec_task.suite == "metaworld"
        else "not defined for this suite (always false); use the return",
        "actions": "clipped to the action box before they were stored and stepped",
        "collection": {"collector_version": COLLECTOR_VERSION, "chunk_size": chunk_size, "workers": workers,
                       "wall_seconds": round(time.time() - t_start, 2),
                       "rollout_steps_per_second": round(steps / max(roll_seconds, 1e-9), 1) if steps else None},
    })
    write_dataset(ds, target, metadata)
    shutil.rmtree(partial, ignore_errors=True)
    return target


def _partial_config(target: Path, partial: Path, resume_settings: dict[str, Any], force: bool) -> dict[str, Any] | None:
    """The config of the partial collection to resume (None: start afresh). Temporaries of killed
    writers are removed; chunks that do not say what they were collected with are discarded, and
    chunks of other settings are an error naming them (or dropped with `force`)."""
    stale = remove_stale_temporaries(target.parent, names=(target.name,), only_dead=False)
    stale += remove_stale_temporaries(partial, only_dead=False)
    if stale:
        log.info("removed %d temporary files left by an interrupted run: %s", len(stale),
                 ", ".join(p.name for p in stale))
    old_cfg = _read_config(partial / "config.json") if partial.exists() else None
    if partial.exists() and (old_cfg is None or "settings" not in old_cfg):
        n_old = len(list(partial.glob("chunk-*.npz")))
        if n_old:
            why = "no readable config.json" if old_cfg is None else "a config.json of an older corl-bench"
            log.warning("%s has %s recording what its %d chunks were collected with: discarding them", partial,
                        why, n_old)
        shutil.rmtree(partial)
        old_cfg = None
    if old_cfg is not None and old_cfg["settings"] != resume_settings:
        diffs = [k for k in sorted(set(old_cfg["settings"]) | set(resume_settings))
                 if old_cfg["settings"].get(k) != resume_settings.get(k)]
        old_cfg = _other_partial(partial, f"other settings ({', '.join(diffs)})", force)
    return old_cfg


def _roll_until_done(spec_task: TaskSpec, quality: str, spec: PolicySpec, env: Any, seed: int, digest: str,
                     episodes: int, chunk_size: int, workers: int, progress: bool, successful_only: bool,
                     chunk_path: Any) -> tuple[list[tuple[int, int]], int]:
    """Roll out every missing chunk: (the chunks' episode bounds, env steps rolled here). With
    `successful_only`, episodes 0, 1, 2, ... are rolled out in whole chunks until `episodes` of them
    succeeded (the first that did are kept), so the count tried is known only at the end."""
    total = _round_up(episodes, chunk_size) if successful_only else episodes
    steps, first = 0, True
    while True:
        bounds = [(a, min(a + chunk_size, total)) for a in range(0, total, chunk_size)]
        rolled, succeeded = _roll_missing(spec_task.name, quality, spec, env, seed, digest, bounds, chunk_path,
                                          workers, progress, spec_task.suite, episodes if successful_only else None,
                                          announce_resume=first)
        steps += rolled
        first = False
        if not successful_only or succeeded >= episodes:
            return bounds, steps
        if total >= MAX_TRIES_PER_EPISODE * episodes:
            raise CollectionError(f"{spec_task.name}: only {succeeded} of {total} episodes succeeded, short of the "
                                  f"{episodes} asked with --successful-only; ask for fewer episodes, or drop "
                                  "--successful-only")
        rate = max(succeeded / total, 1.0 / MAX_TRIES_PER_EPISODE)
        total = min(MAX_TRIES_PER_EPISODE * episodes,
                    _round_up(total + math.ceil((episodes - succeeded) / rate), chunk_size))


def _saved_chunks(bounds: list[tuple[int, int]], chunk_path: Any, seed: int, digest: str) -> list[Any]:
    """Every chunk again, as it is on disk: one collection, one seed, every episode once (a chunk
    that is not is removed, and the error says to run the command again)."""
    chunks = []
    for b in bounds:
        c = load_chunk(chunk_path(b))
        problem = _chunk_problem(c, b, seed, digest)
        if problem is not None:
            chunk_path(b).unlink(missing_ok=True)
            raise CollectionError(f"saved chunk {chunk_path(b)} is not part of this collection ({problem}); it was "
                                  "removed: run the same command again to recompute it")
        chunks.append(c)
    return chunks


def _keep_successes(ds: OfflineDataset, episodes: int, metadata: dict[str, Any]) -> OfflineDataset:
    """The first `episodes` episodes that succeeded (`--successful-only`), recorded in `metadata`."""
    tried = ds.episode_index["success"]
    kept = np.flatnonzero(tried)[:episodes]
    metadata["successful_only"] = {
        "rule": "episodes k = 0, 1, ... rolled out in order; the first ones that succeeded are kept",
        "episodes_tried": int(tried.size), "episodes_kept": int(kept.size),
        "success_of_tried": float(np.mean(tried)), "kept_episode_indices": kept.tolist()}
    return ds.select_episodes(kept)


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def _roll_missing(name: str, quality: str, spec: PolicySpec, env: Any, seed: int, digest: str,
                  bounds: list[tuple[int, int]], chunk_path: Any, workers: int, progress: bool, suite: str,
                  wanted_successes: int | None, announce_resume: bool = True) -> tuple[int, int]:
    """Roll out (and save) every chunk of `bounds` that is not saved yet with this collection's
    settings; a saved chunk of other settings is discarded. Returns the env steps rolled here and
    the successful episodes in all of `bounds`.
    The progress bar counts successes against `wanted_successes` where only successes are kept."""
    done_chunks = {}
    for b in bounds:
        if chunk_path(b).exists():
            c = load_chunk(chunk_path(b))
            problem = _chunk_problem(c, b, seed, digest)
            if problem is None:
                done_chunks[b] = c
            else:
                log.warning("discarding saved chunk %s: %s", chunk_path(b), problem)
                chunk_path(b).unlink()
    todo = [b for b in bounds if b not in done_chunks]
    n_done = sum(b[1] - b[0] for b in done_chunks)
    total = bounds[-1][1]
    if done_chunks and announce_resume:
        log.info("resuming %s/%s: %d of %d episodes already saved in %s", name, quality, n_done, total,
                 chunk_path(bounds[0]).parent)
    done_successes = sum(int(c["ep_success"].sum()) for c in done_chunks.values())
    if not todo:
        return 0, done_successes
    desc = f"{name} {quality}" + (f" (first {wanted_successes} successes)" if wanted_successes else "")
    bar = _Progress(total, n_done, done_successes, desc, progress, suite)
    steps_before = bar.steps
    chunk_file = {b: chunk_path(b) for b in todo}
    try:
        if workers <= 1 or len(todo) <= 1:
            pol = make_policy(spec, env.action_space.low, env.action_space.high)
            for b in todo:
                chunk = rollout_chunk(env, pol, seed, range(*b), lambda ep: bar.episode(ep.length, int(ep.succeeded)))
                save_chunk(chunk, chunk_file[b], settings=digest)
        else:
            _run_pool(name, spec, seed, digest, todo, chunk_file, workers, bar)
    finally:
        bar.close()
    return bar.steps - steps_before, bar.successes


def _spec_json(spec: PolicySpec) -> dict[str, Any]:
    d = dict(spec.__dict__)
    if d["expert"] == "metaworld":  # the default, left out: partial collections of older versions still resume
        del d["expert"]
    d["sac_paths"] = [os.path.basename(p) for p in spec.sac_paths]
    d["condition"] = list(spec.condition) if spec.condition is not None else None
    return d


def _build_spec(task: TaskSpec, quality: str, policy: str, seed: int, episodes: int, base_root: Path,
                target: Path, opts: dict[str, Any], env: Any, metadata: dict[str, Any],
                progress: bool, old_cfg: dict[str, Any] | None = None) -> tuple[PolicySpec, dict[str, Any]]:
    """The policy spec for this collection (training SAC or calibrating medium data as needed), and
    the settings the recorded command must name."""
    if policy == "random":
        _no_unused(opts)
        return PolicySpec("random", task.name), {}
    if policy == "scripted":
        return _scripted_spec(task, quality, seed, episodes, target, opts, env, metadata, progress, old_cfg)
    sac = _sac_options(task, quality, opts)
    if sac["actors_file"] is not None:  # the committed actors of a card: no training
        return _actors_spec(task, quality, seed, target, sac, env, metadata, progress)
    return _trained_sac_spec(task, quality, seed, base_root, target, sac, env, metadata, progress)


def _scripted_spec(task: TaskSpec, quality: str, seed: int, episodes: int, target: Path, opts: dict[str, Any],
                   env: Any, metadata: dict[str, Any], progress: bool,
                   old_cfg: dict[str, Any] | None) -> tuple[PolicySpec, dict[str, Any]]:
    """A scripted expert, for medium data perturbed at a strength calibrated here (or reused from
    the partial collection, or given)."""
    extra: dict[str, Any] = {}
    if not has_scripted_policy(task):
        raise ValueError(f"{task.name} has no scripted expert (only Meta-World tasks do); use --policy sac")
    expert = str(opts.pop("scripted_expert", "metaworld"))  # checked where the suite builds the expert
    if expert != "metaworld":
        extra["scripted_expert"] = expert
    if quality == "expert":
        _no_unused(opts)
        return PolicySpec("scripted", task.name, expert=expert), extra
    band = tuple(opts.pop("band", DEFAULT_BAND))
    n_cal = int(opts.pop("calibration_episodes", CALIBRATION_EPISODES))
    strength = opts.pop("strength", None)
    _no_unused(opts)
    base = PolicySpec("scripted", task.name, expert=expert)
    if strength is not None:
        cal = {"method": "given", "strength": float(strength)}
        extra["strength"] = strength
    elif old_cfg is not None and isinstance(old_cfg.get("calibration"), dict) and \
            old_cfg["calibration"].get("episodes") == min(n_cal, episodes):
        cal = old_cfg["calibration"]  # the partial run's (same settings, checked by the caller)
        log.info("reusing the calibration saved with the partial collection of %s", target)
    else:
        n = min(n_cal, episodes)
        if progress:
            print(f"calibrating the medium perturbation of {task.name} on {n} episodes ...", file=sys.stderr)
        cal = calibrate_strength(env, base, seed, episodes=n, band=band)  # type: ignore[arg-type]
    extra["calibration_episodes"] = n_cal  # always in the recorded command: it decides the bytes
    metadata["calibration"] = cal
    return PolicySpec("scripted", task.name, perturbation=float(cal["strength"]), expert=expert), extra


def _sac_options(task: TaskSpec, quality: str, opts: dict[str, Any]) -> dict[str, Any]:
    """The SAC options of a collection, taken out of `opts` and checked (every option used once)."""
    from corl_bench.collect.sac import DEFAULT_SAC_STEPS

    out: dict[str, Any] = {"steps": int(opts.pop("sac_steps", DEFAULT_SAC_STEPS))}
    out["group"] = [get_task(t).name for t in (opts.pop("sac_tasks", None) or [task.name])]
    if task.name not in out["group"]:
        raise ValueError(f"sac_tasks {out['group']} must include the task being collected ({task.name})")
    out["every"] = opts.pop("sac_checkpoint_every", None)
    out["save_buffer"] = bool(opts.pop("sac_save_buffer", True))
    out["starts"] = opts.pop("sac_learning_starts", None)
    out["hyper"] = opts.pop("sac_hyperparameters", None)
    out["deterministic"] = bool(opts.pop("sac_deterministic", quality == "expert"))
    out["pool"] = opts.pop("sac_medium_pool", None)
    if out["pool"] is not None and quality == "expert":
        raise ValueError("sac_medium_pool chooses the checkpoints of medium data; expert data uses the final policy")
    out["band"] = opts.pop("sac_medium_band", None)
    out["band_episodes"] = int(opts.pop("sac_band_episodes", BAND_EPISODES))
    out["reference"] = None
    if out["band"] is not None:
        if quality != "medium":
            raise ValueError("sac_medium_band chooses the checkpoints of medium data; add --quality medium")
        from corl_bench.data.cards import paper_reference

        out["reference"] = paper_reference(task.name, "expert").get("locomotion")
        if out["reference"] is None:
            raise ValueError(f"sac_medium_band is a fraction of the paper's expert return, and the paper has none "
                             f"for {task.name} (Ant-dir and Cheetah-dir have one); use --sac-medium-pool")
    out["actors_file"] = opts.pop("sac_actors", None)
    _no_unused(opts)
    return out


def _actors_spec(task: TaskSpec, quality: str, seed: int, target: Path, sac: dict[str, Any], env: Any,
                 metadata: dict[str, Any], progress: bool) -> tuple[PolicySpec, dict[str, Any]]:
    """Roll out the SAC actors a card committed (`--sac-actors`): no training."""
    from corl_bench.collect.sac import read_actors, subset_actors

    actors_file, band = sac["actors_file"], sac["band"]
    extra: dict[str, Any] = {}
    doc = read_actors(actors_file)
    train = doc["train"]
    group = list(train.get("tasks") or [task.name])
    if task.name not in group:
        raise ValueError(f"{actors_file} holds the SAC of {group}, not of {task.name}")
    extra["sac_actors"] = str(actors_file)
    metadata["sac_training"] = dict(train)
    condition = tuple(task.condition) if len(group) > 1 else None
    paths_a = tuple(f"{actors_file}#{k}" for k in range(len(doc["actors"])))
    if band is not None:  # e.g. a committed history of a SAC's actors, its checkpoints gone
        names = [str(n) for n in doc["checkpoints"]]
        chosen = _band_pool(env, task, list(paths_a), names, condition, seed, band, sac["band_episodes"],
                            sac["reference"], (0.0, 1.0), None, progress, metadata, extra)
        keep = [names.index(n) for n in chosen]
        paths_a = tuple(paths_a[k] for k in keep)
        target.parent.mkdir(parents=True, exist_ok=True)
        metadata["actors_file"] = subset_actors(doc, keep, target.with_name(f"{target.stem}.actors.pt")).name
    elif quality != "expert":
        metadata["behaviour_pool"] = {"checkpoints": list(doc["checkpoints"]),
                                      "rule": f"the actors of {Path(actors_file).name}, one drawn per episode"}
    return PolicySpec("sac", task.name, sac_paths=paths_a, deterministic=sac["deterministic"],
                      condition=condition), extra


def _trained_sac_spec(task: TaskSpec, quality: str, seed: int, base_root: Path, target: Path, sac: dict[str, Any],
                      env: Any, metadata: dict[str, Any], progress: bool) -> tuple[PolicySpec, dict[str, Any]]:
    """Train (or reuse) the SAC, then its final policy (expert) or a pool of its checkpoints (medium)."""
    from corl_bench.collect.sac import (
        DEFAULT_MEDIUM_POOL,
        behaviour_checkpoints,
        copy_provenance,
        export_actors,
        train_record,
        train_sac,
    )

    group, pool, band = sac["group"], sac["pool"], sac["band"]
    extra: dict[str, Any] = {}
    sac_dir = train_sac(group, base_root, steps=sac["steps"], seed=seed, checkpoint_every=sac["every"],
                        save_buffer=sac["save_buffer"], learning_starts=sac["starts"], progress=progress,
                        hyperparameters=sac["hyper"])
    condition = tuple(task.condition) if len(group) > 1 else None
    extra["sac_steps"] = sac["steps"]
    if len(group) > 1:
        extra["sac_tasks"] = ",".join(group)
    train_info = json.loads((sac_dir / "train.json").read_text())
    # what the SAC was built and checkpointed with decides the bytes: name it in the command
    if train_info.get("checkpoint_every") and quality != "expert":  # the behaviour pool's checkpoints
        extra["sac_checkpoint_every"] = int(train_info["checkpoint_every"])
    if train_info.get("hyperparameters"):
        extra["sac_hp"] = dict(train_info["hyperparameters"])
    metadata["sac_training"] = train_record(train_info)
    if quality == "expert":
        paths: tuple[str, ...] = (str(sac_dir / "final.zip"),)
    elif band is None:
        window = tuple(float(x) for x in (pool if pool is not None else DEFAULT_MEDIUM_POOL))
        paths = tuple(str(p) for p in behaviour_checkpoints(sac_dir, window))  # type: ignore[arg-type]
        if pool is not None:
            extra["sac_medium_pool"] = f"{window[0]:g}:{window[1]:g}"
        metadata["behaviour_pool"] = {"checkpoints": [Path(p).name for p in paths], "window": list(window),
                                      "rule": f"one checkpoint saved between {window[0]:.0%} and {window[1]:.0%} "
                                              "of training drawn per episode"}
    else:  # the checkpoints whose own return lies in a band of the paper's expert return (all of training)
        window = tuple(float(x) for x in (pool if pool is not None else (0.0, 1.0)))
        candidates = [str(p) for p in behaviour_checkpoints(sac_dir, window)]  # type: ignore[arg-type]
        names = [Path(p).name for p in candidates]
        chosen = _band_pool(env, task, candidates, names, condition, seed, band, sac["band_episodes"],
                            sac["reference"], window, pool, progress, metadata, extra)
        paths = tuple(candidates[names.index(n)] for n in chosen)
    target.parent.mkdir(parents=True, exist_ok=True)
    metadata["policy_file"] = copy_provenance(sac_dir, target).name
    metadata["actors_file"] = export_actors(paths, target.with_name(f"{target.stem}.actors.pt"), train_info).name
    return PolicySpec("sac", task.name, sac_paths=paths, deterministic=sac["deterministic"],
                      condition=condition), extra


def _band_pool(env: Any, task: TaskSpec, candidates: list[str], names: list[str], condition: Any, seed: int,
               band: tuple[float, float], episodes: int, reference: dict[str, Any], window: tuple[float, ...],
               pool: Any, progress: bool, metadata: dict[str, Any], extra: dict[str, Any]) -> list[str]:
    """The names of the candidates whose own return lies in `band` x the paper's expert return
    (`band_checkpoints`); records the pool in `metadata` and its flags in `extra` (the command)."""
    ref = float(reference["mean_return"])
    returns = tuple(sorted((round(band[0] * ref, 3), round(band[1] * ref, 3))))
    if progress:
        print(f"choosing the medium behaviour pool of {task.name}: {len(candidates)} checkpoints, "
              f"{episodes} episodes each, return band {returns[0]:.1f}-{returns[1]:.1f} ...", file=sys.stderr)
    found = band_checkpoints(env, task.name, candidates, condition, seed, returns, episodes,  # type: ignore[arg-type]
                             names=names)
    if pool is not None:
        extra["sac_medium_pool"] = f"{window[0]:g}:{window[1]:g}"
    extra["sac_medium_band"] = f"{band[0]:g}:{band[1]:g}"
    extra["sac_band_episodes"] = episodes  # always in the recorded command: it decides the bytes
    metadata["behaviour_pool"] = {
        "checkpoints": list(found["chosen"]), "window": list(window),
        "band": dict(found, fraction=[float(band[0]), float(band[1])], reference_return=ref,
                     reference=f"the paper's expert data of {reference['task']}"),
        "rule": f"one checkpoint drawn per episode among those saved between {window[0]:.0%} and "
                f"{window[1]:.0%} of training whose own mean return lies in {band[0]:g}-{band[1]:g} of the "
                f"paper's expert return ({ref:.1f})"}
    return list(found["chosen"])


def _no_unused(opts: dict[str, Any]) -> None:
    if opts:
        raise ValueError(f"options {sorted(opts)} do not apply to this policy/quality")


def _run_pool(task: str, spec: PolicySpec, seed: int, digest: str, todo: list[tuple[int, int]], chunk_file: dict,
              workers: int, bar: _Progress) -> None:
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        q = manager.Queue()
        with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx, initializer=_init_worker,
                                    initargs=(task, spec, seed, digest, q)) as pool:
            futures = [pool.submit(_work_chunk, a, b, str(chunk_file[(a, b)])) for a, b in todo]
            pending = set(futures)
            while pending:
                done, pending = cf.wait(pending, timeout=0.2)
                for f in done:
                    f.result()  # re-raise a worker error
                while True:
                    try:
                        length, succ = q.get_nowait()
                    except queue.Empty:
                        break
                    bar.episode(length, succ)
            while True:  # reports that arrived after the last future
                try:
                    length, succ = q.get_nowait()
                except queue.Empty:
                    break
                bar.episode(length, succ)


def _assemble(chunks: list[dict[str, np.ndarray]]) -> OfflineDataset:
    cat = {k: np.concatenate([c[k] for c in chunks]) for k in CHUNK_KEYS}
    if not np.array_equal(cat["ep_index"], np.arange(len(cat["ep_index"]))):
        raise CollectionError("chunks do not cover the episodes contiguously")
    lengths = cat["ep_length"]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    arrays = {"observations": cat["observations"], "actions": cat["actions"], "rewards": cat["rewards"],
              "terminals": cat["terminals"], "timeouts": cat["timeouts"], "infos/success": cat["success"]}
    episodes = {"start": starts, "length": lengths, "return": cat["ep_return"], "success": cat["ep_success"],
                "seed": cat["ep_seed"], "final_observations": cat["ep_final_observation"]}
    return OfflineDataset(arrays, episodes)


def episode_statistics(ds: OfflineDataset) -> dict[str, Any]:
    """Episodes, transitions, success and return statistics of a dataset."""
    ep = ds.episode_index
    r = ep["return"]
    return {"episodes": ds.num_episodes, "transitions": ds.num_transitions,
            "mean_success": float(np.mean(ep["success"])) if len(r) else 0.0,
            "return_mean": float(np.mean(r)), "return_std": float(np.std(r)), "return_min": float(np.min(r)),
            "return_median": float(np.median(r)), "return_max": float(np.max(r)),
            "length_mean": float(np.mean(ep["length"])), "terminals": int(ds.terminals.sum())}
