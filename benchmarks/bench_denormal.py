"""Does flushing denormal floats speed up CoD's training step on this CPU?

Times the `cpu` preset's `update()` (fp32, one torch thread, synthetic Meta-World-sized data) in
alternating rounds with `torch.set_flush_denormal` off and on, in one process, so both modes see
the same load. Denormals slow some CPUs down by orders of magnitude; if they occurred in the
U-Net's activations or gradients, the "on" rounds would be faster.

    python benchmarks/bench_denormal.py [--rounds 6] [--steps 15] [--warmup 30]

Prints one JSON object: steps/s per round for each mode (ABBA order), their means and medians, and
the ratio of the medians, on over off.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_cod import stream_info, synthetic_dataset  # noqa: E402

from cod.agent import CoD  # noqa: E402
from corl_bench.machine import cpu_model, cpu_vector_isa  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=6, help="rounds per mode, alternating (default 6)")
    ap.add_argument("--steps", type=int, default=15, help="timed update() calls per round (default 15)")
    ap.add_argument("--warmup", type=int, default=30, help="untimed update() calls first (default 30)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = dataclasses.replace(CoD.presets()["cpu"], precision="fp32")
    agent = CoD(stream_info(), cfg, seed=0)
    agent.begin_task(0, None, synthetic_dataset())
    for _ in range(args.warmup):
        agent.update()
    rates: dict[str, list[float]] = {"off": [], "on": []}
    for r in range(args.rounds):
        for mode in (("off", "on") if r % 2 == 0 else ("on", "off")):  # ABBA: a drift in load hits both alike
            if not torch.set_flush_denormal(mode == "on") and mode == "on":
                raise SystemExit("bench_denormal: this CPU does not support flushing denormals (needs SSE3)")
            t = time.perf_counter()
            for _ in range(args.steps):
                agent.update()
            rates[mode].append(args.steps / (time.perf_counter() - t))
    torch.set_flush_denormal(False)
    mean = {m: statistics.fmean(v) for m, v in rates.items()}
    median = {m: statistics.median(v) for m, v in rates.items()}
    out = {"machine": {"cpu": cpu_model(), "isa": cpu_vector_isa(), "torch": torch.__version__,
                       "threads": torch.get_num_threads(), "loadavg": list(os.getloadavg())},
           "steps_per_s": rates, "mean_steps_per_s": mean,
           "median_steps_per_s": median, "ratio_on_over_off_of_medians": median["on"] / median["off"]}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
