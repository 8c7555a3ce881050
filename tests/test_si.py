"""Synaptic Intelligence (`corl_bench_baselines/si.py`): the path-integral importance against a hand
computation, the same quantity on the real BC learner's Adam path, and SI on both models and
composed with A-GEM (`si`, `cod+si`, `si+agem`), resuming bit for bit."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from helpers import stream_info

from corl_bench.algorithms import get_algorithm
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.checkpoint import load_checkpoint, save_checkpoint
from corl_bench_baselines.si import SIConfig, SIPlugin

OBS, ACT = 4, 2


def task_data(k: int, episodes: int = 4, length: int = 24) -> OfflineDataset:
    rng = np.random.default_rng(50 + k)
    n = episodes * length
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    act = np.tanh(obs[:, :ACT] * (1.0 if k % 2 == 0 else -1.0)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return OfflineDataset({"observations": obs, "actions": act, "rewards": rng.normal(size=n).astype(np.float32),
                           "timeouts": timeouts})


def build(name: str, num_tasks: int = 2, seed: int = 0, **kw):
    spec = get_algorithm(name)
    cfg = dataclasses.replace(spec.make_config("smoke"), **kw)
    if hasattr(cfg, "horizon"):
        cfg = dataclasses.replace(cfg, horizon=8)
    return spec.build(stream_info(num_tasks, OBS, ACT), cfg, seed=seed)


def run_task(algo, i: int, data: OfflineDataset, steps: int, end: bool = True) -> list[dict[str, float]]:
    algo.begin_task(i, None, data)
    logs = [algo.update() for _ in range(steps)]
    if end:
        algo.end_task(i, None, data)
    return logs


def test_si_importance_is_the_damped_path_integral_by_hand():
    """One weight theta = 1, loss theta^2 / 2, three plain gradient steps of 0.1: g_k = theta_k and
    theta_{k+1} = 0.9 theta_k, so omega = 0.1 (1 + 0.81 + 0.6561) = 0.24661 and, with
    theta_end - theta_start = 0.729 - 1 and xi = 0.1, Omega = 0.24661 / (0.271^2 + 0.1)."""
    w = torch.nn.Parameter(torch.tensor([1.0], dtype=torch.float64))
    net = torch.nn.Module()
    net.w = w
    config = SIConfig(reg_lambda=2.0, damping=0.1)
    learner = SimpleNamespace(network=net, config=config, torch_device=torch.device("cpu"))
    si = SIPlugin(learner)
    si.on_begin_task(0, None)
    opt = torch.optim.SGD([w], lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        (0.5 * w ** 2).sum().backward()
        si.after_backward()
        opt.step()
        si.after_step()
    assert float(si.omega["w"]) == pytest.approx(0.1 * (1 + 0.81 + 0.6561), rel=1e-12)
    assert si.penalty() is None                       # nothing consolidated yet: no penalty on the first task
    si.on_end_task(0, None)
    expected = 0.24661 / (0.271 ** 2 + 0.1)
    assert float(si.importance["w"]) == pytest.approx(expected, rel=1e-12)
    si.on_begin_task(1, None)                         # theta* = 0.729, omega starts again
    assert float(si.omega["w"]) == 0.0 and float(si.anchor["w"]) == pytest.approx(0.729)
    with torch.no_grad():
        w.add_(0.5)
    assert float(si.penalty().detach()) == pytest.approx(2.0 * expected * 0.25, rel=1e-12)  # c Omega (theta - theta*)^2
    # a weight whose steps raised the loss on balance gets importance 0, not a negative one
    si.omega["w"].fill_(-1.0)
    si.on_end_task(1, None)
    assert float(si.importance["w"]) == pytest.approx(expected, rel=1e-12)


def test_si_on_the_bc_learner_integrates_the_steps_adam_takes():
    """On the BC learner, omega after a task is sum_steps -g * (theta_after - theta_before) of the
    gradients and steps the optimizer really took, recorded here independently; the task's
    importance is omega / ((theta_end - theta_start)^2 + xi), clipped at 0."""
    algo = build("si", damping=0.05)
    si = algo.plugin("si")
    net = algo.network
    step = algo.optimizer.step
    want = {n: torch.zeros_like(p, dtype=torch.float64) for n, p in net.named_parameters()}

    def recorded_step(*args, **kwargs):
        before = {n: (p.detach().double().clone(), p.grad.detach().double().clone()) for n, p in net.named_parameters()}
        out = step(*args, **kwargs)
        for n, p in net.named_parameters():
            theta, g = before[n]
            want[n] -= g * (p.detach().double() - theta)
        return out

    algo.optimizer.step = recorded_step
    d0 = task_data(0)
    start = {n: p.detach().double().clone() for n, p in net.named_parameters()}
    run_task(algo, 0, d0, 8, end=False)
    for n in want:
        torch.testing.assert_close(si.omega[n].double(), want[n], rtol=1e-5, atol=1e-9)
    assert sum(float(v.sum()) for v in want.values()) > 0     # training lowered the loss along its path
    algo.end_task(0, None, d0)
    for n, p in net.named_parameters():
        omega = want[n] / ((p.detach().double() - start[n]) ** 2 + 0.05)
        torch.testing.assert_close(si.importance[n].double(), omega.clamp_min(0.0), rtol=1e-5, atol=1e-9)
    logs = run_task(algo, 1, task_data(1), 3)
    assert all(lg["penalty"] > 0 for lg in logs[1:])


@pytest.mark.parametrize("name", ["si", "cod+si", "si+agem"])
def test_si_composes_and_resumes_bit_for_bit(name, tmp_path):
    """`si` on BC, `cod+si` on the planner's U-Net and `si+agem` consolidate after task 0, penalize
    task 1, and a checkpoint in task 1 continues bit for bit."""
    a = build(name, seed=1)
    assert a.plugin("si").name == "si"
    run_task(a, 0, task_data(0), 4)
    assert a.plugin("si").consolidated == 1
    a.begin_task(1, None, task_data(1))
    logs = [a.update() for _ in range(2)]
    assert all("penalty" in lg for lg in logs) and logs[-1]["penalty"] > 0   # zero at theta* on the first step
    assert ("agem_dot" in logs[0]) == (name == "si+agem")
    path = save_checkpoint(tmp_path / "c.pt", {"algo": a.state_dict()})
    b = build(name, seed=9)
    b.begin_task(1, None, task_data(1))
    b.load_state_dict(load_checkpoint(path)["algo"])
    assert [a.update() for _ in range(3)] == [b.update() for _ in range(3)]
    assert all(torch.equal(a.plugin("si").omega[n], b.plugin("si").omega[n]) for n in a.plugin("si").omega)
