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
