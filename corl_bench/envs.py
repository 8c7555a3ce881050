"""Building a task's Gymnasium environment, seeded and reproducible, without rendering.

Meta-World: one `metaworld.MT1(name, seed=seed)` benchmark gives 50 goal/initial-state
variations; each episode picks one from its episode seed, so the goal and start are a pure
function of (seed, episode). The goal is observable and `info["success"]` passes through.
Ant-dir / Cheetah-dir: Gymnasium's `Ant-v5` / `HalfCheetah-v5` with the reward recomputed for
the task's direction (Ant-dir: the torso velocity projected on the goal direction plus the
healthy, control and contact terms; Cheetah-dir: direction times forward velocity plus the
control term). Every env stops at the task's 200-step limit.
"""

from __future__ import annotations

import contextlib
import functools
import math
import types
import warnings
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

if TYPE_CHECKING:  # types only: tasks imports envs (lazily, to make envs), not the reverse
    from corl_bench.tasks import TaskSpec


def episode_seed(base_seed: int, episode: int) -> int:
    """The seed of episode `episode` of an env built with `base_seed` (a 31-bit integer)."""
    return int(np.random.SeedSequence([int(base_seed), int(episode)]).generate_state(1)[0] & 0x7FFFFFFF)


@contextlib.contextmanager
def quiet_metaworld() -> Iterator[None]:
    """Silence Meta-World's warnings: its scripted policies warn at almost every step, and its
    observation space keeps a stale goal bound that Gymnasium's checker reports; both harmless."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", module=r"metaworld.*")
        warnings.filterwarnings("ignore", message=r".*not within the observation space.*")
        yield


@functools.lru_cache(maxsize=64)
def _mt1_benchmark(name: str, seed: int) -> Any:
    """`metaworld.MT1(name, seed)`: its 50 task variations are plain data, so one per
    (name, seed) is shared by all envs of a process (it costs about a second to build)."""
    import metaworld

    with quiet_metaworld():
        return metaworld.MT1(name, seed=seed)


class _SeededEpisodes(gym.Env):
    """Common part: a base seed, an episode counter and the step limit."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: TaskSpec, seed: int) -> None:
        self.task = task
        self.base_seed = int(seed)
        self.episode = 0
        self.current_seed: int | None = None
        self.t = 0
        self.max_episode_steps = task.max_episode_steps

    def _next_seed(self, seed: int | None) -> int:
        s = episode_seed(self.base_seed, self.episode) if seed is None else int(seed)
        self.episode += 1
        self.current_seed = s
        self.t = 0
        return s


def touching_object_fast(env: Any, object_geom_id: int) -> bool:
    """Meta-World's `SawyerXYZEnv.touching_object` with the contact filter done on MuJoCo's contact
    arrays instead of a Python loop over every contact (a quarter of a step's time). The forces of
    the matching contacts are summed in the same order with the same arithmetic, so the answer is
    identical, and so are the rewards and datasets (tested against the original on rollouts)."""
    data = env.data
    contacts = data.contact
    g1, g2 = np.asarray(contacts.geom1), np.asarray(contacts.geom2)
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)
    efc_address, efc_force = contacts.efc_address, data.efc_force

    def force(pad: int) -> Any:
        total: Any = 0  # sum() of Meta-World: an int 0 plus each contact's force, in contact order
        for k in np.flatnonzero(on_object & ((g1 == pad) | (g2 == pad))):
            total = total + efc_force[efc_address[k]]
        return total

    return 0 < force(data.geom("leftpad_geom").id) and 0 < force(data.geom("rightpad_geom").id)


