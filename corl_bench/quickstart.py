"""`corl-quickstart`: the whole pipeline on a laptop CPU in minutes.

Collects small scripted-expert datasets for the two-task `quickstart` stream (push, then
window-close) into the local cache, trains Continual Diffuser and three BC baselines through the
harness at the `cpu` preset (two at a time on a machine with two or more cores), prints the
leaderboard and writes the plots. Every step is the real one, only smaller.
Every argument is checked before anything is collected or written.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from corl_bench.cliutil import ArgumentParser, pipe_safe

DEFAULT_ALGOS = "cod,finetune,il-rehearsal,multitask"
#: The quickstart's budget at the `cpu` preset: a third of the protocol's 3,000 steps per task, so the
#: whole command (CoD included) ends in minutes on two cores. Other presets keep their own.
QUICK_STEPS = 1000


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="corl-quickstart", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stream", default="quickstart", help="stream to run (default: quickstart, 2 Meta-World tasks)")
    p.add_argument("--algos", default=DEFAULT_ALGOS,
                   help=f"comma-separated algorithms (default: {DEFAULT_ALGOS}; the longest first, so that with "
                   "two jobs the BC baselines run beside CoD)")
    p.add_argument("--episodes", type=int, default=50, help="episodes collected per task (default: 50)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds, or a range like 0-2 (default: 0)")
    p.add_argument("--preset", default="cpu", choices=["smoke", "cpu", "paper"], help="budget preset (default: cpu)")
    p.add_argument("--out", default="runs",
                   help="where runs go, as corl-run lays them out: <out>/<stream>/<algo>/<preset>-seed<k>; the "
                        "report goes to <out>/<stream>/report (default: runs)")
    p.add_argument("--steps-per-task", type=int, default=None,
                   help=f"gradient steps per task for every algorithm (default: {QUICK_STEPS:,} with the cpu preset, a "
                   "third of its protocol's budget, so the quickstart ends in minutes; the preset's own otherwise)")
    p.add_argument("--jobs", type=int, default=None,
                   help="runs at once, one core each (default: 2 where the machine has 2 or more cores, else 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


@pipe_safe
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    from corl_bench import results
    from corl_bench.collect import collect_dataset
    from corl_bench.data.cache import datasets_dir
    from corl_bench.data.format import DatasetError
    from corl_bench.harness.cli import describe_plan, parse_seeds, result_line
    from corl_bench.harness.launch import check_configs, expand, launch, unique_configs
    from corl_bench.harness.runner import RunConfig, TrainingDiverged, build_stream
    from corl_bench.naming import UnknownNameError

    t0 = time.perf_counter()
    try:  # every argument first: nothing is collected or written before they are all good
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        algos = list(dict.fromkeys(a.strip() for a in args.algos.split(",") if a.strip()))
        if not algos:
            raise ValueError(f"--algos {args.algos!r} names no algorithm")
        if args.jobs is not None and args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        jobs = args.jobs if args.jobs is not None else min(2, os.cpu_count() or 1)
        seeds = parse_seeds(args.seeds)
        stream = build_stream(RunConfig(stream=args.stream))
        steps = args.steps_per_task if args.steps_per_task is not None else (
            QUICK_STEPS if args.preset == "cpu" else None)
        configs = unique_configs(expand(RunConfig(preset=args.preset, out=args.out, steps_per_task=steps), algos,
                                        [args.stream], seeds))
        check_configs(configs)  # the datasets it reports missing are collected below
    except (UnknownNameError, ValueError, ImportError) as exc:
        print(f"corl-quickstart: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    try:
        print(f"[1/3] datasets for {stream.name}: {', '.join(stream.task_names)} -> {datasets_dir()}")
        for e in stream:
            path = collect_dataset(e.name, e.quality, episodes=args.episodes, progress=not args.no_progress,
                                  mismatch="warn")
            print(f"      {e.name} ({e.quality}): {path}")
        print("[2/3] " + describe_plan(configs, [], "local").removeprefix("corl-run: "))
        launch(configs, "local", progress=not args.no_progress, jobs=jobs,
               on_done=lambda d: print(f"      {result_line(d)}", flush=True))
    except (DatasetError, RuntimeError, OSError) as exc:
        what = "training diverged" if isinstance(exc, TrainingDiverged) else "error"
        print(f"corl-quickstart: {what}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    report = Path(args.out) / stream.name / "report"
    print(f"[3/3] leaderboard and plots -> {report}")
    rc = results.main([str(Path(args.out) / stream.name), "--out", str(report)])
    print(f"done in {time.perf_counter() - t0:.0f} s. Plots: {report}/*.png")
    return rc


if __name__ == "__main__":
    sys.exit(main())
