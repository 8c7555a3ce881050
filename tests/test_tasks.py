"""Task registry and environments: every task builds, steps, has the right dims; determinism."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import corl_bench
from corl_bench.naming import UnknownNameError
from corl_bench.tasks import get_task, list_tasks

ALL = list_tasks()


def test_registry_counts_and_conditions():
    assert len(list_tasks("metaworld")) == 50
    assert len(list_tasks("ant-dir")) == 40
    assert list_tasks("cheetah-dir") == ["cheetah-dir-forward", "cheetah-dir-backward"]
    conds = {}
    for name in ALL:
        t = corl_bench.get_task(name)
        assert t.metric == ("success" if t.suite == "metaworld" else "return")
        conds.setdefault(t.suite, []).append(t.condition)
    for suite, rows in conds.items():
        assert len(set(rows)) == len(rows), f"{suite} has repeated condition vectors"
    mw = np.array(conds["metaworld"])
    assert mw.shape == (50, 50) and np.array_equal(mw, np.eye(50))
    ant = corl_bench.get_task("ant-dir-10")
    assert math.isclose(math.degrees(math.atan2(ant.condition[1], ant.condition[0])) % 360, 311.1, abs_tol=0.1)


def test_alias_resolves_and_warns_once():
    from corl_bench import tasks

    tasks._ALIAS_NOTED.discard("push-wall-v1")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert corl_bench.get_task("push-wall-v1").name == "push-wall-v3"
        assert corl_bench.get_task("push-wall-v1").name == "push-wall-v3"
    assert sum("resolves to 'push-wall-v3'" in str(x.message) for x in w) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert corl_bench.get_task("push-wall-v2").name == "push-wall-v3"
        assert corl_bench.get_task("push-wall").name == "push-wall-v3"


def test_unknown_name_suggests():
    with pytest.raises(UnknownNameError, match="push-wall-v3"):
        corl_bench.get_task("push-wal-v3")
    with pytest.raises(UnknownNameError, match="Did you mean"):
        corl_bench.get_task("ant-dir-999")


@pytest.mark.parametrize("name", ALL)
def test_every_task_builds_steps_and_has_dims(name):
    task = corl_bench.get_task(name)
    env = task.make_env(seed=0)
    obs, info = env.reset()
    assert obs.shape == (task.obs_dim,) and obs.dtype == np.float32
    assert env.action_space.shape == (task.act_dim,)
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, task.act_dim).astype(np.float32))
        assert obs.shape == (task.obs_dim,) and np.isfinite(r)
    if task.suite == "metaworld":
        assert info["success"] in (0.0, 1.0)
    env.close()


def _rollout(task, seed, steps=200):
    env = task.make_env(seed=seed)
    rng = np.random.default_rng(1)
    traj = []
    for _ep in range(2):
        obs, _ = env.reset()
        traj.append(obs)
        for _ in range(steps):
            obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, task.act_dim).astype(np.float32))
            traj.append(np.append(obs, r))
            if term or trunc:
                break
    return traj


@pytest.mark.parametrize("name", ["push-wall-v3", "ant-dir-10", "cheetah-dir-backward"])
def test_same_seed_same_trajectory(name):
    task = corl_bench.get_task(name)
    a, b = _rollout(task, 7), _rollout(task, 7)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    c = _rollout(task, 8)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_episode_limit_and_goal_from_seed():
    task = corl_bench.get_task("reach-v3")
    env = task.make_env(seed=0)
    env.reset()
    n = 0
    while True:
        _, _, term, trunc, _ = env.step(np.zeros(4, np.float32))
        n += 1
        if term or trunc:
            break
    assert n == 200 and trunc
    with pytest.raises(RuntimeError):
        env.step(np.zeros(4, np.float32))
    o1, _ = env.reset(seed=123)
    o2, _ = task.make_env(seed=0).reset(seed=123)
    assert np.array_equal(o1, o2)  # the episode is a function of its seed
    goals = {tuple(env.reset(seed=s)[0][-3:]) for s in range(6)}
    assert len(goals) > 1  # different episode seeds give different goals


def test_locomotion_reward_matches_direction():
    fwd, bwd = corl_bench.get_task("cheetah-dir-forward"), corl_bench.get_task("cheetah-dir-backward")
    ef, eb = fwd.make_env(seed=0), bwd.make_env(seed=0)
    ef.reset(seed=5)
    eb.reset(seed=5)
    a = np.full(6, 0.3, np.float32)
    _, rf, *_, info_f = ef.step(a)
    _, rb, *_, info_b = eb.step(a)
    assert np.isclose(rf, info_f["x_velocity"] + info_f["reward_ctrl"])
    assert np.isclose(rb, -info_b["x_velocity"] + info_b["reward_ctrl"])
    ant = corl_bench.get_task("ant-dir-25")
    e = ant.make_env(seed=0)
    e.reset(seed=1)
    _, r, *_, info = e.step(np.zeros(8, np.float32))
    g = ant.param["goal"]
    expect = (info["x_velocity"] * math.cos(g) + info["y_velocity"] * math.sin(g) + info["reward_survive"]
              + info["reward_ctrl"] + info["reward_contact"])
    assert np.isclose(r, expect)


@pytest.mark.parametrize("name", ["pick-place-v3", "push-back-v3", "shelf-place-v3", "stick-pull-v3", "push-wall-v3"])
def test_fast_contact_check_equals_metaworlds_own(name):
    """The vectorized `touching_object` gives Meta-World's answer at every step of a scripted
    episode that grasps, and the episode (observations, rewards, success) is bit-identical with
    Meta-World's own loop over contacts."""
    from corl_bench.collect.policies import PolicySpec, make_policy
    from corl_bench.suites.metaworld import touching_object_fast

    task = corl_bench.get_task(name)

    def rollout(fast: bool):
        env = task.make_env(seed=3)
        mw = env.unwrapped_metaworld
        if not fast:
            del mw.touching_object  # back to the class's method
        policy = make_policy(PolicySpec("scripted", task.name), -np.ones(task.act_dim), np.ones(task.act_dim))
        policy.reset(np.random.default_rng(0))
        obs, _ = env.reset(seed=11)
        rows, agree, touched = [obs], [], 0
        for _ in range(task.max_episode_steps):
            gid = mw._get_id_main_object() if hasattr(mw, "_get_id_main_object") else None
            if gid is not None:
                slow = type(mw).touching_object(mw, gid)
                agree.append(slow == touching_object_fast(mw, gid))
                touched += bool(slow)
            obs, r, term, trunc, info = env.step(policy.act(obs))
            rows.append(np.concatenate([obs, [r, info["success"]]]))
            if term or trunc:
                break
        env.close()
        return np.concatenate(rows[1:]), agree, touched

    fast_rows, agree, touched = rollout(True)
    slow_rows, _, _ = rollout(False)
    assert agree and all(agree)
    assert touched > 0, "the episode never touched the object: the check was not exercised"
    np.testing.assert_array_equal(fast_rows, slow_rows)




