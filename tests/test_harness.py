"""The harness: smoke runs of every registered algorithm on a real two-task stream, determinism,
kill-and-resume equality, NaN handling, entry-point plugins and the corl-run CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import helpers
import numpy as np
import pytest
import torch

from corl_bench import algorithms as registry
from corl_bench import results
from corl_bench.algorithms import Algorithm, get_algorithm, list_algorithms
from corl_bench.config import doc_field
from corl_bench.harness.checkpoint import load_checkpoint
from corl_bench.harness.runner import RunConfig, TrainingDiverged, resume, run
from corl_bench.machine import cpu_vector_isa

STREAM = "push-v3,window-close-v3"


@pytest.fixture(scope="session")
def data_root(tmp_path_factory):
    """Real scripted-expert datasets of two Meta-World tasks, collected once for this module."""
    from corl_bench.collect import collect_dataset

    root = tmp_path_factory.mktemp("datasets")
    for task in ("push-v3", "window-close-v3"):
        collect_dataset(task, "expert", episodes=4, root=root, progress=False)
    return str(root)


def _cfg(data_root, out, **kw):
    base = dict(algo="finetune", stream=STREAM, seed=0, preset="smoke", steps_per_task=6, eval_episodes=1,
                evals_per_task=2, data_root=data_root, out=str(out))
    base.update(kw)
    return RunConfig(**base)


@pytest.mark.parametrize("algo", list_algorithms())
def test_every_registered_algorithm_runs(algo, data_root, tmp_path):
    """The smoke run of each registered name (algorithms and plugins, third-party entry points
    included) is whole; it is also the golden run, so where a golden file recorded on this CPU
    model holds the algorithm it must equal it to the bit (tests/test_golden.py notes the others)."""
    golden = helpers.golden()
    with golden.every_step_logged():
        d = run(golden.golden_config(algo, data_root, tmp_path), progress=False)
    for f in golden.matching_files():
        want = golden.load(f)["algorithms"].get(algo)
        if want is None:   # a file holds the algorithms registered when it was recorded, or added since
            continue
        diff = golden.first_difference(want, golden.golden_of_run(d), algo)
        assert diff is None, f"{f.name}: {diff}; if the change means to alter results, re-record the golden file"
    r = results.read_run(d)
    assert r.matrix.shape == (3, 2) and r.complete and np.isfinite(r.matrix).all()
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["algo"] == algo and cfg["tasks"] == ["push-v3", "window-close-v3"]
    assert cfg["package_version"] and "algo_config" in cfg and cfg["eval_seeds"]["per_position"]
    assert {t["sha256"] for t in cfg["train_data"]} and len(cfg["train_data"]) == 2
    m = json.loads((d / "metrics.json").read_text())
    assert {"performance", "forgetting", "ft", "total_score"} <= set(m)
    s = json.loads((d / "summary.json").read_text())
    assert s["wall_time_s"] > 0 and s["peak_memory_mb"] > 0 and s["global_steps"] == 12
    if "precision" in cfg["algo_config"]:  # the diffusion planners: the numerics that trained are recorded
        assert s["algorithm"] == {"precision": cfg["algo_config"]["precision"],
                                  "bf16_autocast": {"train": False, "sample": False}}  # smoke: fp32
    assert cfg["machine"]["cpu_isa"] == cpu_vector_isa()
    curves = r.curves
    assert sorted(set(curves["step"].tolist())) == [0, 3, 6, 9, 12]
    # the evaluation before any training is in no task's window
    assert set(curves["train_task"][curves["step"] == 0].tolist()) == {-1}
    assert set(curves["train_task"][curves["step"] > 0].tolist()) == {0, 1}
    assert r.start is not None and np.isfinite(r.start).all()  # p_i(start) of both positions
    assert cfg["steps_per_task"] == 6 and cfg["eval_episodes"] == 1 and cfg["ft_p0"] == "measured"
    assert 0.0 <= cfg["kept_data_fraction"] <= 1.0 and cfg["machine"]["cpus"] >= 1
    assert m["ft_p0"] == "measured" and len(m["per_task"]["start"]) == 2
    log = [json.loads(x) for x in (d / "log.jsonl").read_text().splitlines()]
    assert any(e["event"] == "update" for e in log) and log[-1]["event"] == "done"
    assert (d / "checkpoints" / "task00.pt").exists() and (d / "checkpoints" / "task01.pt").exists()


def _weights(run_dir):
    return load_checkpoint(Path(run_dir) / "checkpoints" / "latest.pt")["algo"]


def _flat(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _flat(v, f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for k, v in enumerate(obj):
            yield from _flat(v, f"{prefix}/{k}")
    else:
        yield prefix, obj


def _equal_states(a, b):
    fa, fb = dict(_flat(a)), dict(_flat(b))
    assert fa.keys() == fb.keys()
    for k in fa:
        x, y = fa[k], fb[k]
        if isinstance(x, torch.Tensor):
            assert torch.equal(x, y), k
        elif isinstance(x, np.ndarray):
            assert np.array_equal(x, y), k
        else:
            assert x == y, k


def test_same_seed_same_results(data_root, tmp_path):
    a = run(_cfg(data_root, tmp_path / "a", steps_per_task=20), progress=False)
    b = run(_cfg(data_root, tmp_path / "b", steps_per_task=20), progress=False)
    ra, rb = results.read_run(a), results.read_run(b)
    assert np.array_equal(ra.matrix, rb.matrix)
    assert np.array_equal(ra.curves["value"], rb.curves["value"])
    _equal_states(_weights(a), _weights(b))
    c = run(_cfg(data_root, tmp_path / "c", steps_per_task=20, seed=1), progress=False)
    with pytest.raises(AssertionError):
        _equal_states(_weights(a), _weights(c))


@pytest.mark.parametrize("algo", ["finetune", "il-rehearsal"])
def test_interrupt_mid_task_and_resume_equals_unbroken_run(algo, data_root, tmp_path):
    kw = dict(algo=algo, steps_per_task=20, checkpoint_every=5)
    full = run(_cfg(data_root, tmp_path / "full", **kw), progress=False)
    cfg = _cfg(data_root, tmp_path / "broken", stop_after_steps=27, **kw)  # mid task 1, after a checkpoint
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    d = cfg.run_dir()
    assert json.loads((d / "checkpoints" / "latest.json").read_text())["global_step"] == 25
    assert not (d / "metrics.json").exists()
    resume(d, progress=False)
    assert np.array_equal(results.read_run(full).matrix, results.read_run(d).matrix)
    assert np.array_equal(results.read_run(full).curves["value"], results.read_run(d).curves["value"])
    _equal_states(_weights(full), _weights(d))


def test_killed_process_resumes_to_same_results(data_root, tmp_path):
    """A real SIGKILL of `corl-run`, then `corl-run --resume`."""
    args = ["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--steps-per-task", "400",
            "--eval-episodes", "1", "--evals-per-task", "1", "--checkpoint-every", "50", "--data-root", data_root,
            "--no-progress"]
    env = dict(os.environ, CORL_BENCH_THREADS="1")
    subprocess.run([sys.executable, "-m", "corl_bench.harness.cli", *args, "--out", str(tmp_path / "full")],
                   check=True, env=env, capture_output=True)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "corl_bench.harness.cli", *args, "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    marker = out / "push-v3+window-close-v3" / "finetune" / "smoke-seed0" / "checkpoints" / "latest.json"
    deadline = time.time() + 240
    while time.time() < deadline:
        if marker.exists() and json.loads(marker.read_text())["global_step"] >= 100:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    d = marker.parent.parent
    assert not (d / "summary.json").exists(), "the run finished before it could be killed"
    r = subprocess.run([sys.executable, "-m", "corl_bench.harness.cli", "--resume", str(d), "--no-progress"],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    full = tmp_path / "full" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    assert np.array_equal(results.read_run(full).matrix, results.read_run(d).matrix)
    _equal_states(_weights(full), _weights(d))


@dataclasses.dataclass(frozen=True)
class _NaNConfig:
    steps_per_task: int = doc_field(10, "steps")
    batch_size: int = doc_field(1, "unused")
    nan_at: int = doc_field(7, "the update that returns NaN")


class _NaNAlgo(Algorithm):
    """Returns a NaN loss at one step (a stand-in learner for testing the harness's guard)."""

    Config = _NaNConfig

    def __init__(self, info, config, *, device="cpu", seed=0):
        super().__init__(info, config, device=device, seed=seed)
        self.steps = 0

    def begin_task(self, i, task, data):
        pass

    def update(self):
        self.steps += 1
        return {"loss": float("nan") if self.steps == self.config.nan_at else 1.0}

    def act(self, obs, task_index):
        return np.zeros((len(obs), self.info.act_dim), np.float32)

    def state_dict(self):
        return {"steps": self.steps}

    def load_state_dict(self, state):
        self.steps = state["steps"]


def test_nan_loss_stops_and_keeps_last_good_checkpoint(data_root, tmp_path):
    registry.register_algorithm("test-nan", _NaNAlgo, replace=True)
    try:
        cfg = _cfg(data_root, tmp_path, algo="test-nan", steps_per_task=None, checkpoint_every=3)
        with pytest.raises(TrainingDiverged, match="loss became nan at task 0"):
            run(cfg, progress=False)
        ck = load_checkpoint(cfg.run_dir() / "checkpoints" / "latest.pt")
        assert ck["harness"]["global_step"] == 6 and ck["algo"]["steps"] == 6
    finally:
        registry._REGISTRY.pop("test-nan", None)


def _registry_from_path(path, monkeypatch):
    """Put `path` (holding distribution metadata) first on sys.path and make the registry re-read
    the entry points on its next lookup."""
    monkeypatch.syspath_prepend(str(path))
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    monkeypatch.setattr(registry, "_REGISTRY", {})


def test_entry_point_plugin_registers(tmp_path, monkeypatch):
    """A tiny installed distribution declaring the `corl_bench.algorithms` entry point."""
    site = tmp_path / "site"
    pkg = site / "tiny_corl_plugin"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent('''
        from corl_bench.algorithms import AlgorithmSpec
        SPEC = AlgorithmSpec("ignored", "corl_bench_baselines.bc:BCLearner", {"steps_per_task": 3}, "a plugin")
    '''))
    dist = site / "tiny_corl_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: tiny-corl-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[corl_bench.algorithms]\ntiny-plugin = tiny_corl_plugin:SPEC\n")
    _registry_from_path(site, monkeypatch)
    assert "tiny-plugin" in registry.list_algorithms()
    spec = registry.get_algorithm("tiny-plugin")
    assert spec.name == "tiny-plugin" and spec.make_config("smoke").steps_per_task == 3


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    """`corl-run argv` in this process: (exit status, stdout, stderr)."""
    from corl_bench.harness import cli

    try:
        rc = cli.main(list(argv))
    except SystemExit as e:  # argparse's usage errors and --help
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_help_list_and_bad_input(tmp_path, capsys):
    exe = [sys.executable, "-m", "corl_bench.harness.cli"]
    h = subprocess.run([*exe, "--help"], capture_output=True, text=True)  # the module runs as a program
    assert h.returncode == 0 and "--resume" in h.stdout and "corl-report" in h.stdout
    rc, out, _ = _cli(capsys, "--list")  # the rest in this process: each program start costs ~2 s of imports
    assert rc == 0 and "finetune" in out and "cw10" in out
    rc, _, err = _cli(capsys, "--algo", "finetun", "--out", str(tmp_path))
    assert rc == 2 and "Did you mean: finetune" in err
    rc, _, err = _cli(capsys, "--stream", "cw11", "--out", str(tmp_path))
    assert rc == 2 and "cw10" in err
    rc, _, err = _cli(capsys, "--stream", "reach-v3,push-v3", "--out", str(tmp_path),
                      "--data-root", str(tmp_path / "none"))
    assert rc == 2 and "corl-collect --env reach-v3,push-v3 --quality expert --out" in err
    assert not any(tmp_path.iterdir())  # nothing written before the inputs are known good
    rc, out, _ = _cli(capsys, "--algo", "finetune", "--show-config")
    assert rc == 0 and "steps_per_task" in out
    rc, _, err = _cli(capsys, "--algo", "finetune", "--set", "lr=notanumber", "--out", str(tmp_path))
    assert rc == 2 and "--set lr=notanumber: field 'lr'" in err
    rc, _, err = _cli(capsys, "--seeds", "abc", "--out", str(tmp_path))
    assert rc == 2 and "--seeds 'abc'" in err


