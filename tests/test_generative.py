"""Tests of the generative-replay baselines DGR, t-DGR and CRIL (`corl_bench_baselines.generative`).

What could break and what catches it: a generator that does not learn the state distribution
(mean, spread, correlation of the generated states against the data's), a t-DGR generator that
ignores its timestep condition (samples at timestep t against the data at t and at a distant
timestep), a CRIL dynamics model that does not learn (held-out transitions against a constant
predictor), replay drawn from the current or a future task or at the wrong ratio, labels not
produced by the learner as it was at the end of the previous task, rollouts that leave the
data's range, and a checkpoint round trip that does not continue identically.
Data are synthetic `OfflineDataset`s built here from numpy arrays; networks are tiny.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import stream_info

from corl_bench.algorithms import StreamInfo, get_algorithm
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.checkpoint import load_checkpoint, save_checkpoint
from corl_bench_baselines.bc import BCLearner
from corl_bench_baselines.generative import CRILPlugin, DGRPlugin, TDGRPlugin

# the registry's learners: the BC learner with each plugin (no learner class of their own)
DGR, TDGR, CRIL = (get_algorithm(name).load() for name in ("dgr", "tdgr", "cril"))

OBS, ACT = 3, 2
# a generator small and fast enough to learn a 3-d distribution in a few hundred steps on a busy CPU
FAST_GEN = dict(gen_dim=32, gen_dim_mults=(1,), gen_batch_size=64, gen_lr=1e-3, gen_diffusion_steps=20,
                gen_sampling_steps=10, gen_ema_start=100, gen_ema_decay=0.98)


def make_info(num_tasks: int = 3) -> StreamInfo:
    return stream_info(num_tasks, OBS, ACT)


def dataset(obs: np.ndarray, act: np.ndarray, length: int, final_obs: np.ndarray | None = None) -> OfflineDataset:
    n = len(obs)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    episodes = None
    if final_obs is not None:
        episodes = {"start": np.arange(0, n, length), "length": np.full(n // length, length),
                    "final_observations": final_obs}
    return OfflineDataset({"observations": obs.astype(np.float32), "actions": act.astype(np.float32),
                           "rewards": np.zeros(n, np.float32), "timeouts": timeouts}, episodes)


def task_data(k: int, episodes: int = 6, length: int = 20) -> OfflineDataset:
    """Task k: states around 3 k, actions a fixed smooth function of the state."""
    rng = np.random.default_rng(10 + k)
    obs = rng.normal(size=(episodes * length, OBS)) + 3.0 * k
    return dataset(obs, np.tanh(obs[:, :ACT] - 3.0 * k), length)


def skewed_data(seed: int = 0, episodes: int = 20, length: int = 20) -> OfflineDataset:
    """dim 0 exponential (skewed: its mean is far from the middle of its range), dim 1 = 2 dim 0 +
    noise (correlated), dim 2 Gaussian."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    x = rng.exponential(1.0, n)
    obs = np.stack([x + 2.0, 2.0 * x + 0.1 * rng.normal(size=n), 5.0 + 0.5 * rng.normal(size=n)], 1)
    return dataset(obs, np.tanh(obs[:, :ACT] - 2.0), length)


