"""The Ant-dir pilot's symmetry arm: carry a per-goal expert's gait to other goals, no training.

    python benchmarks/ant_symmetry.py check                  # the 8 maps against MuJoCo, JSON
    python benchmarks/ant_symmetry.py scan --sources ant-dir-7,ant-dir-10 --goals ant-dir-44,ant-dir-45
    python benchmarks/ant_symmetry.py export --source ant-dir-7 --goal ant-dir-44 \
        --out data_cards/paper/ant-dir-44/expert_actors.pt

`check` runs each of the 8 symmetries (`corl_bench.collect.symmetry`) on two Ant-v5 envs side by
side and prints the largest gaps (observation, reward terms, torso velocity). `scan` maps each
source's committed actor (`data_cards/paper/<source>/expert_actors.pt`) by the symmetry whose image
of the source direction lies nearest each goal, and evaluates it on the goal as the pilot and the
cards' goal table do (deterministic actions, `sac_goals.py`'s seeds): one JSON line per pair. A
symmetry maps directions exactly onto 8 images, so a goal between images gets the gait of a nearby
direction: its velocity along the goal is the gait's times the cosine of the gap. `export` writes
the mapped actor as the goal's actors file, whose record names the source, the symmetry and the gap;
then `corl-collect --sac-actors` and `corl-data card` make the dataset and its card as for any goal.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_goals import goal_returns  # noqa: E402  (the cards' evaluation: same env, same seeds)

CARDS = Path(__file__).resolve().parent.parent / "data_cards" / "paper"


def _source(name: str, cards: Path = CARDS) -> dict[str, Any]:
    """A committed per-goal actors file's contents (one actor)."""
    from corl_bench.collect.sac import read_actors

    path = cards / name / "expert_actors.pt"
    if not path.exists():
        raise SystemExit(f"ant_symmetry: {path} not found: the source must be a goal with a committed actors file")
    doc = read_actors(path)
    if len(doc["actors"]) != 1:
        raise SystemExit(f"ant_symmetry: {path} holds {len(doc['actors'])} actors; a source needs exactly one")
    first = (doc["train"].get("finetune") or {}).get("goal")
    if (doc["train"].get("finetune") or {}).get("mapped_to"):  # its record would describe another goal's training
        raise SystemExit(f"ant_symmetry: {name}'s actor is {first}'s mapped by symmetry; map from --source {first}")
    return doc


def mapped(source: str, doc: dict[str, Any], goal: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The source's actors file mapped to `goal` by the nearest image, and the record of how."""
    from corl_bench.collect.symmetry import map_actor, nearest_images
    from corl_bench.tasks import get_task

    src, dst = get_task(source), get_task(goal)
    gap, element = nearest_images(src.param["goal"], dst.param["goal"])[0]
    actor = map_actor(doc["actors"][0], element, np.asarray(src.condition, np.float64))
    record = {"source": source, "symmetry": element.name, "quarter_turns": element.quarter_turns,
              "mirror": element.mirror, "source_degrees": round(math.degrees(src.param["goal"]), 2),
              "image_degrees": round(math.degrees(element.angle(src.param["goal"])), 2),
              "goal_degrees": round(math.degrees(dst.param["goal"]), 2), "gap_degrees": round(gap, 2)}
    return dict(doc, actors=[actor]), record


def evaluate(doc: dict[str, Any], goal: str, episodes: int, seed: int) -> list[float]:
    """The actor's deterministic returns on `goal`, with the pilot's and the goal table's seeds."""
    from corl_bench.collect.sac import actor_policy
    from corl_bench.tasks import list_tasks

    tasks = list_tasks("ant-dir")
    return goal_returns(actor_policy(doc, 0), tasks, episodes, seed, positions=[tasks.index(goal)])[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="the 8 maps against MuJoCo")
    c.add_argument("--steps", type=int, default=200)
    s = sub.add_parser("scan", help="evaluate mapped actors on goals")
    s.add_argument("--sources", required=True, help="comma-separated goals with committed actors, e.g. ant-dir-7")
    s.add_argument("--goals", required=True, help="comma-separated goals to evaluate on")
    e = sub.add_parser("export", help="write a mapped actor as a goal's actors file")
    e.add_argument("--source", required=True)
    e.add_argument("--goal", required=True)
    e.add_argument("--out", required=True, metavar="FILE.pt")
    for p in (s, e):
        p.add_argument("--cards", default=str(CARDS), help="where the sources' actors files are (default: "
                       "this checkout's data_cards/paper)")
        p.add_argument("--episodes", type=int, default=5, help="evaluation episodes (default 5, the pilot's)")
        p.add_argument("--seed", type=int, default=123, help="evaluation seed (the pilot's default)")
    args = ap.parse_args(argv)

    import torch

    from corl_bench.collect.symmetry import ELEMENTS, check_on_env
    from corl_bench.data.cards import paper_reference
    from corl_bench.naming import unknown_name_error
    from corl_bench.tasks import list_tasks

    torch.set_num_threads(1)
    if args.cmd == "check":
        for g in ELEMENTS:
            gaps = check_on_env(g, steps=args.steps)
            print(json.dumps({"symmetry": g.name, "steps": args.steps} | {k: float(v) for k, v in gaps.items()}))
        return 0
    names = list_tasks("ant-dir")
    goals = args.goals.split(",") if args.cmd == "scan" else [args.goal]
    sources = args.sources.split(",") if args.cmd == "scan" else [args.source]
    for name in goals + sources:
        if name not in names:
            print(f"ant_symmetry: {unknown_name_error('Ant-dir goal', name, names)}", file=sys.stderr)
            return 2
    docs = {source: _source(source, Path(args.cards)) for source in sources}  # each file read once
    best: dict[str, Any] = {}
    for goal in goals:
        paper = float(paper_reference(goal, "expert")["locomotion"]["mean_return"])
        for source in sources:
            t0 = time.perf_counter()
            doc, record = mapped(source, docs[source], goal)
            rets = evaluate(doc, goal, args.episodes, args.seed)
            row = {"goal": goal} | record | {"return": round(float(np.mean(rets)), 1),
                                             "returns": [round(r, 1) for r in rets], "paper": round(paper, 1),
                                             "ratio": round(float(np.mean(rets)) / paper, 3),
                                             "wall_s": round(time.perf_counter() - t0, 1)}
            print(json.dumps(row), flush=True)
            if row["ratio"] > best.get("ratio", -math.inf):
                best = row | {"doc": doc}
    if args.cmd == "export":
        from corl_bench.collect.sac import save_actors

        doc = best.pop("doc")
        train = dict(doc["train"])
        ft = dict(train.get("finetune") or {})
        train["finetune"] = ft | {"goal": args.source, "mapped_to": args.goal,
                                  "symmetry": {k: v for k, v in best.items() if k not in ("goal", "returns")}}
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        save_actors(dict(doc, train=train), out)
        print(f"ant_symmetry: wrote {out} ({best['source']} by {best['symmetry']}, gap {best['gap_degrees']} deg, "
              f"ratio {best['ratio']} over {args.episodes} episodes)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
