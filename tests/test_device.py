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

from corl_bench.algorithms import get_algorithm, list_algorithms
from corl_bench.collect import collect_dataset
from corl_bench.data.loaders import load_dataset
from corl_bench.streams import make_stream

STREAM = "push-v3,window-close-v3"


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    root = tmp_path_factory.mktemp("devdata")
    for t in STREAM.split(","):
        collect_dataset(t, "expert", episodes=2, root=root, progress=False)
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
