"""Whether bfloat16 autocast pays on this machine, decided once per machine and network size.

bf16 autocast is a speed choice, not a modelling one, and its worth depends on the processor:
measured on this project's CPUs, 1.8x faster on an Intel Xeon with AMX for the paper-size U-Net,
20x *slower* on an AMD EPYC without bf16 instructions. So it is never assumed:
- CUDA: bf16 where `torch.cuda.is_bf16_supported()`.
- CPU without bf16 instructions (no `avx512_bf16` / `amx_bf16` among the Linux CPU flags): fp32,
  nothing measured.
- otherwise a short timing of the real network, fp32 against bf16, for a training step and for a
  sampling step separately (their batch shapes differ, and so can the answer); bf16 is chosen
  where it is at least `MIN_GAIN` faster. The result is cached in
  `$CORL_BENCH_HOME/cache/autocast.json` under the CPU model, torch version, thread count and
  the network's size, so the timing runs once per machine and size.
"""

from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch

from corl_bench.machine import cpu_bf16_instructions, cpu_model, cpu_vector_isa

MIN_GAIN = 1.1  # bf16 must be this much faster to be chosen (timing noise on a shared CPU)
CHOICES = ("auto", "fp32", "bf16")


def _cache_file() -> Path:
    from corl_bench.data.cache import home

    return home() / "cache" / "autocast.json"


def _time(fn: Callable[[], None], seconds: float) -> float:
    """Seconds per call of `fn`, after one warm-up call, over at least 3 calls / `seconds`."""
    fn()
    n, t0 = 0, time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def measure(train_step: Callable[[bool], None], sample_step: Callable[[bool], None],
            seconds: float = 0.5) -> dict[str, float]:
    """Seconds per call of a training and a sampling step, fp32 and bf16."""
    return {f"{kind}_{'bf16' if bf16 else 'fp32'}_s": _time(lambda f=fn, b=bf16: f(b), seconds)
            for kind, fn in (("train", train_step), ("sample", sample_step)) for bf16 in (False, True)}


def choose(precision: str, device: torch.device, key: str,
           probe: Callable[[], dict[str, float]]) -> dict[str, bool]:
    """{'train': bool, 'sample': bool}: whether to autocast to bf16 in each phase.

    `precision` is 'fp32', 'bf16' or 'auto'; for 'auto' on a CPU with bf16 instructions `probe()`
    returns `measure(...)`'s timings, run once per `key` and cached."""
    if precision not in CHOICES:
        raise ValueError(f"precision must be one of {CHOICES}, got {precision!r}")
    if precision != "auto":
        return {"train": precision == "bf16", "sample": precision == "bf16"}
    if device.type == "cuda":
        ok = bool(torch.cuda.is_bf16_supported())
        return {"train": ok, "sample": ok}
    if device.type != "cpu" or cpu_bf16_instructions() is False:
        return {"train": False, "sample": False}
    full_key = (f"{cpu_model()} [{cpu_vector_isa()}] | torch {torch.__version__} | "
                f"threads {torch.get_num_threads()} | {key}")
    path = _cache_file()
    try:
        cache = json.loads(path.read_text())
    except (OSError, ValueError):
        cache = {}
    entry = cache.get(full_key)
    if not isinstance(entry, dict) or not {"train", "sample"} <= set(entry):
        t = probe()
        entry = {"train": t["train_fp32_s"] / t["train_bf16_s"] >= MIN_GAIN,
                 "sample": t["sample_fp32_s"] / t["sample_bf16_s"] >= MIN_GAIN, **t}
        cache[full_key] = entry
        try:
            from corl_bench.fsutil import atomic_write_text

            atomic_write_text(path, json.dumps(cache, indent=1, sort_keys=True))
        except OSError:
            pass  # a read-only cache: measure again next time, never fail a run over it
    return {"train": bool(entry["train"]), "sample": bool(entry["sample"])}


def probe_network(net: torch.nn.Module, loss_fn: Callable[[torch.nn.Module], torch.Tensor],
                  sample_fn: Callable[[torch.nn.Module], None]) -> dict[str, float]:
    """Time a copy of `net` (the caller's weights, optimizer and RNG streams stay untouched)."""
    twin = copy.deepcopy(net)
    opt = torch.optim.Adam(twin.parameters(), lr=1e-6)

    def train(bf16: bool) -> None:
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = loss_fn(twin)
        loss.backward()
        opt.step()

    def sample(bf16: bool) -> None:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            sample_fn(twin)

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return measure(train, sample, float(os.environ.get("CORL_BENCH_AUTOCAST_PROBE_S", "0.5")))
