"""Pilot for the Ant-dir experts: which per-goal learner reaches 0.8 of the paper's return soonest.

    python benchmarks/sac_goal_pilot.py --goal ant-dir-10 --method warm --save-dir DIR
        [--steps 300000] [--eval-every 10000] [--episodes 5] [--gradient-steps N] [--out FILE.jsonl]

Methods (one goal at a time, the goal's condition kept in the observation so the actor can merge
back into the shared file of actors):
- `warm`: the shared goal-conditioned SAC checkpoint (actor, critics, entropy coefficient), every
  episode on this goal. Its replay buffer was not committed, so the buffer is filled first with the
  policy's own actions (no updates: random actions undo the training) and then kept for good.
- `mapped`: as `warm`, but from another goal's fine-tuned model (`--from-model`, a `best.zip` of
  `--from-goal`) carried to this goal by the Ant's symmetry nearest to it (actor and critics mapped,
  optimizer moments afresh; `corl_bench.collect.symmetry`): a fast gait of a nearby direction.
- `sac` / `tqc` / `crossq`: a fresh learner on the goal alone (TQC and CrossQ from sb3-contrib).

Evaluation is `sac_goals.py`'s: deterministic actions, the same seeds as the cards' goal table.
Everything needed to go on is saved in `--save-dir` after each evaluation (model, replay buffer,
records; written then renamed), and the same command resumes from it; `best.zip` holds the model
of the best evaluation so far. One JSON line per evaluation
goes to stderr (and `--out`), a summary with the first step at >= 0.8 of the paper to stdout.

A lagging goal's expert, start to card (the best evaluation's actor, then the paper's 1,000 episodes):

    python benchmarks/sac_goal_pilot.py --goal ant-dir-16 --method warm --save-dir DIR --steps 250000 \
        --refill 50000 --stop-at-target --target 0.9 --export-actor data_cards/paper/ant-dir-16/expert_actors.pt
    corl-collect --env ant-dir-16 --quality expert --data-version paper --policy sac --seed 0 \
        --sac-actors data_cards/paper/ant-dir-16/expert_actors.pt
    corl-data card ant-dir-16 --quality expert --root $CORL_BENCH_HOME/versions/paper/datasets --out data_cards/paper
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_goals import goal_returns  # noqa: E402  (the sibling script's evaluation, same seeds)

TARGET = 0.8


def _replace(tmp: Path, path: Path) -> None:
    """fsync `tmp`, then rename it onto `path` (a stop never leaves half a file under `path`)."""
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _learner(method: str, env: Any, seed: int, gradient_steps: int | None) -> Any:
    """A fresh per-goal learner; SB3's defaults but for the training frequency of the shared SAC."""
    kw: dict[str, Any] = {"seed": seed, "device": "cpu", "learning_starts": 10_000, "verbose": 0}
    if method == "sac":
        from stable_baselines3 import SAC as cls
    elif method == "tqc":
        from sb3_contrib import TQC as cls
    elif method == "crossq":
        from sb3_contrib import CrossQ as cls
    else:
        raise ValueError(f"unknown method {method!r}")
    if gradient_steps:
        kw.update(train_freq=1, gradient_steps=gradient_steps)
    return cls("MlpPolicy", env, **kw)


def _command(argv: list[str]) -> str:
    """The training command as a card records it; the save folder is the machine's own, so it reads DIR."""
    out, after_save = ["python", "benchmarks/sac_goal_pilot.py"], False
    for a in argv:
        out.append("DIR" if after_save else "--save-dir=DIR" if a.startswith("--save-dir=") else a)
        after_save = a == "--save-dir"
    return " ".join(out)


