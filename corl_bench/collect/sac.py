"""SAC behaviour policies through stable-baselines3: training with checkpoints, resuming, and
the final policy kept as provenance.

Training directory (`sac_dir`): `checkpoints/step_<n>.zip` every `checkpoint_every` env steps,
`replay_buffer.pkl` (the latest one only, SB3's own pickle format), `final.zip` and
`train.json` (settings, progress, wall time). A restarted training loads the newest checkpoint
and, if present, the replay buffer saved with it, and continues the step count up to `steps`.

One SAC per task by default. `train_sac` given several tasks of one suite trains a single
goal-conditioned SAC (`MultiTaskEnv`): each episode runs one of the tasks, drawn at random, and
the task's condition vector (e.g. Ant-dir's (cos g, sin g)) is appended to the observation; the
policy of task t then acts on `obs + condition(t)`.

SB3 saves models as its zip files and the replay buffer with pickle (an exception to storing
plain arrays and JSON); both are SB3's formats, read back only by SB3 from the training directory
this collector wrote. Unpickling can run code: never load a policy file that came from a pull.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import re
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from corl_bench.fsutil import atomic_copy, atomic_path, atomic_write_text, remove_stale_temporaries
from corl_bench.tasks import TaskSpec, get_task

log = logging.getLogger(__name__)

DEFAULT_SAC_STEPS = 1_000_000
_CKPT_RE = re.compile(r"step_(\d+)\.zip$")


class MultiTaskEnv(gym.Env):
    """Several tasks of one suite behind one env; the task's condition is appended to observations.

    `reset()` draws the task from the env's own generator (seeded), unless `options={"task": i}`.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, tasks: Sequence[TaskSpec], seed: int = 0) -> None:
        if len({(t.suite, t.obs_dim, t.act_dim, len(t.condition)) for t in tasks}) != 1:
            raise ValueError("a goal-conditioned SAC needs tasks of one suite with equal dimensions")
        self.tasks = list(tasks)
        self.envs = [t.make_env(seed) for t in self.tasks]
        self._rng = np.random.default_rng(seed)
        self.current = 0
        cdim = len(self.tasks[0].condition)
        self.action_space = self.envs[0].action_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.tasks[0].obs_dim + cdim,), np.float32)
        self.max_episode_steps = self.tasks[0].max_episode_steps

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([obs, self.tasks[self.current].condition_vector]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if options and "task" in options:
            self.current = int(options["task"])
        else:
            self.current = int(self._rng.integers(len(self.tasks)))
        obs, info = self.envs[self.current].reset(seed=int(self._rng.integers(2**31)))
        info["task"] = self.tasks[self.current].name
        return self._obs(obs), info

    def step(self, action):
        obs, r, terminated, truncated, info = self.envs[self.current].step(action)
        return self._obs(obs), r, terminated, truncated, info

    def close(self) -> None:
        for e in self.envs:
            e.close()


MAX_SAC_DIR_NAME = 120  # file systems allow 255 bytes per name; leave room for temporaries' suffixes


def sac_dir_for(tasks: Sequence[str], root: Path) -> Path:
    """Where the SAC of `tasks` trains: `<root>/<task>/sac` for one task, `<root>/_sac/<a+b+..>` for
    several; a list too long for one file name (the 40 Ant-dir goals: 600 characters) becomes
    `<first>+...+<last>-<n>-tasks-<hash of the list>`."""
    if len(tasks) == 1:
        return root / tasks[0] / "sac"
    name = "+".join(tasks)
    if len(name) > MAX_SAC_DIR_NAME:
        digest = hashlib.sha256(name.encode()).hexdigest()[:12]
        name = f"{tasks[0]}+...+{tasks[-1]}-{len(tasks)}-tasks-{digest}"
    return root / "_sac" / name


def checkpoint_step(name: str | Path) -> int | None:
    """The training step of a checkpoint file name (`step_000120000.zip` -> 120000), else None."""
    m = _CKPT_RE.search(str(name))
    return int(m.group(1)) if m else None


def list_checkpoints(sac_dir: Path) -> list[tuple[int, Path]]:
    """(step, path) of the saved checkpoints, by step."""
    found = ((checkpoint_step(p.name), p) for p in (sac_dir / "checkpoints").glob("step_*.zip"))
    return sorted((s, p) for s, p in found if s is not None)


def _atomic_save(save: Any, path: Path) -> None:
    """`save(tmp)` (SB3 keeps the suffix it is given), then fsync and rename onto `path`."""
    with atomic_path(path, suffix=path.suffix) as tmp:
        save(tmp)


def _make_callback(sac_dir: Path, every: int, save_buffer: bool, total: int, progress: bool, info: dict):
    from stable_baselines3.common.callbacks import BaseCallback

    class Checkpointer(BaseCallback):
        """Saves model (and the latest replay buffer) every `every` steps; shows a progress bar.

        A checkpoint is named by the step count it holds; its buffer holds every transition so far.
        """

        def _on_training_start(self) -> None:
            self.bar = None
            if progress:
                from corl_bench.cliutil import progress_bar

                self.bar = progress_bar(total, initial=self.model.num_timesteps, unit="step", desc="SAC")
            if not hasattr(self, "t0"):  # a refill and the training after it are two `learn` calls
                self.t0 = time.time()

            self.last_saved = self.model.num_timesteps
            self.ended = 0  # training episodes ended since the last checkpoint

        def _on_step(self) -> bool:
            self.ended += int(np.sum(self.locals.get("dones", 0)))
            if self.bar is not None:
                self.bar.update(self.model.num_timesteps - self.bar.n)
            return True

        def _on_rollout_end(self) -> None:
            # after the rollout's transitions are in the buffer (on_step runs before they are stored)
            n = self.model.num_timesteps
            if n // every > self.last_saved // every or n >= total:
                self.save(n)
                self.last_saved = n

        def save(self, n: int) -> None:
            ck = sac_dir / "checkpoints" / f"step_{n:09d}.zip"
            ck.parent.mkdir(parents=True, exist_ok=True)
            _atomic_save(self.model.save, ck)
            if save_buffer:
                _atomic_save(self.model.save_replay_buffer, sac_dir / "replay_buffer.pkl")
                atomic_write_text(sac_dir / "replay_buffer.step", str(n))
            info["steps_done"] = n
            info["wall_seconds"] = info.get("wall_seconds_before", 0.0) + time.time() - self.t0
            # the learning curve: mean return of the training episodes (stochastic actions) that ended
            # since the last checkpoint, as SB3's Monitor recorded them
            ended, self.ended = self.ended, 0
            recent = [float(e["r"]) for e in list(self.model.ep_info_buffer)[-ended:]] if ended > 0 else []
            point = {"step": n, "episodes": len(recent), "mean_return": round(float(np.mean(recent)), 3) if recent
                     else None, "wall_seconds": round(info["wall_seconds"], 1)}
            if n <= self.model.learning_starts:  # the random-action warm-up, not the policy
                point["random_actions"] = True
            elif self.model.gradient_steps == 0:  # a refill: the policy's own actions, no updates
                point["refill"] = True
            info.setdefault("curve", []).append(point)
            _write_json(sac_dir / "train.json", info)

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()

    return Checkpointer()


def _write_json(path: Path, obj: dict) -> None:
    """Write a JSON record atomically (unique temporary, fsync, rename)."""
    atomic_write_text(path, json.dumps(obj, indent=1))


def refill_buffer(model: Any, n: int, callback: Any = None) -> dict[str, Any]:
    """`n` env steps with the model's own (stochastic) actions into its replay buffer and no updates
    (SB3's `learn` with `gradient_steps = 0`); returns the record of it, with whether the policy's
    weights changed (measured: they must not)."""
    import torch

    start = int(model.num_timesteps)
    before = [p.detach().clone() for p in model.policy.parameters()]
    steps, model.gradient_steps = model.gradient_steps, 0
    try:
        model.learn(total_timesteps=n, callback=callback, reset_num_timesteps=False)
    finally:
        model.gradient_steps = steps
    changed = any(not torch.equal(a, p.detach()) for a, p in zip(before, model.policy.parameters(), strict=True))
    return {"step": start, "steps": int(model.num_timesteps) - start, "actions": "policy",
            "policy_changed": bool(changed)}


def train_sac(tasks: Sequence[str], root: Path, *, steps: int = DEFAULT_SAC_STEPS, seed: int = 0,
              checkpoint_every: int | None = None, save_buffer: bool = True, learning_starts: int | None = None,
              progress: bool = True, hyperparameters: dict[str, Any] | None = None) -> Path:
    """Train (or resume, or reuse) the SAC of `tasks`; returns the directory holding `final.zip`.

    SB3 SAC defaults (MLP 256x256, lr 3e-4, batch 256, gamma 0.99, tau 0.005, one gradient step
    per env step) except: buffer = min(1M, steps); learning_starts = min(10k, steps/10);
    one torch thread. `hyperparameters` overrides any SAC keyword.
    """
    import torch
    from stable_baselines3 import SAC

    names = [get_task(t).name for t in tasks]
    sac_dir = sac_dir_for(names, Path(root))
    final = sac_dir / "final.zip"
    info_path = sac_dir / "train.json"
    every = int(checkpoint_every or max(1000, steps // 20))
    if final.exists() and info_path.exists():
        done = json.loads(info_path.read_text())
        if done.get("finished") and int(done.get("steps_done", 0)) >= steps:
            log.info("SAC of %s already trained (%d steps): %s", names, done["steps_done"], final)
            return sac_dir
    sac_dir.mkdir(parents=True, exist_ok=True)
    for d in (sac_dir, sac_dir / "checkpoints"):  # left by a killed training
        remove_stale_temporaries(d, only_dead=True)
    torch.set_num_threads(1)
    specs = [get_task(n) for n in names]
    env = specs[0].make_env(seed) if len(specs) == 1 else MultiTaskEnv(specs, seed)
    kwargs: dict[str, Any] = {"buffer_size": min(1_000_000, steps),
                              "learning_starts": learning_starts if learning_starts is not None
                              else min(10_000, steps // 10)}
    kwargs.update(copy.deepcopy(hyperparameters or {}))  # SB3 writes into policy_kwargs: not the caller's dict
    info: dict[str, Any] = {"tasks": names, "goal_conditioned": len(names) > 1, "steps": steps, "seed": seed,
                            "checkpoint_every": every, "save_buffer": save_buffer,
                            "hyperparameters": copy.deepcopy(kwargs),  # as asked, before SB3 adds to it
                            "library": "stable-baselines3 SAC", "finished": False}
    ckpts = list_checkpoints(sac_dir)
    refill = 0  # steps of the policy's own actions to put in an empty buffer before learning again
    if ckpts:
        step0, path = ckpts[-1]
        log.info("resuming SAC of %s from %s", names, path)
        model = SAC.load(path, env=env, device="cpu")
        buf, buf_step = sac_dir / "replay_buffer.pkl", sac_dir / "replay_buffer.step"
        has_buffer = buf.exists() and buf_step.exists() and int(buf_step.read_text()) == step0
        if has_buffer:
            model.load_replay_buffer(buf)
        if info_path.exists():
            prev = json.loads(info_path.read_text())
            info["wall_seconds_before"] = prev.get("wall_seconds", 0.0)
            info["resumed_from"] = prev.get("resumed_from", []) + [step0]
            for key in ("refilled_from", "refills"):
                if prev.get(key):
                    info[key] = list(prev[key])
            # the loaded model keeps the settings it was built with
            info["hyperparameters"] = prev.get("hyperparameters", info["hyperparameters"])
            info["first_steps_target"] = prev.get("first_steps_target", prev.get("steps"))
            info["curve"] = [c for c in prev.get("curve", []) if c["step"] <= step0]
        if not has_buffer:
            # e.g. a checkpoint committed without its buffer, continued on another machine: refill the
            # buffer first with as many steps as the first warm-up (as recorded: a checkpoint of the old
            # random refill carries a learning_starts moved past its own start), acting with the loaded
            # policy and making no updates. (Random actions, as at the start, fill it with states the
            # policy no longer visits, and learning from them undid much of the training: measured on
            # the 40-goal Ant-dir SAC, training return 170 at 110k steps, 35 after such a refill.)
            refill = int(info["hyperparameters"].get("learning_starts", kwargs["learning_starts"]))
    else:
        model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kwargs)
    remaining = steps - model.num_timesteps
    if refill and remaining > 0:  # a checkpoint that already has the steps asked for is used as it is
        info["refilled_from"] = info.get("refilled_from", []) + [step0]
        log.warning("no replay buffer saved with %s: resuming with an empty buffer, refilled with %d steps of "
                    "the policy's own actions before learning again (this can undo much of the training: measured on "
                    "a 40-goal Ant-dir SAC; --sac-steps %d uses the checkpoint as it is)", path.name, refill, step0)
    if remaining > 0:
        cb = _make_callback(sac_dir, every, save_buffer, steps, progress, info)
        if refill:
            info.setdefault("refills", []).append(refill_buffer(model, min(refill, remaining), cb))
            remaining = steps - model.num_timesteps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=cb, reset_num_timesteps=False)
    _atomic_save(model.save, final)
    info.update(steps_done=int(model.num_timesteps), finished=True)
    info.setdefault("wall_seconds", info.get("wall_seconds_before", 0.0))
    _write_json(info_path, info)
    env.close()
    return sac_dir


DEFAULT_MEDIUM_POOL = (0.5, 1.0)  # the paper's medium: behaviour policies from the middle to the end of training


def behaviour_checkpoints(sac_dir: Path, pool: tuple[float, float] = DEFAULT_MEDIUM_POOL) -> list[Path]:
    """The checkpoints saved between fractions `pool` = (start, end) of training, both ends included
    (the medium behaviour pool; an earlier window gives weaker data when training converges early)."""
    info = json.loads((sac_dir / "train.json").read_text())
    total = int(info["steps_done"])
    start, end = pool
    found = [p for s, p in list_checkpoints(sac_dir) if start * total <= s <= end * total]
    if not found:
        raise FileNotFoundError(f"no SAC checkpoints in {sac_dir} between {start:.0%} and {end:.0%} of training "
                                f"(checkpoint every {info.get('checkpoint_every')} of {total} steps): widen "
                                "--sac-medium-pool")
    return found


ACTORS_FORMAT = "corl-bench-sac-actors/1"
TRAIN_RECORD_KEYS = ("tasks", "goal_conditioned", "steps_done", "seed", "checkpoint_every", "wall_seconds",
                     "hyperparameters", "resumed_from", "refilled_from", "refills", "curve", "finetune")


def train_record(train_info: dict[str, Any]) -> dict[str, Any]:
    """The part of a training's `train.json` that a dataset's metadata and an actors file keep."""
    return {k: train_info.get(k) for k in TRAIN_RECORD_KEYS}


def save_actors(doc: dict[str, Any], out: Path) -> None:
    """Write an actors file's contents: torch.save through an open file, so the bytes depend on the
    contents only (given a path, torch names the archive's folder after the file, here a random
    temporary name), then fsync and rename."""
    import torch

    with atomic_path(out, suffix=".pt") as tmp_path, open(tmp_path, "wb") as fh:
        torch.save(doc, fh)


def export_actors(paths: Sequence[str | Path], out: Path, train_info: dict[str, Any]) -> Path:
    """Write the actor networks of SAC model files into one small file: no critics, no optimizer
    state, about a tenth of a model file, small enough to commit beside a data card. It holds what
    rollouts need (the spaces, the policy keywords and each actor's weights) and the training
    record (`train_info`), as tensors and plain values only, so it loads with
    `torch.load(weights_only=True)`, which runs no code (unlike SB3's pickled zips)."""
    import torch
    from stable_baselines3 import SAC

    actors, settings = [], None
    for path in paths:
        model = SAC.load(path, device="cpu")
        if settings is None:
            kwargs = dict(model.policy_kwargs)
            try:  # --sac-hp values are JSON, so the keywords are too; anything else cannot be stored safely
                json.dumps(kwargs)
            except TypeError:
                raise ValueError(f"the SAC of {path} was built with policy keywords that are not plain values "
                                 f"({kwargs}): its actors cannot be exported") from None
            settings = {"policy_kwargs": kwargs}
            for name, space in (("observation", model.observation_space), ("action", model.action_space)):
                settings[f"{name}_low"] = torch.from_numpy(np.array(space.low))
                settings[f"{name}_high"] = torch.from_numpy(np.array(space.high))
        actors.append({k: v.detach().clone() for k, v in model.policy.actor.state_dict().items()})
    train = json.loads(json.dumps(train_record(train_info)))
    doc = {"format": ACTORS_FORMAT, "checkpoints": [Path(p).name for p in paths], "policy": settings,
           "actors": actors, "train": train}
    save_actors(doc, out)
    return out


def subset_actors(doc: dict[str, Any], keep: Sequence[int], out: Path) -> Path:
    """Write entries `keep` of an actors file's contents (`read_actors`) as an actors file of their own."""

    sub = dict(doc, checkpoints=[doc["checkpoints"][k] for k in keep], actors=[doc["actors"][k] for k in keep])
    save_actors(sub, out)
    return out


def merge_actors(docs: Sequence[dict[str, Any]], out: Path) -> Path:
    """Write the entries of several actors files' contents (`read_actors`) of one training as one
    actors file, in checkpoint order, each checkpoint once; the training record is the longest one's.
    So a committed history can grow as the training goes on without its older checkpoints."""
    import torch

    if not docs:
        raise ValueError("merge_actors needs at least one actors file")
    first = docs[0]
    for doc in docs[1:]:
        same = doc["policy"]["policy_kwargs"] == first["policy"]["policy_kwargs"] and all(
            torch.equal(doc["policy"][k], first["policy"][k]) for k in first["policy"] if k != "policy_kwargs")
        if not same or doc["train"].get("tasks") != first["train"].get("tasks"):
            raise ValueError("these actors files come from different SAC trainings (policy settings or tasks "
                             "differ): they cannot be merged")
    entries: dict[int, tuple[str, dict]] = {}
    for doc in docs:
        for name, actor in zip(doc["checkpoints"], doc["actors"], strict=True):
            step = checkpoint_step(name)
            if step is None:
                raise ValueError(f"actors entry {name!r} has no step in its name (step_<n>.zip)")
            entries.setdefault(step, (name, actor))
    longest = max(docs, key=lambda d: int(d["train"].get("steps_done") or 0))
    steps = sorted(entries)
    merged = dict(longest, checkpoints=[entries[s][0] for s in steps], actors=[entries[s][1] for s in steps])
    save_actors(merged, out)
    return out


def read_actors(path: str | Path) -> dict[str, Any]:
    """An actors file's contents (tensors and plain values, read without running code); ValueError
    naming the file if it is not one."""
    import torch

    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same one-line error
        raise ValueError(f"{path} is not a readable SAC actors file ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != ACTORS_FORMAT:
        raise ValueError(f"{path} is not a corl-bench SAC actors file (format {ACTORS_FORMAT})")
    return doc


def actor_policy(doc: dict[str, Any], index: int) -> Any:
    """An SB3 `SACPolicy` whose actor holds entry `index` of an actors file's contents (`read_actors`);
    `predict` acts as the original model's did (its critics are freshly initialized and never used)."""
    import torch
    from stable_baselines3.sac.policies import SACPolicy

    st = doc["policy"]
    spaces = [gym.spaces.Box(low=st[f"{n}_low"].numpy(), high=st[f"{n}_high"].numpy(),
                             dtype=st[f"{n}_low"].numpy().dtype) for n in ("observation", "action")]
    with torch.random.fork_rng(devices=[]):  # building the unused critics must not move the caller's RNG
        policy = SACPolicy(spaces[0], spaces[1], lambda _: 0.0, **st["policy_kwargs"])
    policy.actor.load_state_dict(doc["actors"][index])
    policy.set_training_mode(False)
    return policy


def copy_provenance(sac_dir: Path, target: Path) -> Path:
    """Copy the final SAC policy beside a dataset (`<quality>.policy.zip`) with its train.json."""
    dst = target.with_name(f"{target.stem}.policy.zip")
    atomic_copy(sac_dir / "final.zip", dst)
    atomic_copy(sac_dir / "train.json", target.with_name(f"{target.stem}.policy.json"))
    return dst