def test_sweep_grid_expands():
    from corl_bench.harness.launch import expand

    base = RunConfig(preset="cpu")
    cfgs = expand(base, ["cod"], ["ant-dir-4"], [0, 1], ["rehearsal_every=2,10,14", "rehearsal_fraction=0.01,0.1"])
    assert len(cfgs) == 12
    assert len({c.run_dir() for c in cfgs}) == 12
    assert ("rehearsal_every=10", "rehearsal_fraction=0.01") in {c.overrides for c in cfgs}


# ----------------------------------------------------------------------------- protocol

@dataclasses.dataclass(frozen=True)
class _SpyConfig:
    steps_per_task: int = doc_field(10, "the algorithm preset's budget, which a harness run must ignore")
    batch_size: int = doc_field(1, "unused")
    joint: bool = doc_field(False, "train jointly")


class _SpyAlgo(Algorithm):
    """Records the order of the harness's calls (a stand-in learner for testing the protocol)."""

    Config = _SpyConfig

    def __init__(self, info, config, *, device="cpu", seed=0):
        super().__init__(info, config, device=device, seed=seed)
        self.events: list[tuple] = []
        self.updates = 0

    @property
    def trains_jointly(self):
        return self.config.joint

    def begin_task(self, i, task, data):
        assert data.num_episodes > 0
        self.events.append(("begin", i))

    def update(self):
        self.updates += 1
        if not self.events or self.events[-1][0] != "update":
            self.events.append(("update", self.updates))
        return {"loss": 1.0}

    def end_task(self, i, task, data):
        self.events.append(("end", i))

    def act(self, obs, task_index):
        """One ("act", tasks seen, updates so far) event per evaluation (consecutive calls merge)."""
        tasks = set(np.asarray(task_index).tolist())
        if self.events and self.events[-1][0] == "act" and self.events[-1][2] == self.updates:
            tasks |= set(self.events.pop()[1])
        self.events.append(("act", tuple(sorted(tasks)), self.updates))
        return np.zeros((len(obs), self.info.act_dim), np.float32)

    def state_dict(self):
        return {"updates": self.updates}

    def load_state_dict(self, state):
        self.updates = state["updates"]


