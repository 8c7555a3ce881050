"""The Meta-World v3 suite: the 50 manipulation tasks, with Meta-World's scripted experts (and
corl-bench's corrected ones for four of them, `corl_bench.suites.metaworld_experts`).

One `metaworld.MT1(name, seed=seed)` benchmark gives 50 goal/initial-state variations; each
episode picks one from its episode seed, so the goal and start are a pure function of (seed,
episode). The goal is observable and `info["success"]` passes through. Conditions: a one-hot over
the 50 tasks in alphabetical order. v1/v2 names (and bare names) are aliases of the v3 task and say
so once.
"""

from __future__ import annotations

import contextlib
import functools
import re
import types
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np

from corl_bench.suites.base import SeededEpisodes, Suite, TaskSpec, check_scripted_expert

# The 50 Meta-World v3 tasks (metaworld 3.1: `metaworld.ALL_V3_ENVIRONMENTS`), alphabetical.
METAWORLD_TASKS: tuple[str, ...] = (
    "assembly", "basketball", "bin-picking", "box-close", "button-press-topdown",
    "button-press-topdown-wall", "button-press", "button-press-wall", "coffee-button", "coffee-pull",
    "coffee-push", "dial-turn", "disassemble", "door-close", "door-lock", "door-open", "door-unlock",
    "drawer-close", "drawer-open", "faucet-close", "faucet-open", "hammer", "hand-insert",
    "handle-press-side", "handle-press", "handle-pull-side", "handle-pull", "lever-pull",
    "peg-insert-side", "peg-unplug-side", "pick-out-of-hole", "pick-place", "pick-place-wall",
    "plate-slide-back-side", "plate-slide-back", "plate-slide-side", "plate-slide", "push-back",
    "push", "push-wall", "reach", "reach-wall", "shelf-place", "soccer", "stick-pull", "stick-push",
    "sweep-into", "sweep", "window-close", "window-open",
)
METAWORLD_ALIASES = {"peg-insert": "peg-insert-side", "bin-pick": "bin-picking"}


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


class MetaWorldEnv(SeededEpisodes):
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
        s = self.next_seed(seed)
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


class MetaWorldSuite(Suite):
    """The 50 Meta-World v3 tasks (success metric, 39-dim observations, 4-dim actions)."""

    name = "metaworld"
    metric = "success"
    description = "Meta-World v3 manipulation (Continual World's tasks), scripted experts"
    paper_episodes = {"expert": 5000, "medium": 2000, "random": 1000}

    def tasks(self) -> list[TaskSpec]:
        n = len(METAWORLD_TASKS)
        out = []
        for k, base in enumerate(METAWORLD_TASKS):
            onehot = [0.0] * n
            onehot[k] = 1.0
            name = f"{base}-v3"
            out.append(TaskSpec(name, self.name, 39, 4, tuple(onehot), "success", params=(("env_name", name),),
                                description=f"Meta-World v3 {base} (condition: one-hot index {k} of {n})"))
        return out

    def make_env(self, task: TaskSpec, seed: int) -> gym.Env:
        return MetaWorldEnv(task, seed)

    def aliases(self, name: str) -> str | None:
        m = re.fullmatch(r"(.+?)(?:-v([0-9]))?", name)
        base = m.group(1) if m else name
        base = METAWORLD_ALIASES.get(base, base)
        return f"{base}-v3" if base in METAWORLD_TASKS else None

    def scripted_policy(self, task: TaskSpec, expert: str = "metaworld") -> Any | None:
        cls = self._expert_class(task, expert)
        return None if cls is None else cls()

    def scripted_policy_name(self, task: TaskSpec, expert: str = "metaworld") -> str | None:
        cls = self._expert_class(task, expert)
        return None if cls is None else f"{cls.__module__}.{cls.__name__}"

    @staticmethod
    def _expert_class(task: TaskSpec, expert: str) -> type | None:
        """Meta-World's expert; with expert="corrected", corl-bench's corrected one where there is one."""
        from metaworld.policies import ENV_POLICY_MAP

        from corl_bench.suites.metaworld_experts import CORRECTED_EXPERTS

        check_scripted_expert(expert)
        if expert == "corrected" and task.param["env_name"] in CORRECTED_EXPERTS:
            return CORRECTED_EXPERTS[task.param["env_name"]]
        return ENV_POLICY_MAP.get(task.param["env_name"])


SUITE = MetaWorldSuite()