def timed_data(seed: int = 0, episodes: int = 20, length: int = 20) -> OfflineDataset:
    """The state depends on the trajectory timestep t: dim 0 = t / 4, dim 1 = cos(t / 3), plus noise."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    t = np.tile(np.arange(length), episodes)
    obs = np.stack([t / 4 + 0.1 * rng.normal(size=n), np.cos(t / 3) + 0.1 * rng.normal(size=n),
                    rng.normal(size=n)], 1)
    return dataset(obs, np.tanh(obs[:, :ACT]), length)


def smoke(cls, info: StreamInfo, seed: int = 0, **overrides):
    return cls(info, dataclasses.replace(cls.presets()["smoke"], **overrides), seed=seed)


def rp(algo):
    """The generative-replay plugin the learner runs (its generator, pools and models)."""
    (plugin,) = algo.plugin_objects
    return plugin


def train(algo, i: int, data: OfflineDataset, steps: int, end: bool = True) -> list[dict[str, float]]:
    algo.begin_task(i, None, data)
    logs = [algo.update() for _ in range(steps)]
    if end:
        algo.end_task(i, None, data)
    return logs


# ------------------------------------------------------------------------------------- registry
def test_registry_entries_presets_and_paper_ratios():
    for cls, plugin in ((DGR, DGRPlugin), (TDGR, TDGRPlugin), (CRIL, CRILPlugin)):
        assert issubclass(cls, BCLearner) and cls.plugins == (plugin,)   # the BC learner running the plugin
        assert get_algorithm(plugin.name).load() is cls                   # made once, the same each lookup
        presets = cls.presets()
        assert {"smoke", "cpu", "paper"} <= set(presets)
        assert all(isinstance(p, cls.Config) for p in presets.values())
        assert presets["smoke"].steps_per_task < presets["cpu"].steps_per_task < presets["paper"].steps_per_task
    assert DGR.Config().replay_ratio == 0.85 and not DGR.Config().time_conditioned
    assert TDGR.Config().replay_ratio == 0.9 and TDGR.Config().time_conditioned
    assert CRIL.Config().replay_ratio == 0.85 and CRIL.Config().rollout_horizon == 200
    assert CRIL.presets()["cpu"].rollout_horizon < 200 and CRIL.presets()["smoke"].rollout_horizon < 200
    with pytest.raises(ValueError):
        DGR.Config(replay_ratio=1.0)


# ------------------------------------------------------------------------------------ generators
def test_dgr_generated_states_match_the_data_distribution():
    data = skewed_data()
    algo = smoke(DGR, make_info(2), gen_horizon=2, **FAST_GEN)
    train(algo, 0, data, steps=400, end=False)
    gen = rp(algo).generate_states(0, 256).reshape(-1, OBS)
    obs = data.observations
    lo, hi = obs.min(0), obs.max(0)
    assert np.all(gen >= lo - 1e-4) and np.all(gen <= hi + 1e-4)
    # the range holds because the generator learned it, not because the clipping did the work
    at_bounds = np.isclose(gen, lo, atol=1e-4) | np.isclose(gen, hi, atol=1e-4)
    assert at_bounds.mean() < 0.05
    z = np.abs(gen.mean(0) - obs.mean(0)) / obs.std(0)
    assert np.all(z < 0.25), z  # the middle of dim 0's range is ~2.7 std above its mean
    assert np.all(np.abs(gen.std(0) / obs.std(0) - 1) < 0.35)
    assert np.corrcoef(gen[:, 0], gen[:, 1])[0, 1] > 0.9


def test_tdgr_samples_at_a_timestep_match_the_data_at_that_timestep():
    data = timed_data()
    algo = smoke(TDGR, make_info(2), gen_horizon=2, time_embed_dim=16, **FAST_GEN)
    train(algo, 0, data, steps=400, end=False)
    obs, ts = data.observations, data.timesteps
    h = rp(algo).gen_horizon

    def data_mean(t0: int) -> np.ndarray:  # mean window of the data starting at timestep t0
        return np.stack([obs[ts == t0 + k].mean(0) for k in range(h)])[:, :2]

    for near, far in [(2, 14), (14, 2), (6, 11)]:
        gen = rp(algo).generate_states(0, 128, np.full(128, near)).mean(0)[:, :2]
        err_near = np.abs(gen - data_mean(near)).mean()
        err_far = np.abs(gen - data_mean(far)).mean()
        assert err_near < 0.25 * err_far, (near, far, err_near, err_far)
    with pytest.raises(ValueError):
        rp(algo).generate_states(0, 4)  # a time-conditioned generator needs the timestep


# ---------------------------------------------------------------------------------------- replay
@pytest.mark.parametrize("cls", [DGR, TDGR, CRIL])
def test_replay_is_drawn_only_for_previous_tasks_at_the_configured_ratio(cls):
    info = make_info(3)
    algo = smoke(cls, info)
    c = algo.config
    n_rep = round(c.replay_ratio * c.batch_size)
    n_gen_rep = round(c.replay_ratio * c.gen_batch_size)
    algo.begin_task(0, None, task_data(0))
    for _ in range(3):
        assert algo.replay_rows() == 0
        logs = algo.update()
        assert logs["replay_rows"] == 0
        assert np.all(algo.last_batch.task.numpy() == 0) and np.all(rp(algo).last_gen_batch_tasks == 0)
    algo.end_task(0, None, task_data(0))
    assert set(rp(algo).replay_task.tolist()) == {0} and set(rp(algo).gen_pool_task.tolist()) == {0}
    seen = set()
    for i in (1, 2):
        algo.begin_task(i, None, task_data(i))
        for _ in range(6):
            logs = algo.update()
            tasks = algo.last_batch.task.numpy()
            assert len(tasks) == c.batch_size and logs["replay_rows"] == n_rep
            assert np.all(tasks[: c.batch_size - n_rep] == i)       # the current task's rows
            assert np.all(tasks[c.batch_size - n_rep:] < i)         # replay: previous tasks only
            gen_tasks = rp(algo).last_gen_batch_tasks
            assert np.sum(gen_tasks < i) == n_gen_rep and np.all(gen_tasks <= i)
            if cls is CRIL:  # the dynamics model's batches too
                dyn_tasks = rp(algo).last_dyn_batch_tasks
                assert np.sum(dyn_tasks < i) == round(c.replay_ratio * c.dyn_batch_size) and np.all(dyn_tasks <= i)
            if i == 2:
                seen |= set(tasks[tasks < i].tolist())
        algo.end_task(i, None, task_data(i))
        assert set(rp(algo).replay_task.tolist()) == set(range(i + 1))  # the pool for the next task
    assert seen == {0, 1}
    if cls is CRIL:
        assert len(rp(algo).replay_next) == len(rp(algo).replay_task)  # the dynamics replay: (s, a, s') of the pool


def test_dgr_pool_labels_are_the_learners_at_the_end_of_the_task_and_stay_frozen():
    algo = smoke(TDGR, make_info(3))
    c = algo.config
    train(algo, 0, task_data(0), steps=5)
    assert rp(algo).gen_pool.shape == (c.pool_windows_per_task, c.gen_horizon, OBS)
    assert len(rp(algo).replay_obs) == c.pool_windows_per_task * c.gen_horizon
    labels = rp(algo).label(rp(algo).replay_obs, 0)
    assert np.array_equal(rp(algo).replay_act, labels)
    # t-DGR's windows start at timesteps spread over the whole episode (length 20, horizon 4)
    assert rp(algo).gen_pool_time.min() == 0 and rp(algo).gen_pool_time.max() == 20 - c.gen_horizon
    pool = (rp(algo).replay_obs.copy(), rp(algo).replay_act.copy())
    train(algo, 1, task_data(1), steps=10, end=False)
    assert np.array_equal(rp(algo).replay_obs, pool[0]) and np.array_equal(rp(algo).replay_act, pool[1])
    assert not np.allclose(rp(algo).label(pool[0], 0), pool[1])  # the learner moved on; the labels did not


# ------------------------------------------------------------------------------------------ CRIL
def linear_system(seed: int, episodes: int, length: int = 20) -> OfflineDataset:
    """s' = A s + B a + small noise, random actions; final observations stored."""
    rng = np.random.default_rng(seed)
    a_mat = np.array([[0.9, 0.1, 0.0], [-0.1, 0.9, 0.0], [0.0, 0.0, 0.8]])
    b_mat = np.array([[0.5, 0.0], [0.0, 0.5], [0.3, -0.3]])
    obs, act, finals = [], [], []
    for _ in range(episodes):
        s = rng.normal(size=OBS)
        for _ in range(length):
            a = rng.uniform(-1, 1, size=ACT)
            obs.append(s)
            act.append(a)
            s = a_mat @ s + b_mat @ a + 0.01 * rng.normal(size=OBS)
        finals.append(s)
    return dataset(np.array(obs), np.array(act), length, np.array(finals, np.float32))