@pytest.fixture
def spy():
    seen = []

    class Recorded(_SpyAlgo):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            seen.append(self)

    registry.register_algorithm("test-spy", Recorded, replace=True)
    try:
        yield seen
    finally:
        registry._REGISTRY.pop("test-spy", None)


def test_start_evaluation_after_begin_task_before_first_update(spy, data_root, tmp_path):
    """p_i(start): task i alone, after begin_task(i) and before its first update; the budget is
    the protocol's (smoke: 20 steps), not the algorithm preset's 10."""
    d = run(_cfg(data_root, tmp_path, algo="test-spy", steps_per_task=None, evals_per_task=1), progress=False)
    ev = spy[-1].events
    both = (0, 1)
    assert ev == [("act", both, 0), ("begin", 0), ("act", (0,), 0), ("update", 1), ("end", 0), ("act", both, 20),
                  ("begin", 1), ("act", (1,), 20), ("update", 21), ("end", 1), ("act", both, 40)]
    r = results.read_run(d)
    assert r.steps_per_task == 20 and r.config["algo_config"]["steps_per_task"] == 20
    start = results.read_table(d / results.START_FILE, results.START_SCHEMA).to_pylist()
    assert [(x["eval_task"], x["step"], x["episodes"]) for x in start] == [(0, 0, 1), (1, 20, 1)]
    assert r.config["kept_data_fraction"] == 0.0


