"""Tests of the diffusion planners DD-w/o rehearsal and MTDiff (`cod.planners`).

What could break and what catches it: a Decision Diffuser that still diffuses actions or is not
conditioned on the return-to-go (network widths, the training batch's states and conditions read
back against the data), an inverse dynamics model that does not recover held-out actions, rehearsal
sneaking into DD-w/o rehearsal, MTDiff prompts that are not segments of the task's best episodes or
not attached to the right rows, a planner that reads the task vector instead of the prompt (or
ignores the prompt), a joint training that does not learn both tasks, and checkpoint round trips
that do not continue identically. Synthetic `OfflineDataset`s, tiny networks.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from helpers import stream_info

from cod.planners import DecisionDiffuser, DecisionDiffuserConfig, MTDiff, MTDiffConfig
from cod.variants import CoDMultitask
from corl_bench.algorithms import StreamInfo, get_algorithm
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.checkpoint import load_checkpoint, save_checkpoint

OBS, ACT = 3, 2
B_MAT = np.array([[0.5, 0.0], [0.0, 0.5], [0.3, -0.3]])


def make_info(num_tasks: int = 2, conditions: np.ndarray | None = None) -> StreamInfo:
    return stream_info(num_tasks, OBS, ACT, conditions=conditions)


def dataset(obs, act, rewards, length: int) -> OfflineDataset:
    n = len(obs)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1::length] = True
    return OfflineDataset({"observations": np.asarray(obs, np.float32), "actions": np.asarray(act, np.float32),
                           "rewards": np.asarray(rewards, np.float32), "timeouts": timeouts})


def linear_system(seed: int, episodes: int, length: int = 20, shift: float = 0.0) -> OfflineDataset:
    """s' = 0.9 s + B a + small noise, actions uniform in [-1, 1]; reward 1 per step."""
    rng = np.random.default_rng(seed)
    obs, act = [], []
    for _ in range(episodes):
        s = rng.normal(size=OBS) + shift
        for _ in range(length):
            a = rng.uniform(-1, 1, size=ACT)
            obs.append(s)
            act.append(a)
            s = 0.9 * (s - shift) + shift + B_MAT @ a + 0.01 * rng.normal(size=OBS)
    return dataset(obs, act, np.ones(len(obs)), length)


def encoded(episodes: int = 6, length: int = 12, seed: int = 0) -> OfflineDataset:
    """obs = (episode, timestep, noise); episode e earns reward e + 1 per step (later ones are better)."""
    rng = np.random.default_rng(seed)
    e = np.repeat(np.arange(episodes), length)
    t = np.tile(np.arange(length), episodes)
    obs = np.stack([e, t, rng.normal(size=len(e))], 1)
    return dataset(obs, rng.uniform(-1, 1, size=(len(e), ACT)), e + 1.0, length)


def smoke(cls, info: StreamInfo, seed: int = 0, **overrides):
    return cls(info, dataclasses.replace(cls.presets()["smoke"], **overrides), seed=seed)


# ------------------------------------------------------------------------------------- registry
def test_registry_presets_and_configs():
    assert get_algorithm("dd-norehearsal").load() is DecisionDiffuser
    assert get_algorithm("mtdiff").load() is MTDiff
    for cls, cfg_cls in ((DecisionDiffuser, DecisionDiffuserConfig), (MTDiff, MTDiffConfig)):
        presets = cls.presets()
        assert {"smoke", "cpu", "paper"} <= set(presets) and all(isinstance(p, cfg_cls) for p in presets.values())
        assert presets["smoke"].steps_per_task < presets["cpu"].steps_per_task < presets["paper"].steps_per_task
        assert presets["smoke"].sampling_steps <= 2
    assert all(not p.rehearsal and p.condition == "return" for p in DecisionDiffuser.presets().values())
    assert issubclass(MTDiff, CoDMultitask) and not any(f.name == "multitask" for f in dataclasses.fields(MTDiffConfig))
    with pytest.raises(ValueError):
        smoke(DecisionDiffuser, make_info(), condition="task")
    with pytest.raises(ValueError, match="prompt_segments"):
        smoke(MTDiff, make_info(), prompt_segments=0)
    assert smoke(MTDiff, make_info()).trains_jointly and not smoke(DecisionDiffuser, make_info()).trains_jointly


