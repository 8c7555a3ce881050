"""A short check of Continual Diffuser on a GPU, at the paper's preset: training steps per second,
the time of one plan with DDIM-10 against all 200 denoising steps, each in fp32 and with bf16
autocast, against the paper's RTX 3090 figures (about 19 training steps/s; 0.159 s against
3.085 s per generation).

    python benchmarks/gpu_check.py                      # --device cuda, the paper preset
    python benchmarks/gpu_check.py --device cpu --quick # the same code path, tiny, anywhere

Synthetic data with Meta-World's sizes (obs 39, act 4, 4 tasks); nothing is downloaded. The agent
is built through the registry (`cod`, preset `paper`) on `--device`, so every tensor it makes must
be on that device. Prints one JSON object; `--out` also writes it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time

import numpy as np
import torch

OBS, ACT, TASKS = 39, 4, 4
PAPER_3090 = {"train_steps_per_s": 19.0, "seconds_per_plan_ddim10": 0.159, "seconds_per_plan_ddpm200": 3.085}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, n: int, device: torch.device, warmup: int = 1) -> float:
    """Seconds per call of `fn`, the device synchronized before and after."""
    for _ in range(warmup):
        fn()
    _sync(device)
    t = time.perf_counter()
    for _ in range(n):
        fn()
    _sync(device)
    return (time.perf_counter() - t) / n


def _agent(device: str, precision: str, quick: bool, **changes):
    from corl_bench.algorithms import StreamInfo, get_algorithm
    from corl_bench.data.dataset import OfflineDataset

    spec = get_algorithm("cod")
    cfg = spec.make_config("paper")
    if quick:  # the same code path at a size any CPU runs in seconds
        cfg = dataclasses.replace(cfg, dim=32, dim_mults=(1, 2), horizon=8, batch_size=4, grad_accum=1,
                                  diffusion_steps=20, sampling_steps=2, narrow_ok=True)
    cfg = dataclasses.replace(cfg, precision=precision, **changes)
    info = StreamInfo(OBS, ACT, TASKS, np.eye(TASKS, dtype=np.float32), -np.ones(ACT, np.float32),
                      np.ones(ACT, np.float32), tuple(f"t{i}" for i in range(TASKS)), "success")
    agent = spec.build(info, cfg, device=device, seed=0)
    rng = np.random.default_rng(0)
    n = 8 * 200
    timeouts = np.zeros(n, bool)
    timeouts[199::200] = True
    data = OfflineDataset({"observations": rng.normal(size=(n, OBS)).astype(np.float32),
                           "actions": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                           "rewards": rng.normal(size=n).astype(np.float32), "timeouts": timeouts})
    agent.begin_task(0, None, data)
    return agent, cfg


def measure(device: str, quick: bool, steps: int) -> dict:
    dev = torch.device(device)
    obs = np.random.default_rng(1).normal(size=(1, OBS)).astype(np.float32)
    out: dict = {}
    for precision in ("fp32", "bf16"):
        agent, cfg = _agent(device, precision, quick)
        row = {"train_steps_per_s": 1.0 / _timed(agent.update, steps, dev)}
        for name, changes in (("ddim10", {"sampler": "ddim", "sampling_steps": 2 if quick else 10}),
                              ("ddpm200", {"sampler": "ddpm"})):
            planner, _ = _agent(device, precision, quick, **changes)
            row[f"seconds_per_plan_{name}"] = _timed(lambda p=planner: p.act(obs, np.zeros(1, np.int64)), 2, dev)
        row["ddpm200_over_ddim10"] = row["seconds_per_plan_ddpm200"] / row["seconds_per_plan_ddim10"]
        row["parameters"] = agent.num_parameters()
        out[precision] = row
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", help="torch device (default: cuda)")
    ap.add_argument("--quick", action="store_true", help="a tiny U-Net: the code path, not the paper's size")
    ap.add_argument("--steps", type=int, default=20, help="timed training steps per precision (default: 20)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    if torch.device(args.device).type == "cuda" and not torch.cuda.is_available():
        sys.exit(f"gpu_check: --device {args.device}: this torch ({torch.__version__}) sees no CUDA GPU; run it on a "
                 "machine with one, or use --device cpu --quick for the code path")
    result = {"machine": {"device": args.device, "gpu": torch.cuda.get_device_name(torch.device(args.device))
                          if args.device.startswith("cuda") else None, "torch": torch.__version__,
                          "python": platform.python_version(), "quick": args.quick},
              "paper_rtx3090": PAPER_3090, "cod_paper_preset": measure(args.device, args.quick, args.steps)}
    text = json.dumps(result, indent=1, default=float)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return result


if __name__ == "__main__":
    main()