def test_joint_learner_start_is_the_shared_clock(spy, data_root, tmp_path):
    """A joint learner has every task's data from step 0: p_0(start) is evaluated after all
    begin_task calls, p_1(start) is the evaluation at the start of window 1 (step 20)."""
    d = run(_cfg(data_root, tmp_path, algo="test-spy", steps_per_task=None, evals_per_task=1,
                 overrides=("joint=true",)), progress=False)
    ev = spy[-1].events
    assert ev[:5] == [("act", (0, 1), 0), ("begin", 0), ("begin", 1), ("act", (0,), 0), ("update", 1)]
    assert [e for e in ev if e[0] == "act"] == [("act", (0, 1), 0), ("act", (0,), 0), ("act", (0, 1), 20),
                                               ("act", (0, 1), 40)]
    r = results.read_run(d)
    assert r.start[1] == r.matrix[1, 1]  # the end-of-window-0 evaluation: same weights, same step
    assert r.config["kept_data_fraction"] == 1.0


def test_budget_belongs_to_the_protocol(data_root, tmp_path):
    from corl_bench.harness.runner import CPU_STEPS_PER_TASK, PROTOCOLS, Run

    assert PROTOCOLS["cpu"].steps_per_task == CPU_STEPS_PER_TASK and PROTOCOLS["cpu"].eval_episodes >= 20
    assert PROTOCOLS["smoke"].steps_per_task <= 20
    for algo in ("finetune", "il-rehearsal"):  # algorithm presets disagree; the protocol decides
        r = Run(RunConfig(algo=algo, stream=STREAM, preset="cpu", data_root=data_root, out=str(tmp_path)))
        assert r.steps_per_task == CPU_STEPS_PER_TASK == r.algo_config.steps_per_task
        r.close()
    r = Run(RunConfig(algo="finetune", stream=STREAM, preset="cpu", steps_per_task=77, data_root=data_root))
    assert r.steps_per_task == 77 == r.algo_config.steps_per_task and r.protocol.steps_per_task == 77
    r.close()
    with pytest.raises(ValueError, match="--steps-per-task"):
        Run(RunConfig(algo="finetune", stream=STREAM, overrides=("steps_per_task=5",), data_root=data_root))
    with pytest.raises(ValueError, match=r"--set lr=notanumber: field 'lr' of BCConfig takes float"):
        Run(RunConfig(algo="finetune", stream=STREAM, overrides=("lr=notanumber",), data_root=data_root))