# ---------------------------------------------------------------------------- Decision Diffuser
def test_dd_diffuses_states_only_conditioned_on_the_return_to_go():
    dd = smoke(DecisionDiffuser, make_info())
    assert dd.network.transition_dim == OBS and dd.network.cond_dim == 1
    assert dd.diffusion.obs_dim == OBS and dd.diffusion.act_dim == 0
    length = 12
    data = encoded(length=length)
    dd.begin_task(0, None, data)
    full, cond, tasks = dd.training_batch(0, dd.data[0])
    x0 = dd.diffused(full)
    assert full.shape[-1] == OBS + ACT and torch.equal(x0, full[..., :OBS])
    assert x0.shape == (dd.config.batch_size, dd.config.horizon, OBS) and np.all(tasks == 0)
    raw = x0[:, 0].numpy() * dd.normalizers.obs_std[0] + dd.normalizers.obs_mean[0]
    episode, t0 = np.rint(raw[:, 0]), np.rint(raw[:, 1])
    rtg = (episode + 1) * (length - t0)             # reward e + 1 per step to the end of the episode
    scale = 6 * length                              # the largest |return-to-go| of the data
    assert np.allclose(cond.numpy()[:, 0], rtg / scale, atol=1e-5)
    plan_first = torch.from_numpy(dd.normalizers.normalize_obs(data.observations[:4], np.zeros(4, np.int64)))
    plan = dd.ema_diffusion.sample(plan_first, dd.eval_condition(np.zeros(4, np.int64)), dd.config.horizon,
                                   dd.sample_gen, steps=1)
    assert plan.shape == (4, dd.config.horizon, OBS) and torch.allclose(plan[:, 0], plan_first)


def test_dd_inverse_dynamics_recovers_held_out_actions():
    dd = smoke(DecisionDiffuser, make_info(), inv_hidden_sizes=(64, 64), inv_lr=3e-3)
    dd.begin_task(0, None, linear_system(0, episodes=20))
    logs = [dd.update() for _ in range(300)]
    assert logs[-1]["inv_loss"] < 0.2 * logs[0]["inv_loss"]
    assert logs[-1]["loss"] == pytest.approx(logs[-1]["diffusion_loss"] + logs[-1]["inv_loss"])
    q = linear_system(1, episodes=5).qlearning_dataset()
    ti = np.zeros(len(q["observations"]), np.int64)
    s = torch.from_numpy(dd.normalizers.normalize_obs(q["observations"], ti))
    s_next = torch.from_numpy(dd.normalizers.normalize_obs(q["next_observations"], ti))
    pred = dd.normalizers.unnormalize_act(dd.predict_actions_normalized(s, s_next).numpy(), ti)
    rmse = np.sqrt(np.mean((pred - q["actions"]) ** 2, axis=0))
    assert np.all(rmse < 0.25 * q["actions"].std(0)), rmse


def test_dd_norehearsal_trains_tasks_in_turn_without_rehearsal():
    dd = smoke(DecisionDiffuser, make_info())
    for i in range(2):
        data = linear_system(i, episodes=4, shift=3.0 * i)
        dd.begin_task(i, None, data)
        logs = [dd.update() for _ in range(4)]
        assert all(x["rehearsal"] == 0.0 and x["batch_task"] == i for x in logs)
        dd.end_task(i, None, data)
        assert dd.rehearsal is None and dd.kept_data_fraction == 0.0
    obs = np.random.default_rng(0).normal(size=(4, OBS)).astype(np.float32)
    act = dd.act(obs, np.array([0, 1, 0, 1]))
    assert act.shape == (4, ACT) and np.all(np.abs(act) <= 1.0)