def test_cril_dynamics_model_predicts_held_out_transitions_better_than_a_constant():
    train_data, held_out = linear_system(0, episodes=20), linear_system(1, episodes=5)
    algo = smoke(CRIL, make_info(2), dyn_hidden_sizes=(64, 64), dyn_batch_size=64, dyn_lr=3e-3)
    algo.begin_task(0, None, train_data)
    for _ in range(600):
        rp(algo).dynamics_step()  # the dynamics part of every update()
    q = held_out.qlearning_dataset()
    pred = rp(algo).predict_next(q["observations"], q["actions"], 0)
    mse_model = np.mean((pred - q["next_observations"]) ** 2)
    constant = train_data.qlearning_dataset()["next_observations"].mean(0)
    mse_constant = np.mean((constant - q["next_observations"]) ** 2)
    assert mse_model < 0.01 * mse_constant, (mse_model, mse_constant)  # untrained (identity + noise): ~0.2


def test_cril_rollouts_fill_the_pools_consistently_and_stay_in_range():
    algo = smoke(CRIL, make_info(3))
    c = algo.config
    data = linear_system(0, episodes=6)
    train(algo, 0, data, steps=5)
    per_task = c.rollouts_per_task * c.rollout_horizon
    assert len(rp(algo).replay_obs) == per_task and len(rp(algo).replay_next) == per_task
    assert rp(algo).gen_pool.shape == (c.rollouts_per_task, 1, OBS)
    s = rp(algo).replay_obs.reshape(c.rollouts_per_task, c.rollout_horizon, OBS)
    nxt = rp(algo).replay_next.reshape(c.rollouts_per_task, c.rollout_horizon, OBS)
    assert np.array_equal(s[:, 1:], nxt[:, :-1])          # each rollout is one chain of the dynamics model
    assert np.array_equal(s[:, 0], rp(algo).gen_pool[:, 0])   # ... from the generated start states
    g = rp(algo)
    assert np.allclose(g.replay_act, g.label(g.replay_obs, 0), atol=1e-6)  # the learner's actions
    assert np.all(g.replay_obs >= g.state_low[0] - 1e-5) and np.all(g.replay_obs <= g.state_high[0] + 1e-5)
    train(algo, 1, linear_system(1, episodes=6), steps=3)
    assert len(g.replay_obs) == 2 * per_task and np.array_equal(np.bincount(g.replay_task), [per_task] * 2)


