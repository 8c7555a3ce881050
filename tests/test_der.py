"""Dark Experience Replay++ (`corl_bench_baselines/der.py`): the memory keeps the policy's outputs,
the distillation term is the mean squared distance to them (by hand, with its gradient), it really
holds the outputs on the memory while a conflicting task trains, the replay term is the BC loss on
the stored actions, and DER is refused on the planner with its reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import stream_info

from corl_bench.algorithms import CompositionError, get_algorithm
from corl_bench.data.dataset import OfflineDataset

OBS, ACT = 4, 2


def task_data(k: int, episodes: int = 8, length: int = 25, sign: float = 1.0) -> OfflineDataset:
    rng = np.random.default_rng(70 + k)
    n = episodes * length
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    act = np.tanh(sign * obs[:, :ACT]).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return OfflineDataset({"observations": obs, "actions": act, "rewards": np.zeros(n, np.float32),
                           "timeouts": timeouts})


def build(name: str = "der", seed: int = 0, **kw):
    spec = get_algorithm(name)
    return spec.build(stream_info(2, OBS, ACT), dataclasses.replace(spec.make_config("smoke"), **kw), seed=seed)


def run_task(algo, i: int, data: OfflineDataset, steps: int, end: bool = True) -> list[dict[str, float]]:
    algo.begin_task(i, None, data)
    logs = [algo.update() for _ in range(steps)]
    if end:
        algo.end_task(i, None, data)
    return logs


def test_the_memory_keeps_the_shared_budget_and_the_policys_outputs():
    algo = build(der_memory_fraction=0.25)
    d0 = task_data(0)
    logs = run_task(algo, 0, d0, 10)
    assert all("der_distill" not in lg and "penalty" not in lg for lg in logs)   # nothing to replay yet
    der = algo.plugin("der")
    kept = der.memory[0]
    assert kept.num_episodes == 2 and algo.kept_data_fraction == 0.25          # 25% of the 8 episodes
    b = algo.make_batch(kept.observations, kept.actions, 0)
    np.testing.assert_array_equal(der.outputs[0], algo.predict_normalized(b.obs, b.task).numpy())


def test_the_distillation_term_is_the_distance_to_the_stored_outputs_by_hand():
    """With beta = 0 the penalty is alpha times the mean squared distance between the current
    outputs and the stored ones on the drawn rows, and its gradient through the outputs is
    2 alpha (f - z) / (rows x action dims)."""
    algo = build(der_alpha=0.7, der_beta=0.0, der_batch_size=12)
    run_task(algo, 0, task_data(0), 6)
    der = algo.plugin("der")
    algo.begin_task(1, None, task_data(1, sign=-1.0))
    for _ in range(3):
        algo.update()
    pen = der.penalty().detach()
    rows = der.last_rows["distill"]
    x = algo.policy_input(rows.obs, rows.task).detach()
    t = rows.task.numpy()
    obs_raw = rows.obs.numpy() * algo.normalizers.obs_std[t] + algo.normalizers.obs_mean[t]
    pool_obs, _, _, pool_out = der.pool()
    idx = [int(np.abs(pool_obs - o).max(1).argmin()) for o in obs_raw]          # which memory rows were drawn
    z = torch.as_tensor(pool_out[idx])
    f = algo.network(x)
    by_hand = 0.7 * float(((f.detach().double() - z.double()) ** 2).mean())
    assert float(pen) == pytest.approx(by_hand, rel=1e-5) and float(pen) > 0
    assert der.config.der_beta == 0.0
    grad_f = torch.autograd.grad(0.7 * ((f - z) ** 2).mean(), f)[0]
    torch.testing.assert_close(grad_f, 2 * 0.7 * (f - z).detach() / f.numel())


def test_the_distillation_holds_the_outputs_on_the_memory_while_an_opposite_task_trains():
    """Task 1 asks for the opposite mapping; with the distillation term (alpha > 0) the policy's
    outputs on the kept rows of task 0 stay far closer to the stored ones than without it."""
    d0, d1 = task_data(0), task_data(1, sign=-1.0)

    def drift(alpha: float) -> float:
        algo = build(der_alpha=alpha, der_beta=0.0, der_batch_size=32, batch_size=32, lr=3e-3, seed=3)
        run_task(algo, 0, d0, 150)
        der = algo.plugin("der")
        run_task(algo, 1, d1, 150)
        obs, act, task, stored = der.pool()
        b = algo.make_batch(obs, act, task)
        return float(((algo.predict_normalized(b.obs, b.task).numpy() - stored) ** 2).mean())

    held, free = drift(5.0), drift(0.0)
    print(f"mean squared drift of the outputs on the memory: {held:.4f} with the term, {free:.4f} without")
    assert held < 0.3 * free, (held, free)


def test_the_replay_term_is_the_bc_loss_on_the_stored_actions():
    algo = build(der_alpha=0.0, der_beta=1.5)
    run_task(algo, 0, task_data(0), 4)
    der = algo.plugin("der")
    algo.begin_task(1, None, task_data(1, sign=-1.0))
    logs = algo.update()
    assert logs["der_distill"] >= 0 and logs["der_replay"] > 0
    assert logs["penalty"] == pytest.approx(1.5 * logs["der_replay"])
    pen = der.penalty().detach()
    rows = der.last_rows["replay"]
    want = algo.bc_loss(algo.network(algo.policy_input(rows.obs, rows.task)), rows).detach()
    assert float(pen) == pytest.approx(1.5 * float(want), rel=1e-6)


def test_der_composes_on_bc_and_is_refused_on_the_planner_with_its_reason():
    algo = build("der+ewc")
    assert [p.name for p in algo.plugin_objects] == ["der", "ewc"]
    for name in ("cod+der", "cod-norehearsal+der"):
        with pytest.raises(CompositionError, match="der does not fit the diffusion learner: it distills the BC"):
            get_algorithm(name)
