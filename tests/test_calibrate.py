"""benchmarks/calibrate_cod.py: the data's own policy is evaluated on the planner's evaluation episodes."""

from __future__ import annotations

import helpers
import numpy as np
import pytest

from corl_bench.harness.evaluation import EVAL_SEED_BASE, BatchedEvaluator
from corl_bench.tasks import get_task


def test_the_scripted_expert_runs_the_evaluators_own_episodes():
    """ExpertActor through the evaluator succeeds exactly where the scripted expert, rolled out by
    hand on the same seeds, does (push-back's expert fails on some episodes, so both outcomes occur)."""
    cal = helpers.benchmark("calibrate_cod")
    scripted = helpers.benchmark("scripted_success")
    task = get_task("push-back-v3")
    ev = BatchedEvaluator([task], 6, run_seed=0, env_workers=0)
    got = ev.evaluate(cal.ExpertActor(task)).successes[0]
    ev.close()
    env = task.make_env(seed=EVAL_SEED_BASE)
    by_hand = [scripted.first_success(env, cal.ExpertActor(task).policy, s) is not None for s in ev.seeds[0]]
    assert list(got) == by_hand


def test_paired_counts_each_episode_once():
    cal = helpers.benchmark("calibrate_cod")
    out = cal.paired(np.array([1, 1, 0, 0, 1], bool), np.array([1, 0, 1, 0, 1], bool))
    assert out == {"expert_success": 0.6, "both": 2, "planner_only": 1, "expert_only": 1, "neither": 1}


def test_expert_noise_compares_the_noisy_expert_with_itself_on_the_same_episodes():
    records = helpers.benchmark("expert_noise").main(["--episodes", "3", "--run-seeds", "0", "--noise", "0.05"])
    assert [r["noise_std"] for r in records] == [0.0, 0.05]
    clean = records[0]
    assert clean["success"] == clean["expert_success"] and clean["planner_only"] == clean["expert_only"] == 0
    assert sum(records[1][k] for k in ("both", "planner_only", "expert_only", "neither")) == 3


def test_expert_noise_refuses_a_task_without_a_scripted_expert_in_one_line():
    with pytest.raises(SystemExit, match="no scripted expert"):
        helpers.benchmark("expert_noise").main(["--task", "ant-dir-10"])


def test_medium_behaviour_rates_follow_their_episodes():
    """benchmarks/medium_behaviour.py: the mean per-step rate of the collector's per-episode rule,
    and each evaluator row perturbed at its own episode's rate (rows are a subset of the slots)."""
    mb = helpers.benchmark("medium_behaviour")
    u = (np.arange(200_000) + 0.5) / 200_000
    for s in (0.25, 0.5, 0.75, 1.0):
        assert mb.mean_rate(s) == pytest.approx(np.minimum(1, 2 * s * u).mean(), abs=1e-4)
    task = get_task("push-back-v3")
    actor = mb.PerturbedExpert(task, "metaworld", 1.0, per_episode=False, seed=0)
    actor.reset_episodes(np.ones(4, bool))
    actor.rates[:] = [0.0, 1.0, 0.0, 1.0]
    env = task.make_env(seed=EVAL_SEED_BASE)
    obs = np.stack([env.reset(seed=s)[0] for s in range(2)])
    expert = actor.expert.act(obs, np.zeros(2, np.int64))
    got = actor.act_episodes(obs, np.zeros(2, np.int64), np.array([0, 2]))  # two rate-0 episodes
    np.testing.assert_array_equal(got, expert)
    got = actor.act_episodes(obs, np.zeros(2, np.int64), np.array([1, 3]))  # two rate-1 episodes
    assert not np.allclose(got, expert)