def _pendulum_suite():
    import gymnasium as gym

    from corl_bench.suites import Suite, TaskSpec
    from corl_bench.suites.base import SeededEpisodes

    class PendulumEnv(SeededEpisodes):
        def __init__(self, task, seed):
            super().__init__(task, seed)
            self._env = gym.make("Pendulum-v1", g=task.param["g"], max_episode_steps=None,
                                 disable_env_checker=True).unwrapped
            self.action_space, self.observation_space = self._env.action_space, self._env.observation_space

        def reset(self, *, seed=None, options=None):
            obs, info = self._env.reset(seed=self.next_seed(seed))
            return obs.astype(np.float32), dict(info, episode_seed=self.current_seed)

        def step(self, action):
            obs, r, term, _tr, info = self._env.step(np.asarray(action, np.float32))
            self.t += 1
            return obs.astype(np.float32), float(r), bool(term), self.t >= self.max_episode_steps, dict(info)

    class PendulumGravity(Suite):
        name, metric = "pendulum-gravity", "return"

        def tasks(self):
            return [TaskSpec(f"pendulum-g{g}", self.name, 3, 1, (g / 10,), "return", max_episode_steps=20,
                             params=(("g", float(g)),)) for g in (5, 10)]

        def make_env(self, task, seed):
            return PendulumEnv(task, seed)

    return PendulumGravity()


def test_a_new_suite_is_one_module(tmp_path, monkeypatch):
    """Registering one `Suite` makes its tasks known everywhere: the registry, envs, collection,
    loading and streams."""
    from corl_bench import suites
    from corl_bench.collect import collect_dataset
    from corl_bench.data.loaders import load_dataset

    monkeypatch.setattr(suites, "_SUITES", dict(suites._SUITES))  # leave the real registry as it was
    suites.register_suite(_pendulum_suite())
    assert list_tasks("pendulum-gravity") == ["pendulum-g5", "pendulum-g10"]
    env = corl_bench.get_task("pendulum-g10").make_env(seed=3)
    o1, _ = env.reset()
    o2, _ = corl_bench.get_task("pendulum-g10").make_env(seed=3).reset()
    assert np.array_equal(o1, o2)  # seeded per episode like every suite
    path = collect_dataset("pendulum-g5", "random", episodes=3, root=tmp_path, progress=False)
    ds = load_dataset("pendulum-g5", "random", root=tmp_path)
    assert path.exists() and len(ds) == 60 and ds.actions.shape == (60, 1) and ds.num_episodes == 3
    stream = corl_bench.make_stream("pendulum-g5,pendulum-g10", root=tmp_path, quality="random")
    assert [e.task.name for e in stream] == ["pendulum-g5", "pendulum-g10"]
    with pytest.raises(UnknownNameError, match="pendulum-gravity"):
        list_tasks("pendulum-gravit")
    suites.register_suite(_pendulum_suite(), replace=True)
    with pytest.raises(ValueError, match="already registered"):
        suites.register_suite(_pendulum_suite())


def test_suggestions_rank_the_nearest_spelling_first():
    """A typo one edit away is suggested first, ahead of names difflib scores the same
    ('ant-dir-1O': ant-dir-10, not ant-dir-41), and case does not hide a match."""
    from corl_bench.naming import close_matches, edit_distance

    assert edit_distance("ant-dir-1O", "ant-dir-10") == 1 and edit_distance("kitten", "sitting") == 3
    with pytest.raises(UnknownNameError, match=r"Did you mean: ant-dir-10,"):
        get_task("ant-dir-1O")
    assert close_matches("Hammer-V3", ["hammer-v3", "hamper-v3"])[0] == "hammer-v3"
