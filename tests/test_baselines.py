"""Tests of the shared BC learner and the continual-learning baselines built on it.

Each mechanism is checked against a hand computation or an invariant that a broken
implementation would violate: the Fisher / MAS importances against closed-form gradients of a
one-hidden-layer ReLU net, the L2 penalty and its gradient, PackNet's freezing (bit-identical
weights and actions of the previous task), A-GEM's projection, VCL's KL, IL-rehearsal's
schedule, that BC learns, and that a checkpoint round trip continues identically.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import stream_info

from corl_bench.algorithms import StreamInfo, get_algorithm, list_algorithms
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.checkpoint import load_checkpoint, save_checkpoint
from corl_bench_baselines.agem import project_gradient
from corl_bench_baselines.bc import BCConfig, BCLearner
from corl_bench_baselines.regularizers import fisher_diagonal, mas_importance
from corl_bench_baselines.vcl import VCL, gaussian_kl

OBS, ACT = 6, 2
#: this package's registry names on the BC learner (the generative replays have tests of their own too)
EXPECTED = {"finetune", "multitask", "l2", "ewc", "mas", "vcl", "packnet", "agem", "il-rehearsal", "dgr", "tdgr",
            "cril"}


def _bc_names() -> list[str]:
    """Every registered name that runs on the BC learner: this package's and any other's plugins."""
    return sorted(n for n in list_algorithms() if issubclass(get_algorithm(n).load(), BCLearner))


NAMES = _bc_names()
# the registry's learners of the plugin methods: the BC learner with each plugin, no class of their own
L2, EWC, PackNet, AGEM, ILRehearsal = (get_algorithm(n).load() for n in ("l2", "ewc", "packnet", "agem",
                                                                         "il-rehearsal"))


def make_info(num_tasks: int = 3, low: float = -1.0, high: float = 1.0) -> StreamInfo:
    return stream_info(num_tasks, OBS, ACT, low=low, high=high)


def make_task_data(k: int, episodes: int = 6, length: int = 50, sign: float | None = None) -> OfflineDataset:
    """Task k: obs[:, 0] = 10 k (+ small noise) marks the task; actions = tanh(W_k obs[:, 1:])."""
    rng = np.random.default_rng(100 + k)
    n = episodes * length
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    obs[:, 0] = 10.0 * k + 0.01 * rng.normal(size=n)
    w = rng.normal(size=(OBS - 1, ACT)) if sign is None else sign * np.ones((OBS - 1, ACT))
    act = np.tanh(obs[:, 1:] @ w / np.sqrt(OBS)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return OfflineDataset({"observations": obs, "actions": act, "rewards": np.zeros(n, np.float32),
                           "timeouts": timeouts})


def tiny(cls, info: StreamInfo, seed: int = 0, **overrides):
    base = cls.presets()["smoke"]
    return cls(info, dataclasses.replace(base, **overrides), seed=seed)


def run_task(algo, i: int, data: OfflineDataset, steps: int | None = None) -> list[dict[str, float]]:
    algo.begin_task(i, None, data)
    logs = [algo.update() for _ in range(steps if steps is not None else algo.config.steps_per_task)]
    algo.end_task(i, None, data)
    return logs


# ------------------------------------------------------------------------------------ registry
def test_registry_names_are_the_expected_ones():
    assert EXPECTED <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_smoke_every_registered_baseline(name):
    spec = get_algorithm(name)
    cls = spec.load()
    presets = cls.presets()
    assert {"smoke", "cpu", "paper"} <= set(presets)
    for cfg in presets.values():
        assert isinstance(cfg, cls.Config) and cfg.steps_per_task >= 1 and cfg.batch_size >= 1
    assert presets["paper"].steps_per_task > presets["cpu"].steps_per_task > presets["smoke"].steps_per_task
    cfg = dataclasses.replace(spec.make_config("smoke"), steps_per_task=6)
    info = make_info(num_tasks=2, low=-0.5, high=0.5)
    algo = spec.build(info, cfg, seed=0)
    data = [make_task_data(0), make_task_data(1)]
    if algo.trains_jointly:
        for i in range(2):
            algo.begin_task(i, None, data[i])
        logs = [algo.update() for _ in range(2 * cfg.steps_per_task)]
        for i in range(2):
            algo.end_task(i, None, data[i])
    else:
        logs = []
        for i in range(2):
            logs += run_task(algo, i, data[i])
    assert all("loss" in log and np.isfinite(log["loss"]) for log in logs)
    assert all(isinstance(v, float) for log in logs for v in log.values())
    obs = np.concatenate([data[0].observations[:5], data[1].observations[:5]]) * 50.0  # far out: clips
    ti = np.array([0] * 5 + [1] * 5)
    a = algo.act(obs, ti)
    assert a.shape == (10, ACT) and a.dtype == np.float32
    assert np.all(a >= -0.5) and np.all(a <= 0.5)
    assert np.any(np.isclose(np.abs(a), 0.5))  # the box really clipped something
    assert algo.num_parameters() > 0


# --------------------------------------------------------------------------------- importances
def _tiny_net_and_samples():
    info = make_info(num_tasks=2)
    algo = BCLearner(info, BCConfig(hidden_sizes=(3,), steps_per_task=1, batch_size=4), seed=3)
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.normal(size=(7, OBS + 2)).astype(np.float32))
    a = torch.as_tensor(rng.normal(size=(7, ACT)).astype(np.float32))
    p = {n: v.detach().numpy().astype(np.float64) for n, v in algo.network.named_parameters()}
    return algo.network, x, a, p


def _hand_forward(p, xi):
    w1, b1, w2, b2 = p["linears.0.weight"], p["linears.0.bias"], p["linears.1.weight"], p["linears.1.bias"]
    z = w1 @ xi + b1
    h = np.maximum(z, 0)
    return z, h, w2 @ h + b2


def test_fisher_diagonal_matches_hand_computation():
    net, x, a, p = _tiny_net_and_samples()
    xs, as_ = x.numpy().astype(np.float64), a.numpy().astype(np.float64)
    w2 = p["linears.1.weight"]
    emp = {k: np.zeros_like(v) for k, v in p.items()}
    exact = {k: np.zeros_like(v) for k, v in p.items()}
    for xi, ai in zip(xs, as_):
        z, h, f = _hand_forward(p, xi)
        r = f - ai                                  # d(0.5 |f - a|^2)/df
        dz = (w2.T @ r) * (z > 0)
        emp["linears.1.weight"] += np.outer(r, h) ** 2
        emp["linears.1.bias"] += r ** 2
        emp["linears.0.weight"] += np.outer(dz, xi) ** 2
        emp["linears.0.bias"] += dz ** 2
        col = (w2 ** 2).sum(0) * (z > 0)            # sum_d (W2[d, j] relu'(z_j))^2
        exact["linears.1.weight"] += np.tile(h ** 2, (ACT, 1))
        exact["linears.1.bias"] += np.ones(ACT)
        exact["linears.0.weight"] += np.outer(col, xi ** 2)
        exact["linears.0.bias"] += col
    for kind, ref in (("empirical", emp), ("exact", exact)):
        got = fisher_diagonal(net, x, a, kind=kind, chunk=3)
        for k in ref:
            np.testing.assert_allclose(got[k].numpy(), ref[k] / len(xs), rtol=1e-4, atol=1e-7, err_msg=kind + k)


def test_mas_importance_matches_hand_computation():
    net, x, _, p = _tiny_net_and_samples()
    w2 = p["linears.1.weight"]
    ref = {k: np.zeros_like(v) for k, v in p.items()}
    for xi in x.numpy().astype(np.float64):
        z, h, f = _hand_forward(p, xi)
        r = 2 * f                                   # d|f|^2/df
        dz = (w2.T @ r) * (z > 0)
        ref["linears.1.weight"] += np.abs(np.outer(r, h))
        ref["linears.1.bias"] += np.abs(r)
        ref["linears.0.weight"] += np.abs(np.outer(dz, xi))
        ref["linears.0.bias"] += np.abs(dz)
    got = mas_importance(net, x, chunk=4)
    for k in ref:
        np.testing.assert_allclose(got[k].numpy(), ref[k] / len(x), rtol=1e-4, atol=1e-7)


def test_ewc_importances_accumulate_over_tasks():
    info = make_info()
    algo = tiny(EWC, info, steps_per_task=3)
    computed = []
    ewc = algo.plugin("ewc")
    original = ewc.compute_importance

    def spy(i, data):
        out = original(i, data)
        computed.append({k: v.clone() for k, v in out.items()})
        return out

    ewc.compute_importance = spy
    run_task(algo, 0, make_task_data(0))
    run_task(algo, 1, make_task_data(1))
    assert len(computed) == 2
    for k, v in ewc.importance.items():
        torch.testing.assert_close(v, computed[0][k] + computed[1][k])
    assert all(float(v.sum()) > 0 for v in computed[1].values())


# ----------------------------------------------------------------------------------- L2 penalty
def test_l2_penalty_zero_at_anchor_and_gradient():
    info = make_info()
    lam = 0.37
    algo = tiny(L2, info, steps_per_task=4, reg_lambda=lam)
    run_task(algo, 0, make_task_data(0))
    assert algo.penalty() is not None
    algo.begin_task(1, None, make_task_data(1))
    for n, p in algo.network.named_parameters():   # theta* is the start of the task
        assert torch.equal(algo.plugin("l2").anchor[n], p.detach())
    assert float(algo.penalty().detach()) == 0.0
    gen = torch.Generator().manual_seed(0)
    deltas = {}
    with torch.no_grad():
        for n, p in algo.network.named_parameters():
            deltas[n] = 0.01 * torch.randn(p.shape, generator=gen)
            p.add_(deltas[n])
    pen = algo.penalty()
    expect = lam * sum(float((d.double() ** 2).sum()) for d in deltas.values())
    assert float(pen.detach()) == pytest.approx(expect, rel=1e-4)
    params = list(algo.network.parameters())
    grads = torch.autograd.grad(pen, params)
    for (n, p), g in zip(algo.network.named_parameters(), grads):
        torch.testing.assert_close(g, 2 * lam * (p.detach() - algo.plugin("l2").anchor[n]), rtol=1e-4, atol=1e-8)
    # importances add up: after two tasks every L2 weight is 2
    for _ in range(2):
        algo.update()
    algo.end_task(1, None, make_task_data(1))
    assert all(torch.all(w == 2.0) for w in algo.plugin("l2").importance.values())


def test_no_penalty_on_first_task():
    algo = tiny(EWC, make_info(), steps_per_task=3)
    logs = run_task(algo, 0, make_task_data(0))
    assert all("penalty" not in log for log in logs)
    algo.begin_task(1, None, make_task_data(1))
    assert "penalty" in algo.update()


# -------------------------------------------------------------------------------------- PackNet
def test_packnet_freezes_previous_tasks_weights_and_actions():
    info = make_info(num_tasks=3)
    algo = tiny(PackNet, info, steps_per_task=40, retrain_fraction=0.25, batch_size=32)
    pk = algo.plugin("packnet")
    d0, d1 = make_task_data(0), make_task_data(1)
    logs = run_task(algo, 0, d0)
    assert [log["retraining"] for log in logs] == [0.0] * 30 + [1.0] * 10
    params = dict(algo.network.named_parameters())
    for n in pk.prunable:
        share = float((pk.owner[n] == 0).float().mean())
        assert share == pytest.approx(1 / 3, abs=0.02)
        assert torch.all(params[n][pk.owner[n] == -1] == 0)     # freed weights were zeroed
    before = {n: p.detach().clone() for n, p in params.items()}
    owner0 = {n: (pk.owner[n] == 0).clone() for n in pk.prunable}
    probe = d0.observations[:20]
    act0 = algo.act(probe, np.zeros(20, int))
    step = algo.optimizer.step
    masked = []

    def checked_step(*args, **kwargs):   # gradients never reach task 0's weights or the biases
        for n, p in algo.network.named_parameters():
            if n in pk.prunable:
                masked.append(bool(torch.all(p.grad[owner0[n]] == 0)))
            else:
                masked.append(p.grad is None or bool(torch.all(p.grad == 0)))
        return step(*args, **kwargs)

    algo.optimizer.step = checked_step
    logs = run_task(algo, 1, d1)
    assert len(masked) > 0 and all(masked)
    assert logs[-1]["retraining"] == 1.0
    changed = False
    for n, p in algo.network.named_parameters():
        if n in pk.prunable:
            assert torch.equal(p.detach()[owner0[n]], before[n][owner0[n]]), n
            changed |= not torch.equal(p.detach()[~owner0[n]], before[n][~owner0[n]])
        else:
            assert torch.equal(p.detach(), before[n]), n                # biases frozen after task 0
    assert changed, "task 1 trained nothing"
    np.testing.assert_array_equal(algo.act(probe, np.zeros(20, int)), act0)
    for n in pk.prunable:
        assert float((pk.owner[n] == 1).float().mean()) == pytest.approx(1 / 3, abs=0.02)
    # rows of different tasks in one call get their own task's network; a batch of another size may
    # round differently (vectorized float sums, e.g. AVX-512 on Intel), so these compare within 1e-6
    mixed_obs = np.concatenate([probe[:5], d1.observations[:5]])
    mixed = algo.act(mixed_obs, np.array([0] * 5 + [1] * 5))
    np.testing.assert_allclose(mixed[:5], act0[:5], rtol=0, atol=1e-6)
    np.testing.assert_allclose(mixed[5:], algo.act(d1.observations[:5], np.ones(5, int)), rtol=0, atol=1e-6)
    other = algo.act(probe[:5], np.ones(5, int))
    assert np.abs(other - act0[:5]).max() > 1e-3  # task 1's network is another function


def test_packnet_last_task_keeps_everything():
    info = make_info(num_tasks=2)
    algo = tiny(PackNet, info, steps_per_task=10, retrain_fraction=0.5)
    pk = algo.plugin("packnet")
    run_task(algo, 0, make_task_data(0))
    logs = run_task(algo, 1, make_task_data(1))
    assert all(log["retraining"] == 0.0 for log in logs)
    for n in pk.prunable:
        assert torch.all(pk.owner[n] >= 0)


# ---------------------------------------------------------------------------------------- A-GEM
def test_agem_projection_function():
    gen = torch.Generator().manual_seed(0)
    g_ref = torch.randn(50, generator=gen, dtype=torch.float64)
    g = -g_ref + 0.3 * torch.randn(50, generator=gen, dtype=torch.float64)   # conflicts
    assert torch.dot(g, g_ref) < 0
    out, projected = project_gradient(g, g_ref)
    assert projected
    assert float(torch.dot(out, g_ref)) >= -1e-9 * float(g_ref.norm() * g.norm())
    assert float(torch.dot(out, g_ref)) == pytest.approx(0.0, abs=1e-9)
    torch.testing.assert_close(out + (torch.dot(g, g_ref) / g_ref.dot(g_ref)) * g_ref, g)
    g2 = g_ref + 0.3 * torch.randn(50, generator=gen, dtype=torch.float64)    # agrees
    out2, projected2 = project_gradient(g2, g_ref)
    assert not projected2 and torch.equal(out2, g2)


def test_agem_learner_gradient_never_conflicts_with_memory():
    info = make_info(num_tasks=2)
    algo = tiny(AGEM, info, steps_per_task=20, memory_fraction=0.5, memory_batch_size=32)
    d0 = make_task_data(0, sign=1.0)
    run_task(algo, 0, d0)
    # half of the 6 episodes (50 steps each), whole episodes from task 0's data
    memory = algo.plugin("agem").memory
    assert memory.tasks == [0] and memory[0].num_episodes == 3 and memory.num_transitions == 150
    kept = memory[0].observations
    assert np.abs(kept[:, None, :] - d0.observations[None, :, :]).max(-1).min(1).max() == 0.0
    step = algo.optimizer.step
    seen = []

    def checked_step(*args, **kwargs):
        params = [p for p in algo.network.parameters() if p.grad is not None]
        g = torch.cat([p.grad.reshape(-1) for p in params])
        mb = algo.plugin("agem").last_memory_batch
        ref = algo.bc_loss(algo.network(algo.policy_input(mb.obs, mb.task)), mb)
        g_ref = torch.cat([x.reshape(-1) for x in torch.autograd.grad(ref, params)])
        seen.append(float(torch.dot(g, g_ref)) / float(g.norm() * g_ref.norm()))
        return step(*args, **kwargs)

    algo.optimizer.step = checked_step
    algo.begin_task(1, None, make_task_data(1, sign=-1.0))            # the opposite mapping
    logs = [algo.update() for _ in range(20)]
    assert len(seen) == 20 and min(seen) >= -1e-5
    assert sum(log["agem_projected"] for log in logs) >= 1            # conflicts happened and were removed
    assert any(log["agem_dot"] < 0 for log in logs)


def test_every_method_that_keeps_old_data_shares_one_memory_budget():
    """A-GEM and IL-rehearsal keep the same default fraction of each task's episodes (the paper's
    xi = 10%); methods that keep no data say 0, joint learners 1."""
    from corl_bench.rehearsal import MEMORY_FRACTION

    assert MEMORY_FRACTION == 0.1
    expected = {"agem": 0.1, "il-rehearsal": 0.1, "multitask": 1.0}
    info = make_info(num_tasks=2)
    for name in sorted(EXPECTED):
        algo = get_algorithm(name).build(info, get_algorithm(name).make_config("cpu"), seed=0)
        assert algo.kept_data_fraction == expected.get(name, 0.0), name
    agem = tiny(AGEM, info, memory_fraction=0.25)
    assert agem.kept_data_fraction == 0.25
    d = make_task_data(0, episodes=20)
    agem.begin_task(0, None, d)
    agem.end_task(0, None, d)
    assert agem.plugin("agem").memory.num_transitions == 5 * 50  # 25% of 20 episodes
    reh = tiny(ILRehearsal, info, rehearsal_fraction=0.25)
    reh.begin_task(0, None, d)
    reh.end_task(0, None, d)
    assert reh.plugin("rehearsal").buffer.num_transitions == agem.plugin("agem").memory.num_transitions


# ------------------------------------------------------------------------------------------ VCL
def test_vcl_kl_zero_when_posterior_equals_prior_and_closed_form():
    info = make_info()
    algo = tiny(VCL, info, steps_per_task=5)
    logs = run_task(algo, 0, make_task_data(0))
    assert all("penalty" not in log for log in logs)                 # no KL on the first task
    layer = algo.bayes_layers()[0]
    assert torch.all(layer.w_logvar != 0)
    assert float(algo.kl().detach()) > 0                                       # prior N(0, 1) != posterior
    algo.begin_task(1, None, make_task_data(1))
    assert float(algo.kl().detach()) == 0.0                                    # prior <- posterior
    with torch.no_grad():
        layer.w_mu.add_(0.1)
        layer.w_logvar.sub_(0.5)
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(layer.w_mu, (0.5 * layer.w_logvar).exp()),
        torch.distributions.Normal(layer.prior_w_mu, (0.5 * layer.prior_w_logvar).exp())).sum()
    got = gaussian_kl(layer.w_mu, layer.w_logvar, layer.prior_w_mu, layer.prior_w_logvar)
    assert float(got.detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    assert float(algo.kl().detach()) == pytest.approx(float(ref.detach()), rel=1e-5)
    assert algo.update()["penalty"] == pytest.approx(float(algo.kl_scale * ref.detach()), rel=1e-2)


def test_vcl_acts_with_posterior_mean_and_trains_with_samples():
    info = make_info()
    algo = tiny(VCL, info, steps_per_task=3)
    d = make_task_data(0)
    run_task(algo, 0, d)
    probe = d.observations[:8]
    a1, a2 = algo.act(probe, np.zeros(8, int)), algo.act(probe, np.zeros(8, int))
    np.testing.assert_array_equal(a1, a2)
    b = algo.make_batch(probe, d.actions[:8], 0)
    x = algo.policy_input(b.obs, b.task)
    with torch.no_grad():
        mean = algo.network(x)
        s1, s2 = algo.forward_train(x, b.task), algo.forward_train(x, b.task)
    assert not torch.equal(s1, s2) and not torch.equal(s1, mean)
    expect = np.clip(algo.normalizers.unnormalize_act(mean.numpy(), np.zeros(8, int)), -1, 1)
    np.testing.assert_allclose(a1, expect, rtol=1e-6, atol=1e-6)


# --------------------------------------------------------------------------------- IL-rehearsal
def test_il_rehearsal_draws_scheduled_batches_from_previous_tasks_only():
    info = make_info(num_tasks=3)
    algo = tiny(ILRehearsal, info, steps_per_task=12, rehearsal_every=2, rehearsal_fraction=0.34, batch_size=8)
    data = [make_task_data(k) for k in range(3)]

    def sources(batch):
        obs = batch.obs.numpy() * algo.normalizers.obs_std[batch.task.numpy()] \
            + algo.normalizers.obs_mean[batch.task.numpy()]
        return np.round(obs[:, 0] / 10.0).astype(int), obs

    for i in range(3):
        algo.begin_task(i, None, data[i])
        for s in range(algo.config.steps_per_task):
            log = algo.update()
            b = algo.last_batch
            marker, raw = sources(b)
            tasks = set(b.task.tolist())
            if i > 0 and (s + 1) % 2 == 0:
                k = int(log["rehearsal_task"])
                assert 0 <= k < i and tasks == {k}
                assert set(marker) == {k}                       # rows really are task k's data
                buf = algo.plugin("rehearsal").buffer[k].observations
                dist = np.abs(raw[:, None, :] - buf[None, :, :]).max(-1).min(1)
                assert dist.max() < 1e-4                        # ... and from its buffer
            else:
                assert log["rehearsal_task"] == -1.0 and tasks == {i} and set(marker) == {i}
        algo.end_task(i, None, data[i])
        assert algo.plugin("rehearsal").buffer[i].num_episodes == 3                 # ceil(0.34 * 6) episodes kept
    # both previous tasks get rehearsed during task 2
    algo2 = tiny(ILRehearsal, info, steps_per_task=40, rehearsal_every=2, batch_size=4)
    for i in range(2):
        run_task(algo2, i, data[i], steps=2)
    algo2.begin_task(2, None, data[2])
    chosen = [algo2.update()["rehearsal_task"] for _ in range(40)]
    assert set(chosen) == {-1.0, 0.0, 1.0}


# ------------------------------------------------------------------------------------- learning
def test_finetune_learns_a_simple_mapping():
    info = make_info(num_tasks=1)
    algo = tiny(BCLearner, info, steps_per_task=300, batch_size=32, lr=3e-3)
    d = make_task_data(0, episodes=10)
    logs = run_task(algo, 0, d)
    first = np.mean([log["loss"] for log in logs[:10]])
    last = np.mean([log["loss"] for log in logs[-10:]])
    assert last < 0.25 * first
    pred = algo.act(d.observations[:200], np.zeros(200, int))
    assert np.mean((pred - d.actions[:200]) ** 2) < 0.25 * np.mean((d.actions[:200] - d.actions.mean(0)) ** 2)


def test_multitask_samples_every_task_and_uses_the_condition():
    info = make_info(num_tasks=2)
    algo = tiny(get_algorithm("multitask").load(), info, steps_per_task=400, batch_size=64, lr=3e-3)
    assert algo.trains_jointly
    data = [make_task_data(0, sign=1.0), make_task_data(1, sign=-1.0)]   # opposite mappings
    for i in range(2):
        algo.begin_task(i, None, data[i])
    counts = np.zeros(2)
    for _ in range(400):
        algo.update()
        counts += np.bincount(algo.last_batch.task.numpy(), minlength=2)
    assert abs(counts[0] / counts.sum() - 0.5) < 0.05
    b = algo.last_batch
    torch.testing.assert_close(algo.policy_input(b.obs, b.task)[:, OBS:], algo.conditions[b.task])
    for i in range(2):   # per-task normalization hides the obs marker: only the condition tells them apart
        pred = algo.act(data[i].observations[:200], np.full(200, i))
        target = data[i].actions[:200]
        assert np.mean((pred - target) ** 2) < 0.2 * np.mean(target ** 2)


# ----------------------------------------------------------------------------------- checkpoints
def _assert_plain(x, path="state"):
    if isinstance(x, (torch.Tensor, np.ndarray, int, float, str, bool)) or x is None:
        return
    if isinstance(x, dict):
        for k, v in x.items():
            assert isinstance(k, (str, int)), f"{path}: key {k!r}"
            _assert_plain(v, f"{path}.{k}")
        return
    if isinstance(x, (list, tuple)):
        for j, v in enumerate(x):
            _assert_plain(v, f"{path}[{j}]")
        return
    raise AssertionError(f"{path} holds a {type(x).__name__}")


@pytest.mark.parametrize("order", ["begin_then_load", "load_then_begin"])
@pytest.mark.parametrize("name", NAMES)
def test_state_dict_round_trip_continues_identically(name, order, tmp_path):
    """A checkpoint taken mid-task resumes identically, whether the data is handed back by
    begin_task before load_state_dict (the harness's order) or after it."""
    spec = get_algorithm(name)
    cfg = dataclasses.replace(spec.make_config("smoke"), steps_per_task=8)
    info = make_info(num_tasks=3)
    data = [make_task_data(k) for k in range(3)]
    algo = spec.build(info, cfg, seed=0)
    if algo.trains_jointly:
        for i in range(3):
            algo.begin_task(i, None, data[i])
        for _ in range(5):
            algo.update()
        resume = [0, 1, 2]
    else:
        run_task(algo, 0, data[0])
        algo.begin_task(1, None, data[1])
        for _ in range(7):          # PackNet: past its prune step (0.8 * 8), mid retrain
            algo.update()
        resume = [1]
    state = algo.state_dict()
    _assert_plain(state)
    path = save_checkpoint(tmp_path / "ckpt.pt", {"algo": state})
    other = spec.build(info, cfg, seed=123)             # another seed: everything must come from the state
    if order == "begin_then_load":
        for i in resume:
            other.begin_task(i, None, data[i])
        other.load_state_dict(load_checkpoint(path)["algo"])
    else:
        other.load_state_dict(load_checkpoint(path)["algo"])
        for i in resume:
            other.begin_task(i, None, data[i])
    probe = np.concatenate([d.observations[:4] for d in data])
    ti = np.repeat(np.arange(3), 4)
    np.testing.assert_array_equal(other.act(probe, ti), algo.act(probe, ti))
    for _ in range(2):
        assert other.update() == algo.update()
    for (n, p), (_, q) in zip(algo.network.named_parameters(), other.network.named_parameters()):
        assert torch.equal(p, q), n
    if not algo.trains_jointly:
        algo.end_task(1, None, data[1])
        other.end_task(1, None, data[1])
        for o in (algo, other):
            o.begin_task(2, None, data[2])
        assert other.update() == algo.update()
    np.testing.assert_array_equal(other.act(probe, ti), algo.act(probe, ti))


def test_update_before_begin_task_after_resume_is_an_error():
    info = make_info()
    algo = tiny(BCLearner, info, steps_per_task=3)
    algo.begin_task(0, None, make_task_data(0))
    algo.update()
    other = tiny(BCLearner, info)
    other.load_state_dict(algo.state_dict())
    with pytest.raises(RuntimeError):
        other.update()


# ---------------------------------------------------------------------------------- composition
def test_plugins_compose_and_finetune_plus_a_method_is_that_method(tmp_path):
    """`ewc+agem` is the BC learner with both plugins (both penalty and projection act, both
    states are checkpointed); `finetune+ewc` trains bit for bit like `ewc`."""
    info = make_info(num_tasks=2)
    d0, d1 = make_task_data(0, episodes=6), make_task_data(1, episodes=6)

    def build(name, **kw):
        spec = get_algorithm(name)
        return spec.build(info, dataclasses.replace(spec.make_config("smoke"), steps_per_task=5, **kw), seed=4)

    plain, composed = build("ewc"), build("finetune+ewc")
    assert [p.name for p in composed.plugin_objects] == ["ewc"]
    for algo in (plain, composed):
        run_task(algo, 0, d0)
    assert run_task(plain, 1, d1) == run_task(composed, 1, d1)
    both = build("ewc+agem", reg_lambda=5.0, memory_batch_size=8)
    assert type(both.config).__name__ == "EwcAgemConfig" and both.kept_data_fraction == 0.1
    run_task(both, 0, d0)
    logs = run_task(both, 1, d1)
    assert all("penalty" in log and "agem_dot" in log for log in logs)
    state = save_checkpoint(tmp_path / "c.pt", {"algo": both.state_dict()})
    again = build("ewc+agem", reg_lambda=5.0, memory_batch_size=8)
    again.load_state_dict(load_checkpoint(state)["algo"])
    assert again.plugin("agem").memory.num_transitions == both.plugin("agem").memory.num_transitions > 0
    assert all(torch.equal(a, b) for a, b in zip(again.plugin("ewc").importance.values(),
                                                  both.plugin("ewc").importance.values()))
    assert "importance_samples" in get_algorithm("mas+il-rehearsal").make_config("cpu").__dataclass_fields__


@pytest.mark.parametrize("name, reason", [
    ("cod+il-rehearsal", "il-rehearsal does not fit the diffusion learner: the planner runs the rehearsal plugin"),
    ("cod-norehearsal+il-rehearsal", "il-rehearsal does not fit the diffusion learner: the planner runs the"),
    ("cod+packnet", "packnet does not fit the diffusion learner: its per-task weight views"),
    ("cod-multitask+ewc", "cod-multitask trains on every task at once"),
    ("mtdiff+ewc", "mtdiff trains on every task at once"),
    ("dd-norehearsal+agem", "dd-norehearsal changes the learner itself"),
    ("cod+finetune", "cod and finetune are two learners"),
    ("cod-lora+ewc", "cod-lora freezes the shared weights"),
    ("cod+cod-norehearsal", "cod and cod-norehearsal are two learners"),
    ("vcl+agem", "vcl changes the learner itself"),
    ("multitask+ewc", "multitask trains on every task at once"),
    ("l2+ewc", "l2 and ewc both have the setting 'reg_lambda'"),
    ("ewc+ewc", "ewc is named twice"),
    ("il-rehearsal+dgr", "il-rehearsal and dgr both choose the replayed rows"),
    ("dgr+tdgr", "dgr and tdgr both choose the replayed rows"),
    ("cod+cril", "cril does not fit the diffusion learner: it labels its generated states with the BC policy"),
    ("vcl+ewc", "vcl changes the learner itself"),
    ("ewc+", "an empty part"),
])
def test_invalid_compositions_are_refused_with_the_reason(name, reason):
    from corl_bench.algorithms import CompositionError

    with pytest.raises(CompositionError, match=reason):
        get_algorithm(name)


def test_an_unknown_part_suggests_names():
    from corl_bench.naming import UnknownNameError

    with pytest.raises(UnknownNameError, match="agem"):
        get_algorithm("ewc+agen")


def _before_the_skeleton(state: dict, extra: dict) -> dict:
    """`state` (today's layout) as the BC learner wrote it before the core's checkpoint skeleton:
    no format, the weights under `policy`, the noise generator under `torch_gen`, `extra` holding
    the plugins' or the subclass's state."""
    skeleton = ("format", "network", "generators", "plugins", "own", "data_low", "data_high")
    old = {k: v for k, v in state.items() if k not in skeleton}
    return {**old, "policy": state["network"], "torch_gen": state["generators"]["train_gen"], "extra": extra}


@pytest.mark.parametrize("layout", ["flat", "il-rehearsal key", "plugins"])
def test_a_checkpoint_from_before_plugins_still_loads(layout):
    """Checkpoints of the BC learner written before the core's skeleton load into today's:
    ewc/agem/il-rehearsal/packnet written before the plugins held the method's state flat in
    `extra`, il-rehearsal's written before its plugin was the shared rehearsal one kept it under
    "il-rehearsal", and later ones under "plugins"; all load into the plugin."""
    info = make_info(num_tasks=2)
    a = tiny(ILRehearsal, info, steps_per_task=3)
    run_task(a, 0, make_task_data(0))
    own = a.state_dict()["plugins"]["rehearsal"]
    extra = {"flat": own, "il-rehearsal key": {"plugins": {"il-rehearsal": own}},
             "plugins": {"plugins": {"rehearsal": own}}}[layout]
    state = _before_the_skeleton(a.state_dict(), extra)
    b = tiny(ILRehearsal, info, steps_per_task=3)
    b.load_state_dict(state)
    assert b.plugin("rehearsal").buffer.num_transitions == a.plugin("rehearsal").buffer.num_transitions > 0


def test_a_packnet_checkpoint_from_before_its_plugin_resumes_bit_for_bit():
    info = make_info(num_tasks=2)
    a = tiny(PackNet, info, steps_per_task=8, retrain_fraction=0.5)
    run_task(a, 0, make_task_data(0))
    a.begin_task(1, None, make_task_data(1))
    a.update()
    state = a.state_dict()
    state = _before_the_skeleton(state, state["plugins"]["packnet"])  # the masks, flat, as PackNet's learner kept them
    b = tiny(PackNet, info, steps_per_task=8, retrain_fraction=0.5)
    b.begin_task(1, None, make_task_data(1))
    b.load_state_dict(state)
    assert all(torch.equal(b.plugin("packnet").owner[n], o) for n, o in a.plugin("packnet").owner.items())
    assert [a.update() for _ in range(3)] == [b.update() for _ in range(3)]


def test_a_vcl_checkpoint_from_before_the_skeleton_resumes_bit_for_bit():
    """VCL kept its own state (the KL scale) in `extra`; it is the model's own state now."""
    info = make_info(num_tasks=2)
    a = tiny(VCL, info, steps_per_task=4)
    run_task(a, 0, make_task_data(0))
    a.begin_task(1, None, make_task_data(1))
    a.update()
    state = _before_the_skeleton(a.state_dict(), a.state_dict()["own"])
    assert state["extra"]["kl_scale"] > 0
    b = tiny(VCL, info, steps_per_task=4, seed=9)
    b.begin_task(1, None, make_task_data(1))
    b.load_state_dict(state)
    assert b.kl_scale == a.kl_scale and [a.update() for _ in range(2)] == [b.update() for _ in range(2)]


def test_task_io_checks_observations_and_clips_actions():
    from corl_bench.data.dataset import GaussianNormalizer
    from corl_bench.learner import TaskIO

    info = make_info(num_tasks=2)
    io = TaskIO(info)
    o, a = info.obs_dim, info.act_dim
    io.fit(1, GaussianNormalizer(np.zeros(o, np.float32), np.ones(o, np.float32), np.full(a, 0.5, np.float32),
                                 np.full(a, 2.0, np.float32)))
    obs, ti = io.observations(np.zeros((3, o)), 1)
    assert obs.dtype == np.float32 and ti.tolist() == [1, 1, 1]  # one index is every row's
    with pytest.raises(IndexError, match="task_index outside"):
        io.observations(np.zeros((2, o)), [0, 2])
    with pytest.raises(ValueError, match="act expects observations"):
        io.observations(np.zeros((2, o + 1)), [0, 1])
    with pytest.raises(ValueError, match="2 entries for 3 observations"):
        io.observations(np.zeros((3, o)), [0, 1])
    act = io.actions(np.array([[0.0] * a, [10.0] * a], np.float32), np.array([1, 1]))
    np.testing.assert_array_equal(act[0], np.clip(np.full(a, 0.5), info.action_low, info.action_high))
    np.testing.assert_array_equal(act[1], np.asarray(info.action_high, np.float32))


def test_task_book_is_one_resume_protocol_for_both_orders():
    """`TaskBook`: a begin of a new task resets the counters; after `load_state_dict` the tasks in
    progress await their data (update refused) and their begin only re-attaches it; data handed in
    before the load (the harness's order) is kept; a joint book holds every begun task."""
    from corl_bench.learner import TaskBook

    d0, d1 = make_task_data(0), make_task_data(1)
    a = TaskBook(joint=False)
    assert a.begin(0, d0) and a.active == [0]
    a.step()
    a.end(0)
    assert a.begin(1, d1) and (a.task, a.step_in_task, a.total_steps, a.active) == (1, 0, 1, [1])
    a.step()
    state = a.state_dict()
    reverse = TaskBook(joint=False)
    reverse.load_state_dict(state)
    assert reverse.awaiting == {1}
    with pytest.raises(RuntimeError, match="before begin_task"):
        reverse.check_ready()
    assert reverse.begin(1, d1) is False and reverse.data[1] is d1 and reverse.step_in_task == 1
    reverse.check_ready()
    harness = TaskBook(joint=False)
    assert harness.begin(1, d1)
    harness.load_state_dict(state)
    assert harness.data == {1: d1} and not harness.awaiting and harness.total_steps == 2
    joint = TaskBook(joint=True)
    assert joint.begin(0, d0) and joint.begin(1, d1) and sorted(joint.data) == [0, 1]


@pytest.mark.parametrize("name, bad, match", [
    ("packnet", {"retrain_fraction": 1.5}, "retrain_fraction"),
    ("packnet+ewc", {"retrain_fraction": 1.5}, "retrain_fraction"),
    ("cod+agem", {"memory_fraction": 0.0}, "memory_fraction"),
    ("l2+il-rehearsal", {"rehearsal_every": 0}, "upsilon"),
    ("cod+ewc", {"fisher": "nope"}, "fisher"),
    ("cod+ewc", {"sampler": "x"}, "sampler"),
    ("ewc+agem", {"batch_size": 0}, "batch_size"),
])
def test_a_composed_config_is_checked_by_every_part(name, bad, match):
    """`--set` on a composition is refused where the part owning the field would refuse it alone."""
    cfg = get_algorithm(name).make_config("smoke")
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(cfg, **bad)


# ------------------------------------------------------------------------------ plugins as entries
def test_plugins_are_registry_entries_with_no_learner_class_of_their_own():
    """Each method is a `corl_bench.plugins` entry whose config holds only its own fields; named
    alone it is the BC learner running it (one composed class, the same at each lookup)."""
    from corl_bench.algorithms import get_plugin, list_plugins
    from corl_bench.learner import Plugin

    bc_fields = {f.name for f in dataclasses.fields(BCConfig)}
    for name in {"l2", "ewc", "mas", "packnet", "agem", "il-rehearsal", "dgr", "tdgr", "cril"}:
        assert name in list_plugins()
        plugin = get_plugin(name).load()
        assert issubclass(plugin, Plugin) and get_plugin(name).alone_on() == "finetune"
        own = {f.name for f in dataclasses.fields(plugin.Config)}
        assert own and not own & bc_fields, (name, own & bc_fields)   # never the learner's fields
        cls = get_algorithm(name).load()
        assert cls.__bases__ == (BCLearner,) and cls.plugins == (plugin,) and get_algorithm(name).load() is cls
        assert own | bc_fields == {f.name for f in dataclasses.fields(cls.Config)}


def test_a_plugin_registered_in_process_runs_alone_and_composes(monkeypatch):
    """`register_plugin` adds a method at run time: it runs on its learner, composes, and its
    config holds its one field beside the learner's."""
    from corl_bench import algorithms as registry
    from corl_bench.config import doc_field
    from corl_bench.learner import Plugin

    @dataclasses.dataclass(frozen=True)
    class ScaleConfig:
        scale: float = doc_field(0.5, "a made-up setting")

    class Shrink(Plugin):
        """Pulls every weight towards zero (a test plugin)."""

        name = "shrink"
        Config = ScaleConfig
        learner = "finetune"

        def penalty(self):
            return self.config.scale * sum((p ** 2).sum() for p in self.learner.network.parameters())

    monkeypatch.setattr(registry, "_PLUGINS", dict(registry._PLUGINS))
    registry.register_plugin("shrink", Shrink)
    with pytest.raises(ValueError, match="already registered"):
        registry.register_plugin("shrink", Shrink)
    with pytest.raises(ValueError, match="as an algorithm"):
        registry.register_plugin("finetune", Shrink)
    assert "shrink" in list_algorithms() and get_algorithm("shrink").make_config("smoke").scale == 0.5
    algo = tiny(get_algorithm("shrink+agem").load(), make_info(2), steps_per_task=2)
    assert [p.name for p in algo.plugin_objects] == ["shrink", "agem"]
    assert all("penalty" in log for log in run_task(algo, 0, make_task_data(0)))


def test_preset_values_for_fields_a_part_does_not_own_are_refused_not_dropped():
    """One core function merges every model's presets: a plugin's preset naming a field it does
    not own is refused with its name, on either learner (it was dropped on BC and a TypeError on
    the planner)."""
    from corl_bench.learner import merge_presets
    from corl_bench_baselines.regularizers import L2Config, L2Plugin

    class Sloppy(L2Plugin):
        @classmethod
        def preset_overrides(cls):
            return {"smoke": {"importance_samples": 8}}

    composed = get_algorithm("l2").load()
    with pytest.raises(ValueError, match="Sloppy.preset_overrides sets .'importance_samples'. in preset 'smoke'"):
        merge_presets(composed.Config, BCLearner.learner_presets(), [Sloppy])
    with pytest.raises(ValueError, match="not fields of"):
        merge_presets(composed.Config, {"smoke": {"no_such_field": 1}}, [])
    assert merge_presets(composed.Config, BCLearner.learner_presets(), [L2Plugin])["smoke"].reg_lambda == \
        L2Config().reg_lambda


def test_a_refusal_lists_what_composes_from_the_registry():
    """The learners and plugins a refusal names are read from the registry (packnet included),
    with the models a plugin is limited to."""
    from corl_bench.algorithms import CompositionError, list_plugins

    with pytest.raises(CompositionError) as err:
        get_algorithm("vcl+ewc")
    text = str(err.value)
    assert "finetune (bc)" in text and "cod (diffusion)" in text and "packnet (bc only)" in text
    assert all(p in text for p in list_plugins()) and "vcl (" not in text and "multitask (" not in text