# ---------------------------------------------------------------------------------------- MTDiff
def test_mtdiff_prompts_are_segments_of_the_best_episodes_and_follow_each_row():
    mt = smoke(MTDiff, make_info(), prompt_segments=2, prompt_length=3, prompts_per_task=4, prompt_episodes=2)
    c = mt.config
    data = [encoded(seed=0), encoded(seed=1)]
    for i in range(2):
        mt.begin_task(i, None, data[i])
    d = OBS + ACT
    assert mt.prompt_dim == c.prompt_segments * c.prompt_length * d and mt.network.cond_dim == mt.prompt_dim + 1
    for i in range(2):
        seg = mt.prompts[i].reshape(c.prompts_per_task * c.prompt_segments, c.prompt_length, d)
        obs = seg[..., :OBS] * mt.normalizers.obs_std[i] + mt.normalizers.obs_mean[i]
        episode, t = np.rint(obs[..., 0]), np.rint(obs[..., 1])
        assert set(episode.ravel().tolist()) <= {4.0, 5.0}           # the two highest-return episodes
        assert np.all(episode == episode[:, :1]) and np.all(np.diff(t, axis=1) == 1)  # consecutive steps
        rows = (episode * 12 + t).astype(int)                        # back to dataset rows
        assert np.allclose(obs[..., 2], data[i].observations[rows, 2], atol=1e-5)
    assert not np.allclose(mt.prompts[0], mt.prompts[1])
    x0, cond, tasks = mt.training_batch(-1, None)
    assert set(tasks.tolist()) == {0, 1}
    for row in range(len(tasks)):
        p = cond[row, : mt.prompt_dim].numpy()
        assert np.any(np.all(np.isclose(mt.prompts[tasks[row]], p), axis=1))  # one of its own task's prompts
    assert torch.all(cond[:, -1] > 0) and torch.all(cond[:, -1] <= 1)      # the scaled return-to-go


def test_mtdiff_task_reaches_the_planner_only_through_its_prompt_and_normalizer():
    """Distinct condition vectors are ignored: give task 1 task 0's prompt, normalizer, return
    scale and data range and it plans exactly as task 0 (same sampling noise); change its prompt
    and the plan changes."""
    mt = smoke(MTDiff, make_info())
    data = [linear_system(0, episodes=4), linear_system(1, episodes=4, shift=3.0)]
    for i in range(2):
        mt.begin_task(i, None, data[i])
    for _ in range(3):
        mt.update()
    obs = np.random.default_rng(9).normal(size=(8, OBS)).astype(np.float32)
    zeros, ones = np.zeros(8, np.int64), np.ones(8, np.int64)
    gen_state = mt.sample_gen.get_state()

    def plan(tasks: np.ndarray) -> np.ndarray:
        mt.sample_gen.set_state(gen_state)
        return mt.act(obs, tasks)

    a0 = plan(zeros)
    assert not np.allclose(plan(ones), a0)
    for arr in (mt.prompts, mt.normalizers.obs_mean, mt.normalizers.obs_std, mt.normalizers.act_mean,
                mt.normalizers.act_std, mt.return_scale, mt.return_best, mt.io.data_low, mt.io.data_high):
        arr[1] = arr[0]
    assert np.array_equal(plan(ones), a0)
    mt.prompts[1] += 1.0
    assert not np.allclose(plan(ones), a0)


