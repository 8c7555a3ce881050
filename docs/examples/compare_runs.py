"""Compare two algorithms seed by seed (what `corl-report --paired A,B` prints), from Python.
python docs/examples/compare_runs.py [--smoke]"""
import sys

import corl_bench
from corl_bench import results
from corl_bench.collect import collect_dataset

smoke = "--smoke" in sys.argv
stream = "push-v3,window-close-v3"
for task in stream.split(","):
    collect_dataset(task, "expert", episodes=3 if smoke else 50, progress=False)
runs = corl_bench.run_experiment(["il-rehearsal", "finetune"], stream, seeds=[0, 1, 2],
                                 preset="smoke" if smoke else "cpu", out="runs/compare", progress=not smoke)
pairs = results.pair_runs(runs, "il-rehearsal", "finetune")   # same goals and data within a seed
for q in ("forgetting_before_last", "performance"):
    s = results.summarize(pairs, q)
    print(f"{q}: il-rehearsal - finetune = {s.mean:+.2f}, 90% t interval [{s.ci[0]:+.2f}, {s.ci[1]:+.2f}], "
          f"per seed {[round(d, 2) for d in s.diff]}")
print(results.paired_markdown(pairs))