class MetaWorldEnv(_SeededEpisodes):
    """A Meta-World v3 task with a fixed goal per episode, observable goal, 200-step limit."""

    def __init__(self, task: TaskSpec, seed: int = 0) -> None:
        super().__init__(task, seed)
        name = task.param["env_name"]
        with quiet_metaworld():
            self._mt1 = _mt1_benchmark(name, self.base_seed)
            self._env = self._mt1.train_classes[name]()
            self._env.set_task(self._mt1.train_tasks[0])
        self._env._partially_observable = False
        self._env.touching_object = types.MethodType(touching_object_fast, self._env)  # same answer, faster
        self._env.max_path_length = self.max_episode_steps + 1  # we truncate ourselves, before MW does
        self.action_space = gym.spaces.Box(-1.0, 1.0, (task.act_dim,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (task.obs_dim,), np.float32)
        self.variation: int | None = None

    @property
    def unwrapped_metaworld(self) -> Any:
        return self._env

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        s = self._next_seed(seed)
        self.variation = int(np.random.default_rng(s).integers(len(self._mt1.train_tasks)))
        with quiet_metaworld():
            self._env.set_task(self._mt1.train_tasks[self.variation])
            obs, info = self._env.reset()
        info = dict(info)
        info.update(episode_seed=s, variation=self.variation)
        return obs.astype(np.float32), info

    def step(self, action: np.ndarray):
        if self.t >= self.max_episode_steps:
            raise RuntimeError("step() after the episode ended; call reset() first")
        with quiet_metaworld():
            obs, reward, terminated, _truncated, info = self._env.step(
                np.clip(np.asarray(action, np.float64), -1.0, 1.0))
        self.t += 1
        truncated = self.t >= self.max_episode_steps
        info = dict(info)
        info["success"] = float(info.get("success", 0.0))
        return obs.astype(np.float32), float(reward), bool(terminated), truncated, info

    def close(self) -> None:
        self._env.close()


class DirectionalLocomotionEnv(_SeededEpisodes):
    """Ant-v5 / HalfCheetah-v5 rewarded for moving along the task's direction."""

    def __init__(self, task: TaskSpec, seed: int = 0) -> None:
        super().__init__(task, seed)
        if task.suite == "ant-dir":
            self._env = gym.make("Ant-v5", include_cfrc_ext_in_observation=False,
                                 max_episode_steps=None, disable_env_checker=True).unwrapped
            g = task.param["goal"]
            self._dir = (math.cos(g), math.sin(g))
        else:
            self._env = gym.make("HalfCheetah-v5", max_episode_steps=None, disable_env_checker=True).unwrapped
            self._dir = (float(task.param["direction"]), 0.0)
        self.action_space = self._env.action_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (task.obs_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        s = self._next_seed(seed)
        obs, info = self._env.reset(seed=s)
        info = dict(info)
        info["episode_seed"] = s
        return obs.astype(np.float32), info

    def reward(self, info: dict[str, Any]) -> float:
        """The task reward from Gymnasium's info terms (ctrl/contact terms carry their sign)."""
        if self.task.suite == "ant-dir":
            v = info["x_velocity"] * self._dir[0] + info["y_velocity"] * self._dir[1]
            return float(v + info["reward_survive"] + info["reward_ctrl"] + info["reward_contact"])
        return float(self._dir[0] * info["x_velocity"] + info["reward_ctrl"])

    def step(self, action: np.ndarray):
        if self.t >= self.max_episode_steps:
            raise RuntimeError("step() after the episode ended; call reset() first")
        obs, _r, terminated, _tr, info = self._env.step(np.asarray(action, np.float32))
        self.t += 1
        info = dict(info)
        reward = self.reward(info)
        info["forward_reward"] = reward
        return obs.astype(np.float32), reward, bool(terminated), self.t >= self.max_episode_steps, info

    def close(self) -> None:
        self._env.close()


def make_env(task: TaskSpec, seed: int = 0, **kwargs: Any) -> gym.Env:
    """The environment of `task`, seeded with `seed` (see the module docstring)."""
    if kwargs:
        raise TypeError(f"make_env got unexpected options {sorted(kwargs)}")
    if task.suite == "metaworld":
        return MetaWorldEnv(task, seed)
    if task.suite in ("ant-dir", "cheetah-dir"):
        return DirectionalLocomotionEnv(task, seed)
    raise ValueError(f"no environment builder for suite {task.suite!r}")
