"""Behaviour preserved to the bit: every registered algorithm's smoke run equals the golden file
recorded on this CPU model and torch version (`benchmarks/golden.py`; docs/architecture.md).

Floats differ between vector instruction sets, so only a file recorded on this machine's CPU
model proves anything here; with none, the test skips and says how to record one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from corl_bench.machine import cpu_model

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted((ROOT / "benchmarks" / "golden").glob("*.json"))


def _matching() -> list[Path]:
    out = []
    for f in FILES:
        doc = json.loads(f.read_text())
        if doc["machine"] == cpu_model() and doc["torch"] == torch.__version__:
            out.append(f)
    return out


def test_golden_files_name_their_machine_and_every_algorithm():
    from corl_bench.algorithms import list_algorithms

    assert FILES, "no golden file under benchmarks/golden/"
    for f in FILES:
        doc = json.loads(f.read_text())
        assert doc["machine"] and doc["torch"] and doc["stream"] == "push-v3,window-close-v3"
        assert set(doc["algorithms"]) == set(list_algorithms()), f"{f.name}: re-record it for the registry"
        for algo, g in doc["algorithms"].items():
            assert len(g["updates"]) == 12 and g["matrix"], algo


@pytest.mark.parametrize("golden", _matching() or [None], ids=lambda f: f.name if f else "none-for-this-machine")
def test_every_algorithm_reproduces_its_golden_run_to_the_bit(golden, tmp_path):
    if golden is None:
        pytest.skip(f"no golden file was recorded on {cpu_model()!r} with torch {torch.__version__}: "
                    "python benchmarks/golden.py --record benchmarks/golden/<machine>-<commit>.json")
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "golden.py"), "--check", str(golden)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=1800)
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    different = [line for line in lines if line["status"] != "identical"]
    assert proc.returncode == 0 and not different, different or proc.stderr[-2000:]
    assert len(lines) == len(json.loads(golden.read_text())["algorithms"])
