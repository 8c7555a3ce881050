"""Behaviour policies that generate datasets: scripted experts, the medium perturbation, SAC
(stable-baselines3) and uniform random actions.

A policy is built from a `PolicySpec` (a small, picklable description), so every worker process
builds its own copy. Before each episode the collector calls `reset(rng)` with a generator
derived from that episode's seed, so an episode's actions depend only on its seed, never on the
episodes a worker ran before it.

The medium perturbation (`PerturbedPolicy`) has one parameter, the strength `lam` in [0, 1]:
each episode draws its own random-action rate `rho = min(1, 2 * lam * u)` with `u ~ U(0, 1)`,
and at every step, with probability `rho`, the expert's action is replaced by a uniform random
one. `lam = 0` is the expert; raising `lam` raises every episode's rate, so success falls
monotonically. The spread of rates across episodes gives the mix of clean, clumsy and failed
episodes that a policy taken during training shows, and it turns the steep per-task success
cliff of a fixed rate into a smooth curve that a short bisection can calibrate
(`corl_bench.collect.medium`).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from corl_bench.suites import get_suite
from corl_bench.tasks import TaskSpec, get_task

POLICY_KINDS = ("scripted", "sac", "random")


class BehaviourPolicy(Protocol):
    """What the collector needs of a policy."""

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode; `rng` is derived from the episode seed."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The (unclipped) action for one observation."""


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """A picklable description of a behaviour policy.

    kind: scripted | sac | random. task: canonical task name. perturbation: the medium strength
    `lam` (None: unperturbed). sac_paths: SAC model files (several = a pool of checkpoints, one
    picked per episode). deterministic: SAC mean action (True) or its own Gaussian sampling.
    condition: a vector appended to the observation (a goal-conditioned SAC), or None.
    expert: the scripted expert's source, "metaworld" or "corrected" (`SCRIPTED_EXPERTS`).
    """

    kind: str
    task: str
    perturbation: float | None = None
    sac_paths: tuple[str, ...] = ()
    deterministic: bool = True
    condition: tuple[float, ...] | None = None
    expert: str = "metaworld"

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "scripted":
            d["source"] = scripted_policy_name(self.task, self.expert)
        if self.kind == "sac":
            d.update(library="stable-baselines3 SAC", files=[os.path.basename(p) for p in self.sac_paths],
                     action_selection="deterministic (mean action)" if self.deterministic
                     else "stochastic (the policy's own Gaussian, seeded per episode)",
                     goal_conditioned=self.condition is not None)
        if self.kind == "random":
            d["source"] = "uniform over the action box"
        if self.perturbation is not None:
            d["perturbation"] = {"name": "per-episode random-action rate", "strength": self.perturbation,
                                 "rule": "rho_e = min(1, 2*strength*u_e), u_e ~ U(0,1) per episode; each step "
                                         "the action is replaced by a uniform random one with probability rho_e"}
        return d


def has_scripted_policy(task: str | TaskSpec) -> bool:
    """True where the task's suite ships a scripted expert for it (all 50 Meta-World v3 tasks)."""
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    return get_suite(spec.suite).scripted_policy_name(spec) is not None


def scripted_policy_name(task: str, expert: str = "metaworld") -> str:
    """The dotted name of the scripted expert class that acts on `task` (recorded in cards)."""
    spec = get_task(task)
    name = get_suite(spec.suite).scripted_policy_name(spec, expert)
    if name is None:
        raise ValueError(f"suite {spec.suite!r} has no scripted expert for {spec.name}")
    return name


