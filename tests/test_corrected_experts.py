"""The corrected scripted experts: they succeed where Meta-World's fail, and collection records them."""

from __future__ import annotations

import shlex

import numpy as np
import pytest

from corl_bench.collect import collect_dataset
from corl_bench.collect.cli import build_parser
from corl_bench.collect.cli import main as collect_main
from corl_bench.collect.policies import PolicySpec, ScriptedPolicy, make_policy, scripted_policy_name
from corl_bench.collect.rollout import run_episode
from corl_bench.data.format import read_dataset
from corl_bench.envs import episode_seed
from corl_bench.naming import UnknownNameError
from corl_bench.suites.metaworld_experts import CORRECTED_EXPERTS
from corl_bench.tasks import get_task


def _successes(task: str, expert: str, episodes: int) -> list[bool]:
    """Success within 200 steps of episodes 0.. of seed 0, rolled out as the collector does."""
    spec = get_task(task)
    env, policy = spec.make_env(0), ScriptedPolicy(spec, expert)
    out = [run_episode(env, policy, episode_seed(0, k)).succeeded for k in range(episodes)]
    env.close()
    return out


@pytest.mark.parametrize("task", sorted(CORRECTED_EXPERTS))
def test_corrected_expert_succeeds_where_metaworlds_fails(task):
    """On the same 12 episodes the corrected expert succeeds in all (100 of 100 measured per task in
    the benchmark) and never does worse than Meta-World's own on an episode."""
    ours, theirs = _successes(task, "corrected", 12), _successes(task, "metaworld", 12)
    assert all(ours), (task, ours)
    assert sum(theirs) <= sum(ours)


def test_stick_pull_steers_the_handle_to_far_goals():
    """Episode 13 of seed 0 puts the goal beyond the thermos's slide (x 0.445): Meta-World's expert
    stops the handle 5 cm from the goal, outside the success radius; the corrected one succeeds."""
    spec = get_task("stick-pull-v3")
    env = spec.make_env(0)
    mw = run_episode(env, ScriptedPolicy(spec, "metaworld"), episode_seed(0, 13))
    ours = run_episode(env, ScriptedPolicy(spec, "corrected"), episode_seed(0, 13))
    env.close()
    assert not mw.succeeded and ours.succeeded


def test_corrected_is_metaworlds_expert_elsewhere_and_names_its_class():
    assert scripted_policy_name("push-back-v3", "corrected") == "corl_bench.suites.metaworld_experts.PushBackExpert"
    assert scripted_policy_name("push-back-v3").startswith("metaworld.policies.")
    assert scripted_policy_name("reach-v3", "corrected") == scripted_policy_name("reach-v3")
    with pytest.raises(UnknownNameError, match="corrected"):
        scripted_policy_name("push-back-v3", "corected")
    spec = PolicySpec("scripted", "push-back-v3", expert="corrected")
    assert spec.describe()["source"].endswith("PushBackExpert")
    pol = make_policy(spec, -np.ones(4), np.ones(4))
    obs = get_task("push-back-v3").make_env(0).reset(seed=episode_seed(0, 0))[0]
    a = pol.act(obs)
    assert a.shape == (4,) and np.all(np.abs(a) <= 1.0)


def test_collection_records_the_corrected_expert(tmp_path, capsys):
    """The dataset's command, settings and policy source name the corrected expert; its command
    parses back to the same choice (so `corl-data reproduce` re-collects it); Meta-World's default
    collection keeps its settings as before (no new key), so older cards still compare equal."""
    path = collect_dataset("push-back-v3", "expert", episodes=3, chunk_size=3, scripted_expert="corrected",
                           progress=False, root=tmp_path / "c")
    ds = read_dataset(path)
    assert ds.episode_index["success"].all()
    assert ds.metadata["settings"]["scripted_expert"] == "corrected"
    assert ds.metadata["policy"]["source"].endswith("PushBackExpert")
    args = build_parser().parse_args(shlex.split(ds.metadata["command"])[1:])
    assert args.scripted_expert == "corrected"
    plain = read_dataset(collect_dataset("push-back-v3", "expert", episodes=3, chunk_size=3, progress=False,
                                         root=tmp_path / "m"))
    assert "scripted_expert" not in plain.metadata["settings"] and "--scripted-expert" not in plain.metadata["command"]
    assert not np.array_equal(plain.actions, ds.actions)
    # the choice applies to scripted experts only: one line, nothing written
    assert collect_main(["--env", "ant-dir-10", "--quality", "expert", "--scripted-expert", "corrected",
                         "--no-progress", "--out", str(tmp_path / "x")]) == 1
    assert "--scripted-expert chooses the scripted expert" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_corrected_expert_card_reproduces(tmp_path, capsys):
    """`corl-data reproduce` re-runs the card's recorded command, `--scripted-expert corrected`
    included, and gets the card's sha256 back."""
    from corl_bench.data.cards import write_cards
    from corl_bench.data_cli import main as data_main

    root = tmp_path / "datasets"
    path = collect_dataset("push-back-v3", "expert", episodes=2, chunk_size=2, scripted_expert="corrected",
                           root=root, progress=False)
    write_cards([path], tmp_path / "cards")
    assert data_main(["reproduce", "push-back-v3", "expert", "--cards", str(tmp_path / "cards"),
                      "--root", str(root)]) == 0
    assert "match: push-back-v3/expert re-collects to its card's bytes" in capsys.readouterr().out