def test_resume_does_not_repeat_log_records_and_a_finished_run_is_left_alone(data_root, tmp_path):
    kw = dict(steps_per_task=20, checkpoint_every=5, evals_per_task=2)
    full = run(_cfg(data_root, tmp_path / "full", **kw), progress=False)
    cfg = _cfg(data_root, tmp_path / "broken", stop_after_steps=27, **kw)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    d = cfg.run_dir()
    resume(d, progress=False)

    def events(path):
        return [(e["event"], e["step"]) for e in map(json.loads, (path / "log.jsonl").read_text().splitlines())]

    resumed = events(d)
    assert resumed.count(("resume", 25)) == 1
    assert [e for e in resumed if e[0] != "resume"] == events(full)  # steps 26, 27 logged once
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in d.iterdir() if p.is_file()}
    assert resume(d, progress=False) == d
    r = subprocess.run([sys.executable, "-m", "corl_bench.harness.cli", "--resume", str(d), "--no-progress"],
                       capture_output=True, text=True, env=dict(os.environ, CORL_BENCH_THREADS="1"))
    assert r.returncode == 0 and "already finished, nothing to do" in r.stdout
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in d.iterdir() if p.is_file()}
    assert after == before  # summary.json not rewritten, no second "done" in the log


def test_cli_reference_runs_give_cw_forward_transfer(data_root, tmp_path, capsys):
    """`corl-run --reference` end to end at the smoke preset, then corl-report on the output,
    and `--publish` copying the small files."""
    from corl_bench.harness import cli

    out, pub = tmp_path / "runs", tmp_path / "results"
    args = ["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--steps-per-task", "4",
            "--eval-episodes", "1", "--evals-per-task", "2", "--data-root", data_root, "--out", str(out),
            "--reference", "--no-progress", "--publish", str(pub)]
    assert cli.main(args) == 0
    refs = sorted(p.parent.relative_to(out).as_posix() for p in (out / "reference").rglob("config.json"))
    assert refs == ["reference/push-v3-expert/finetune/smoke-seed0",
                    "reference/window-close-v3-expert/finetune/smoke-seed0"]
    cfg = json.loads((out / refs[0] / "config.json").read_text())
    assert cfg["tasks"] == ["push-v3"] and cfg["steps_per_task"] == 4
    capsys.readouterr()
    assert results.main([str(out), "--no-plots"]) == 0
    md = capsys.readouterr().out
    assert "Machine: " in md and "CPUs" in md and (f"[{cpu_vector_isa()}]" in md or not cpu_vector_isa())
    rows = [ln for ln in md.splitlines() if ln.startswith("| finetune |")]
    assert len(rows) == 2  # overview row, then the stream's table
    header = next(ln for ln in md.splitlines() if ln.startswith("| algorithm | seeds"))
    assert "CW FT" in header
    m = results.run_metrics(results.read_run(out / "push-v3+window-close-v3/finetune/smoke-seed0"),
                            reference_aucs=[0.0, 0.0])
    assert math.isfinite(m["cw_ft"])
    published = sorted(p.name for p in (pub / "push-v3+window-close-v3/finetune/smoke-seed0").iterdir())
    assert published == sorted(["config.json", "eval_matrix.parquet", "curves.parquet", "start_eval.parquet",
                                "metrics.json", "summary.json"])
    assert (pub / refs[1] / "curves.parquet").exists() and not (pub / refs[1] / "checkpoints").exists()
    # the published tree regenerates the same leaderboard as the runs
    assert results.main([str(pub), "--no-plots"]) == 0
    assert [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| finetune |")] == rows


def test_local_launcher_runs_in_parallel_with_the_results_of_one_at_a_time(data_root, tmp_path, capsys):
    from corl_bench.harness.launch import launch

    def configs(out):
        return [_cfg(data_root, out, algo=a, steps_per_task=10) for a in ("finetune", "il-rehearsal")]

    seen: dict[str, list] = {"serial": [], "parallel": []}
    serial = launch(configs(tmp_path / "serial"), "local", progress=False, on_done=seen["serial"].append)
    parallel = launch(configs(tmp_path / "parallel"), "local", progress=True, jobs=2, on_done=seen["parallel"].append)
    assert "2 runs, 2 at once" in capsys.readouterr().out
    assert seen["serial"] == serial and sorted(seen["parallel"]) == sorted(parallel)  # each run as it finished
    assert [p.relative_to(tmp_path / "parallel") for p in parallel] == \
        [p.relative_to(tmp_path / "serial") for p in serial]
    for a, b in zip(serial, parallel, strict=True):
        ra, rb = results.read_run(a), results.read_run(b)
        assert np.array_equal(ra.matrix, rb.matrix)
        _equal_states(_weights(a), _weights(b))
    with pytest.raises(ValueError, match="jobs"):
        launch(configs(tmp_path / "x"), "local", jobs=0)


def test_a_run_process_that_dies_is_one_clear_error_and_keeps_the_finished_runs(data_root, tmp_path, monkeypatch):
    """A pool process killed mid-run (the out-of-memory killer) surfaces as RunProcessDied naming
    the likely cause and the way to resume; the runs finished before it were handed on."""
    import concurrent.futures as cf
    import threading
    from concurrent.futures.process import BrokenProcessPool

    from corl_bench.harness.launch import RunProcessDied, launch

    class OneDies:
        def __init__(self, *a, **k):
            self.kw = k

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, cfg, *a):
            f = cf.Future()
            if cfg.algo == "finetune":
                f.set_result(str(tmp_path / "done-run"))
            else:  # dies after the other run finished
                threading.Timer(0.2, f.set_exception,
                                [BrokenProcessPool("A process in the process pool was terminated abruptly")]).start()
            return f

    monkeypatch.setattr(cf, "ProcessPoolExecutor", OneDies)
    cfgs = [_cfg(data_root, tmp_path / "out", algo=a, steps_per_task=10) for a in ("finetune", "cod-norehearsal")]
    finished = []
    with pytest.raises(RunProcessDied, match="out of memory is the usual cause") as info:
        launch(cfgs, "local", progress=False, jobs=2, on_done=finished.append)
    assert "the same command resumes the others" in str(info.value)
    assert finished == [tmp_path / "done-run"]


