"""Fine-tune the shared goal-conditioned SAC on one goal: does that goal's return climb toward the paper's?

    python benchmarks/sac_finetune_goal.py --goal ant-dir-13 [--steps 60000] [--eval-every 10000]
        [--episodes 5] [--step 780000] [--out FILE.jsonl]

The 40-goal Ant-dir SAC runs at about the same speed in every direction, so on the 15 goals whose
paper expert returns 524-994 its deterministic return stays at 0.2-0.75 of the paper's. This pilot
asks whether a short training on one goal alone, starting from the shared checkpoint (its actor
and critics; the goal's condition is kept in the observation), lifts that goal. The replay buffer
is not in a checkpoint: it is refilled first with the policy's own actions and no updates (random
actions undo the training, see docs/collect.md). Evaluation uses `sac_goals.py`'s deterministic
episodes and seeds, so step 0 is the shared policy's own number. Prints one JSON line per
evaluation (stderr as it goes) and a summary on stdout; writes nothing to the datasets root.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_goals import goal_returns  # noqa: E402  (the sibling script's evaluation, same seeds)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--goal", required=True, help="the goal to fine-tune on, e.g. ant-dir-13")
    ap.add_argument("--suite", default="ant-dir", help="the suite of the shared SAC (default ant-dir)")
    ap.add_argument("--root", help="datasets root holding the shared SAC (default: $CORL_BENCH_HOME/datasets)")
    ap.add_argument("--step", type=int, help="the shared checkpoint's step (default: the newest)")
    ap.add_argument("--steps", type=int, default=60_000, help="fine-tuning env steps (default 60000)")
    ap.add_argument("--refill", type=int, default=10_000,
                    help="env steps of the policy's own actions put in the empty buffer first (default 10000)")
    ap.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations (default 10000)")
    ap.add_argument("--episodes", type=int, default=5, help="evaluation episodes (default 5)")
    ap.add_argument("--seed", type=int, default=123, help="evaluation seed (sac_goals.py's default)")
    ap.add_argument("--out", help="also append every evaluation to this JSON-lines file")
    args = ap.parse_args(argv)

    import torch
    from stable_baselines3 import SAC

    from corl_bench.collect.sac import MultiTaskEnv, list_checkpoints, refill_buffer, sac_dir_for
    from corl_bench.data.cache import datasets_dir
    from corl_bench.data.cards import paper_reference
    from corl_bench.machine import cpu_model
    from corl_bench.tasks import get_task, list_tasks

    torch.set_num_threads(1)
    tasks = list_tasks(args.suite)
    if args.goal not in tasks:
        print(f"sac_finetune_goal: {args.goal} is not a goal of {args.suite}", file=sys.stderr)
        return 2
    goal = tasks.index(args.goal)
    sac_dir = sac_dir_for(tasks, datasets_dir(args.root))
    ckpts = dict(list_checkpoints(sac_dir))
    if not ckpts:
        print(f"sac_finetune_goal: no checkpoints under {sac_dir}", file=sys.stderr)
        return 1
    step0 = args.step if args.step is not None else max(ckpts)
    if step0 not in ckpts:
        print(f"sac_finetune_goal: no checkpoint at step {step0}; saved: {sorted(ckpts)[-5:]}", file=sys.stderr)
        return 1
    paper = float(paper_reference(args.goal, "expert")["locomotion"]["mean_return"])

    class OneGoal(MultiTaskEnv):
        """The shared SAC's environment (all goals' conditions), every episode on `goal`."""

        def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
            return super().reset(seed=seed, options={"task": goal})

    env = OneGoal([get_task(t) for t in tasks], seed=0)
    model = SAC.load(ckpts[step0], env=env, device="cpu")
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def evaluate(done: int) -> None:
        rets = goal_returns(model, tasks, args.episodes, args.seed, positions=[goal])[0]
        rec = {"goal": args.goal, "from_step": step0, "finetune_steps": done, "return": round(float(np.mean(rets)), 1),
               "returns": [round(r, 1) for r in rets], "paper": round(paper, 1),
               "ratio": round(float(np.mean(rets)) / paper, 3), "wall_s": round(time.perf_counter() - t0, 1)}
        records.append(rec)
        print(json.dumps(rec), file=sys.stderr, flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(json.dumps(rec) + "\n")

    evaluate(0)
    refill = refill_buffer(model, args.refill)
    done = 0
    while done < args.steps:
        n = min(args.eval_every, args.steps - done)
        model.learn(total_timesteps=n, reset_num_timesteps=False)
        done += n
        evaluate(done)
    env.close()
    best = max(records, key=lambda r: r["ratio"])
    print(json.dumps({"benchmark": "sac_finetune_goal", "goal": args.goal, "from_step": step0, "cpu": cpu_model(),
                      "refill": refill, "hyperparameters": {k: getattr(model, k) for k in
                                                            ("train_freq", "gradient_steps", "batch_size")},
                      "start_ratio": records[0]["ratio"], "final_ratio": records[-1]["ratio"],
                      "best": {k: best[k] for k in ("finetune_steps", "ratio")},
                      "wall_s": round(time.perf_counter() - t0, 1)}, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
