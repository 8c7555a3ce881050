"""docs/examples/: every script a researcher copies runs, at smoke size, as written."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
EXPECT = {"load_and_train.py": "final BC loss", "run_experiment.py": "| il-rehearsal |",
          "compare_runs.py": "forgetting_before_last: il-rehearsal - finetune"}


def test_every_example_is_covered():
    assert {p.name for p in EXAMPLES.glob("*.py")} == set(EXPECT)


@pytest.mark.parametrize("script", sorted(EXPECT))
def test_example_runs_at_smoke_size(script, tmp_path):
    env = {**os.environ, "CORL_BENCH_HOME": str(tmp_path / "home"), "CORL_BENCH_THREADS": "1"}
    p = subprocess.run([sys.executable, str(EXAMPLES / script), "--smoke"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert EXPECT[script] in p.stdout, p.stdout[-2000:]
