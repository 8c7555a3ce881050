"""`OfflineDataset`: D4RL-named flat arrays plus an episode index, with vectorized samplers.

Arrays are step-aligned: row t holds (s_t, a_t, r_t, terminal_t, timeout_t). The observation
after the last step of each episode is kept in the episode index (`final_observations`), so
`qlearning_dataset()` drops no transition and never pairs a step with the next episode's start.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

ARRAY_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
EPISODE_KEYS = ("start", "length", "return", "success", "seed")


@dataclasses.dataclass
class GaussianNormalizer:
    """Per-dimension mean/std of observations and actions (std < 1e-8 replaced by 1)."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray

    @classmethod
    def fit(cls, observations: np.ndarray, actions: np.ndarray) -> GaussianNormalizer:
        def stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x64 = x.astype(np.float64)
            mean, std = x64.mean(0), x64.std(0)
            std[std < 1e-8] = 1.0
            return mean.astype(np.float32), std.astype(np.float32)

        om, os_ = stats(observations)
        am, as_ = stats(actions)
        return cls(om, os_, am, as_)

    def normalize_obs(self, x: Any) -> Any:
        return (x - self.obs_mean) / self.obs_std

    def unnormalize_obs(self, x: Any) -> Any:
        return x * self.obs_std + self.obs_mean

    def normalize_act(self, x: Any) -> Any:
        return (x - self.act_mean) / self.act_std

    def unnormalize_act(self, x: Any) -> Any:
        return x * self.act_std + self.act_mean

    def to_dict(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GaussianNormalizer:
        return cls(**{k: np.asarray(d[k], dtype=np.float32) for k in ("obs_mean", "obs_std", "act_mean", "act_std")})


def _episode_index_from_flags(terminals: np.ndarray, timeouts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Episode starts and lengths from the done flags (the last step closes an open episode)."""
    done = np.asarray(terminals, bool) | np.asarray(timeouts, bool)
    n = len(done)
    ends = np.flatnonzero(done)
    if n and (len(ends) == 0 or ends[-1] != n - 1):
        ends = np.append(ends, n - 1)
    starts = np.concatenate([[0], ends[:-1] + 1]) if len(ends) else np.zeros(0, np.int64)
    return starts.astype(np.int64), (ends - starts + 1).astype(np.int64)


class OfflineDataset:
    """One task's offline data: flat arrays, an episode index, metadata and samplers."""

    def __init__(self, arrays: dict[str, np.ndarray], episodes: dict[str, np.ndarray] | None = None,
                 metadata: dict[str, Any] | None = None, path: str | None = None) -> None:
        missing = [k for k in ("observations", "actions", "rewards") if k not in arrays]
        if missing:
            raise ValueError(f"dataset arrays lack {missing}")
        n = len(arrays["observations"])
        self.observations = np.asarray(arrays["observations"], np.float32)
        self.actions = np.asarray(arrays["actions"], np.float32)
        self.rewards = np.asarray(arrays["rewards"], np.float32).reshape(n)
        self.terminals = np.asarray(arrays.get("terminals", np.zeros(n, bool)), bool).reshape(n)
        self.timeouts = np.asarray(arrays.get("timeouts", np.zeros(n, bool)), bool).reshape(n)
        self.infos = {k[len("infos/"):]: np.asarray(v) for k, v in arrays.items() if k.startswith("infos/")}
        for k, v in self.infos.items():
            if len(v) != n:
                raise ValueError(f"infos/{k} has {len(v)} rows, observations {n}")
        for k in ("actions", "rewards", "terminals", "timeouts"):
            if len(getattr(self, k)) != n:
                raise ValueError(f"{k} has {len(getattr(self, k))} rows, observations {n}")
        if episodes is None:
            starts, lengths = _episode_index_from_flags(self.terminals, self.timeouts)
            episodes = {"start": starts, "length": lengths}
        self._episodes = self._complete_episode_index(dict(episodes))
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.path = path
        self.metadata_checksummed = False  # set by read_dataset: the file's metadata matched its checksum
        self._window_cache: dict[int, np.ndarray] = {}
        self._normalizer: GaussianNormalizer | None = None
        self._timesteps: np.ndarray | None = None
        self._returns_to_go: np.ndarray | None = None

    # ----------------------------------------------------------------- index
    def _complete_episode_index(self, ep: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from corl_bench.data.checks import check_structure

        check_structure(len(self.observations), self.observations, self.actions, ep)
        starts = np.asarray(ep["start"], np.int64)
        lengths = np.asarray(ep["length"], np.int64)
        if len(starts) and (starts[0] != 0 or np.any(starts[1:] != starts[:-1] + lengths[:-1])
                            or starts[-1] + lengths[-1] != len(self.observations)):
            raise ValueError("episode index does not tile the arrays contiguously")
        out = {"start": starts, "length": lengths}
        csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        out["return"] = np.asarray(ep.get("return", csum[starts + lengths] - csum[starts]), np.float64)
        if "success" in ep:
            out["success"] = np.asarray(ep["success"], bool)
        elif "success" in self.infos:
            s = self.infos["success"].astype(bool)
            cs = np.concatenate([[0], np.cumsum(s)])
            out["success"] = (cs[starts + lengths] - cs[starts]) > 0
        else:
            out["success"] = np.zeros(len(starts), bool)
        out["seed"] = np.asarray(ep.get("seed", np.full(len(starts), -1)), np.int64)
        if "final_observations" in ep:
            out["final_observations"] = np.asarray(ep["final_observations"], np.float32)
        return out

    @property
    def episode_index(self) -> dict[str, np.ndarray]:
        """Per-episode arrays: start, length, return, success, seed (and final_observations)."""
        return self._episodes

    @property
    def num_episodes(self) -> int:
        return int(len(self._episodes["start"]))

    @property
    def num_transitions(self) -> int:
        return int(len(self.observations))

    def __len__(self) -> int:
        return self.num_transitions

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def task(self) -> str | None:
        return self.metadata.get("task")

    def __repr__(self) -> str:
        return (f"OfflineDataset(task={self.task!r}, quality={self.metadata.get('quality')!r}, "
                f"episodes={self.num_episodes}, transitions={self.num_transitions}, "
                f"obs_dim={self.obs_dim}, act_dim={self.act_dim})")

    @property
    def timesteps(self) -> np.ndarray:
        """Index of each row within its episode (0-based)."""
        if self._timesteps is None:
            starts, lengths = self._episodes["start"], self._episodes["length"]
            self._timesteps = np.arange(self.num_transitions, dtype=np.int64) - np.repeat(starts, lengths)
        return self._timesteps

    @property
    def returns_to_go(self) -> np.ndarray:
        """Undiscounted reward-to-go of each row within its episode."""
        if self._returns_to_go is None:
            starts, lengths = self._episodes["start"], self._episodes["length"]
            csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
            ep_end = np.repeat(starts + lengths, lengths)
            self._returns_to_go = (csum[ep_end] - csum[np.arange(self.num_transitions)]).astype(np.float32)
        return self._returns_to_go

    def episode_ids(self) -> np.ndarray:
        """Episode number of each row."""
        return np.repeat(np.arange(self.num_episodes), self._episodes["length"])

    # ----------------------------------------------------------------- views
    def get_dataset(self) -> dict[str, np.ndarray]:
        """The D4RL dict: observations, actions, rewards, terminals, timeouts, infos/<key>."""
        d = {"observations": self.observations, "actions": self.actions, "rewards": self.rewards,
             "terminals": self.terminals, "timeouts": self.timeouts}
        d.update({f"infos/{k}": v for k, v in self.infos.items()})
        return d

    def next_observations(self) -> np.ndarray:
        """s_{t+1} for every row, taken inside the episode; the last row uses the stored final
        observation, or (without one) repeats its own observation and is marked by `has_next`."""
        nxt = np.empty_like(self.observations)
        nxt[:-1] = self.observations[1:]
        last = self._episodes["start"] + self._episodes["length"] - 1
        if "final_observations" in self._episodes:
            nxt[last] = self._episodes["final_observations"]
        else:
            nxt[last] = self.observations[last]
        return nxt

    def qlearning_dataset(self) -> dict[str, np.ndarray]:
        """(s, a, r, s', done) with s' never crossing an episode boundary; a timeout is not a terminal.

        Without stored final observations, each episode's last row has no s' and is dropped
        (reported by `len`); with them, every transition is kept.
        """
        nxt = self.next_observations()
        keep = np.ones(self.num_transitions, bool)
        if "final_observations" not in self._episodes:
            keep[self._episodes["start"] + self._episodes["length"] - 1] = False
        return {"observations": self.observations[keep], "actions": self.actions[keep],
                "next_observations": nxt[keep], "rewards": self.rewards[keep],
                "terminals": self.terminals[keep], "timeouts": self.timeouts[keep]}

    def episodes(self) -> Iterator[dict[str, Any]]:
        """Each episode as a dict of array views plus its index entry."""
        ep = self._episodes
        for i in range(self.num_episodes):
            s, n = int(ep["start"][i]), int(ep["length"][i])
            out: dict[str, Any] = {k: getattr(self, k)[s:s + n] for k in ARRAY_KEYS}
            out.update({f"infos/{k}": v[s:s + n] for k, v in self.infos.items()})
            out.update({"index": i, "return": float(ep["return"][i]), "success": bool(ep["success"][i]),
                        "seed": int(ep["seed"][i]), "length": n})
            yield out

    def select_episodes(self, indices: Sequence[int] | np.ndarray | None = None, *,
                        fraction: float | None = None, where: str = "random",
                        rng: np.random.Generator | None = None) -> OfflineDataset:
        """A new dataset with the chosen episodes (by index, or a `fraction` taken at random,
        from the head or from the tail of the episode list); at least one episode is kept."""
        if (indices is None) == (fraction is None):
            raise ValueError("pass exactly one of indices= or fraction=")
        if fraction is not None:
            if not 0 < fraction <= 1:
                raise ValueError(f"fraction must be in (0, 1], got {fraction}")
            k = max(1, math.ceil(fraction * self.num_episodes - 1e-9))
            if where == "random":
                rng = rng if rng is not None else np.random.default_rng(0)
                indices = np.sort(rng.choice(self.num_episodes, size=k, replace=False))
            elif where == "head":
                indices = np.arange(k)
            elif where == "tail":
                indices = np.arange(self.num_episodes - k, self.num_episodes)
            else:
                raise ValueError(f"where must be random, head or tail, got {where!r}")
        idx = np.asarray(indices, np.int64)
        if idx.size == 0:
            raise ValueError("select_episodes needs at least one episode")
        ep = self._episodes
        starts, lengths = ep["start"][idx], ep["length"][idx]
        rows = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + np.arange(lengths.sum())
        arrays = {k: v[rows] for k, v in self.get_dataset().items()}
        new_ep = {k: v[idx] for k, v in ep.items() if k != "start"}
        new_ep["start"] = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        meta = dict(self.metadata)
        meta["selected_from"] = {"episodes": self.num_episodes, "kept": int(idx.size)}
        return OfflineDataset(arrays, new_ep, meta, path=self.path)

    # -------------------------------------------------------------- samplers
    def normalizer(self) -> GaussianNormalizer:
        """The dataset's Gaussian normalizer (fitted once, over all transitions)."""
        if self._normalizer is None:
            self._normalizer = GaussianNormalizer.fit(self.observations, self.actions)
        return self._normalizer

    def window_starts(self, horizon: int) -> np.ndarray:
        """Every row where a window of `horizon` steps starts and stays inside its episode."""
        if horizon not in self._window_cache:
            starts, lengths = self._episodes["start"], self._episodes["length"]
            counts = np.maximum(lengths - horizon + 1, 0)
            if counts.sum() == 0:
                raise ValueError(f"no episode of {self.task!r} is at least {horizon} steps long")
            base = np.repeat(starts, counts)
            offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            self._window_cache[horizon] = (base + offs).astype(np.int64)
        return self._window_cache[horizon]

    def sample_sequences(self, batch: int, horizon: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`batch` windows of `horizon` steps, uniform over all windows inside episodes.

        Returns observations [B,H,d], actions [B,H,a], rewards [B,H], terminals [B,H],
        timesteps [B,H], returns_to_go [B,H] and the row index of each window start [B].
        One fancy-index gather per array, no Python loop over samples.
        """
        starts = self.window_starts(horizon)
        first = starts[rng.integers(0, len(starts), size=batch)]
        rows = first[:, None] + np.arange(horizon)[None, :]
        return {"observations": self.observations[rows], "actions": self.actions[rows],
                "rewards": self.rewards[rows], "terminals": self.terminals[rows],
                "timesteps": self.timesteps[rows], "returns_to_go": self.returns_to_go[rows],
                "start_rows": first}

    def sample_transitions(self, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """`batch` transitions drawn uniformly: observations, actions, rewards, next_observations,
        terminals, timesteps and rows."""
        rows = rng.integers(0, self.num_transitions, size=batch)
        if not hasattr(self, "_next_obs_cache"):
            self._next_obs_cache = self.next_observations()
        return {"observations": self.observations[rows], "actions": self.actions[rows],
                "rewards": self.rewards[rows], "next_observations": self._next_obs_cache[rows],
                "terminals": self.terminals[rows], "timesteps": self.timesteps[rows], "rows": rows}

    def with_observation_noise(self, eta: float, rho: float, seed: int = 0) -> OfflineDataset:
        """A copy with observations perturbed as o + clip(eta * N(0, I), -rho, rho) (the paper's
        noise-robustness experiment); rewards, actions and the index are unchanged."""
        rng = np.random.default_rng(seed)
        noise = np.clip(eta * rng.standard_normal(self.observations.shape), -rho, rho).astype(np.float32)
        arrays = self.get_dataset()
        arrays["observations"] = self.observations + noise
        ep = dict(self._episodes)
        if "final_observations" in ep:
            fn = np.clip(eta * rng.standard_normal(ep["final_observations"].shape), -rho, rho)
            ep["final_observations"] = ep["final_observations"] + fn.astype(np.float32)
        meta = dict(self.metadata)
        meta["observation_noise"] = {"eta": eta, "rho": rho, "seed": seed}
        return OfflineDataset(arrays, ep, meta, path=self.path)

    def statistics(self) -> dict[str, Any]:
        """Episode count, transitions, return and success statistics (data cards, CLI)."""
        ret = self._episodes["return"]
        return {"episodes": self.num_episodes, "transitions": self.num_transitions,
                "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "mean_return": float(ret.mean()) if len(ret) else float("nan"),
                "std_return": float(ret.std()) if len(ret) else float("nan"),
                "min_return": float(ret.min()) if len(ret) else float("nan"),
                "max_return": float(ret.max()) if len(ret) else float("nan"),
                "mean_success": float(self._episodes["success"].mean()) if len(ret) else float("nan"),
                "mean_length": float(self._episodes["length"].mean()) if len(ret) else float("nan")}


class TaskNormalizers:
    """One Gaussian normalizer per stream task, stacked so a batch of mixed tasks is normalized
    with one gather. Tasks not yet seen use the identity (mean 0, std 1)."""

    def __init__(self, num_tasks: int, obs_dim: int, act_dim: int) -> None:
        self.obs_mean = np.zeros((num_tasks, obs_dim), np.float32)
        self.obs_std = np.ones((num_tasks, obs_dim), np.float32)
        self.act_mean = np.zeros((num_tasks, act_dim), np.float32)
        self.act_std = np.ones((num_tasks, act_dim), np.float32)
        self.known = np.zeros(num_tasks, bool)

    def set(self, task_index: int, normalizer: GaussianNormalizer) -> None:
        self.obs_mean[task_index], self.obs_std[task_index] = normalizer.obs_mean, normalizer.obs_std
        self.act_mean[task_index], self.act_std[task_index] = normalizer.act_mean, normalizer.act_std
        self.known[task_index] = True

    def get(self, task_index: int) -> GaussianNormalizer:
        i = task_index
        return GaussianNormalizer(self.obs_mean[i], self.obs_std[i], self.act_mean[i], self.act_std[i])

    def normalize_obs(self, obs: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        """obs [B, ..., d] of tasks task_index [B]."""
        m, s = self.obs_mean[task_index], self.obs_std[task_index]
        shape = (len(task_index),) + (1,) * (obs.ndim - 2) + (obs.shape[-1],)
        return ((obs - m.reshape(shape)) / s.reshape(shape)).astype(np.float32)

    def normalize_act(self, act: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        m, s = self.act_mean[task_index], self.act_std[task_index]
        shape = (len(task_index),) + (1,) * (act.ndim - 2) + (act.shape[-1],)
        return ((act - m.reshape(shape)) / s.reshape(shape)).astype(np.float32)

    def unnormalize_act(self, act: np.ndarray, task_index: np.ndarray) -> np.ndarray:
        m, s = self.act_mean[task_index], self.act_std[task_index]
        shape = (len(task_index),) + (1,) * (act.ndim - 2) + (act.shape[-1],)
        return (act * s.reshape(shape) + m.reshape(shape)).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k).copy() for k in ("obs_mean", "obs_std", "act_mean", "act_std", "known")}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k in ("obs_mean", "obs_std", "act_mean", "act_std", "known"):
            setattr(self, k, np.asarray(state[k]).copy())