def export_best_actor(save: Path, out: Path, sac_dir: Path, args: argparse.Namespace, state: dict[str, Any],
                      argv: list[str]) -> Path:
    """Write `best.zip`'s actor as an actors file: the shared SAC's `train.json` record plus a `finetune`
    entry (goal, method, refill, training steps, wall time, best ratio, machine, command), which the
    data card turns into its sentence on how this goal's expert was made."""
    import shutil
    import tempfile

    from corl_bench.collect.sac import export_actors, read_actors
    from corl_bench.machine import cpu_model, cpu_vector_isa

    best = state["best"]
    refill = int((state.get("refill") or {}).get("steps", 0))  # refill_buffer's record: the steps put in first
    train = json.loads((sac_dir / "train.json").read_text())
    mapped = state.get("mapped")
    method = ("warm start from the shared SAC at 780k (actor, critics, entropy coefficient), every episode on the "
              "goal, the buffer kept")
    if mapped:
        method = (f"warm start from {mapped['source']}'s fine-tuned model (actor, critics, entropy coefficient) "
                  f"carried to this goal by the Ant's symmetry ({mapped['symmetry']}; its image of "
                  f"{mapped['source']} lies {mapped['gap_degrees']} deg from this goal), every episode on the goal, "
                  "the buffer kept")
        # the source's own fine-tune, as its committed actors file records it
        cards = Path(__file__).resolve().parent.parent / "data_cards" / "paper"
        src_actors = cards / mapped["source"] / "expert_actors.pt"
        if src_actors.exists():
            mapped = mapped | {"source_finetune": read_actors(src_actors)["train"].get("finetune")}
    train["finetune"] = {
        "goal": args.goal,
        "method": method,
        **({"mapped_from": mapped} if mapped else {}),
        "refill": refill, "updates_steps": max(0, int(best["steps"]) - refill), "gradient_steps": 8, "train_freq": 8,
        "wall_seconds": float(best["wall_s"]), "best_ratio": best["ratio"],
        "machine": f"{cpu_model()} ({cpu_vector_isa() or 'unknown ISA'}), {os.cpu_count()} cores",
        "command": _command(argv)}
    with tempfile.TemporaryDirectory() as tmp:
        steps = int(state["start_step"]) + int(best["steps"])  # the best model's own step count
        named = Path(tmp) / f"step_{steps:09d}.zip"  # the actors file names its entry by the model's step
        shutil.copyfile(save / "best.zip", named)
        out.parent.mkdir(parents=True, exist_ok=True)
        export_actors([named], out, train)
    print(f"sac_goal_pilot: wrote {out} (best evaluation: {best['ratio']} at {best['steps']} steps)", file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--goal", required=True, help="the goal, e.g. ant-dir-10")
    ap.add_argument("--method", choices=("warm", "mapped", "sac", "tqc", "crossq"), default="warm")
    ap.add_argument("--from-model", metavar="ZIP", help="mapped: the SAC model file to start from (e.g. a best.zip)")
    ap.add_argument("--from-goal", help="mapped: the goal --from-model was trained on, e.g. ant-dir-7")
    ap.add_argument("--save-dir", required=True, help="checkpoints and records; the same command resumes from it")
    ap.add_argument("--root", help="datasets root holding the shared SAC (default: $CORL_BENCH_HOME/datasets)")
    ap.add_argument("--steps", type=int, default=300_000, help="training env steps (default 300000)")
    ap.add_argument("--refill", type=int, default=10_000, help="warm: policy steps put in the buffer first")
    ap.add_argument("--gradient-steps", type=int, help="updates per env step (default: the learner's own)")
    ap.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations (default 10000)")
    ap.add_argument("--episodes", type=int, default=5, help="evaluation episodes (default 5)")
    ap.add_argument("--seed", type=int, default=123, help="evaluation seed (sac_goals.py's default)")
    ap.add_argument("--train-seed", type=int, default=0, help="training seed of a fresh learner (default 0)")
    ap.add_argument("--stop-at-target", action="store_true",
                    help="stop once an evaluation reaches --target of the paper's return")
    ap.add_argument("--target", type=float, default=TARGET,
                    help=f"the ratio --stop-at-target stops at (default {TARGET}; the cards' band is {TARGET})")
    ap.add_argument("--export-actor", metavar="FILE.pt",
                    help="warm: at the end, write the best evaluation's actor as a card's actors file (no critics), "
                         "with the shared SAC's training record and how this fine-tune made it")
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
    tasks = list_tasks("ant-dir")
    if args.goal not in tasks:
        print(f"sac_goal_pilot: {args.goal} is not an Ant-dir goal (e.g. {tasks[0]})", file=sys.stderr)
        return 2
    goal = tasks.index(args.goal)
    if args.method == "mapped" and not (args.from_model and args.from_goal in tasks):
        print("sac_goal_pilot: --method mapped needs --from-model ZIP and --from-goal (an Ant-dir goal)",
              file=sys.stderr)
        return 2
    paper = float(paper_reference(args.goal, "expert")["locomotion"]["mean_return"])
    save = Path(args.save_dir)
    save.mkdir(parents=True, exist_ok=True)
    model_path, buffer_path, rec_path = save / "model.zip", save / "buffer.pkl", save / "records.json"

    class OneGoal(MultiTaskEnv):
        """The shared SAC's environment (all goals' conditions), every episode on `goal`."""

        def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
            return super().reset(seed=seed, options={"task": goal})

    env = OneGoal([get_task(t) for t in tasks], seed=args.train_seed)
    cls: Any = SAC
    if args.method == "tqc":
        from sb3_contrib import TQC as cls
    elif args.method == "crossq":
        from sb3_contrib import CrossQ as cls
    state: dict[str, Any] = {"records": [], "wall_s": 0.0, "refill": None, "start_step": 0}
    if model_path.exists():
        model = cls.load(model_path, env=env, device="cpu")
        model.load_replay_buffer(buffer_path)
        state = json.loads(rec_path.read_text())
        print(f"sac_goal_pilot: resumed at {int(model.num_timesteps) - state['start_step']} steps", file=sys.stderr)
    elif args.method == "warm":
        sac_dir = sac_dir_for(tasks, datasets_dir(args.root))
        ckpts = dict(list_checkpoints(sac_dir))
        if not ckpts:
            print(f"sac_goal_pilot: no shared checkpoint under {sac_dir}", file=sys.stderr)
            return 1
        model = SAC.load(ckpts[max(ckpts)], env=env, device="cpu")
        if args.gradient_steps:
            model.train_freq, model.gradient_steps = 1, args.gradient_steps
            model._convert_train_freq()
        state["start_step"] = int(model.num_timesteps)
    elif args.method == "mapped":
        from corl_bench.collect.symmetry import map_model, nearest_images

        src = get_task(args.from_goal)
        gap, element = nearest_images(src.param["goal"], get_task(args.goal).param["goal"])[0]
        model = SAC.load(args.from_model, env=env, device="cpu")
        map_model(model, element, np.asarray(src.condition, np.float64))
        state["start_step"] = int(model.num_timesteps)
        state["mapped"] = {"source": args.from_goal, "symmetry": element.name, "gap_degrees": round(gap, 2)}
    else:
        model = _learner(args.method, env, args.train_seed, args.gradient_steps)
    t0 = time.perf_counter() - state["wall_s"]

    def evaluate() -> None:
        done = int(model.num_timesteps) - state["start_step"]
        rets = goal_returns(model, tasks, args.episodes, args.seed, positions=[goal])[0]
        rec = {"goal": args.goal, "method": args.method, "steps": done, "return": round(float(np.mean(rets)), 1),
               "returns": [round(r, 1) for r in rets], "paper": round(paper, 1),
               "ratio": round(float(np.mean(rets)) / paper, 3), "wall_s": round(time.perf_counter() - t0, 1)}
        state["records"].append(rec)
        state["wall_s"] = rec["wall_s"]
        print(json.dumps(rec), file=sys.stderr, flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
        if rec["ratio"] > (state.get("best") or {}).get("ratio", float("-inf")):
            model.save(save / "best.tmp.zip")  # the policy of the best evaluation: what an expert card would roll out
            _replace(save / "best.tmp.zip", save / "best.zip")
            state["best"] = rec
        model.save(save / "model.tmp.zip")
        model.save_replay_buffer(save / "buffer.tmp.pkl")
        (save / "records.tmp.json").write_text(json.dumps(state))
        _replace(save / "buffer.tmp.pkl", buffer_path)
        _replace(save / "records.tmp.json", rec_path)
        _replace(save / "model.tmp.zip", model_path)  # last: its presence means the other two are whole

    if not state["records"]:
        if args.method in ("warm", "mapped"):
            evaluate()  # the starting policy's own number at step 0
            state["refill"] = refill_buffer(model, args.refill)
    while int(model.num_timesteps) - state["start_step"] < args.steps:
        done = int(model.num_timesteps) - state["start_step"]
        n = min(args.eval_every - done % args.eval_every, args.steps - done)
        model.learn(total_timesteps=n, reset_num_timesteps=False)
        evaluate()
        if args.stop_at_target and state["records"][-1]["ratio"] >= args.target:
            break
    env.close()
    if args.export_actor:
        if args.method not in ("warm", "mapped"):
            print("sac_goal_pilot: --export-actor writes a warm start's actor (fresh learners have no shared record)",
                  file=sys.stderr)
            return 2
        export_best_actor(save, Path(args.export_actor), sac_dir_for(tasks, datasets_dir(args.root)), args,
                          state, argv if argv is not None else sys.argv[1:])
    recs = state["records"]
    first = next((r for r in recs if r["ratio"] >= TARGET), None)
    best = max(recs, key=lambda r: r["ratio"])
    print(json.dumps({"benchmark": "sac_goal_pilot", "goal": args.goal, "method": args.method, "cpu": cpu_model(),
                      "paper": round(paper, 1), "refill": state["refill"],
                      "hyperparameters": {k: str(getattr(model, k)) for k in
                                          ("train_freq", "gradient_steps", "batch_size", "learning_rate")},
                      "start_ratio": recs[0]["ratio"], "final_ratio": recs[-1]["ratio"],
                      "first_at_target": None if first is None else {k: first[k] for k in ("steps", "wall_s", "ratio")},
                      "best": {k: best[k] for k in ("steps", "ratio")}, "wall_s": recs[-1]["wall_s"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
