"""Both launchers against a real local Ray instance (num_cpus=2, started once for this module):
runs and collections give exactly what the local launcher gives."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason='Ray is optional: pip install "corl-bench[ray]"')

from corl_bench import results  # noqa: E402
from corl_bench.collect import Job, collect_dataset, collect_many  # noqa: E402
from corl_bench.collect.cli import main as collect_main  # noqa: E402
from corl_bench.data.format import read_dataset  # noqa: E402
from corl_bench.harness import cli  # noqa: E402

STREAM = "reach-v3,window-close-v3"


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance of 2 CPUs for every test here (starting one costs seconds). Its workers
    run at normal priority: Ray's default (nice 15) starves them beside the suite's other worker
    (pytest-xdist), and a test that waits on them takes minutes instead of seconds."""
    if ray.is_initialized():
        ray.shutdown()
    before = os.environ.get("RAY_worker_niceness")
    os.environ["RAY_worker_niceness"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()
    if before is None:
        os.environ.pop("RAY_worker_niceness", None)
    else:
        os.environ["RAY_worker_niceness"] = before


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    for task in STREAM.split(","):
        collect_dataset(task, "expert", episodes=3, root=root, progress=False)
    return str(root)


def _outputs(run_dir: Path) -> dict:
    r = results.read_run(run_dir)
    metrics = json.loads((run_dir / results.METRICS_FILE).read_text())
    cfg = json.loads((run_dir / results.CONFIG_FILE).read_text())
    return {"matrix": r.matrix, "curves": np.asarray(r.curves["value"]), "start": r.start,
            "metrics": {k: v for k, v in metrics.items() if k != "wall_time_s"},
            "tasks": cfg["tasks"], "train_data": cfg["train_data"], "eval_seeds": cfg["eval_seeds"]}


def test_runs_on_ray_equal_local_runs(ray_instance, data_root, tmp_path, monkeypatch, capsys):
    """`corl-run --launcher ray` (two algorithms x two seeds, smoke preset, relative --out) against
    `--launcher local`: the same run directories with the same matrices, curves, p_i(start), metrics."""
    monkeypatch.chdir(tmp_path)  # Ray workers start elsewhere: the relative --out must land here
    common = ["--algo", "finetune,il-rehearsal", "--stream", STREAM, "--seeds", "0,1,1", "--preset", "smoke",
              "--steps-per-task", "4", "--eval-episodes", "1", "--evals-per-task", "2", "--data-root", data_root,
              "--no-progress"]
    assert cli.main([*common, "--out", "local"]) == 0
    assert cli.main([*common, "--out", "on_ray", "--launcher", "ray"]) == 0
    out = capsys.readouterr().out
    assert "4 run(s): finetune, il-rehearsal" in out and "launcher ray" in out  # seed 1 named twice, run once
    local = sorted(p.parent.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("metrics.json"))
    remote = sorted(p.parent.relative_to(tmp_path / "on_ray") for p in (tmp_path / "on_ray").rglob("metrics.json"))
    assert local == remote and len(local) == 4
    for rel in local:
        a, b = _outputs(tmp_path / "local" / rel), _outputs(tmp_path / "on_ray" / rel)
        assert np.array_equal(a["matrix"], b["matrix"], equal_nan=True)
        assert np.array_equal(a["curves"], b["curves"]) and np.array_equal(a["start"], b["start"])
        assert a["metrics"] == b["metrics"] and a["tasks"] == b["tasks"] and a["eval_seeds"] == b["eval_seeds"]
        assert a["train_data"] == b["train_data"]  # the same dataset files (sha256) were read
    # a finished run is left alone on Ray too
    assert cli.main([*common, "--out", "on_ray", "--launcher", "ray"]) == 0


def test_collections_on_ray_equal_local_ones(ray_instance, tmp_path, monkeypatch, isolated_cache, capsys):
    """`collect_many(launcher="ray")` and `corl-collect --launcher ray` (into this test's cache, which the
    Ray workers did not start with) write the same datasets as local collection."""
    jobs = [Job("reach-v3", "expert"), Job("push-v3", "random")]
    kw = dict(episodes=3, progress=False, workers=1, chunk_size=2)
    local = collect_many(jobs, launcher="local", root=tmp_path / "local", **kw)
    remote = collect_many(jobs, launcher="ray", root=tmp_path / "ray", **kw)
    for a, b in zip(local, remote):
        assert b.parent.parent == tmp_path / "ray"
        ma, mb = read_dataset(a).metadata, read_dataset(b).metadata
        assert ma["sha256"] == mb["sha256"] and ma["settings"] == mb["settings"]
    assert collect_main(["--env", "reach-v3", "--quality", "expert", "--episodes", "3", "--launcher", "ray",
                         "--no-progress"]) == 0
    made = isolated_cache / "datasets" / "reach-v3" / "expert.hdf5"
    assert made.exists() and f"wrote {made}" in capsys.readouterr().out
    assert read_dataset(made).metadata["sha256"] == read_dataset(local[0]).metadata["sha256"]
