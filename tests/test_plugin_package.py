"""The third-party plugin walkthrough is a real package (docs/examples/plugin_package/): built with
pip into a temporary folder, registered through its `corl_bench.plugins` entry point, run through
`corl-run` as `cod+anchor-l1` and `finetune+anchor-l1` at the smoke preset, reported by
`corl-report`, and covered by the project's registered smoke test without editing it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from corl_bench import algorithms as registry

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "docs" / "examples" / "plugin_package"
STREAM = "push-v3,window-close-v3"


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The example package built and installed (no dependencies, offline) into a folder of its own."""
    tmp = tmp_path_factory.mktemp("plugin")
    source = tmp / "source"
    shutil.copytree(PACKAGE, source)   # the build writes its metadata beside the sources: not into the repo
    target = tmp / "site"
    done = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(target), str(source)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    return target


@pytest.fixture()
def registered(installed, monkeypatch) -> Path:
    """The registry re-read with the installed example package on the path."""
    monkeypatch.syspath_prepend(str(installed))
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_PLUGINS", {})
    monkeypatch.setattr(registry, "_COMPOSED", {})
    return installed


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> str:
    from corl_bench.collect import collect_dataset

    root = tmp_path_factory.mktemp("datasets")
    for task in STREAM.split(","):
        collect_dataset(task, "expert", episodes=4, root=root, progress=False)
    return str(root)


def test_the_package_registers_through_its_entry_point(registered):
    entry_points = next(registered.glob("corl_anchor_l1-*.dist-info")) / "entry_points.txt"
    assert "[corl_bench.plugins]" in entry_points.read_text()
    assert "anchor-l1" in registry.list_plugins() and "anchor-l1" in registry.list_algorithms()
    spec = registry.get_algorithm("anchor-l1")
    assert spec.load().plugins[0].__module__ == "corl_anchor_l1"
    config = registry.get_algorithm("anchor-l1+agem").make_config("smoke")
    assert config.l1_lambda == 1e-2 and config.memory_batch_size == 16   # both plugins' smoke presets


def test_cod_and_finetune_with_the_plugin_run_through_corl_run_and_corl_report(registered, data_root, tmp_path,
                                                                               capsys):
    from corl_bench.harness import cli
    from corl_bench.results import main as report

    out = tmp_path / "runs"
    common = ["--stream", STREAM, "--preset", "smoke", "--steps-per-task", "4", "--eval-episodes", "1",
              "--evals-per-task", "1", "--data-root", data_root, "--out", str(out), "--no-progress"]
    assert cli.main(["--algo", "finetune+anchor-l1", *common]) == 0
    assert cli.main(["--algo", "cod+anchor-l1", "--set", "actions_per_plan=4", *common]) == 0
    for algo in ("finetune+anchor-l1", "cod+anchor-l1"):
        (run,) = (out / "push-v3+window-close-v3" / algo).iterdir()
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["algo"] == algo and cfg["algo_config"]["l1_lambda"] == 1e-2
        updates = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
        second = [e for e in updates if e.get("event") == "update" and e.get("task") == 1]
        assert second and all(e["anchor_l1"] >= 0 and "penalty" in e for e in second)   # the pull acts on task 1
        assert (run / "metrics.json").exists()
    capsys.readouterr()
    assert report([str(out), "--no-plots"]) == 0
    table = capsys.readouterr().out
    assert "finetune+anchor-l1" in table and "cod+anchor-l1" in table


def test_the_registered_smoke_test_covers_the_installed_plugin_without_editing_a_test(installed):
    """With the package installed, `test_every_registered_algorithm_runs` is collected for it and
    passes (no golden file holds it: it is run, not compared)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(installed), os.environ.get("PYTHONPATH", "")]),
           "CORL_BENCH_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "0",
                           str(REPO / "tests" / "test_harness.py"), "-k",
                           "test_every_registered_algorithm_runs and anchor"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "1 passed" in done.stdout, done.stdout[-2000:]
