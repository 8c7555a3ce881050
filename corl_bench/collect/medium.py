"""Calibrating the medium perturbation so a dataset's mean success lands in a band.

`success(lam)` of `PerturbedPolicy` falls monotonically from the expert's success (lam = 0)
towards the random policy's (lam = 1). `calibrate_strength` bisects lam on [0, 1] towards the
middle of the band (default band 0.3-0.8, target 0.55), evaluating each candidate on the same
episodes: the dataset's own first `n` episode seeds (common random numbers, so successive
estimates differ only through lam). A dataset of at most `n` episodes therefore lands at the
calibrated success exactly; a larger one is the same policy on further seeds, within sampling
error of it. Calibration rollouts stop at the first success (only the success flag is needed).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench.collect.policies import PolicySpec, make_policy
from corl_bench.envs import episode_seed

log = logging.getLogger(__name__)

CALIBRATION_EPISODES = 30  # episodes per bisection step; what every committed medium card used
DEFAULT_BAND = (0.3, 0.8)


def success_rate(env, spec: PolicySpec, seed: int, episodes: int) -> float:
    """Mean ever-success of `spec` over episodes 0..episodes-1 of base seed `seed`."""
    low, high = env.action_space.low, env.action_space.high
    policy = make_policy(spec, low, high)
    wins = 0
    for k in range(episodes):
        s = episode_seed(seed, k)
        policy.reset(np.random.default_rng([s, 1]))
        obs, _ = env.reset(seed=s)
        for _ in range(env.max_episode_steps):
            a = np.clip(np.asarray(policy.act(obs), np.float64), low, high).astype(np.float32)
            obs, _r, terminated, truncated, info = env.step(a)
            if info.get("success", 0.0) >= 1.0:
                wins += 1
                break
            if terminated or truncated:
                break
    return wins / max(episodes, 1)


def calibrate_strength(env, base: PolicySpec, seed: int, *, episodes: int = 40,
                       band: tuple[float, float] = DEFAULT_BAND, target: float | None = None,
                       tolerance: float = 0.08, iterations: int = 8) -> dict[str, Any]:
    """Bisect the perturbation strength so `success` is near `target` (the band's middle).

    Returns the calibration record stored in the dataset metadata: the chosen `strength`, its
    `calibrated_success`, whether it is `in_band`, and the `trace` of (strength, success) pairs.
    """
    lo_band, hi_band = band
    target = (lo_band + hi_band) / 2 if target is None else target
    trace: list[tuple[float, float]] = []

    def f(lam: float) -> float:
        s = success_rate(env, PolicySpec(**{**base.__dict__, "perturbation": lam}), seed, episodes)
        trace.append((round(lam, 6), s))
        log.info("calibration %s: strength %.4f -> success %.3f", base.task, lam, s)
        return s

    s0 = f(0.0)
    if s0 <= target + tolerance:
        chosen = 0.0
        note = ("the unperturbed expert is already at or below the target" if s0 >= lo_band
                else "the unperturbed expert is below the band: medium cannot be reached by perturbing it")
    else:
        lo, hi = 0.0, 1.0
        s_hi = f(hi)
        note = "bisection"
        if s_hi > target:
            note = "even full strength stays above the target"
        elif abs(s_hi - target) > tolerance:
            for _ in range(iterations):
                mid = (lo + hi) / 2
                s = f(mid)
                if abs(s - target) <= tolerance:
                    break
                if s > target:
                    lo = mid
                else:
                    hi = mid
        # the evaluated strength closest to the target, preferring the band; distances are rounded
        # so that float noise never decides, and an exact tie goes to the smaller strength
        best = min(trace, key=lambda p: (not (lo_band <= p[1] <= hi_band), round(abs(p[1] - target), 9), p[0]))
        chosen = best[0]
    calibrated = dict(trace)[round(chosen, 6)]
    in_band = lo_band <= calibrated <= hi_band
    if not in_band:
        log.warning("medium calibration of %s could not reach the band %s (success %.2f at strength %.3f): %s",
                    base.task, band, calibrated, chosen, note)
    return {"method": "bisection over the perturbation strength", "parameter": "strength",
            "band": list(band), "target": target, "tolerance": tolerance, "episodes": episodes,
            "episode_seeds": f"episode_seed({seed}, k) for k < {episodes}: the dataset's first episodes",
            "trace": [list(p) for p in trace], "strength": chosen, "calibrated_success": calibrated,
            "in_band": in_band, "note": note,
            "rule": "stop at the first strength within tolerance of the target (full strength included); else "
                    "the evaluated strength closest to the target, in the band first, a tie to the smaller"}


BAND_EPISODES = 5  # episodes per checkpoint when choosing a return band's behaviour pool


def band_checkpoints(env, task: str, candidates: list[str], condition: tuple[float, ...] | None, seed: int,
                     returns: tuple[float, float], episodes: int = BAND_EPISODES,
                     names: list[str] | None = None) -> dict[str, Any]:
    """The SAC checkpoints among `candidates` whose own mean return, sampling their Gaussian actions
    as medium data does, lies within `returns` = (lo, hi) on the dataset's first `episodes` episode
    seeds (common random numbers, as the perturbation calibration uses). Every checkpoint in the
    band keeps the pool's mean in it. Returns the record (every evaluation and the chosen names);
    ValueError naming the closest checkpoint when none is in the band. `names`: how the record
    names the candidates (default: their file names; an actors file's entries, their checkpoints')."""
    from corl_bench.collect.rollout import run_episode

    lo, hi = returns
    evaluated = []
    for i, path in enumerate(candidates):
        name = names[i] if names is not None else Path(path).name
        policy = make_policy(PolicySpec("sac", task, sac_paths=(str(path),), deterministic=False, condition=condition),
                             env.action_space.low, env.action_space.high)
        rets = [run_episode(env, policy, episode_seed(seed, k)).ret for k in range(episodes)]
        mean = round(float(np.mean(rets)), 3)  # rounded: float noise must not move a checkpoint across a bound
        evaluated.append({"checkpoint": name, "mean_return": mean})
        log.info("return band %s: %s -> %.1f", task, name, mean)
    chosen = [e["checkpoint"] for e in evaluated if lo <= e["mean_return"] <= hi]
    if not chosen:
        near = min(evaluated, key=lambda e: (min(abs(e["mean_return"] - lo), abs(e["mean_return"] - hi)),
                                             e["checkpoint"]))
        raise ValueError(f"no SAC checkpoint of {task} returns within [{lo:.1f}, {hi:.1f}] on {episodes} episodes "
                         f"(closest: {near['checkpoint']} with {near['mean_return']:.1f} of {len(evaluated)} "
                         "evaluated): widen --sac-medium-band, or train the SAC longer")
    return {"returns": [float(lo), float(hi)], "episodes": episodes,
            "episode_seeds": f"episode_seed({seed}, k) for k < {episodes}: the dataset's first episodes",
            "evaluated": evaluated, "chosen": chosen,
            "rule": "every checkpoint whose mean return (stochastic actions) lies in the band, both ends included"}
