"""The documented Python API: docs/harness.md's "From Python" block runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import corl_bench
from corl_bench.collect import collect_dataset

DOC = Path(__file__).resolve().parents[1] / "docs" / "harness.md"


def _block() -> str:
    text = DOC.read_text()
    m = re.search(r"<!-- tested: tests/test_api.py runs this block -->\n```python\n(.*?)```", text, re.S)
    assert m, "docs/harness.md lost its tested Python block"
    return m.group(1)


def test_the_documented_python_example_runs(tmp_path, monkeypatch, capsys, isolated_cache):
    for t in ("push-v3", "window-close-v3"):
        collect_dataset(t, "expert", episodes=3, progress=False)  # into this test's own cache
    monkeypatch.chdir(tmp_path)
    exec(compile(_block(), str(DOC), "exec"), {})  # noqa: S102 - the documentation's own example
    out = capsys.readouterr().out
    assert out.count("finetune ") >= 2 and "il-rehearsal 1 " in out and "| il-rehearsal | 2 |" in out
    run_dir = tmp_path / "runs" / "api" / "push-v3+window-close-v3" / "finetune" / "smoke-seed1"
    assert (run_dir / "metrics.json").exists()


def test_run_experiment_checks_inputs_before_writing(tmp_path):
    with pytest.raises(corl_bench.MissingDatasetsError, match="corl-collect --stream cw10"):
        corl_bench.run_experiment("finetune", "cw10", out=str(tmp_path / "o"))
    with pytest.raises(TypeError, match="unknown RunConfig field"):
        corl_bench.plan("finetune", "cw10", stepz=3)
    with pytest.raises(Exception, match="codd"):
        corl_bench.plan("codd", "cw10")
    assert not (tmp_path / "o").exists()


def test_plan_is_the_command_lines_expansion(isolated_cache):
    collect_dataset("push-v3", "expert", episodes=2, progress=False)
    configs = corl_bench.plan("finetune", "push-v3", seeds=[0, 2], preset="smoke", sweep={"lr": [1e-3, 1e-4]},
                              overrides={"batch_size": 16})
    assert [c.run_dir().as_posix() for c in configs] == [
        "runs/push-v3/finetune/lr0.001/smoke-seed0", "runs/push-v3/finetune/lr0.001/smoke-seed2",
        "runs/push-v3/finetune/lr0.0001/smoke-seed0", "runs/push-v3/finetune/lr0.0001/smoke-seed2"]
    assert configs[0].overrides == ("batch_size=16", "lr=0.001")
