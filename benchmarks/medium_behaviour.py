"""What success should an imitator of a medium dataset reach? The data's own policies, measured.

A medium Meta-World dataset is the scripted expert whose actions are replaced by uniform random
ones at a rate drawn once per episode (rho_e = min(1, 2 * strength * u_e)). An imitator that sees
one state (or one short window) at a time cannot know its episode's rate; what it can learn is the
rate averaged over the episodes that reach a state. This script evaluates, on the very evaluation
episodes (goals and starts) that `corl-run` uses, the policies that bracket that target:

- `expert`: the scripted expert that made the data (no perturbation);
- `behaviour`: the data's own policy (per-episode rate, as collected);
- `per-step`: the same mean rate, drawn afresh at every step (an imitator that learned the
  average rate everywhere);
- `random`: uniform random actions (rate 1).

It prints one JSON line per policy and task: success over `--episodes` episodes.

    python benchmarks/medium_behaviour.py --tasks push-wall-v3 [--data-root DIR] [--episodes 20] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def mean_rate(strength: float) -> float:
    """E[min(1, 2 * strength * u)] for u ~ U(0, 1): the data's random-action rate per step."""
    return strength if strength <= 0.5 else 1.0 - 1.0 / (4.0 * strength)


class PerturbedExpert:
    """A scripted expert behind the evaluator's interface, its actions replaced by uniform random
    ones at a rate per episode slot (drawn per episode as the collector does, or one fixed rate)."""

    def __init__(self, task, expert: str, strength: float, per_episode: bool, seed: int) -> None:
        """`per_episode`: draw each episode's rate from `strength` as the collector does; else
        `strength` is the rate itself, at every step."""
        from calibrate_cod import ExpertActor  # the scripts import each other from this folder

        self.expert = ExpertActor(task, expert)
        self.strength, self.per_episode = strength, per_episode
        self.rng = np.random.default_rng(seed)
        self.rates: np.ndarray | None = None

    def reset_episodes(self, mask: np.ndarray) -> None:
        if self.rates is None:
            self.rates = np.zeros(len(mask))
        draws = np.minimum(1.0, 2.0 * self.strength * self.rng.random(len(mask)))
        self.rates = np.where(mask, draws if self.per_episode else self.strength, self.rates)

    def act_episodes(self, obs: np.ndarray, tasks: np.ndarray, episodes: np.ndarray) -> np.ndarray:
        """Actions for the evaluator's rows `episodes` (a subset of the slots: finished episodes
        and the other group are left out), each perturbed at its own episode's rate."""
        assert self.rates is not None, "the evaluator resets every episode before it acts"
        expert = self.expert.act(obs, tasks)
        rand = self.rng.uniform(-1.0, 1.0, expert.shape)
        swap = self.rng.random(len(obs)) < self.rates[np.asarray(episodes)]
        return np.where(swap[:, None], rand, expert)


def main(argv: list[str] | None = None) -> list[dict]:
    """Print (and return) one record per task and policy."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="push-wall-v3", help="comma-separated Meta-World tasks")
    ap.add_argument("--quality", default="medium", help="the dataset whose perturbation is read (default: medium)")
    ap.add_argument("--data-root", default=None, help="datasets root (default: $CORL_BENCH_HOME/datasets)")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task (default: 20)")
    ap.add_argument("--seed", type=int, default=0, help="the run seed whose evaluation episodes are used")
    args = ap.parse_args(argv)

    from corl_bench.harness.evaluation import BatchedEvaluator
    from corl_bench.streams import make_stream

    records = []
    for name in [t for t in args.tasks.split(",") if t]:
        entry = make_stream([name], quality=args.quality, root=args.data_root)[0]
        meta = entry.dataset().metadata
        policy = meta.get("policy") if isinstance(meta.get("policy"), dict) else {}
        strength = float((policy.get("perturbation") or {}).get("strength", 0.0))
        expert = (meta.get("settings") or {}).get("scripted_expert", "metaworld")
        ev = BatchedEvaluator([entry.task], args.episodes, run_seed=args.seed)
        # (label, per-episode strength or per-step rate, per_episode)
        cases = [("expert", 0.0, False), ("behaviour", strength, True),
                 ("per-step", mean_rate(strength), False), ("random", 1.0, False)]
        for label, s, per_episode in cases:
            actor = PerturbedExpert(entry.task, expert, s, per_episode, args.seed)
            t0 = time.perf_counter()
            res = ev.evaluate(actor)
            rec = {"task": name, "policy": label, "strength": strength, "expert": expert, "rate": s,
                   "per_episode": per_episode, "success": float(res.values[0]), "episodes": args.episodes,
                   "seed": args.seed, "seconds": round(time.perf_counter() - t0, 1)}
            print(json.dumps(rec), flush=True)
            records.append(rec)
        ev.close()
    return records


if __name__ == "__main__":
    main()
