"""Golden results of every registered algorithm: record them before a refactoring, check after it.

Runs each algorithm's `smoke` preset on a real two-task stream (4 scripted-expert episodes of
push-v3 and window-close-v3, collected here) for 6 steps per task, and keeps what a behaviour-
preserving change must not alter: the evaluation matrix, p_i(start) and every step's logs (the
loss and whatever else the algorithm reports), as exact float64 values. `--check` reruns and
compares bit for bit, naming the first difference. Floats differ between vector instruction
sets, so record and check on one machine; the file names the CPU model and its vector
instruction sets (`corl_bench.machine.cpu_vector_isa`; one model name can cover CPUs with and
without AVX-512) it was recorded on, and `--check` refuses another machine.

    python benchmarks/golden.py --record golden.json
    python benchmarks/golden.py --check golden.json       # exit 1 on any difference
    python benchmarks/golden.py --record golden.json --algo si,der   # add algorithms to an existing file

A file holds the algorithms registered when it was recorded; `--record FILE --algo X` on an
existing file (recorded on this machine and torch) adds or replaces X there and notes, under
`added`, the git revision each was recorded at. `--check` compares the algorithms the file holds
(or those `--algo` names, each of which it must hold). Prints one JSON line per algorithm (name,
seconds, number of values, status).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

STREAM = "push-v3,window-close-v3"
GOLDEN_DIR = Path(__file__).resolve().parent / "golden"


def golden_config(algo: str, data_root: str, out: Path) -> Any:
    """The run a golden file keeps: `algo`'s smoke preset, 6 steps per task, one episode per
    evaluation, two evaluations per task (the harness test's smoke run is the same one)."""
    from corl_bench.harness.runner import RunConfig

    return RunConfig(algo=algo, stream=STREAM, seed=0, preset="smoke", steps_per_task=6, eval_episodes=1,
                     evals_per_task=2, data_root=data_root, out=str(out))


@contextlib.contextmanager
def every_step_logged() -> Iterator[None]:
    """Log every update of a smoke run, not every 10th: a behaviour-preserving change must keep
    each of them. Logging does not change training; the preset is restored on exit."""
    from corl_bench.harness import runner

    before = runner.PROTOCOLS["smoke"]
    runner.PROTOCOLS["smoke"] = dataclasses.replace(before, log_every=1)
    try:
        yield
    finally:
        runner.PROTOCOLS["smoke"] = before


def golden_of_run(run_dir: Path) -> dict[str, Any]:
    """A finished run's matrix, start values and every update's logs (floats, in order)."""
    from corl_bench import results

    r = results.read_run(run_dir)
    updates = [{k: v for k, v in e.items() if k != "event"}
               for e in map(json.loads, (Path(run_dir) / "log.jsonl").read_text().splitlines())
               if e.get("event") == "update"]
    return {"matrix": r.matrix.tolist(), "start": None if r.start is None else r.start.tolist(), "updates": updates}


def golden_of(algo: str, data_root: str, out: Path) -> dict[str, Any]:
    """Run `algo`'s golden smoke run and return what its golden file keeps."""
    from corl_bench.harness.runner import run

    with every_step_logged():
        return golden_of_run(run(golden_config(algo, data_root, out), progress=False))


@functools.cache
def load(path: Path) -> dict[str, Any]:
    """A golden file's contents, read once per process (every harness smoke test compares with it)."""
    return json.loads(Path(path).read_text())


def matching_files(folder: Path = GOLDEN_DIR) -> list[Path]:
    """The golden files recorded on this CPU model, with its vector instruction sets, under this
    torch version: only they prove anything here (floats differ between instruction sets)."""
    return [f for f in sorted(folder.glob("*.json")) if load(f)["torch"] == torch.__version__
            and same_machine(load(f))]


@functools.cache
def this_machine() -> dict[str, Any]:
    """What a golden file records of the machine it was made on (read once per process: every
    harness smoke test asks for the matching files)."""
    from corl_bench.machine import cpu_model, cpu_vector_isa

    return {"machine": cpu_model(), "isa": cpu_vector_isa()}


def same_machine(doc: dict[str, Any]) -> bool:
    """Whether golden file `doc` was recorded on a CPU like this one (model name and instruction sets)."""
    here = this_machine()
    return doc["machine"] == here["machine"] and doc.get("isa") == here["isa"]


def first_difference(want: Any, got: Any, where: str = "") -> str | None:
    """Where two nested lists/dicts of floats first differ (exactly), or None."""
    if isinstance(want, dict) and isinstance(got, dict):
        for k in sorted(set(want) | set(got)):
            if k not in want or k not in got:
                return f"{where}.{k}: present on one side only"
            diff = first_difference(want[k], got[k], f"{where}.{k}")
            if diff:
                return diff
        return None
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return f"{where}: length {len(want)} != {len(got)}"
        for i, (a, b) in enumerate(zip(want, got)):
            diff = first_difference(a, b, f"{where}[{i}]")
            if diff:
                return diff
        return None
    same = want == got or (isinstance(want, float) and isinstance(got, float) and want != want and got != got)
    return None if same else f"{where}: {want!r} != {got!r}"


def _refuse_other_machine(path: Path, doc: dict[str, Any]) -> str | None:
    """Why golden file `doc` cannot be checked or extended here (another CPU or torch), or None."""
    if not same_machine(doc):
        return (f"{path} was recorded on {doc['machine']!r} ({doc.get('isa')}), this is "
                f"{this_machine()['machine']!r} ({this_machine()['isa']}): floats differ between instruction sets; "
                "record a new file here before the change")
    if doc["torch"] != torch.__version__:
        return f"{path} was recorded with torch {doc['torch']}, this is {torch.__version__}: record a new file"
    return None


def main(argv: list[str] | None = None) -> int:
    from corl_bench.algorithms import list_algorithms
    from corl_bench.collect import collect_dataset
    from corl_bench.machine import git_revision
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--record", metavar="FILE", type=Path,
                   help="write FILE; with --algo and an existing FILE, add those algorithms to it")
    g.add_argument("--check", metavar="FILE", type=Path)
    p.add_argument("--algo", default=None, help="comma-separated algorithms (default: every registered one, or "
                   "with --check every one the file holds)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    want = json.loads(args.check.read_text()) if args.check else None
    extend = json.loads(args.record.read_text()) if args.record and args.algo and args.record.exists() else None
    for path, doc in ((args.check, want), (args.record, extend)):
        why = _refuse_other_machine(path, doc) if doc is not None else None
        if why:
            print(f"golden: {why}", file=sys.stderr)
            return 2
    algos = args.algo.split(",") if args.algo else (sorted(want["algorithms"]) if want else list_algorithms())
    got: dict[str, Any] = {}
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "datasets"
        for task in STREAM.split(","):
            collect_dataset(task, "expert", episodes=4, root=root, progress=False)
        for algo in algos:
            t0 = time.perf_counter()
            got[algo] = golden_of(algo, str(root), Path(tmp) / "runs")
            line: dict[str, Any] = {"algo": algo, "seconds": round(time.perf_counter() - t0, 1),
                                    "updates": len(got[algo]["updates"])}
            if want is not None and algo not in want["algorithms"]:
                line["status"] = f"ABSENT: {args.check.name} holds no {algo} (add it: --record FILE --algo {algo})"
                failed += 1
            elif want is not None:
                diff = first_difference(want["algorithms"][algo], got[algo], algo)
                line["status"] = "identical" if diff is None else f"DIFFERENT {diff}"
                failed += diff is not None
            elif extend is not None:
                diff = first_difference(extend["algorithms"].get(algo), got[algo], algo)
                line["status"] = ("added" if algo not in extend["algorithms"] else
                                  "identical to the file's" if diff is None else f"replaced: {diff}")
            print(json.dumps(line), flush=True)
    if args.record and extend is not None:
        revision = git_revision(Path(__file__).resolve().parents[1]) or "unknown"
        added = {**extend.get("added", {}), **{algo: revision for algo in got}}
        doc = {**extend, "algorithms": {**extend["algorithms"], **got}, "added": added}
    elif args.record:
        doc = {**this_machine(), "torch": torch.__version__, "stream": STREAM, "algorithms": got}
    if args.record:
        from corl_bench.fsutil import atomic_write_text

        atomic_write_text(args.record, json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.record}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
