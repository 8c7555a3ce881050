"""Success of Meta-World's scripted experts within 200 steps, for all 50 v3 tasks.

    python benchmarks/scripted_success.py --episodes 30 --workers 2 --out data_cards/scripted_success.json
    python benchmarks/scripted_success.py --scripted-expert corrected \
        --tasks push-back-v3,box-close-v3,peg-insert-side-v3

`--scripted-expert corrected` measures corl-bench's corrected experts instead (Meta-World's where
a task has no correction), so the two can be compared on the same episodes.

Episode k of a task is reset with `episode_seed(seed, k)` (the collector's seeding); actions are
clipped to [-1, 1]; success = info["success"] reached 1 within the 200 steps (an episode stops at
its first success). With `--check-replay`, the last episode of each task is replayed in a freshly
built env and must reach success at the same step (episodes are pure functions of their seed).
Prints JSON; `--out` also writes it (data_cards/README.md shows it after `corl-data card`).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing as mp
import platform
import time

import numpy as np


def first_success(env, policy, seed: int) -> int | None:
    """The step (1-based) of the first success, or None."""
    obs, _ = env.reset(seed=seed)
    for t in range(env.max_episode_steps):
        a = np.clip(policy.act(obs), -1.0, 1.0).astype(np.float32)
        obs, _r, terminated, truncated, info = env.step(a)
        if info.get("success", 0.0) >= 1.0:
            return t + 1
        if terminated or truncated:
            break
    return None


def measure(task: str, episodes: int, seed: int, check_replay: bool, expert: str = "metaworld") -> dict:
    import torch

    torch.set_num_threads(1)
    from corl_bench.collect.policies import ScriptedPolicy
    from corl_bench.envs import episode_seed
    from corl_bench.tasks import get_task

    spec = get_task(task)
    t0 = time.time()
    env = spec.make_env(seed)
    policy = ScriptedPolicy(spec, expert)
    steps = [first_success(env, policy, episode_seed(seed, k)) for k in range(episodes)]
    out = {"success": float(np.mean([s is not None for s in steps])),
           "median_steps_to_success": float(np.median([s for s in steps if s is not None])) if any(steps) else None,
           "seconds": round(time.time() - t0, 2)}
    if check_replay:
        fresh = spec.make_env(seed)
        out["replay_identical"] = first_success(fresh, ScriptedPolicy(spec, expert), episode_seed(seed, episodes - 1)) \
            == steps[-1]
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--tasks", help="comma-separated subset (default: all 50)")
    p.add_argument("--check-replay", action="store_true")
    from corl_bench.suites.base import SCRIPTED_EXPERTS

    p.add_argument("--scripted-expert", choices=SCRIPTED_EXPERTS, default="metaworld",
                   help="whose experts: Meta-World's (default) or corl-bench's corrected ones")
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args(argv)
    from corl_bench.tasks import list_tasks

    tasks = args.tasks.split(",") if args.tasks else list_tasks("metaworld")
    t0 = time.time()
    with cf.ProcessPoolExecutor(max_workers=args.workers, mp_context=mp.get_context("spawn")) as pool:
        futs = {t: pool.submit(measure, t, args.episodes, args.seed, args.check_replay, args.scripted_expert)
                for t in tasks}
        results = {t: f.result() for t, f in futs.items()}
    cmd = f"python benchmarks/scripted_success.py --episodes {args.episodes} --seed {args.seed}"
    if args.scripted_expert != "metaworld":
        cmd += f" --scripted-expert {args.scripted_expert}"
    if args.tasks:
        cmd += f" --tasks {args.tasks}"
    doc = {"command": cmd + (" --check-replay" if args.check_replay else ""), "episodes": args.episodes,
           "seed": args.seed, "scripted_expert": args.scripted_expert,
           "machine": f"{platform.machine()} {mp.cpu_count()} cores (shared)",
           "wall_seconds": round(time.time() - t0, 1),
           "mean_success": float(np.mean([r["success"] for r in results.values()])), "tasks": results}
    text = json.dumps(doc, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return doc


if __name__ == "__main__":
    main()
