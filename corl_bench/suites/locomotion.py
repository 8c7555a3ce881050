"""The locomotion suites: Ant-dir (the paper's 40 goal directions) and Cheetah-dir (forward and
backward), on Gymnasium's MuJoCo `Ant-v5` / `HalfCheetah-v5` with the reward recomputed for the
task's direction (Ant-dir: the torso velocity projected on the goal direction plus the healthy,
control and contact terms; Cheetah-dir: direction times forward velocity plus the control term).
Conditions: Ant-dir the goal direction (cos g, sin g); Cheetah-dir the direction (+1 or -1).
Expert data comes from SAC (stable-baselines3): no scripted experts.
"""

from __future__ import annotations

import functools
import json
import math
import re
from importlib import resources
from typing import Any

import gymnasium as gym
import numpy as np

from corl_bench.suites.base import SeededEpisodes, Suite, TaskSpec


@functools.lru_cache(maxsize=1)
def _ant_goals() -> dict[str, Any]:
    text = resources.files("corl_bench").joinpath("_data/ant_dir_goals.json").read_text()
    return json.loads(text)


def ant_dir_goal(goal_id: int) -> float:
    """The Ant-dir goal angle (radians, counter-clockwise from +x) of `goal_id`."""
    return float(_ant_goals()["goal_radians"][str(goal_id)])


def ant_v5() -> gym.Env:
    """Gymnasium's Ant-v5 as Ant-dir uses it: 27 observations (no contact forces), no time limit."""
    return gym.make("Ant-v5", include_cfrc_ext_in_observation=False, max_episode_steps=None,
                    disable_env_checker=True).unwrapped


class DirectionalLocomotionEnv(SeededEpisodes):
    """Ant-v5 / HalfCheetah-v5 rewarded for moving along the task's direction."""

    def __init__(self, task: TaskSpec, seed: int = 0) -> None:
        super().__init__(task, seed)
        if task.suite == "ant-dir":
            self._env = ant_v5()
            g = task.param["goal"]
            self._dir = (math.cos(g), math.sin(g))
        else:
            self._env = gym.make("HalfCheetah-v5", max_episode_steps=None, disable_env_checker=True).unwrapped
            self._dir = (float(task.param["direction"]), 0.0)
        self.action_space = self._env.action_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (task.obs_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        s = self.next_seed(seed)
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


class AntDirSuite(Suite):
    """Ant-v5 running in one of the paper's 40 benchmark directions (return metric)."""

    name = "ant-dir"
    metric = "return"
    description = "Ant-v5 running in a goal direction (the paper's 40 goals), SAC experts"

    def tasks(self) -> list[TaskSpec]:
        out = []
        for gid in _ant_goals()["benchmark_ids"]:
            g = ant_dir_goal(gid)
            out.append(TaskSpec(f"ant-dir-{gid}", self.name, 27, 8, (math.cos(g), math.sin(g)), "return",
                                params=(("goal_id", gid), ("goal", g)),
                                description=f"Ant-v5 running in direction {math.degrees(g):.1f} deg "
                                            f"(condition: cos, sin of the goal)"))
        return out

    def make_env(self, task: TaskSpec, seed: int) -> gym.Env:
        return DirectionalLocomotionEnv(task, seed)


class CheetahDirSuite(Suite):
    """HalfCheetah-v5 running forward or backward (return metric)."""

    name = "cheetah-dir"
    metric = "return"
    description = "HalfCheetah-v5 running forward or backward, SAC experts"

    def tasks(self) -> list[TaskSpec]:
        return [TaskSpec(f"cheetah-dir-{word}", self.name, 17, 6, (direction,), "return",
                         params=(("direction", direction),),
                         description=f"HalfCheetah-v5 running {word} (condition: {direction:+.0f})")
                for direction, word in ((1.0, "forward"), (-1.0, "backward"))]

    def make_env(self, task: TaskSpec, seed: int) -> gym.Env:
        return DirectionalLocomotionEnv(task, seed)

    def aliases(self, name: str) -> str | None:
        m = re.fullmatch(r"cheetah-dir-(\+?1|-1|fwd|bwd)", name)
        if not m:
            return None
        return "cheetah-dir-forward" if m.group(1) in ("1", "+1", "fwd") else "cheetah-dir-backward"


ANT_DIR = AntDirSuite()
CHEETAH_DIR = CheetahDirSuite()