# ----------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("cls", [DGR, TDGR, CRIL])
def test_state_dict_round_trip_continues_identically(cls, tmp_path):
    info = make_info(3)
    obs = np.random.default_rng(5).normal(size=(6, OBS)).astype(np.float32) + 3.0
    tasks = np.array([0, 1, 2, 0, 1, 2])
    a = smoke(cls, info, seed=3)
    train(a, 0, task_data(0), steps=4)
    train(a, 1, task_data(1), steps=3, end=False)
    path = save_checkpoint(tmp_path / "algo.pt", {"algo": a.state_dict()})
    b = smoke(cls, info, seed=99)  # another seed: everything must come from the checkpoint
    b.begin_task(1, None, task_data(1))
    b.load_state_dict(load_checkpoint(path)["algo"])
    r = smoke(cls, info, seed=98)  # the other order: load first, then hand the data back
    r.load_state_dict(load_checkpoint(path)["algo"])
    r.begin_task(1, None, task_data(1))
    assert np.array_equal(a.act(obs, tasks), b.act(obs, tasks))
    assert np.array_equal(a.act(obs, tasks), r.act(obs, tasks))
    for _ in range(3):
        la = a.update()
        assert la == b.update() == r.update()
    a.end_task(1, None, task_data(1))
    b.end_task(1, None, task_data(1))
    assert np.array_equal(rp(a).replay_obs, rp(b).replay_obs) and np.array_equal(rp(a).replay_act, rp(b).replay_act)
    assert np.array_equal(a.act(obs, tasks), b.act(obs, tasks))
    c = smoke(cls, info, seed=3)
    train(c, 0, task_data(0), steps=4)
    train(c, 1, task_data(1), steps=6)
    assert np.array_equal(rp(a).replay_obs, rp(c).replay_obs)  # and the resumed run is the unbroken one


def test_a_generative_replay_composes_with_a_regularizer():
    """`dgr+ewc`: the BC learner runs both plugins; the generator trains after every step (its
    loss in the logs), EWC's penalty joins once task 0 is consolidated, both states are saved."""
    info = make_info(2)
    spec = get_algorithm("dgr+ewc")
    algo = spec.build(info, dataclasses.replace(spec.make_config("smoke"), importance_samples=16), seed=0)
    assert [p.name for p in algo.plugin_objects] == ["dgr", "ewc"]
    train(algo, 0, task_data(0), steps=3)
    logs = train(algo, 1, task_data(1), steps=3, end=False)
    assert all("gen_loss" in lg and "penalty" in lg and lg["replay_rows"] > 0 for lg in logs)
    assert set(algo.state_dict()["plugins"]) == {"dgr", "ewc"}
    assert algo.num_parameters() > sum(p.numel() for p in algo.network.parameters())  # the generator counts