class ScriptedPolicy:
    """The suite's hand-written expert for a task (Meta-World's, or with expert="corrected"
    corl-bench's fix where there is one); its per-step warnings are silenced."""

    def __init__(self, task: TaskSpec, expert: str = "metaworld") -> None:
        policy = get_suite(task.suite).scripted_policy(task, expert)
        if policy is None:
            raise ValueError(f"suite {task.suite!r} has no scripted expert for {task.name}")
        self._policy = policy

    def reset(self, rng: np.random.Generator) -> None:
        pass  # stateless

    def act(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.asarray(self._policy.get_action(np.asarray(obs, np.float64)), np.float64)


class RandomPolicy:
    """Uniform random actions over the box."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self._rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self._rng.uniform(self.low, self.high)


class PerturbedPolicy:
    """A base policy whose actions are replaced by random ones at a per-episode rate (see module doc)."""

    def __init__(self, base: BehaviourPolicy, strength: float, low: np.ndarray, high: np.ndarray) -> None:
        if not 0.0 <= strength <= 1.0:
            raise ValueError(f"perturbation strength must be in [0, 1], got {strength}")
        self.base, self.strength = base, float(strength)
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self._rng = np.random.default_rng(0)
        self.rate = 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self.rate = min(1.0, 2.0 * self.strength * float(rng.random()))
        self.base.reset(rng)

    def act(self, obs: np.ndarray) -> np.ndarray:
        a = self.base.act(obs)  # always query the base so its internal state advances
        if self._rng.random() < self.rate:
            return self._rng.uniform(self.low, self.high)
        return a


def actors_entry(path: str) -> tuple[str, int | None]:
    """`FILE.pt#K` (entry K of an actors file) as (FILE.pt, K); an SB3 model file as (path, None)."""
    file, sep, k = str(path).rpartition("#")
    if sep and file.endswith(".pt") and k.isdigit():
        return file, int(k)
    return str(path), None


class SB3Policy:
    """A stable-baselines3 SAC policy; several files form a pool (one drawn per episode). A path is
    an SB3 model file or `FILE.pt#K`, entry K of an actors file (`corl_bench.collect.sac`)."""

    def __init__(self, paths: tuple[str, ...], deterministic: bool = True,
                 condition: tuple[float, ...] | None = None) -> None:
        if not paths:
            raise ValueError("an SAC policy needs at least one model file")
        missing = [p for p in paths if not Path(actors_entry(p)[0]).exists()]
        if missing:
            raise FileNotFoundError(f"SAC model files not found: {missing}")
        self.paths = paths
        self.deterministic = deterministic
        self.condition = None if condition is None else np.asarray(condition, np.float32)
        self._models: dict[str, Any] = {}
        self._actors: dict[str, dict[str, Any]] = {}  # actors file -> its contents, read once for all entries
        self._current: Any = None

    def _load(self, path: str) -> Any:
        if path not in self._models:
            import torch
            from stable_baselines3 import SAC

            torch.set_num_threads(1)
            file, index = actors_entry(path)
            if index is not None:  # an actor of a committed actors file
                from corl_bench.collect.sac import actor_policy, read_actors

                if file not in self._actors:
                    self._actors[file] = read_actors(file)
                self._models[path] = actor_policy(self._actors[file], index)
            else:
                self._models[path] = SAC.load(path, device="cpu")
        return self._models[path]

    def reset(self, rng: np.random.Generator) -> None:
        path = self.paths[int(rng.integers(len(self.paths)))] if len(self.paths) > 1 else self.paths[0]
        self._current = self._load(path)
        if not self.deterministic:
            import torch

            torch.manual_seed(int(rng.integers(2**31)))

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        if self.condition is not None:
            x = np.concatenate([x, self.condition])
        action, _ = self._current.predict(x, deterministic=self.deterministic)
        return np.asarray(action, np.float64)


def make_policy(spec: PolicySpec, action_low: np.ndarray, action_high: np.ndarray) -> BehaviourPolicy:
    """Build the policy a spec describes."""
    task = get_task(spec.task)
    base: BehaviourPolicy
    if spec.kind == "scripted":
        if not has_scripted_policy(task):
            raise ValueError(f"{task.name} has no scripted expert (only Meta-World tasks do); use --policy sac")
        base = ScriptedPolicy(task, spec.expert)
    elif spec.kind == "sac":
        base = SB3Policy(spec.sac_paths, spec.deterministic, spec.condition)
    elif spec.kind == "random":
        base = RandomPolicy(action_low, action_high)
    else:
        from corl_bench.naming import unknown_name_error

        raise unknown_name_error("policy", spec.kind, POLICY_KINDS)
    if spec.perturbation is not None:
        return PerturbedPolicy(base, spec.perturbation, action_low, action_high)
    return base