def test_mtdiff_learns_every_task_at_once():
    """Two tasks with the same states and opposite actions, trained jointly: each task's plans act
    like its own data."""
    mt = smoke(MTDiff, make_info(), lr=1e-3, ema_start=0, ema_every=1, ema_decay=0.9)
    rng = np.random.default_rng(0)
    for i, sign in enumerate((1.0, -1.0)):
        n = 200
        act = sign * 0.5 + 0.05 * rng.normal(size=(n, ACT))
        mt.begin_task(i, None, dataset(rng.normal(size=(n, OBS)), act, np.ones(n), 20))
    logs = [mt.update() for _ in range(300)]
    assert {x["batch_task"] for x in logs} == {-1.0}   # every batch mixes the tasks
    obs = np.random.default_rng(9).normal(size=(64, OBS)).astype(np.float32)
    a0, a1 = mt.act(obs, np.zeros(64, np.int64)), mt.act(obs, np.ones(64, np.int64))
    assert np.all(np.abs(a0.mean(0) - 0.5) < 0.15) and np.all(np.abs(a1.mean(0) + 0.5) < 0.15)
    assert np.all(a0.std(0) < 0.2) and np.all(a1.std(0) < 0.2)


# ----------------------------------------------------------------------------------- checkpoints
def test_dd_state_dict_round_trip_continues_identically(tmp_path):
    info = make_info()
    obs = np.random.default_rng(5).normal(size=(4, OBS)).astype(np.float32)
    tasks = np.array([0, 1, 0, 1])
    data = [linear_system(0, episodes=4), linear_system(1, episodes=4, shift=3.0)]
    a = smoke(DecisionDiffuser, info, seed=3)
    a.begin_task(0, None, data[0])
    for _ in range(3):
        a.update()
    a.end_task(0, None, data[0])
    a.begin_task(1, None, data[1])
    a.update()
    path = save_checkpoint(tmp_path / "dd.pt", {"algo": a.state_dict()})
    b = smoke(DecisionDiffuser, info, seed=99)
    b.begin_task(1, None, data[1])
    b.load_state_dict(load_checkpoint(path)["algo"])
    c = smoke(DecisionDiffuser, info, seed=98)   # the other order: load first, then hand the data back
    c.load_state_dict(load_checkpoint(path)["algo"])
    c.begin_task(1, None, data[1])
    for _ in range(2):  # act draws sampling noise: every copy must draw the same
        planned = a.act(obs, tasks)
        assert np.array_equal(planned, b.act(obs, tasks)) and np.array_equal(planned, c.act(obs, tasks))
        la = a.update()
        assert la == b.update() == c.update()
    for other in (b, c):
        for pa, pb in zip(a.inverse_dynamics.parameters(), other.inverse_dynamics.parameters(), strict=True):
            assert torch.equal(pa, pb)


def test_mtdiff_state_dict_round_trip_continues_identically(tmp_path):
    info = make_info()
    obs = np.random.default_rng(5).normal(size=(4, OBS)).astype(np.float32)
    tasks = np.array([0, 1, 0, 1])
    data = [encoded(seed=0), encoded(seed=1)]
    a = smoke(MTDiff, info, seed=3)
    for i in range(2):
        a.begin_task(i, None, data[i])
    for _ in range(3):
        a.update()
    path = save_checkpoint(tmp_path / "mt.pt", {"algo": a.state_dict()})
    b = smoke(MTDiff, info, seed=99)   # other seed, other prompts: all must come from the checkpoint
    for i in range(2):
        b.begin_task(i, None, data[i])
    assert not np.array_equal(a.prompts, b.prompts)
    b.load_state_dict(load_checkpoint(path)["algo"])
    assert np.array_equal(a.prompts, b.prompts)
    c = smoke(MTDiff, info, seed=98)   # the other order: load first, then hand the data back
    c.load_state_dict(load_checkpoint(path)["algo"])
    for i in range(2):
        c.begin_task(i, None, data[i])
    assert np.array_equal(a.prompts, c.prompts)
    for _ in range(2):  # act draws sampling noise: every copy must draw the same
        planned = a.act(obs, tasks)
        assert np.array_equal(planned, b.act(obs, tasks)) and np.array_equal(planned, c.act(obs, tasks))
        la = a.update()
        assert la == b.update() == c.update()