def test_a_finished_run_of_another_budget_is_refused_not_taken_for_this_one(data_root, tmp_path):
    from corl_bench.harness.launch import check_configs, stored_run_differs

    done = run(_cfg(data_root, tmp_path, steps_per_task=6), progress=False)
    assert stored_run_differs(_cfg(data_root, tmp_path, steps_per_task=6)) == []
    assert check_configs([_cfg(data_root, tmp_path, steps_per_task=6)]) == []  # the same run: resumable/skipped
    with pytest.raises(ValueError, match=r"already holds a run with other settings \(steps_per_task 6, asked 7\)"):
        check_configs([_cfg(data_root, tmp_path, steps_per_task=7)])
    with pytest.raises(ValueError, match="overrides"):
        check_configs([_cfg(data_root, tmp_path, steps_per_task=6, overrides=("lr=0.01",))])
    assert (done / "metrics.json").exists()  # nothing was touched


def test_core_names_no_downstream_package():
    """The core (`corl_bench/`) imports neither `cod` nor `corl_bench_baselines`, nor names them as
    import strings: every algorithm arrives through the entry points of its own package."""
    import ast
    import re
    from pathlib import Path

    root = Path(registry.__file__).parent
    offenders = []
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) and " " not in node.value:
                names = [node.value] if re.match(r"(cod[.:]|corl_bench_baselines\b)", node.value) else []
            offenders += [f"{path.relative_to(root)}:{node.lineno} {n}" for n in names
                          if re.match(r"(cod|corl_bench_baselines)\b", n)]
    assert not offenders, offenders


