"""Calibrate CoD's CPU budget: does the diffusion planner learn one task at a given configuration?

For every (configuration, task) it trains `cod-norehearsal` on that one task's dataset, then
prints one JSON line with: optimizer steps, training wall time, the final loss (mean of the last
100 updates), the plan-action error (MSE between the first action of plans made from dataset
states and the dataset's actions, beside the data's own action variance: the error of predicting
the mean; also per action dimension), the start-action spread (standard deviation of the first
action over 32 plans from each episode's first state, mean over states and dimensions: 0 for a
planner as deterministic as the scripted expert), and the success rate (Meta-World) or mean
return and its ratio to the data's mean return (Ant-dir, Cheetah-dir) over `--eval-episodes`
evaluation episodes whose goals and starts are disjoint from the training data's. Where the task
has a scripted expert (Meta-World), the expert that made the data (Meta-World's or the corrected
one, read from the dataset's recorded settings) is evaluated on the very same episodes too
(`expert_success`, and per episode which of the two succeeded): the planner's target is its data's
success rate, and the fair comparison is on the same goals and starts, not on the data's. With
`--ablation` it also runs, for each knob of the chosen preset that differs from the old CPU
configuration, the chosen preset with that one knob reverted.

    python benchmarks/calibrate_cod.py --data-root DIR [--tasks hammer-v3,...] [--preset cpu]
        [--set key=value ...] [--ablation] [--jobs 2] [--out calib.jsonl] [--eval-episodes 20]

Results are appended to `--out` as they finish, and (configuration, task, seed, steps) records
already there are skipped, so an interrupted calibration resumes. The summary table is printed as markdown
at the end. Each job is its own process with one torch thread; `--jobs 2` fills two cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import platform
import time
from pathlib import Path
from typing import Any

# The configuration the `cpu` preset had before this calibration (it learned nothing): the
# ablation reverts the chosen preset's knobs towards these values one at a time.
OLD_CPU = {"prediction": "eps", "dim": 32, "dim_mults": (1, 2, 4), "lr": 1e-3, "sampling_steps": 5,
           "guidance": 1.2, "eta": 1.0, "diffusion_steps": 200, "horizon": 16, "ema_start": 500,
           "ema_decay": 0.995, "ema_every": 1, "batch_size": 32, "grad_accum": 1, "steps_per_task": 1500,
           "cond_dropout": 0.25, "lr_decay": "constant", "lr_warmup": 0, "state_condition": False}

DEFAULT_TASKS = "hammer-v3,push-wall-v3,faucet-close-v3,push-back-v3,ant-dir-10,ant-dir-25"


def _parse_set(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        key, sep, value = it.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {it!r}")
        out[key.strip()] = value.strip()
    return out


def configurations(preset: str, sets: dict[str, str], ablation: bool) -> list[tuple[str, dict[str, Any]]]:
    """(name, overrides) of the chosen configuration and, with `ablation`, of each one-knob revert."""
    from corl_bench.algorithms import get_algorithm

    spec = get_algorithm("cod-norehearsal")
    chosen = spec.make_config(preset, [f"{k}={v}" for k, v in sets.items()])
    name = preset + "".join(f",{k}={v}" for k, v in sets.items())
    configs: list[tuple[str, dict[str, Any]]] = [(name, dict(sets))]
    if ablation:
        for key, old in OLD_CPU.items():
            if key == "steps_per_task" or getattr(chosen, key) == old:
                continue
            value = ",".join(map(str, old)) if isinstance(old, tuple) else str(old)
            configs.append((f"{name} but {key}={value}", {**sets, key: value}))
    return configs


class ExpertActor:
    """The task's scripted expert behind the evaluator's `act` interface (one action per row)."""

    def __init__(self, task, expert: str = "metaworld") -> None:
        from corl_bench.collect.policies import ScriptedPolicy

        self.policy = ScriptedPolicy(task, expert)

    def reset_episodes(self, mask) -> None:
        pass  # the scripted experts keep no per-episode state

    def act(self, obs, tasks):
        import numpy as np

        return np.clip(np.stack([self.policy.act(o) for o in obs]), -1.0, 1.0)


def paired(planner, expert) -> dict[str, Any]:
    """Per-episode comparison of two success vectors over the same evaluation episodes."""
    import numpy as np

    planner, expert = np.asarray(planner, bool), np.asarray(expert, bool)
    return {"expert_success": float(expert.mean()), "both": int((planner & expert).sum()),
            "planner_only": int((planner & ~expert).sum()), "expert_only": int((~planner & expert).sum()),
            "neither": int((~planner & ~expert).sum())}


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Train one configuration on one task and measure it (runs in a worker process)."""
    import warnings

    import numpy as np
    import torch

    warnings.filterwarnings("ignore", category=UserWarning)
    torch.set_num_threads(1)
    from corl_bench.algorithms import get_algorithm
    from corl_bench.config import apply_overrides
    from corl_bench.harness.evaluation import BatchedEvaluator
    from corl_bench.streams import make_stream

    spec = get_algorithm("cod-norehearsal")
    cfg = spec.make_config(job["preset"], [f"{k}={v}" for k, v in job["overrides"].items()])
    if job["steps"] is not None:
        cfg = dataclasses.replace(cfg, steps_per_task=job["steps"])
    stream = make_stream([job["task"]], quality=job["quality"], root=job["data_root"])
    entry = stream[0]
    data = entry.dataset()
    algo = spec.build(stream.info(), cfg, seed=job["seed"])
    algo.begin_task(0, entry.task, data)
    losses = []
    t0 = time.perf_counter()
    for _ in range(cfg.steps_per_task):
        losses.append(algo.update()["loss"])
    train_s = time.perf_counter() - t0
    algo.end_task(0, entry.task, data)
    if job.get("save"):
        tag = hashlib.sha256(job["name"].encode()).hexdigest()[:10]
        path = Path(job["save"]) / f"{job['task']}-seed{job['seed']}-{cfg.steps_per_task}-{tag}.pt"
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"config": dataclasses.asdict(cfg), "name": job["name"], "state": algo.state_dict()}, path)

    rng = np.random.default_rng(job["seed"] + 12345)
    rows = rng.choice(len(data.observations), size=min(256, len(data.observations)), replace=False)
    obs, acts = data.observations[rows], data.actions[rows]
    t0 = time.perf_counter()
    pred = algo.act(obs, np.zeros(len(rows), np.int64))
    plan_s = time.perf_counter() - t0
    # spread of the first action over 32 plans from each episode's first state: the scripted experts
    # are deterministic, so any spread is the planner's own uncertainty (a bimodal first action,
    # e.g. "descend now" against "align first", shows up here before it shows up as failures)
    starts = np.asarray(data.episode_index["start"])[:50]
    reps = 32
    first = algo.act(np.repeat(data.observations[starts], reps, axis=0), np.zeros(len(starts) * reps, np.int64))
    spread = float(first.reshape(len(starts), reps, -1).std(axis=1).mean())
    ev = BatchedEvaluator([entry.task], job["eval_episodes"], run_seed=job["seed"])
    evals = {}
    for label, changes in [("", [])] + [(v, v.split(";")) for v in job["eval_variants"]]:
        algo.config = apply_overrides(cfg, changes)
        try:
            evals[label] = ev.evaluate(algo)
        except Exception as exc:  # noqa: BLE001 - a bad variant must not lose the trained planner's numbers
            if not label:
                raise
            evals[label] = exc
    algo.config = cfg
    res = evals.pop("")
    expert = None
    source = (data.metadata.get("settings") or {}).get("scripted_expert", "metaworld")
    if entry.task.metric == "success":
        try:
            actor = ExpertActor(entry.task, source)
        except ValueError:  # a suite without a scripted expert
            actor = None
        if actor is not None:
            expert = paired(res.successes[0], ev.evaluate(actor).successes[0])
    ev.close()
    sq_err = (pred - acts) ** 2
    out = {"config": job["name"], "task": job["task"], "quality": job["quality"], "seed": job["seed"],
           "steps": cfg.steps_per_task, "train_s": round(train_s, 1),
           "steps_per_s": round(cfg.steps_per_task / train_s, 2),
           "final_loss": float(np.mean(losses[-100:])),
           "plan_action_mse": float(np.mean(sq_err)),
           "data_action_var": float(np.mean(acts.var(0))),
           "plan_action_mse_per_dim": [round(float(v), 5) for v in sq_err.mean(axis=0)],
           "start_action_spread": round(spread, 5),
           "plans_per_s_batch256": round(len(rows) / plan_s, 1),
           "metric": entry.task.metric, "eval_episodes": job["eval_episodes"],
           "eval_s": round(res.seconds, 1), "eval_env_steps_per_s": round(res.env_steps / res.seconds),
           "params": algo.num_parameters(), "cpu": platform.processor() or platform.machine()}
    if entry.task.metric == "success":
        out["success"] = float(res.values[0])
        out["data_success"] = float(np.mean(data.episode_index["success"]))
        if expert is not None:
            out.update(expert, expert_source=source)
    else:
        data_ret = float(np.mean(data.episode_index["return"]))
        out["return"] = float(res.values[0])
        out["data_return"] = data_ret
        out["return_ratio"] = float(res.values[0]) / data_ret
    if evals:
        out["eval_variants"] = {k: {"error": str(r)} if isinstance(r, Exception) else
                                {"value": float(r.values[0]), "eval_s": round(r.seconds, 1),
                                 "eval_env_steps_per_s": round(r.env_steps / r.seconds)} for k, r in evals.items()}
    return out


