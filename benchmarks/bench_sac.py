"""SAC training throughput (stable-baselines3) on a locomotion task: env steps/s while learning.

    python benchmarks/bench_sac.py [--task ant-dir-10] [--steps 2000] [--learning-starts 1000]

Times SB3's SAC as the collector trains it (MLP 256x256, batch 256, one gradient step per env
step, one torch thread) against variants that change how the same work is done or how much of
it there is:
- `train_freq=8`: the same updates per env step, done 8 at a time (less per-step overhead);
- `2 envs (subprocess)`: two environments stepped in parallel processes, 2 updates per vector step;
- `UTD 0.5, batch 512`: half the gradient steps, each on twice the batch (the same samples per
  env step, fewer optimizer steps: a change to the algorithm, so it needs its own learning curve);
- `2 torch threads`: the reference with two intra-op threads.
Only the steps after `learning_starts` are timed (random-action warm-up excluded). The reference
runs first and last; its rate is the mean of the two, to cancel drift on a shared machine, and each
variant's ratio is against it. Also the bare environment's steps/s with random actions. Prints JSON
(each configuration also as one line on stderr as soon as it is measured).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

from corl_bench.machine import cpu_model


def env_rate(task: str, steps: int, seed: int) -> float:
    """The environment alone: uniform random actions, resets included."""
    from corl_bench.tasks import get_task

    env = get_task(task).make_env(seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _o, _r, term, trunc, _i = env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def sac_rate(task: str, steps: int, learning_starts: int, seed: int, *, n_envs: int = 1, threads: int = 1,
             **hp: Any) -> dict[str, float]:
    """Env steps/s and gradient steps/s of SB3 SAC over `steps` env steps after `learning_starts`."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from corl_bench.tasks import get_task

    torch.set_num_threads(threads)
    spec = get_task(task)
    env = spec.make_env(seed) if n_envs == 1 else SubprocVecEnv(
        [lambda i=i: get_task(task).make_env(seed + i) for i in range(n_envs)], start_method="spawn")

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.t0: float | None = None
            self.n0 = 0
            self.updates0 = 0

        def _on_step(self) -> bool:
            if self.t0 is None and self.num_timesteps >= learning_starts:
                self.t0, self.n0 = time.perf_counter(), self.num_timesteps
                self.updates0 = self.model._n_updates
            return True

    clock = Clock()
    model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, buffer_size=learning_starts + steps + 10,
                learning_starts=learning_starts, **hp)
    model.learn(total_timesteps=learning_starts + steps, callback=clock)
    wall = time.perf_counter() - clock.t0
    env.close()
    torch.set_num_threads(1)
    return {"env_steps_per_s": round((model.num_timesteps - clock.n0) / wall, 1),
            "gradient_steps_per_s": round((model._n_updates - clock.updates0) / wall, 1)}


VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("train_freq=8, gradient_steps=8", {"train_freq": 8, "gradient_steps": 8}),
    ("2 envs (subprocess), gradient_steps=2", {"n_envs": 2, "train_freq": 1, "gradient_steps": 2}),
    ("UTD 0.5, batch 512", {"train_freq": 2, "gradient_steps": 1, "batch_size": 512}),
    ("2 torch threads", {"threads": 2}),
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="ant-dir-10")
    p.add_argument("--steps", type=int, default=2000, help="timed env steps per configuration")
    p.add_argument("--learning-starts", type=int, default=1000, help="random-action steps first (not timed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", type=lambda v: [x.strip() for x in v.split(";") if x.strip()], default=[],
                   help="only these variants, ';'-separated names as printed (default: all)")
    args = p.parse_args(argv)
    if args.steps < 100 or args.learning_starts < 256:
        p.error("--steps must be >= 100 and --learning-starts >= 256 (one batch)")
    common = (args.task, args.steps, args.learning_starts, args.seed)
    t_start = time.time()
    unknown = sorted(set(args.variants) - {name for name, _ in VARIANTS})
    if unknown:
        p.error(f"unknown variant(s) {unknown}; choose from {[name for name, _ in VARIANTS]}")
    chosen = [v for v in VARIANTS if not args.variants or v[0] in args.variants]

    def measured(name: str, **kw: Any) -> dict[str, Any]:
        row = {"variant": name, **sac_rate(*common, **kw)}
        print(json.dumps(row), file=sys.stderr, flush=True)  # each row as it is measured
        return row

    ref_first = measured("reference (first)")
    rows = [measured(name, **kw) for name, kw in chosen]
    ref_last = measured("reference (last)")
    ref = (ref_first["env_steps_per_s"] + ref_last["env_steps_per_s"]) / 2
    for r in rows:
        r["ratio_to_reference"] = round(r["env_steps_per_s"] / ref, 2)
    out = {"task": args.task, "timed_steps": args.steps, "learning_starts": args.learning_starts,
           "environment_alone_steps_per_s": round(env_rate(args.task, args.steps, args.seed), 1),
           "reference": {"variant": "SB3 defaults (train_freq 1, gradient_steps 1, batch 256), 1 thread",
                         "env_steps_per_s": round(ref, 1),
                         "first": {k: v for k, v in ref_first.items() if k != "variant"},
                         "last": {k: v for k, v in ref_last.items() if k != "variant"}},
           "variants": rows,
           "machine": {"cpu": cpu_model(), "cpus": os.cpu_count(),
                       "load_average": [round(x, 2) for x in os.getloadavg()]},
           "seconds": round(time.time() - t_start, 1)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
