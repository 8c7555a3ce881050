"""How much of a scripted expert's success survives small action noise, on the harness's own
evaluation episodes: the yardstick for a learned policy that imitates the expert almost exactly.

    python benchmarks/expert_noise.py [--task push-back-v3] [--episodes 100] [--run-seeds 0,1,2]
        [--noise 0.02,0.045,0.1] [--out f.jsonl]

For each run seed it evaluates the task's scripted expert on the `BatchedEvaluator` episodes of
that seed (the ones `calibrate_cod.py` evaluates a planner on), then the same expert with
Gaussian noise of each standard deviation added to its actions (clipped to [-1, 1]), and prints
one JSON line per (run seed, noise) with the success and, per episode, which of the noisy and
the noiseless expert succeeded (`paired`'s counts: `planner_only` is the noisy expert alone).
Environments step in this process; nothing is trained.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from corl_bench.harness.evaluation import BatchedEvaluator
from corl_bench.tasks import get_task


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="push-back-v3")
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes per run seed")
    ap.add_argument("--run-seeds", default="0,1,2")
    ap.add_argument("--noise", default="0.02,0.045,0.1", help="action noise standard deviations")
    ap.add_argument("--seed", type=int, default=123, help="seed of the noise")
    ap.add_argument("--out", default=None, help="also append the records to this file")
    args = ap.parse_args(argv)
    import calibrate_cod as cal  # the sibling script (benchmarks/ is on sys.path), for its expert and counts

    try:
        task = get_task(args.task)
        expert = cal.ExpertActor(task)  # refuses a task without a scripted expert
        run_seeds = [int(s) for s in args.run_seeds.split(",") if s]
        noise = [float(x) for x in args.noise.split(",") if x]
    except (KeyError, ValueError) as exc:  # UnknownNameError is a KeyError, with close matches
        raise SystemExit(f"expert_noise: {exc.args[0] if exc.args else exc}") from None

    class Noisy:
        """The expert with N(0, std^2) added to every action."""

        def __init__(self, std: float) -> None:
            self.std, self.rng = std, np.random.default_rng(args.seed)

        def reset_episodes(self, mask) -> None:
            pass

        def act(self, obs, tasks):
            a = expert.act(obs, tasks)
            return np.clip(a + self.rng.normal(0.0, self.std, a.shape), -1.0, 1.0)

    records = []
    for run_seed in run_seeds:
        ev = BatchedEvaluator([task], args.episodes, run_seed=run_seed, env_workers=0)
        base = ev.evaluate(expert).successes[0]
        rows = [(0.0, base)] + [(std, ev.evaluate(Noisy(std)).successes[0]) for std in noise]
        ev.close()
        for std, s in rows:
            rec = {"task": args.task, "run_seed": run_seed, "noise_std": std, "success": float(s.mean()),
                   **cal.paired(s, base)}
            print(json.dumps(rec), flush=True)
            records.append(rec)
    if args.out:
        with open(args.out, "a") as f:
            for rec in records:
                f.write(json.dumps(rec) + "\n")
    return records


if __name__ == "__main__":
    main()