def _table(rows: list[dict[str, Any]]) -> str:
    head = ("| config | task | steps | train (min) | final loss | plan-action MSE (data var) | "
            "success or return/data |\n|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        expert = f", expert here {r['expert_success']:.2f}" if "expert_success" in r else ""
        score = (f"{r['success']:.2f} (data {r['data_success']:.2f}{expert})" if "success" in r
                 else f"{r['return']:.0f} / {r['data_return']:.0f} = {r['return_ratio']:.2f}")
        lines.append(f"| {r['config']} | {r['task']} | {r['steps']} | {r['train_s'] / 60:.1f} | "
                     f"{r['final_loss']:.4f} | {r['plan_action_mse']:.3f} ({r['data_action_var']:.3f}) | {score} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=DEFAULT_TASKS, help=f"comma-separated tasks (default: {DEFAULT_TASKS})")
    ap.add_argument("--quality", default="expert", help="dataset quality (default: expert)")
    ap.add_argument("--preset", default="cpu", help="CoD preset to start from (default: cpu)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a CoDConfig field of the preset (repeatable)")
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps (default: the preset's)")
    ap.add_argument("--ablation", action="store_true", help="also revert each changed knob one at a time")
    ap.add_argument("--eval-variant", dest="eval_variants", action="append", default=[], metavar="K=V[;K=V]",
                    help="also evaluate the trained planner with these evaluation-time settings, e.g. "
                         "'actions_per_plan=4' or 'guidance=1.2;sampling_steps=10' (repeatable)")
    ap.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes per task (default: 20)")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (default: 0)")
    ap.add_argument("--data-root", default=None, help="datasets root (default: $CORL_BENCH_HOME/datasets)")
    ap.add_argument("--save", default=None, metavar="DIR",
                    help="also save each trained planner (config and state) under DIR, for later analysis")
    ap.add_argument("--jobs", type=int, default=2, help="processes at once (default: 2)")
    ap.add_argument("--out", default="calibration.jsonl", help="results file, appended (default: calibration.jsonl)")
    args = ap.parse_args()

    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        raise SystemExit(f"--seeds expects comma-separated integers, got {args.seeds!r}") from None
    sets = _parse_set(args.sets)
    configs = configurations(args.preset, sets, args.ablation)
    out = Path(args.out)
    done = []
    if out.exists():
        done = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    from corl_bench.algorithms import get_algorithm

    chosen = get_algorithm("cod-norehearsal").make_config(args.preset, [f"{k}={v}" for k, v in sets.items()])
    steps = args.steps if args.steps is not None else chosen.steps_per_task
    # a record stands for (configuration, task, seed, steps): the same configuration at another
    # budget is another measurement
    seen = {(r["config"], r["task"], r["seed"], r["steps"]) for r in done}
    jobs = [{"name": name, "preset": args.preset, "overrides": ov, "task": task, "quality": args.quality,
             "seed": seed, "steps": args.steps, "eval_episodes": args.eval_episodes, "data_root": args.data_root,
             "eval_variants": args.eval_variants, "save": args.save}
            for name, ov in configs for task in args.tasks.split(",") if task for seed in seeds
            if (name, task, seed, steps) not in seen]
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rows = [r for r in done if r["config"] in {n for n, _ in configs}]
    with mp.get_context("spawn").Pool(max(1, args.jobs)) as pool:
        for r in pool.imap_unordered(run_one, jobs):
            print(json.dumps(r), flush=True)
            with out.open("a") as f:
                f.write(json.dumps(r) + "\n")
                f.flush()
                os.fsync(f.fileno())
            rows.append(r)
    rows.sort(key=lambda r: ([n for n, _ in configs].index(r["config"]), r["task"], r["seed"]))
    print(_table(rows))


if __name__ == "__main__":
    main()
