"""Per-goal quality of a goal-conditioned SAC checkpoint, against the paper's expert datasets.

    python benchmarks/sac_goals.py [--suite ant-dir] [--step N | --actors FILE.pt] [--episodes 2] [--out FILE]
    python benchmarks/sac_goals.py --plot RECORDS.jsonl OUT.png

Loads one checkpoint of the shared SAC that `corl-collect --suite ant-dir --sac-shared` trains
(the newest unless `--step`), rolls out its deterministic actions (the expert data's action
selection) on every goal, and divides each goal's mean return by the paper's mean return for that
goal's expert data. Issue-level targets read off it: expert data needs a ratio of at least 0.8,
medium data 0.3-0.7. Training returns (stochastic actions, one random goal per episode) cannot
tell which goals lag; this can. Prints one JSON line per goal on stderr as it goes and a JSON
summary on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench.data.cards import EXPERT_TARGET as EXPERT_RATIO  # the cards' own targets
from corl_bench.data.cards import MEDIUM_TARGET as MEDIUM_BAND


def goal_returns(model: Any, tasks: list[str], episodes: int, seed: int,
                 positions: list[int] | None = None) -> list[list[float]]:
    """Deterministic returns of `episodes` episodes per task (or only the tasks at `positions`),
    each episode seeded on its own."""
    from corl_bench.collect.sac import MultiTaskEnv
    from corl_bench.tasks import get_task

    specs = [get_task(t) for t in tasks]
    env = specs[0].make_env(seed) if len(specs) == 1 else MultiTaskEnv(specs, seed=seed)  # as train_sac builds it
    out = []
    for i in range(len(tasks)) if positions is None else positions:
        rets = []
        for e in range(episodes):
            obs, _ = env.reset(seed=seed + 1000 * i + e, **({"options": {"task": i}} if len(specs) > 1 else {}))
            ret, done = 0.0, False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, r, terminated, truncated, _ = env.step(action)
                ret += float(r)
                done = terminated or truncated
            rets.append(ret)
        out.append(rets)
    env.close()
    return out


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """How many goals reach the expert ratio, how many fall in the medium band, and the mean ratio."""
    ratios = np.array([r["ratio"] for r in rows if r["ratio"] is not None], float)
    lo, hi = MEDIUM_BAND
    return {"goals": len(rows), "mean_ratio": round(float(ratios.mean()), 3) if len(ratios) else None,
            f"goals_at_least_{EXPERT_RATIO}": int((ratios >= EXPERT_RATIO).sum()),
            f"goals_in_{lo}_{hi}": int(((ratios >= lo) & (ratios <= hi)).sum()),
            "below_expert": [r["task"] for r in rows if r["ratio"] is not None and r["ratio"] < EXPERT_RATIO]}


def plot(records: str, png: str) -> int:
    """Each goal's ratio to the paper (thin lines), their median, the 0.8 line and the medium band,
    against training steps; below, how many goals reach 0.8. The newest summary of a step wins."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_step: dict[int, dict[str, Any]] = {}
    for line in Path(records).read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            by_step[int(rec["step"])] = rec
    if not by_step:
        print(f"sac_goals: no summaries in {records}", file=sys.stderr)
        return 1
    steps = sorted(by_step)
    tasks = [r["task"] for r in by_step[steps[-1]]["per_goal"]]
    ratio = np.array([[next((r["ratio"] for r in by_step[s]["per_goal"] if r["task"] == t), np.nan) for s in steps]
                      for t in tasks], float)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True, height_ratios=(3, 1))
    x = np.array(steps) / 1000
    for row in ratio:
        top.plot(x, row, color="#8d99ae", lw=0.6, alpha=0.6)
    top.plot(x, np.nanmedian(ratio, axis=0), color="#1d3557", lw=2, marker=".", label="median goal")
    top.axhspan(*MEDIUM_BAND, color="#e9c46a", alpha=0.25, label="medium band")
    top.axhline(EXPERT_RATIO, color="#e63946", lw=1, ls="--", label=f"expert target ({EXPERT_RATIO})")
    top.set_ylabel("return / paper's expert return")
    top.legend(fontsize=7, frameon=False, loc="upper left")
    top.set_title(f"{by_step[steps[-1]]['sac_dir'][:40]}: {len(tasks)} goals, deterministic actions", fontsize=8)
    bottom.plot(x, (ratio >= EXPERT_RATIO).sum(axis=0), color="#e63946", marker=".")
    bottom.set_ylabel(f"goals >= {EXPERT_RATIO}", fontsize=8)
    bottom.set_xlabel("SAC env steps (thousands)")
    bottom.set_ylim(0, len(tasks))
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    print(json.dumps({"plot": png, "steps": steps, "goals": len(tasks)}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="ant-dir", help="the suite whose shared SAC to evaluate (default ant-dir)")
    ap.add_argument("--tasks", help="comma-separated tasks of that SAC instead of the whole suite")
    ap.add_argument("--root", help="datasets root (default: $CORL_BENCH_HOME/datasets)")
    ap.add_argument("--step", type=int, help="the checkpoint's step (default: the newest)")
    ap.add_argument("--actors", metavar="FILE.pt",
                    help="evaluate every entry of this actors file (e.g. the committed actors_history.pt) instead "
                         "of a checkpoint: one summary per entry")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per goal (default 2)")
    ap.add_argument("--seed", type=int, default=123, help="evaluation seed, apart from the data's seeds")
    ap.add_argument("--out", help="also append the summary, with every goal, to this JSON-lines file")
    ap.add_argument("--plot", nargs=2, metavar=("RECORDS.jsonl", "OUT.png"),
                    help="draw each goal's ratio against training steps from summaries written by --out "
                         "(evaluates nothing)")
    args = ap.parse_args(argv)
    if args.plot:
        return plot(*args.plot)

    import torch
    from stable_baselines3 import SAC

    from corl_bench.collect.sac import list_checkpoints, sac_dir_for
    from corl_bench.data.cache import datasets_dir
    from corl_bench.tasks import list_tasks

    torch.set_num_threads(1)
    tasks = args.tasks.split(",") if args.tasks else list_tasks(args.suite)
    if args.actors:  # an actors file: each entry in turn
        from corl_bench.collect.sac import actor_policy, checkpoint_step, read_actors

        doc = read_actors(args.actors)
        if doc["train"].get("tasks") and list(doc["train"]["tasks"]) != tasks:
            print(f"sac_goals: {args.actors} holds the SAC of {len(doc['train']['tasks'])} other tasks; "
                  "pass them with --tasks", file=sys.stderr)
            return 1
        for k, name in enumerate(doc["checkpoints"]):
            step = checkpoint_step(name)
            report(actor_policy(doc, k), tasks, args, Path(args.actors).name, k if step is None else step)
        return 0
    sac_dir = sac_dir_for(tasks, datasets_dir(args.root))
    ckpts = dict(list_checkpoints(sac_dir))
    if not ckpts:
        print(f"sac_goals: no checkpoints under {sac_dir}: train it with corl-collect --sac-shared first",
              file=sys.stderr)
        return 1
    step = args.step if args.step is not None else max(ckpts)
    if step not in ckpts:
        print(f"sac_goals: no checkpoint at step {step}; saved: {sorted(ckpts)[-5:]} (newest last)", file=sys.stderr)
        return 1
    report(SAC.load(ckpts[step], device="cpu"), tasks, args, sac_dir.name, step)
    return 0


def report(model: Any, tasks: list[str], args: argparse.Namespace, source: str, step: int) -> dict[str, Any]:
    """Evaluate `model` on every task, print the rows and the summary, append it to --out."""
    from corl_bench.data.cards import paper_reference
    from corl_bench.machine import cpu_model

    t0 = time.perf_counter()
    rows = []
    for task, rets in zip(tasks, goal_returns(model, tasks, args.episodes, args.seed)):
        ref = paper_reference(task, "expert").get("locomotion")
        mean = float(np.mean(rets))
        paper = float(ref["mean_return"]) if ref else None
        row = {"task": task, "return": round(mean, 1), "returns": [round(r, 1) for r in rets],
               "paper": round(paper, 1) if paper else None, "ratio": round(mean / paper, 3) if paper else None}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    out = {"benchmark": "sac_goals", "sac_dir": source, "step": step, "episodes_per_goal": args.episodes,
           "cpu": cpu_model(), "wall_s": round(time.perf_counter() - t0, 1), **summarize(rows), "per_goal": rows}
    print(json.dumps(out), flush=True)
    if args.out:
        with open(args.out, "a") as fh:
            fh.write(json.dumps(out) + "\n")
    return out


if __name__ == "__main__":
    sys.exit(main())
