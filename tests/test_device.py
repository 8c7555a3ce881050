"""Ready for a GPU without one: every tensor an algorithm makes is made on the run's device.

With torch's default device set to `meta`, a tensor made without `device=` lands on `meta`, and
the first operation that meets a real CPU tensor fails. Each registered algorithm (a third-party
entry point included) is built with `device="cpu"` and runs `begin_task`, a few updates, a task
switch and one batched `act`: a tensor made on the default device anywhere on that path fails it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import collect_expert

from corl_bench.algorithms import get_algorithm, list_algorithms
from corl_bench.data.loaders import load_dataset
from corl_bench.streams import make_stream

STREAM = "push-v3,window-close-v3"


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    root = collect_expert(STREAM, tmp_path_factory.mktemp("devdata"), episodes=2)
    s = make_stream(STREAM, root=root)
    for e in s:
        e._data = load_dataset(e.name, "expert", root=root)  # loaded before the default device changes
    return s


@pytest.mark.parametrize("algo", list_algorithms())
def test_every_tensor_is_made_on_the_run_device(algo, stream):
    spec = get_algorithm(algo)
    config = spec.make_config("smoke")
    obs = np.zeros((3, stream.info().obs_dim), np.float32)
    before = torch.get_default_device()
    torch.set_default_device("meta")
    try:
        model = spec.build(stream.info(), config, device="cpu", seed=0)
        tasks = list(stream) if model.trains_jointly else list(stream)[:1]
        for e in tasks:
            model.begin_task(e.index, e.task, e.dataset())
        for _ in range(3):
            model.update()
        if not model.trains_jointly:
            first, second = list(stream)
            model.end_task(first.index, first.task, first.dataset())
            model.begin_task(second.index, second.task, second.dataset())
            for _ in range(3):
                model.update()
        act = model.act(obs, np.array([0, 1, 1]))
    finally:
        torch.set_default_device(before)
    assert np.asarray(act).shape == (3, stream.info().act_dim) and np.isfinite(act).all()


def test_the_gpu_check_runs_its_code_path_on_the_cpu(tmp_path):
    """benchmarks/gpu_check.py (CoD's paper preset on a GPU) runs here at a tiny size with
    --device cpu --quick, so it is ready for a machine that has a GPU; without one, --device cuda
    is one line."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"
    out = tmp_path / "gpu.json"
    p = subprocess.run([sys.executable, str(script), "--device", "cpu", "--quick", "--steps", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    row = json.loads(out.read_text())["cod_paper_preset"]
    assert set(row) == {"fp32", "bf16"} and all(r["train_steps_per_s"] > 0 for r in row.values())
    if not torch.cuda.is_available():
        p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
        assert p.returncode != 0 and "sees no CUDA GPU" in p.stderr and "Traceback" not in p.stderr
