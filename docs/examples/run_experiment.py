"""Run an experiment from Python, as corl-run would, and read its metrics back.
python docs/examples/run_experiment.py [--smoke]"""
import sys

import corl_bench
from corl_bench.collect import collect_dataset

smoke = "--smoke" in sys.argv
stream = "push-v3,window-close-v3"                      # a custom two-task stream (or "cw10")
for task in stream.split(","):
    collect_dataset(task, "expert", episodes=3 if smoke else 50, progress=False)
runs = corl_bench.run_experiment(
    ["finetune", "il-rehearsal"], stream, seeds=[0, 1],
    preset="smoke" if smoke else "cpu",                 # the protocol's budget for every algorithm
    overrides={"lr": 1e-3},                             # --set lr=0.001
    out="runs/example", progress=not smoke)
for r in runs:
    m = r.metrics
    print(f"{r.algo:13s} seed {r.seed}: P {m['performance']:.2f}  F {m['forgetting']:.2f}  "
          f"FT paper {m['ft_paper']:.2f}")
print(corl_bench.markdown_leaderboard(runs))            # what corl-report prints for these runs
