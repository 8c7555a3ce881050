"""Evaluation throughput: the harness's batched evaluator, with its environments in a worker
process (planning and physics overlap) and in this process, against one environment at a time
(one `act` call per environment step). Prints JSON with env steps/s and the ratios.

It also times the two halves alone, in this process: the policy (`act` on a batch of as many
observations as environments, rows/s) and the environments (random actions, env steps/s). With one
worker process, planning and physics overlap on two cores, so the evaluation cannot beat the slower
of the two; `bound_overlap` is that rate and `of_bound` how close the evaluator comes to it.

The policies are untrained `finetune` (BC) and `cod` at the given preset, so every episode runs
its full 200 steps (no early success stop): a conservative rate. Their normalizers come from a
synthetic dataset of Meta-World's sizes; nothing is downloaded.

    python benchmarks/bench_eval.py [--algos finetune,cod] [--envs 20,100,200] [--preset cpu]
        [--tasks faucet-close-v3,push-wall-v3,hammer-v3,push-back-v3] [--single-episodes 2]
        [--workers 1,0] [--set actions_per_plan=4]   # config overrides, applied to the algorithms that have the field
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import numpy as np
import torch

import corl_bench
from corl_bench.algorithms import get_algorithm
from corl_bench.config import apply_overrides
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.evaluation import BatchedEvaluator
from corl_bench.streams import Stream


def synthetic(obs_dim: int, act_dim: int, seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    n = 8 * 200
    timeouts = np.zeros(n, bool)
    timeouts[199::200] = True
    return OfflineDataset({"observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
                           "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                           "rewards": np.zeros(n, np.float32), "timeouts": timeouts})


def policy_rate(algo, tasks, n: int, data: OfflineDataset, seconds: float = 3.0) -> float:
    """Rows per second of `act` alone on batches of `n` dataset observations (tasks in turn)."""
    obs = np.resize(data.observations, (n, data.observations.shape[1]))
    task_index = np.arange(n) % len(tasks)
    algo.act(obs, task_index)  # warm-up (first-call allocations)
    rows, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        algo.act(obs, task_index)
        rows += n
    return rows / (time.perf_counter() - t0)


def env_rate(tasks, steps_per_task: int = 600) -> float:
    """Env steps/s of the tasks' environments alone (`bench_sac.env_rate`'s random actions, task
    after task), over all their steps together."""
    from bench_sac import env_rate as one_env_rate  # the sibling script (benchmarks/ is on sys.path)

    return len(tasks) * steps_per_task / sum(steps_per_task / one_env_rate(t.name, steps_per_task, k)
                                             for k, t in enumerate(tasks))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", default="finetune,cod")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--tasks", default="faucet-close-v3,push-wall-v3,hammer-v3,push-back-v3")
    ap.add_argument("--envs", default="20,100,200", help="environments per evaluation (split over the tasks)")
    ap.add_argument("--single-episodes", type=int, default=2, help="episodes timed one environment at a time")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workers", default="1,0", help="environment worker processes to time (0: in this process)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every algorithm whose config has the field (repeatable)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tasks = [corl_bench.get_task(t) for t in args.tasks.split(",")]
    info = Stream("bench", tasks, ["expert"] * len(tasks), "TICORL").info()
    data = synthetic(tasks[0].obs_dim, tasks[0].act_dim)
    out: dict = {"cpus": os.cpu_count(), "torch_threads": args.threads, "preset": args.preset, "tasks": args.tasks,
                 "overrides": args.sets, "load_average_start": [round(x, 2) for x in os.getloadavg()], "results": []}
    envs_alone = env_rate(tasks)
    out["environments_alone_env_steps_per_s"] = round(envs_alone)
    for name in args.algos.split(","):
        spec = get_algorithm(name)
        config = spec.make_config(args.preset)
        fields = {f.name for f in dataclasses.fields(config)}
        config = apply_overrides(config, [s for s in args.sets if s.split("=", 1)[0].strip() in fields])
        algo = spec.build(info, config, seed=0)
        for j, t in enumerate(tasks):
            algo.begin_task(j, t, data)
            algo.end_task(j, t, data)

        # one environment at a time: one act call per env step
        ev1 = BatchedEvaluator(tasks[:1], 1, run_seed=0, env_workers=0)
        ev1.start()
        steps, t0 = 0, time.perf_counter()
        for _ in range(args.single_episodes):
            steps += ev1.evaluate(algo).env_steps
        single = steps / (time.perf_counter() - t0)
        ev1.close()
        row = {"algo": name, "one_env_at_a_time_env_steps_per_s": round(single)}
        for n_envs in [int(x) for x in args.envs.split(",")]:
            per_task = max(1, n_envs // len(tasks))
            for workers in [int(w) for w in args.workers.split(",")]:
                ev = BatchedEvaluator(tasks, per_task, run_seed=0, env_workers=workers)
                ev.start()  # environments (and the worker) built before the clock starts, as in a run
                res = ev.evaluate(algo)
                ev.close()
                rate = res.env_steps / res.seconds
                where = {0: "in_process", 1: "worker"}.get(workers, f"{workers}_workers")
                key = f"{per_task * len(tasks)}_envs_{where}"
                row[key] = {"env_steps_per_s": round(rate), "seconds": round(res.seconds, 1),
                            "vs_one_at_a_time": round(rate / single, 2)}
                if workers == 1:
                    pol = policy_rate(algo, tasks, per_task * len(tasks), data)
                    bound = min(pol, envs_alone)
                    row[key].update(policy_alone_rows_per_s=round(pol), bound_overlap=round(bound),
                                    of_bound=round(rate / bound, 2))
        out["results"].append(row)
        print(json.dumps(row), flush=True)
    out["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