def test_the_two_model_packages_do_not_import_each_other():
    """`cod` and `corl_bench_baselines` both stand on the learner core and `corl_bench.nn`; neither
    imports the other (a composition like cod+ewc is made by the core from registry entries)."""
    import ast

    top = Path(registry.__file__).parents[1]
    offenders = []
    for package, other in (("cod", "corl_bench_baselines"), ("corl_bench_baselines", "cod")):
        for path in (top / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
                offenders += [f"{package}/{path.name}:{node.lineno} {n}" for n in names
                              if n == other or n.startswith(other + ".")]
    assert not offenders, offenders


def test_no_import_runs_up_the_floors():
    """Every import of corl_bench, cod and corl_bench_baselines (module level or inside a function)
    goes to the importer's floor or below, by the floors table of docs/architecture.md, and the
    table places every module."""
    import ast
    import re

    top = Path(registry.__file__).parents[1]
    table = (top / "docs" / "architecture.md").read_text().split("## The floors, from the bottom up")[1]
    floors: dict[str, int] = {}
    for line in table.split("\n\n")[1].splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        for tok in re.findall(r"`([^`]+)`", cells[1]):
            floors[tok if tok.startswith(("corl_bench/", "cod/", "corl_bench_baselines/", "benchmarks/"))
                   else "corl_bench/" + tok] = int(cells[0])

    def floor_of(rel: str) -> int | None:
        hits = [e for e in floors if rel == e or (e.endswith("/") and rel.startswith(e))]
        return floors[max(hits, key=len)] if hits else None

    def module_file(mod: str) -> str | None:
        p = top / mod.replace(".", "/")
        for cand in (p.with_suffix(".py"), p / "__init__.py"):
            if cand.exists():
                return str(cand.relative_to(top))
        return None

    up, unplaced = [], set()
    for pkg in ("corl_bench", "cod", "corl_bench_baselines"):
        for path in sorted((top / pkg).rglob("*.py")):
            rel = str(path.relative_to(top))
            if rel == "corl_bench/__init__.py":  # the package's public names, from every floor
                continue
            here = floor_of(rel)
            if here is None:
                unplaced.add(rel)
                continue
            for node in ast.walk(ast.parse(path.read_text(), filename=rel)):
                mods = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                        [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
                        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
                for m in mods:
                    ours = m.split(".")[0] in ("corl_bench", "cod", "corl_bench_baselines")
                    target = module_file(m) if ours else None
                    if target is None or target == "corl_bench/__init__.py":
                        continue
                    there = floor_of(target)
                    if there is None:
                        unplaced.add(target)
                    elif there > here:
                        up.append(f"{rel}:{node.lineno} (floor {here}) imports {m} (floor {there})")
    assert not up and not unplaced, (up, sorted(unplaced))


def test_every_builtin_algorithm_comes_from_an_entry_point():
    from corl_bench.entrypoints import group_entry_points

    declared = {ep.name: ep.value for group in (registry.ENTRY_POINT_GROUP, registry.PLUGIN_ENTRY_POINT_GROUP)
                for ep in group_entry_points(group)}
    for name in ("finetune", "ewc", "agem", "packnet", "cril", "cod", "cod-norehearsal", "cod-rcr", "mtdiff"):
        assert name in declared, f"{name} is not declared in pyproject.toml's entry points (reinstall?)"
        assert declared[name].split(".")[0] in ("cod", "corl_bench_baselines")
    assert registry.get_algorithm("cod-norehearsal").overrides == {"rehearsal": False}


def test_a_stale_egg_info_does_not_hide_the_installed_entry_points(tmp_path, monkeypatch):
    """A source tree with an old `corl_bench.egg-info` (no algorithm entry points) first on the path
    must not empty the registry, as `importlib.metadata.entry_points` would (it keeps the first
    distribution of each name)."""
    stale = tmp_path / "corl_bench.egg-info"
    stale.mkdir()
    (stale / "PKG-INFO").write_text("Metadata-Version: 2.1\nName: corl-bench\nVersion: 0.0.1\n")
    (stale / "entry_points.txt").write_text("[console_scripts]\ncorl-run = corl_bench.harness.cli:main\n")
    _registry_from_path(tmp_path, monkeypatch)
    assert {"finetune", "cod", "ewc"} <= set(registry.list_algorithms(available_only=False))


def test_empty_registry_says_install(monkeypatch):
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", True)
    monkeypatch.setattr(registry, "_REGISTRY", {})
    with pytest.raises(LookupError, match="pip install -e ."):
        registry.get_algorithm("cod")


def test_one_config_convention_frozen_and_unknown_keys_refused():
    """Every registered algorithm's config is a frozen dataclass checked when made; records with a
    key the config does not know are refused, not half-read."""
    import dataclasses as dc

    from corl_bench.config import from_dict, to_dict

    for name in registry.list_algorithms():
        cls = registry.get_algorithm(name).load().Config
        assert cls.__dataclass_params__.frozen, f"{name}: {cls.__name__} is not frozen"
    cod_config = registry.get_algorithm("cod").make_config("smoke")
    with pytest.raises(dc.FrozenInstanceError):
        cod_config.guidance = 2.0
    with pytest.raises(ValueError, match="lr_decay"):
        dc.replace(cod_config, lr_decay="linear")  # replace is checked like construction
    record = to_dict(cod_config)
    assert from_dict(type(cod_config), record) == cod_config
    with pytest.raises(ValueError, match="has no field 'guidence'"):
        from_dict(type(cod_config), {**record, "guidence": 1.0})
    with pytest.raises(ValueError, match="RunConfig has no field 'stream_name'"):
        from_dict(RunConfig, {**to_dict(RunConfig()), "stream_name": "cw10"})


def _composition_table() -> list[tuple[str, str, bool]]:
    """(learner, plugin, allowed) of every cell of the composition table in docs/baselines.md."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "baselines.md").read_text()
    block = text.split("<!-- compositions:begin -->")[1].split("<!-- compositions:end -->")[0]
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in block.strip().splitlines()]
    learners = [h.split(" ")[0] for h in rows[0][1:]]
    return [(learner, row[0], cell.startswith("yes")) for row in rows[2:]
            for learner, cell in zip(learners, row[1:], strict=True)]


def _composition_cases() -> list[tuple[str, str, bool]]:
    """(learner, plugin, allowed) derived from the registry: every registered plugin (third-party
    ones included) on its own learner and on the first registered learner of each other model,
    allowed as the plugin and the learner declare (`helpers.fits`); plus the documented table's
    cells (tests/test_method_api.py checks that the table says what the declarations say)."""
    cases = set(_composition_table())
    for plugin in registry.list_plugins():
        for learner in helpers.representative_learners(plugin):
            cases.add((learner, plugin, helpers.fits(learner, plugin)))
    return sorted(cases)


@pytest.mark.parametrize("learner, plugin, allowed", _composition_cases())
def test_every_composition_of_the_table_runs(learner, plugin, allowed, data_root, tmp_path):
    """Each allowed composition (the documented table's and those derived from every registered
    plugin's declarations) trains and evaluates end to end through the harness, with the plugin's
    hook visibly at work on the second task; each refused one is refused with a reason."""
    from corl_bench.algorithms import CompositionError

    name = f"{learner}+{plugin}"
    if not allowed:
        with pytest.raises(CompositionError, match=f"{plugin} (does not fit|mixes replayed rows)"):
            get_algorithm(name)
        return
    # a planner replans every 4th step here: evaluation is what this run spends its time on, and
    # replanning every step is the registered runs' (above) and the golden files' schedule
    plan = ("actions_per_plan=4",) if hasattr(get_algorithm(learner).make_config("smoke"), "actions_per_plan") else ()
    d = run(_cfg(data_root, tmp_path, algo=name, steps_per_task=4, evals_per_task=1, overrides=plan), progress=False)
    r = results.read_run(d)
    assert r.complete and r.algo == name and np.isfinite(r.matrix).all()
    logs = [json.loads(line) for line in (d / "log.jsonl").read_text().splitlines()]
    second = [e for e in logs if e.get("event") == "update" and e.get("task") == 1]
    marks = registry.get_plugin(plugin).load().log_keys   # what the plugin declares it logs once it acts
    assert marks and second and all(any(k in e for k in marks) for e in second)


def test_a_progress_bar_written_to_a_log_file_is_plain_lines(monkeypatch):
    import io

    from corl_bench import cliutil

    monkeypatch.setattr(cliutil, "LOG_INTERVAL_S", 0.0)
    log = io.StringIO()   # not a terminal, as a background run's log file
    bar = cliutil.progress_bar(5, desc="cod", unit="step", file=log)
    for _ in range(5):
        bar.update(1)
    bar.close()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and len(lines) >= 2 and "5/5" in lines[-1] and lines[-1].startswith("cod")


def test_a_listing_into_a_closed_pipe_ends_quietly():
    """`corl-run --list | head`: the reader closes the pipe before the listing is written; the
    command stops with the shell's SIGPIPE status and no traceback."""
    from corl_bench.cliutil import SIGPIPE_STATUS

    proc = subprocess.Popen([sys.executable, "-m", "corl_bench.harness.cli", "--list"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.close()   # before the child's first write: its imports take far longer than this
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == SIGPIPE_STATUS and err == ""


def test_a_composed_algorithm_runs_and_a_bad_one_is_one_line(data_root, tmp_path):
    d = run(_cfg(data_root, tmp_path, algo="ewc+agem"), progress=False)
    r = results.read_run(d)
    assert r.complete and r.algo == "ewc+agem" and d.parent.name == "ewc+agem"
    cfg = json.loads((d / "config.json").read_text())
    assert {"reg_lambda", "fisher", "memory_fraction"} <= set(cfg["algo_config"]) and cfg["kept_data_fraction"] == 0.1
    exe = [sys.executable, "-m", "corl_bench.harness.cli"]
    bad = subprocess.run([*exe, "--algo", "cod+il-rehearsal", "--out", str(tmp_path / "x")], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and "il-rehearsal does not fit the diffusion learner" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
