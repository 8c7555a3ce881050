"""Re-evaluation: a finished run's task-boundary checkpoints evaluated again with settings training
never reads changed (`corl-run --reevaluate`)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from helpers import collect_expert, one_line

from corl_bench import results as res
from corl_bench.harness.checkpoint import CheckpointError
from corl_bench.harness.cli import main as run_main
from corl_bench.harness.identity import IdentityMismatch
from corl_bench.harness.runner import RunConfig, reevaluate, reevaluation_config, run
from corl_bench.naming import UnknownNameError

STREAM = "push-v3,window-close-v3"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collect_expert(STREAM, tmp_path_factory.mktemp("reevaldata"), episodes=3)


@pytest.fixture(scope="module")
def finished(data, tmp_path_factory):
    """A finished deterministic run (finetune) and a finished sampling planner run (cod), smoke budget."""
    out = tmp_path_factory.mktemp("reevalruns")
    base = dict(stream=STREAM, preset="smoke", steps_per_task=6, eval_episodes=2, data_root=str(data), out=str(out))
    ft = run(RunConfig(algo="finetune", **base), progress=False)
    cod = run(RunConfig(algo="cod", **base), progress=False)
    return ft, cod


def _matrix(d):
    return res.read_run(d).matrix


def test_deterministic_learner_reevaluated_unchanged_gives_its_numbers(finished, tmp_path):
    ft, _ = finished
    d = reevaluate(ft, out=tmp_path, progress=False)
    assert d == tmp_path / "push-v3+window-close-v3" / "finetune" / "reevaluated" / "smoke-seed0"
    np.testing.assert_array_equal(_matrix(d), _matrix(ft))
    src, new = res.read_run(ft), res.read_run(d)
    np.testing.assert_array_equal(src.start, new.start)
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["reevaluated_from"]["run"] == "push-v3+window-close-v3/finetune/smoke-seed0"
    assert cfg["reevaluated_from"]["identity"] == json.loads((ft / "config.json").read_text())["identity"]["hash"]
    # the rows carry the source's global steps
    assert [int(s) for s in res.read_run(d).matrix_table["step"]] == [int(s) for s in src.matrix_table["step"]]
    assert reevaluate(ft, out=tmp_path, progress=False) == d  # finished: left as it is


def test_sampler_setting_changes_in_its_own_folder(finished, tmp_path):
    _, cod = finished
    d = reevaluate(cod, ["temperature=0"], eval_episodes=3, out=tmp_path, progress=False)
    assert d.parent.name == "temperature0-eval_episodes3"
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["algo_config"]["temperature"] == 0.0 and cfg["eval_episodes"] == 3
    assert "temperature=0" in cfg["run_config"]["overrides"]
    m = json.loads((d / "metrics.json").read_text())
    assert 0.0 <= m["performance"] <= 1.0
    from corl_bench.results.aggregate import group_runs

    labels = sorted(g.label for g in group_runs([res.read_run(cod), res.read_run(d)]))
    assert labels == ["cod (2 episodes, defaults)", "cod (3 episodes, temperature=0, re-evaluated)"]
    # p_i(start) for i > 0 comes from task i-1's checkpoint, whose sampler state it continues
    src_start = res.read_run(cod).start
    same = reevaluate(cod, out=tmp_path / "same", progress=False)
    np.testing.assert_array_equal(res.read_run(same).start, src_start)


def test_a_field_training_reads_is_refused(finished):
    _, cod = finished
    with pytest.raises(ValueError, match="read in training") as e:
        reevaluation_config(cod, ["lr=0.1"])
    assert "temperature" in str(e.value)
    with pytest.raises(UnknownNameError, match="Did you mean: temperature"):  # a typo gets the close match
        reevaluation_config(cod, ["temperatur=0"])


def test_unfinished_run_is_refused(data, tmp_path):
    cfg = RunConfig(algo="finetune", stream=STREAM, preset="smoke", steps_per_task=6, eval_episodes=1,
                    data_root=str(data), out=str(tmp_path), stop_after_steps=8)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    with pytest.raises(ValueError, match="corl-run --resume"):
        reevaluation_config(cfg.run_dir())


def test_damaged_or_foreign_task_checkpoint_is_not_used(finished, tmp_path):
    ft, cod = finished
    src = tmp_path / "src" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    shutil.copytree(ft, src)
    ck = src / "checkpoints" / "task01.pt"
    ck.write_bytes(ck.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(CheckpointError, match="task01.pt is damaged"):
        reevaluate(src, out=tmp_path / "o1", progress=False)
    # another run's checkpoint (with its own marker entry) under this run's name: its identity differs
    other = tmp_path / "src2" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    shutil.copytree(ft, other)
    shutil.copy(cod / "checkpoints" / "task00.pt", other / "checkpoints" / "task00.pt")
    marker = json.loads((other / "checkpoints" / "latest.json").read_text())
    marker["tasks"]["task00.pt"] = json.loads((cod / "checkpoints" / "latest.json").read_text())["tasks"]["task00.pt"]
    (other / "checkpoints" / "latest.json").write_text(json.dumps(marker))
    with pytest.raises(IdentityMismatch, match="another run"):
        reevaluate(other, out=tmp_path / "o2", progress=False)


def test_cli(finished, tmp_path, capsys):
    _, cod = finished
    assert run_main(["--reevaluate", str(cod), "--set", "temperature=0.5", "--out", str(tmp_path / "o"),
                     "--publish", str(tmp_path / "pub"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "re-evaluating" in out and "published" in out
    assert (tmp_path / "pub" / "push-v3+window-close-v3" / "cod" / "temperature0.5" / "smoke-seed0"
            / "metrics.json").exists()
    assert run_main(["--reevaluate", str(cod), "--set", "lr=1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert one_line(err) and "read in training" in err
    assert run_main(["--reevaluate", str(cod), "--seeds", "3"]) == 2
    assert "--seeds cannot go with it" in capsys.readouterr().err
    assert run_main(["--reevaluate", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert one_line(err) and "holds no run" in err
