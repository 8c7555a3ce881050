"""Benchmark of Continual Diffuser (cod/): training steps/s and planning speed, against a plain
reference in the same run.

The reference is the same temporal U-Net trained the plain way: fp32, eager, `torch.optim.Adam`
with its default (per-tensor loop on CPU), epsilon-prediction, classifier-free guidance as two
stacked passes. Against it, the CoD agent's own `update()` / `act()` are timed with
`precision=fp32`, `precision=bf16` and `precision=auto` (the machine's cached choice), and the
ratio to the reference is printed. Synthetic data with Meta-World's sizes (obs 39, act 4, 4 tasks);
nothing is downloaded. One torch thread by default (the harness's default).

    python benchmarks/bench_cod.py [--configs cpu,paper] [--steps 30] [--paper-steps 3] [--threads 1]
        [--plan-batches 1,64,200] [--device cpu|cuda] [--out f.json]

Prints one JSON object: `machine` (CPU model, whether it has bf16 instructions, torch, threads,
load average), and per config `train` and `plan` rows with `*_per_s` and `speedup_vs_reference`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import numpy as np
import torch

from cod.agent import CoD, CoDConfig
from corl_bench.algorithms import StreamInfo
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.runconfig import PROTOCOLS
from corl_bench.nn import precision
from corl_bench.nn.diffusion import GaussianDiffusion
from corl_bench.nn.unet import TemporalUnet

OBS, ACT, TASKS = 39, 4, 4


def synthetic_dataset(episodes: int = 8, length: int = 200, seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    n = episodes * length
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return OfflineDataset({"observations": rng.normal(size=(n, OBS)).astype(np.float32),
                           "actions": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                           "rewards": rng.normal(size=n).astype(np.float32), "timeouts": timeouts})


def stream_info() -> StreamInfo:
    return StreamInfo(OBS, ACT, TASKS, np.eye(TASKS, dtype=np.float32), -np.ones(ACT, np.float32),
                      np.ones(ACT, np.float32), tuple(f"t{i}" for i in range(TASKS)), "success")


DEVICE = torch.device("cpu")


def _sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


def _rate(fn, n: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    _sync()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    _sync()
    return n / (time.perf_counter() - t)


def reference_rates(cfg: CoDConfig, steps: int, batches: list[int]) -> dict:
    """The plain fp32 eager reference: same U-Net, default Adam, eps loss, two-pass guidance."""
    torch.manual_seed(0)
    with torch.device(DEVICE):
        net = TemporalUnet(OBS + ACT, TASKS, cfg.dim, cfg.dim_mults)
        diff = GaussianDiffusion(net, OBS, ACT, cfg.diffusion_steps, "eps")
        x0 = torch.randn(cfg.batch_size, cfg.horizon, OBS + ACT)
        cond, keep = torch.eye(TASKS)[torch.arange(cfg.batch_size) % TASKS], torch.ones(cfg.batch_size)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    g = torch.Generator(device=DEVICE).manual_seed(0)

    def step() -> None:
        opt.zero_grad()
        for _ in range(cfg.grad_accum):
            (diff.loss(x0, cond, keep, g) / cfg.grad_accum).backward()
        opt.step()

    out = {"train_steps_per_s": _rate(step, steps)}
    for b in batches:
        with torch.device(DEVICE):
            first, c = torch.randn(b, OBS), torch.eye(TASKS)[torch.arange(b) % TASKS]
        with torch.no_grad():
            # two stacked passes at every denoising step (guidance != 1), as a plain implementation does
            rate = _rate(lambda f=first, cc=c: diff.sample(f, cc, cfg.horizon, g, guidance=1.2, sampler="ddim",
                                                           steps=cfg.sampling_steps, eta=cfg.eta), 3, 1)
        out[f"plans_per_s_batch_{b}"] = rate * b
    return out


def agent_rates(cfg: CoDConfig, steps: int, batches: list[int]) -> dict:
    agent = CoD(stream_info(), cfg, device=str(DEVICE), seed=0)
    agent.begin_task(0, None, synthetic_dataset())
    out = {"autocast": agent.autocast, "train_steps_per_s": _rate(agent.update, steps)}
    rng = np.random.default_rng(0)
    for b in batches:
        obs = rng.normal(size=(b, OBS)).astype(np.float32)
        ti = np.arange(b) % TASKS
        out[f"plans_per_s_batch_{b}"] = _rate(lambda o=obs, t=ti: agent.act(o, t), 3, 1) * b
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", default="cpu,paper", help="CoD presets to time (default: cpu,paper)")
    ap.add_argument("--steps", type=int, default=30, help="timed training steps of the cpu config")
    ap.add_argument("--paper-steps", type=int, default=3, help="timed training steps of the paper config")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    ap.add_argument("--plan-batches", default="1,64,200", help="planning batch sizes (cpu config)")
    ap.add_argument("--device", default="cpu", help="torch device, e.g. cuda (default: cpu)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    global DEVICE
    DEVICE = torch.device(args.device)
    if DEVICE.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"bench_cod: --device {args.device}: this torch ({torch.__version__}) sees no CUDA GPU")
    if args.threads:
        torch.set_num_threads(args.threads)
    presets = CoD.presets()
    result: dict = {"machine": {"cpu": precision.cpu_model(), "bf16_instructions": precision.cpu_bf16_instructions(),
                                "cores": os.cpu_count(), "torch": torch.__version__,
                                "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
                                "device": str(DEVICE), "gpu": torch.cuda.get_device_name(DEVICE)
                                if DEVICE.type == "cuda" else None,
                                "load_average_start": [round(x, 2) for x in os.getloadavg()]}}
    for name in args.configs.split(","):
        base = presets[name]
        steps = args.steps if name != "paper" else args.paper_steps
        batches = [int(b) for b in args.plan_batches.split(",")] if name != "paper" else [1]
        cfg = dataclasses.replace(base, steps_per_task=10**9)
        ref = reference_rates(cfg, steps, batches)
        row: dict = {"config": {k: getattr(cfg, k) for k in ("dim", "dim_mults", "horizon", "batch_size",
                                                             "grad_accum", "prediction", "guidance",
                                                             "sampling_steps")},
                     "reference_fp32_eager": ref}
        for prec in ("fp32", "bf16", "auto"):
            r = agent_rates(dataclasses.replace(cfg, precision=prec), steps, batches)
            r["speedup_vs_reference"] = {k: round(v / ref[k], 2) for k, v in r.items() if k in ref}
            # the harness's protocol of the same name owns the budget: what one task costs here
            r["seconds_per_step"] = 1 / r["train_steps_per_s"]
            r["projected_hours_per_task"] = PROTOCOLS[name].steps_per_task / r["train_steps_per_s"] / 3600 \
                if name in PROTOCOLS else None
            row[f"cod_{prec}"] = r
        result[name] = row
    result["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]

    def rounded(o):
        if isinstance(o, float):
            return round(o, 3)
        if isinstance(o, dict):
            return {k: rounded(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [rounded(v) for v in o]
        return o

    text = json.dumps(rounded(result), indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
