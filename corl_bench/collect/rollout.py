"""Rolling out one episode, and a chunk of episodes, of a behaviour policy.

Episode k of a collection with base seed `seed` is reset with `episode_seed(seed, k)`; the
policy's generator is `np.random.default_rng([episode_seed, 1])`. Both are fixed by (seed, k), so
a chunk's data is the same whichever worker runs it and in whichever order.
"""

from __future__ import annotations

import dataclasses
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from corl_bench.collect.policies import BehaviourPolicy
from corl_bench.envs import episode_seed
from corl_bench.fsutil import atomic_path

CHUNK_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "success",
              "ep_length", "ep_seed", "ep_return", "ep_success", "ep_final_observation", "ep_index")
SETTINGS_KEY = "settings_sha256"


@dataclasses.dataclass
class Episode:
    """One episode's step arrays and summary."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    success: np.ndarray
    final_observation: np.ndarray
    seed: int

    @property
    def length(self) -> int:
        return int(len(self.rewards))

    @property
    def ret(self) -> float:
        return float(self.rewards.sum(dtype=np.float64))

    @property
    def succeeded(self) -> bool:
        """Ever successful (Meta-World success can drop back to 0 after it was reached)."""
        return bool(self.success.any())


def run_episode(env, policy: BehaviourPolicy, seed: int) -> Episode:
    """One episode from `env.reset(seed=seed)` to termination or the time limit."""
    low = np.asarray(env.action_space.low, np.float64)
    high = np.asarray(env.action_space.high, np.float64)
    policy.reset(np.random.default_rng([int(seed), 1]))
    obs, _info = env.reset(seed=int(seed))
    limit = int(getattr(env, "max_episode_steps", 200))
    obs_l, act_l, rew_l, term_l, tout_l, succ_l = [], [], [], [], [], []
    for _ in range(limit):
        a = np.clip(np.asarray(policy.act(obs), np.float64), low, high).astype(np.float32)
        nxt, r, terminated, truncated, info = env.step(a)
        obs_l.append(np.asarray(obs, np.float32))
        act_l.append(a)
        rew_l.append(r)
        term_l.append(bool(terminated))
        tout_l.append(bool(truncated) and not terminated)
        succ_l.append(float(info.get("success", 0.0)) >= 1.0)
        obs = nxt
        if terminated or truncated:
            break
    else:  # the env has no limit of its own: mark the last step as a timeout
        tout_l[-1] = not term_l[-1]
    return Episode(np.stack(obs_l), np.stack(act_l), np.asarray(rew_l, np.float32), np.asarray(term_l, bool),
                   np.asarray(tout_l, bool), np.asarray(succ_l, bool), np.asarray(obs, np.float32), int(seed))


def rollout_chunk(env, policy: BehaviourPolicy, base_seed: int, episodes: range,
                  on_episode: Callable[[Episode], None] | None = None) -> dict[str, np.ndarray]:
    """Episodes `episodes` (indices) concatenated into chunk arrays (see CHUNK_KEYS)."""
    eps = []
    for k in episodes:
        ep = run_episode(env, policy, episode_seed(base_seed, k))
        eps.append(ep)
        if on_episode is not None:
            on_episode(ep)
    return {
        "observations": np.concatenate([e.observations for e in eps]),
        "actions": np.concatenate([e.actions for e in eps]),
        "rewards": np.concatenate([e.rewards for e in eps]),
        "terminals": np.concatenate([e.terminals for e in eps]),
        "timeouts": np.concatenate([e.timeouts for e in eps]),
        "success": np.concatenate([e.success for e in eps]),
        "ep_length": np.asarray([e.length for e in eps], np.int64),
        "ep_seed": np.asarray([e.seed for e in eps], np.int64),
        "ep_return": np.asarray([e.ret for e in eps], np.float64),
        "ep_success": np.asarray([e.succeeded for e in eps], bool),
        "ep_final_observation": np.stack([e.final_observation for e in eps]),
        "ep_index": np.asarray(list(episodes), np.int64),
    }


def save_chunk(chunk: dict[str, np.ndarray], path: Path, settings: str | None = None) -> None:
    """Write a chunk atomically (temporary file, fsync, rename); `settings` (the collection's settings
    digest) is stored with it, so a resume can tell chunks of another collection apart."""
    arrays = dict(chunk)
    if settings is not None:
        arrays[SETTINGS_KEY] = np.asarray(settings)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def load_chunk(path: Path) -> dict[str, np.ndarray] | None:
    """A saved chunk, or None if it is unreadable or incomplete (it is then recomputed). Its settings
    digest, when stored, is returned under `SETTINGS_KEY` as a str."""
    try:
        with np.load(path, allow_pickle=False) as z:
            chunk = {k: z[k] for k in CHUNK_KEYS}
            settings = str(z[SETTINGS_KEY][()]) if SETTINGS_KEY in z.files else None
    except (OSError, KeyError, ValueError, EOFError, RuntimeError, zipfile.BadZipFile):
        return None
    if int(chunk["ep_length"].sum()) != len(chunk["rewards"]):
        return None
    if settings is not None:
        chunk[SETTINGS_KEY] = settings  # type: ignore[assignment]
    return chunk
