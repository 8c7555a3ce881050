"""Hardening II: run directories, checkpoints and imports under fault; every message one true line.

One test per defect the probe found (each failed on the main before this change): two runs in one
directory, damaged checkpoints, hostile HDF5 and Minari files, a hostile results tree, the inputs
that ended in tracebacks, the writes that were not atomic, and what users read that was not true.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import collect_expert, one_line

from corl_bench import results as res
from corl_bench.collect.cli import main as collect_main
from corl_bench.data.format import read_dataset
from corl_bench.data_cli import main as data_main
from corl_bench.harness.cli import main as run_main
from corl_bench.harness.runner import PROTOCOLS
from corl_bench.results.cli import main as report_main

ROOT = Path(__file__).resolve().parents[1]
STREAM = "push-v3,window-close-v3"


_one_line = one_line


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collect_expert(STREAM, tmp_path_factory.mktemp("h2data"), episodes=3)


def _run_args(data, out, *extra):
    return ["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--steps-per-task", "12",
            "--eval-episodes", "1", "--data-root", str(data), "--out", str(out), "--no-progress", *extra]


def _cli(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "corl_bench.harness.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


# ------------------------------------------------------------------- 1: two runs, one directory
def test_a_second_run_into_a_busy_directory_is_refused_naming_the_first(data, tmp_path):
    """The issue's reproduction: two corl-runs into one --out, 0.3 s apart. Before: both exited 0, and
    config.json (lr 0.001) described the metrics of the lr 0.5 run, with 2x the update records."""
    first = subprocess.Popen([sys.executable, "-m", "corl_bench.harness.cli",
                              *_run_args(data, tmp_path, "--steps-per-task", "200", "--set", "lr=0.5")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    second = _cli(*_run_args(data, tmp_path, "--steps-per-task", "200"))
    _, first_err = first.communicate(timeout=300)
    codes = sorted([first.returncode, second.returncode])
    assert codes[0] == 0 and codes[1] != 0, (first_err, second.stderr)  # exactly one of them ran
    loser_err = second.stderr if second.returncode else first_err
    assert _one_line(loser_err), loser_err
    assert "in use by another corl-run (pid" in loser_err or "other settings" in loser_err, loser_err
    run_dir = tmp_path / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    cfg = json.loads((run_dir / "config.json").read_text())
    winner_lr = ["lr=0.5"] if first.returncode == 0 else []
    assert cfg["run_config"]["overrides"] == winner_lr
    updates = [ln for ln in (run_dir / "log.jsonl").read_text().splitlines() if '"update"' in ln]
    assert len(updates) == 2 * 200 // 10  # one run's records, not two runs' interleaved


def test_the_lock_refuses_a_resume_while_the_run_lives(data, tmp_path):
    from corl_bench.harness.lock import RunDirectoryBusy, run_lock
    from corl_bench.harness.runner import resume

    assert run_main(_run_args(data, tmp_path, "--steps-per-task", "40")) == 0
    d = tmp_path / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    (d / "summary.json").unlink()
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from corl_bench.harness.lock import run_lock\n"
                               f"with run_lock({str(d)!r}):\n    print('held', flush=True); time.sleep(60)"],
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    try:
        with pytest.raises(RunDirectoryBusy, match=rf"pid {holder.pid} "):
            resume(d, progress=False)
        with pytest.raises(RunDirectoryBusy):
            with run_lock(d):
                pass
    finally:
        holder.kill()
        holder.wait()
    resume(d, progress=False)  # the holder is gone: the OS released its lock
    assert (d / "summary.json").exists()


# ------------------------------------------------------------------- 2: checkpoints
@pytest.fixture
def broken_run(data, tmp_path):
    """A run stopped mid-task 1 (global step 18, after the periodic checkpoint of step 12)."""
    from corl_bench.harness.runner import RunConfig, run

    cfg = RunConfig(algo="finetune", stream=STREAM, preset="smoke", steps_per_task=12, eval_episodes=1,
                    checkpoint_every=6, data_root=str(data), out=str(tmp_path / "b"), stop_after_steps=20)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    full = run(RunConfig(**{**cfg.__dict__, "out": str(tmp_path / "f"), "stop_after_steps": None}), progress=False)
    return cfg.run_dir(), full


def _flip_bit(path: Path, offset: int | None = None) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2 if offset is None else offset] ^= 0x01
    path.write_bytes(bytes(b))


def test_a_flipped_bit_in_the_latest_checkpoint_is_refused_with_the_way_back(broken_run, capsys):
    """Before: --resume took the damaged file, exit 0, different losses and weights."""
    d, full = broken_run
    _flip_bit(d / "checkpoints" / "latest.pt")
    assert run_main(["--resume", str(d), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and "latest.pt is damaged" in err and f"corl-run --resume {d} --previous-checkpoint" in err
    assert run_main(["--resume", str(d), "--previous-checkpoint", "--no-progress"]) == 0
    assert (d / "checkpoints" / "latest.pt.damaged").exists()  # kept, not deleted
    np.testing.assert_array_equal(res.read_run(d).matrix, res.read_run(full).matrix)
    a = [json.loads(x) for x in (d / "log.jsonl").read_text().splitlines() if '"update"' in x]
    b = [json.loads(x) for x in (full / "log.jsonl").read_text().splitlines() if '"update"' in x]
    assert a == b  # the steps redone from the previous checkpoint are logged once


@pytest.mark.parametrize("damage", ["truncated", "pickle"])
def test_a_truncated_or_foreign_checkpoint_is_one_line(broken_run, damage, capsys):
    """Before: an OSError traceback (truncated), an UnpicklingError traceback advising weights_only=False (pickle)."""
    import pickle

    d, _ = broken_run
    ck = d / "checkpoints" / "latest.pt"
    if damage == "truncated":
        ck.write_bytes(ck.read_bytes()[:1000])
    else:
        ck.write_bytes(pickle.dumps({"harness": object}))
    assert run_main(["--resume", str(d), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and "weights_only" not in err and "--previous-checkpoint" in err, err


def test_a_kill_between_the_two_renames_loads_the_checkpoint_the_marker_names(broken_run):
    """latest.json is replaced last: with the new latest.pt already in place but the marker still
    describing the one before, the previous file (which the marker names by its sha256) is loaded."""
    from corl_bench.harness.checkpoint import CheckpointStore

    d, _ = broken_run
    store = CheckpointStore(d / "checkpoints")
    before = json.loads((d / "checkpoints" / "latest.json").read_text())
    shutil.copyfile(d / "checkpoints" / "latest.pt", d / "checkpoints" / "previous.pt")
    (d / "checkpoints" / "latest.pt").write_bytes(b"a newer checkpoint whose marker was never written")
    assert store.load()["harness"]["global_step"] == before["global_step"]


def test_a_save_after_that_kill_keeps_the_verified_checkpoint_as_the_previous(broken_run):
    """After a kill between a save's renames, the next save must not rotate the unrecorded file onto
    previous.pt: the verified checkpoint stays the way back, and a damaged newer latest is
    recoverable with --previous-checkpoint."""
    from corl_bench.harness.checkpoint import CheckpointStore

    d, _ = broken_run
    ck = d / "checkpoints"
    before = json.loads((ck / "latest.json").read_text())
    shutil.copyfile(ck / "latest.pt", ck / "previous.pt")
    (ck / "latest.pt").write_bytes(b"a newer checkpoint whose marker was never written")
    store = CheckpointStore(ck)
    payload = store.load()
    payload["harness"]["global_step"] = 21  # a newer state than the one previous.pt holds
    store.save(payload, {"tag": "periodic", "task": 1, "step_in_task": 9, "global_step": 21, "phase": "train",
                         "n_tasks": 2})
    marker = json.loads((ck / "latest.json").read_text())
    assert marker["previous"]["sha256"] == before["sha256"] and marker["previous"]["global_step"] == 18
    _flip_bit(ck / "latest.pt")
    with pytest.raises(Exception, match="previous checkpoint \\(global step 18\\) verifies"):
        CheckpointStore(ck).load()
    CheckpointStore(ck).restore_previous()
    assert CheckpointStore(ck).load()["harness"]["global_step"] == 18


def test_previous_checkpoint_is_refused_when_the_latest_verifies(broken_run, capsys):
    d, _ = broken_run
    assert run_main(["--resume", str(d), "--previous-checkpoint", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and "nothing to go back from" in err
    assert not (d / "checkpoints" / "latest.pt.damaged").exists()


def test_a_damaged_marker_is_refused_not_read_around(broken_run, capsys):
    d, _ = broken_run
    (d / "checkpoints" / "latest.json").write_text("{not json")
    assert run_main(["--resume", str(d), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and "latest.json is damaged" in err


# ------------------------------------------------------------------- 3-4: hostile HDF5 files
def _copy(data: Path, tmp_path: Path) -> Path:
    p = tmp_path / "push-v3" / "expert.hdf5"
    p.parent.mkdir(parents=True)
    shutil.copyfile(data / "push-v3" / "expert.hdf5", p)
    return p


def test_a_non_utf8_array_name_is_refused_in_verify_and_list(data, tmp_path, capsys):
    p = _copy(data, tmp_path)
    with h5py.File(p, "a") as f:
        f["infos"].create_dataset(b"bad\xff\xfename", data=np.zeros(len(f["rewards"])))
    for argv in (["verify", str(p)], ["list", "--root", str(tmp_path)]):
        assert data_main(argv) == 1
        err = capsys.readouterr()
        assert "Traceback" not in err.err and "bad\\xff\\xfename is not a valid array name" in err.out + err.err


def test_declared_sizes_beyond_the_file_are_refused_before_allocation(data, tmp_path, capsys):
    """Before: a 157 KB file declaring observations of shape (2^40, 39) gave ArrayMemoryError."""
    p = _copy(data, tmp_path)
    with h5py.File(p, "a") as f:
        del f["observations"]
        f.create_dataset("observations", shape=(2**40, 39), dtype="f4")
    assert data_main(["verify", str(p)]) == 1
    out = capsys.readouterr()
    assert "more than the whole file" in out.out + out.err and "Traceback" not in out.err
    with pytest.raises(Exception, match="more than the whole file"):
        read_dataset(p)


def test_a_complex_or_object_array_is_refused(data, tmp_path):
    p = _copy(data, tmp_path)
    with h5py.File(p, "a") as f:
        a = f["rewards"][()].astype(np.complex64)
        del f["rewards"]
        f["rewards"] = a
    with pytest.raises(Exception, match="dtype complex64"):
        read_dataset(p)


# ------------------------------------------------------------------- 5: Minari import
@pytest.fixture(scope="module")
def minari_source(data, tmp_path_factory):
    pytest.importorskip("minari")
    from corl_bench.data.minari_io import export_minari

    root = tmp_path_factory.mktemp("minari")
    return export_minari(data / "push-v3" / "expert.hdf5", root=root), root


def _variant(src: Path, tmp_path: Path, fn) -> Path:
    d = tmp_path / "variant"
    shutil.copytree(src, d)
    fn(d)
    return d


def _h5(fn):
    def go(d):
        with h5py.File(d / "data" / "main_data.hdf5", "a") as h:
            fn(h)
    return go


def _replace(key, change):
    def go(h):
        a = change(h[key][()])
        del h[key]
        h[key] = a
    return go


def _nan_at(a):
    a = a.astype(np.float64)
    a.flat[7] = np.nan
    return a


def _meta(change):
    def go(d):
        p = d / "data" / "metadata.json"
        m = json.loads(p.read_text())
        change(m)
        p.write_text(json.dumps(m))
    return go


MINARI_CASES = {
    "nan observations": (_h5(_replace("episode_0/observations", _nan_at)), "non-finite values (1 in observations)"),
    "inf rewards": (_h5(_replace("episode_0/rewards", lambda a: np.where(np.arange(a.size) == 3, np.inf, a))),
                    "non-finite values (1 in rewards)"),
    "nan return": (_h5(lambda h: h["episode_0"].attrs.__setitem__("return", np.nan)), "1 in returns"),
    "complex observations": (_h5(_replace("episode_0/observations", lambda a: a.astype(np.complex64) + 1j)),
                             "dtype complex64"),
    "seed 2^63": (_h5(lambda h: h["episode_0"].attrs.__setitem__("seed", np.uint64(2**63))), "is not a seed"),
    "metadata a JSON list": (_meta(lambda m: m.__setitem__("corl_bench_metadata", "[1, 2]")), "JSON list"),
    "10^12 episodes": (_meta(lambda m: m.__setitem__("total_episodes", 10**12)), "its data holds 3"),
    "observations declared (2^40, 3)": (_h5(lambda h: (h.__delitem__("episode_0/observations"),
                                                       h.create_dataset("episode_0/observations", shape=(2**40, 3),
                                                                        dtype="f4"))), "more than its data file"),
    "metadata 100k deep": (_meta(lambda m: m.__setitem__("corl_bench_metadata", "[" * 100_000 + "]" * 100_000)),
                           "nested too deeply"),
}


@pytest.mark.parametrize("case", list(MINARI_CASES))
def test_bad_minari_data_is_refused_before_anything_is_written(minari_source, tmp_path, case, capsys):
    src, _ = minari_source
    fn, words = MINARI_CASES[case]
    d = _variant(src, tmp_path, fn)
    out = tmp_path / "out.hdf5"
    assert data_main(["import", str(d), "--format", "minari", "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert _one_line(err) and words in err, err
    assert not out.exists()


def test_non_finite_data_imports_with_the_flag_and_says_so_on_its_card(minari_source, tmp_path, capsys):
    src, _ = minari_source
    d = _variant(src, tmp_path, MINARI_CASES["nan observations"][0])
    out = tmp_path / "push-v3" / "expert.hdf5"
    assert data_main(["import", str(d), "--format", "minari", "--out", str(out), "--allow-nonfinite"]) == 0
    ds = read_dataset(out)
    assert ds.metadata["nonfinite"] == {"observations": 1}
    from corl_bench.data.cards import _nonfinite_lines

    assert "1 in observations" in " ".join(_nonfinite_lines(ds.metadata))


def test_an_arrow_minari_dataset_still_imports(tmp_path):
    """Minari's other storage (data_format="arrow", one folder per episode) is counted as such, not
    refused for lacking main_data.hdf5."""
    minari = pytest.importorskip("minari")
    from gymnasium.spaces import Box
    from minari.data_collector.episode_buffer import EpisodeBuffer

    from corl_bench.data.minari_io import import_minari

    rng = np.random.default_rng(0)
    buffers = [EpisodeBuffer(id=k, seed=k, observations=rng.normal(size=(6, 3)).astype(np.float32),
                             actions=rng.uniform(-1, 1, (5, 2)).astype(np.float32), rewards=np.ones(5),
                             terminations=np.zeros(5, bool), truncations=np.r_[np.zeros(4, bool), True], infos={})
               for k in range(3)]
    root = tmp_path / "m"
    import os
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        minari.create_dataset_from_buffers("test/arrow-v0", buffers, observation_space=Box(-9, 9, (3,), np.float32),
                                           action_space=Box(-1, 1, (2,), np.float32), data_format="arrow",
                                           algorithm_name="x", author="x", author_email="x@x", code_permalink="x")
    finally:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    ds = import_minari("test/arrow-v0", root=root, task="t", quality="expert")
    assert ds.num_episodes == 3 and ds.num_transitions == 15


def test_an_export_id_made_from_hostile_metadata_touches_nothing(data, tmp_path, capsys):
    """With no --dataset-id the id comes from the file's own metadata: a task named ../../escaped
    used to make directories outside the Minari root before Minari refused it."""
    pytest.importorskip("minari")
    from corl_bench.data.dataset import OfflineDataset
    from corl_bench.data.minari_io import export_minari

    ds = read_dataset(data / "push-v3" / "expert.hdf5")
    meta = dict(ds.metadata, task="../../../escaped")
    hostile = OfflineDataset(ds.get_dataset(), ds.episode_index, meta)
    root = tmp_path / "a" / "b"
    root.mkdir(parents=True)
    with pytest.raises(ValueError, match="is not a Minari dataset id"):
        export_minari(hostile, root=root)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b"]


def test_a_path_traversal_dataset_id_touches_nothing(data, tmp_path, capsys):
    pytest.importorskip("minari")
    root = tmp_path / "m" / "datasets"
    root.mkdir(parents=True)
    assert data_main(["export", str(data / "push-v3" / "expert.hdf5"), "--format", "minari",
                      "--dataset-id", "../../escape-v0", "--minari-root", str(root)]) == 2
    assert _one_line(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["datasets", "m"]
    assert data_main(["import", "../../escape-v0", "--format", "minari", "--minari-root", str(root),
                      "--out", str(tmp_path / "x.hdf5")]) == 2
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["datasets", "m"]


# ------------------------------------------------------------------- 6: a hostile results tree
@pytest.fixture
def one_run(data, tmp_path):
    assert run_main(_run_args(data, tmp_path / "runs")) == 0
    return tmp_path / "runs" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"


def _set_config(d: Path, **change) -> None:
    cfg = json.loads((d / "config.json").read_text())
    cfg.update(change)
    (d / "config.json").write_text(json.dumps(cfg))


def test_report_escapes_a_pipe_and_refuses_a_newline_in_a_name(one_run, tmp_path, capsys):
    _set_config(one_run, algo="evil|name")
    assert report_main([str(one_run), "--no-plots"]) == 0
    md = capsys.readouterr().out
    assert "| evil\\|name |" in md
    _set_config(one_run, algo="x\n## injected")
    out = tmp_path / "rep"
    assert report_main([str(one_run), "--out", str(out)]) == 2
    assert _one_line(capsys.readouterr().err) and not out.exists()


def test_report_refuses_a_megabyte_name_before_writing_any_file(one_run, tmp_path, capsys):
    """Before: it failed after 4 of its 6 report files were written."""
    _set_config(one_run, algo="a" * 1_000_000)
    out = tmp_path / "rep"
    assert report_main([str(one_run), "--out", str(out)]) == 2
    assert _one_line(capsys.readouterr().err) and not out.exists()


def test_report_bounds_huge_numbers(one_run, capsys):
    from corl_bench.results.tables import _fmt

    assert _fmt(-1e300, 2) == "-1e+300" and _fmt(12.345, 2) == "12.35"
    assert len(_fmt(1e300, 2)) < 10


def test_per_task_csv_has_no_float_noise(tmp_path):
    """Before: per_task.csv held `-0.30000000000000004` (0.7 - 1.0 in binary floating point)."""
    d = tmp_path / "runs" / "r"
    tasks = ["push-v3", "window-close-v3"]
    res.write_config(d, {"algo": "a", "stream": "s", "seed": 0, "preset": "cpu", "tasks": tasks,
                         "metric": "success", "steps_per_task": 10})
    R = [[0.0, 0.0], [0.7, 0.0], [1.0, 1.0]]  # F_0 = 0.7 - 1.0
    res.write_matrix(d, [{"after_task": a - 1, "eval_task": j, "task_name": tasks[j], "value": R[a][j],
                          "step": a * 10, "episodes": 20} for a in range(3) for j in range(2)])
    out = tmp_path / "rep"
    assert report_main([str(d), "--out", str(out), "--no-plots"]) == 0
    text = (out / "per_task.csv").read_text() + (out / "leaderboard.csv").read_text()
    assert "-0.3," in text and "0000000000" not in text and "9999999999" not in text, text


# ------------------------------------------------------------------- 7-8: one line, nothing written
@pytest.mark.parametrize("extra, words", [
    (["--seeds", "0-1000000"], "spans more than 1,000 seeds"),
    (["--seeds", "-1"], "--seeds '-1': seed -1 is outside"),
    (["--seeds", "2147483648"], "outside 0 to 2,147,483,647"),
    (["--set", "batch_size=100000000"], "a batch holds 1 to 65,536"),
    (["--device", "cuda"], "--device cuda"),
    (["--device", "tpu"], "--device 'tpu' is not a torch device"),
])
def test_bad_inputs_stop_before_the_plan_in_one_line(data, tmp_path, extra, words, capsys):
    import torch

    if extra == ["--device", "cuda"] and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "out"
    assert run_main(_run_args(data, out, *extra)) == 2
    cap = capsys.readouterr()
    assert _one_line(cap.err) and words in cap.err, cap.err
    assert "corl-run: 1 run(s)" not in cap.out  # the plan is never printed for a bad input
    assert not out.exists()


def test_tensorboard_without_its_extra_stops_before_anything_is_written(data, tmp_path, capsys, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_tb(name, *a, **k):
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError("no tensorboard")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_tb)
    out = tmp_path / "out"
    assert run_main(_run_args(data, out, "--tensorboard")) == 2
    assert "corl-bench[tensorboard]" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("where", ["out", "publish", "collect"])
def test_an_unwritable_destination_is_one_line(data, tmp_path, where, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    if where == "out":
        argv = _run_args(data, blocker / "runs")
    elif where == "publish":
        argv = _run_args(data, tmp_path / "runs", "--publish", str(blocker / "pub"))
    else:
        argv = ["--algo", "finetune", "--stream", "reach-v3", "--preset", "smoke", "--data-root", str(blocker / "d"),
                "--collect", "2", "--out", str(tmp_path / "runs"), "--no-progress"]
    assert run_main(argv) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "is a file, not a directory" in err, err


def test_report_into_an_unwritable_folder_is_one_line(one_run, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    assert report_main([str(one_run), "--out", str(blocker / "rep")]) == 2
    assert _one_line(capsys.readouterr().err)


def test_a_full_disk_at_a_checkpoint_is_one_line_with_the_resume_command(data, tmp_path, monkeypatch, capsys):
    import errno

    from corl_bench.harness import checkpoint

    calls = {"n": 0}
    real = checkpoint.CheckpointStore._write_verified

    def full(self, data_bytes, name):
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.dir / name))
        return real(self, data_bytes, name)

    monkeypatch.setattr(checkpoint.CheckpointStore, "_write_verified", full)
    assert run_main(_run_args(data, tmp_path, "--checkpoint-every", "6")) == 1
    err = capsys.readouterr().err
    d = tmp_path / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    assert _one_line(err) and "No space left on device" in err and f"corl-run --resume {d}" in err, err


def test_deeply_nested_config_json_is_one_line(one_run, capsys):
    (one_run / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    assert report_main([str(one_run), "--no-plots"]) == 2
    err = capsys.readouterr().err  # the run skipped (why), then that nothing usable is left
    assert "Traceback" not in err and "nested too deeply" in err and len(err.strip().splitlines()) == 2
    (one_run / "summary.json").unlink()
    assert run_main(["--resume", str(one_run), "--no-progress"]) == 2
    assert _one_line(capsys.readouterr().err)


def test_ctrl_c_prints_one_line_with_the_command_that_resumes(data, tmp_path):
    """Before: two tracebacks (an evaluation worker's and the optimizer's) and no resume hint."""
    argv = _run_args(data, tmp_path, "--steps-per-task", "100000", "--checkpoint-every", "50")
    # Ctrl-C as a terminal delivers it: a suite started in the background (`cmd &` in a script)
    # inherits SIGINT ignored, and Python keeps an inherited SIG_IGN, so the child restores the default
    p = subprocess.Popen([sys.executable, "-m", "corl_bench.harness.cli", *argv], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**__import__("os").environ,
                                                                 "CORL_BENCH_ENV_WORKERS": "1"},
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    d = tmp_path / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    deadline = time.time() + 120
    while not (d / "checkpoints" / "latest.json").exists() and time.time() < deadline:
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130
    assert "Traceback" not in err and _one_line(err), err
    assert "corl-run --algo finetune" in err and "Continue with" in err


# ------------------------------------------------------------------- 9: atomic writes
def test_plots_cards_policies_and_the_log_rewrite_never_write_onto_their_final_paths(one_run, data, tmp_path,
                                                                                     monkeypatch):
    """Every file the report, the cards, the policy copy and the log rewrite make is written under a
    temporary name and renamed into place: none is opened for writing under its final name (before:
    the PNGs, card histograms, card .md and README, policy files and the log rewrite were)."""
    import builtins

    from corl_bench.collect.sac import copy_provenance
    from corl_bench.data.cards import write_cards
    from corl_bench.harness.runner import Run, RunConfig, run

    sac = tmp_path / "sac"
    sac.mkdir()
    (sac / "final.zip").write_bytes(b"policy")
    (sac / "train.json").write_text("{}")
    cfg = RunConfig(algo="finetune", stream=STREAM, preset="smoke", steps_per_task=12, eval_episodes=1,
                    checkpoint_every=6, data_root=str(data), out=str(tmp_path / "logrun"), stop_after_steps=20)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    r = Run(cfg)
    r.state = {"global_step": 12}  # a checkpoint without the log's length: the rewrite path
    real = builtins.open
    offenders: list[str] = []

    def watched(file, mode="r", *a, **k):
        if any(c in mode for c in "wax") and str(file).startswith(str(tmp_path)) and ".tmp" not in Path(file).name:
            offenders.append(str(file))
        return real(file, mode, *a, **k)

    monkeypatch.setattr(builtins, "open", watched)
    try:
        assert report_main([str(one_run), "--out", str(tmp_path / "rep")]) == 0  # tables, page, PNGs
        write_cards([data / "push-v3" / "expert.hdf5"], tmp_path / "cards")    # cards, histograms, README
        copy_provenance(sac, tmp_path / "pol" / "expert.hdf5")                  # the policy files
        r._truncate_log()
    finally:
        monkeypatch.setattr(builtins, "open", real)
        r.close()
    assert (tmp_path / "rep" / "index.html").exists() and (tmp_path / "cards" / "README.md").exists()
    assert (tmp_path / "pol" / "expert.policy.zip").read_bytes() == b"policy"
    assert not offenders, offenders


# ------------------------------------------------------------------- 10-18: what users read
def test_docs_state_the_protocol_presets_the_code_runs():
    """docs/harness.md's protocol table and its sample plan line say what PROTOCOLS holds (the cpu
    preset read 2,000 steps there while the code ran 3,000)."""
    text = (ROOT / "docs" / "harness.md").read_text()
    rows = {}
    for line in text.splitlines():
        m = re.match(r"\| (smoke|cpu|paper) \| ([\d ]+)[^|]*\| (\d+) \| (\d+)[^|]*\| (\d+) \|", line)
        if m:
            rows[m.group(1)] = (int(m.group(2).replace(" ", "")), int(m.group(3)), int(m.group(4)), int(m.group(5)))
    assert set(rows) == set(PROTOCOLS)
    for name, p in PROTOCOLS.items():
        assert rows[name] == (p.steps_per_task, p.eval_episodes, p.evals_per_task, p.log_every), name
    cpu = PROTOCOLS["cpu"]
    assert f"preset cpu: {cpu.steps_per_task:,} gradient steps per task, {cpu.eval_episodes} evaluation" in text


def test_a_progress_bar_in_a_log_file_prints_at_most_every_30_seconds(data, tmp_path):
    """Before: `corl-run > file` wrote a line every 100 steps (68 lines in 38 s)."""
    p = _cli(*[a for a in _run_args(data, tmp_path, "--steps-per-task", "3000") if a != "--no-progress"])
    assert p.returncode == 0, p.stderr
    bars = [ln for ln in p.stderr.splitlines() if ln.startswith("finetune on ")]
    assert len(bars) <= 4, bars  # the first, the last (and at most one per 30 s between)


def test_the_smoke_preset_of_cod_does_not_warn_against_itself(data, tmp_path, capsys):
    import warnings

    from cod.agent import NarrowNetworkWarning
    from corl_bench.harness.runner import RunConfig, run

    with warnings.catch_warnings():
        warnings.simplefilter("error", NarrowNetworkWarning)
        run(RunConfig(algo="cod", stream=STREAM, preset="smoke", steps_per_task=2, eval_episodes=1,
                      data_root=str(data), out=str(tmp_path)), progress=False)


def test_warnings_print_as_one_line_without_a_source_line():
    """Before: a command's warning printed with the source line that raised it (a stray line of code)."""
    code = ("import warnings\nfrom corl_bench.cliutil import pipe_safe\n"
            "@pipe_safe\ndef main():\n    warnings.warn('careful\\nnow', UserWarning)\n    return 0\nmain()\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stderr == "warning: careful now\n", p.stderr


def test_the_medium_announcement_says_how_many_episodes_it_calibrates_on(tmp_path, capsys):
    """Before: 'a few rounds of 30 episodes', then calibrating on 20 (--episodes 20)."""
    assert collect_main(["--env", "reach-v3", "--quality", "medium", "--episodes", "4", "--out", str(tmp_path),
                         "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "a few rounds of 4 episodes: --calibration-episodes 30 capped at --episodes 4" in out.out
    meta = read_dataset(tmp_path / "reach-v3" / "medium.hdf5").metadata
    assert meta["calibration"]["episodes"] == 4 and "--calibration-episodes 30" in meta["command"]


def test_recollecting_an_existing_dataset_says_so_once(data, capsys):
    assert collect_main(["--env", "push-v3", "--episodes", "3", "--out", str(data), "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert (cap.out + cap.err).count("exists with these settings") == 1


@pytest.mark.parametrize("prog, argv", [(collect_main, ["--qualty", "expert"]), (run_main, ["--algoo", "x"]),
                                        (report_main, ["--formt", "csv"])])
def test_a_mistyped_option_is_one_line_without_the_usage_block(prog, argv, capsys):
    with pytest.raises(SystemExit) as e:
        prog(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "usage:" not in err and "Did you mean" in err, err


def test_plot_titles_wrap_and_the_std_band_stays_on_the_success_axis(tmp_path):
    """Before: long titles were cut off at the figure's edge and the ± std band went below 0."""
    from matplotlib.collections import PolyCollection

    from corl_bench.results.aggregate import group_runs
    from corl_bench.results.plots import curves_figure

    tasks = ["push-v3", "window-close-v3"]
    for seed, v in ((0, 0.0), (1, 0.0), (2, 0.9)):  # mean 0.3, std 0.42: unclipped, the band reaches -0.12
        d = tmp_path / f"a-very-long-algorithm-name-that-used-to-run-off-the-figure-{seed}"
        res.write_config(d, {"algo": "a-very-long-algorithm-name-that-used-to-run-off-the-figure", "stream":
                             "a-long-stream-name-" * 3, "seed": seed, "preset": "cpu", "tasks": tasks,
                             "metric": "success", "steps_per_task": 10})
        res.write_matrix(d, [{"after_task": a - 1, "eval_task": j, "task_name": tasks[j], "value": 0.0,
                              "step": a * 10, "episodes": 20} for a in range(3) for j in range(2)])
        res.write_curves(d, [{"step": s, "train_task": s // 10 - 1 if s else -1, "eval_task": j,
                              "task_name": tasks[j], "value": v if s else 0.05} for s in (0, 10, 20) for j in range(2)])
    (g,) = group_runs([res.read_run(d) for d in res.find_runs([tmp_path])])
    fig = curves_figure(g)
    ax = fig.axes[0]
    assert "\n" in ax.get_title()  # wrapped, not cut
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert bands
    for b in bands:
        ys = np.concatenate([p.vertices[:, 1] for p in b.get_paths()])
        assert ys.min() >= 0.0 and ys.max() <= 1.0


# ------------------------------------------------------------------- 10: --resume with --publish
def test_resume_publishes_a_killed_run_under_the_name_it_was_launched_with(data, tmp_path, capsys):
    """Before: `--resume DIR --publish results/` finished the run and silently published nothing."""
    from corl_bench.harness.runner import RunConfig, run

    cfg = RunConfig(algo="finetune", stream=STREAM, preset="smoke", steps_per_task=12, eval_episodes=1,
                    checkpoint_every=6, data_root=str(data), out=str(tmp_path / "runs"), stop_after_steps=18)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    moved = tmp_path / "elsewhere" / "kept"
    moved.parent.mkdir()
    shutil.move(str(cfg.run_dir()), moved)  # a run continues wherever its directory now lives
    pub = tmp_path / "results"
    assert run_main(["--resume", str(moved), "--publish", str(pub), "--no-progress"]) == 0
    dest = pub / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    assert (dest / "metrics.json").exists() and (dest / "config.json").exists()
    assert not (dest / "checkpoints").exists()
    assert f"published {dest}" in capsys.readouterr().out
    # a finished run asked again publishes again, and trains nothing
    shutil.rmtree(pub)
    assert run_main(["--resume", str(moved), "--publish", str(pub), "--no-progress"]) == 0
    assert "already finished" in capsys.readouterr().out and (dest / "metrics.json").exists()
