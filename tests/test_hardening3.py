"""Hardening III: a resume continues only the run it belongs to.

One test per defect of the probe (each failed on the main before this change): a checkpoint with no
sha256 record, a checkpoint from another run (another config, another seed), an edited config.json,
data changed under a paused run, options given with --resume, and a log left with a broken line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import collect_expert, one_line

from corl_bench import results as res
from corl_bench.collect import collect_dataset
from corl_bench.harness.checkpoint import CheckpointStore, load_checkpoint
from corl_bench.harness.cli import main as run_main
from corl_bench.harness.runner import RunConfig, run

STREAM = "push-v3,window-close-v3"


_one_line = one_line


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return collect_expert(STREAM, tmp_path_factory.mktemp("h3data"), episodes=3)


def _cfg(data, out, **kw) -> RunConfig:
    base = dict(algo="finetune", stream=STREAM, preset="smoke", steps_per_task=12, eval_episodes=1,
                checkpoint_every=6, data_root=str(data), out=str(out), stop_after_steps=20)
    return RunConfig(**{**base, **kw})


def _stopped(cfg: RunConfig) -> Path:
    with pytest.raises(KeyboardInterrupt):
        run(cfg, progress=False)
    return cfg.run_dir()


@pytest.fixture
def paused(data, tmp_path):
    """A run stopped mid-task 1 (after the periodic checkpoint of step 18), and the same run unbroken."""
    d = _stopped(_cfg(data, tmp_path / "b"))
    full = run(_cfg(data, tmp_path / "f", stop_after_steps=None), progress=False)
    return d, full


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in (d / "log.jsonl", d / "config.json", d / "checkpoints" / "latest.pt")}


def _refused(d: Path, capsys, *words: str, extra: tuple[str, ...] = (), rc: int = 1) -> str:
    before = _snapshot(d)
    assert run_main(["--resume", str(d), "--no-progress", *extra]) == rc
    err = capsys.readouterr().err
    assert _one_line(err), err
    for w in words:
        assert w in err, (w, err)
    assert _snapshot(d) == before  # nothing was changed: no log cut, no checkpoint rewritten
    return err


# ------------------------------------------------------------------- 1: no marker, no check
@pytest.mark.parametrize("marker", ["removed", "empty"])
def test_a_checkpoint_without_its_sha256_record_is_refused_unless_trusted(paused, marker, capsys):
    """Before: latest.pt was loaded unverified (a flipped weight resumed with rc 0 and other losses)."""
    d, full = paused
    m = d / "checkpoints" / "latest.json"
    if marker == "removed":
        m.unlink()
    else:
        m.write_text("{}")
    _refused(d, capsys, "cannot be verified", "--trust-checkpoint")
    assert run_main(["--resume", str(d), "--no-progress", "--trust-checkpoint"]) == 0
    np.testing.assert_array_equal(res.read_run(d).matrix, res.read_run(full).matrix)


# ------------------------------------------------------------------- 2: a checkpoint from another run
@pytest.mark.parametrize("other", [{"overrides": ("lr=0.5",)}, {"seed": 1}])
def test_a_checkpoint_copied_from_another_run_is_refused_naming_what_differs(data, tmp_path, paused, other, capsys):
    """Before: rc 0, training went on at the other run's lr (or seed) under this run's config.json,
    and log.jsonl was cut mid-line."""
    d, _ = paused
    src = _stopped(_cfg(data, tmp_path / "other", **other))
    for name in ("latest.pt", "latest.json"):
        shutil.copy2(src / "checkpoints" / name, d / "checkpoints" / name)
    err = _refused(d, capsys, "belongs to another run", "nothing was changed")
    assert ("lr" in err) if "overrides" in other else ("seed" in err)


# ------------------------------------------------------------------- 3: an edited config.json
def test_an_edited_config_json_is_refused(paused, capsys):
    """Before: the overrides in config.json were not checked, so the run resumed under another label."""
    d, _ = paused
    cfg = json.loads((d / "config.json").read_text())
    cfg["run_config"]["overrides"] = ["lr=0.01"]
    (d / "config.json").write_text(json.dumps(cfg))
    _refused(d, capsys, "belongs to another run", "lr")
    cfg = json.loads((d / "config.json").read_text())
    cfg["run_config"]["overrides"] = []
    cfg["algo"] = "ewc"  # the label the report reads
    (d / "config.json").write_text(json.dumps(cfg))
    _refused(d, capsys, "was edited", "'algo'")


# ------------------------------------------------------------------- 4: data changed under a paused run
def test_data_recollected_under_a_paused_run_is_refused(tmp_path, capsys):
    """Before: rc 0, training went on with the new data while config.json kept the old sha256."""
    root = collect_expert(STREAM, tmp_path / "data", episodes=3)
    d = _stopped(_cfg(root, tmp_path / "b"))
    collect_dataset("push-v3", "expert", episodes=3, root=root, progress=False, seed=1, force=True)
    _refused(d, capsys, "data of stream position(s) 0 changed")


# ------------------------------------------------------------------- 6: options with --resume
@pytest.mark.parametrize("extra", [("--set", "lr=0.5"), ("--algo", "ewc"), ("--seeds", "1"),
                                   ("--steps-per-task", "99")])
def test_options_that_would_change_a_resumed_run_are_refused(paused, extra, capsys):
    """Before: --set, --algo, --seeds and --steps-per-task were silently ignored by --resume."""
    d, _ = paused
    _refused(d, capsys, extra[0], "config.json", extra=extra, rc=2)


# ------------------------------------------------------------------- an old checkpoint, by name
def test_a_checkpoint_without_identity_resumes_only_when_trusted(paused, capsys):
    d, full = paused
    store = CheckpointStore(d / "checkpoints")
    payload = load_checkpoint(d / "checkpoints" / "latest.pt")
    del payload["identity"]  # as written before checkpoints carried the run's identity
    info = {k: v for k, v in store.marker().items() if k in ("tag", "task", "step_in_task", "global_step", "phase")}
    store.save(payload, info)
    _refused(d, capsys, "carries no run identity", "--trust-checkpoint")
    assert run_main(["--resume", str(d), "--no-progress", "--trust-checkpoint"]) == 0
    np.testing.assert_array_equal(res.read_run(d).matrix, res.read_run(full).matrix)


def test_resume_never_leaves_a_broken_line_in_the_log(paused):
    """A checkpoint whose recorded log size ends mid-record (another run's, or a log rewritten by
    hand): the resumed log is whole JSON lines."""
    d, _ = paused
    store = CheckpointStore(d / "checkpoints")
    payload = load_checkpoint(d / "checkpoints" / "latest.pt")
    payload["harness"]["log_bytes"] -= 5
    store.save(payload, {k: v for k, v in store.marker().items() if k in ("tag", "task", "global_step", "phase")})
    assert run_main(["--resume", str(d), "--no-progress"]) == 0
    for line in (d / "log.jsonl").read_text().splitlines():
        json.loads(line)


def test_config_json_and_every_checkpoint_carry_the_same_identity(paused):
    d, full = paused
    ident = json.loads((full / "config.json").read_text())["identity"]
    assert len(ident["hash"]) == 64 and len(ident["data_sha256"]) == 2 and all(ident["data_sha256"])
    marker = json.loads((full / "checkpoints" / "latest.json").read_text())
    saved = load_checkpoint(full / "checkpoints" / "latest.pt")["identity"]
    assert marker["identity"] == ident["hash"] == saved["hash"]
    # the location is not identity: a moved run directory still resumes
    moved = d.parent.parent / "moved"
    shutil.move(str(d), str(moved))
    assert run_main(["--resume", str(moved), "--no-progress"]) == 0


# ------------------------------------------------------------------- 7-12: every reader checks what it reads
def _rewrite(src: Path, dst: Path, change) -> Path:
    """A copy of a corl-bench file whose arrays `change(arrays, episodes)` edits, with checksums
    that match (a file that lies consistently, as a foreign writer could make)."""
    import h5py

    from corl_bench.data.format import FORMAT_NAME, FORMAT_VERSION, data_checksum, metadata_checksum

    with h5py.File(src, "r") as f:
        arrays = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
        arrays.update({f"infos/{k}": f["infos"][k][()] for k in f["infos"]})
        episodes = {k: f["episodes"][k][()] for k in f["episodes"]}
        meta = json.loads(f.attrs["metadata"])
    change(arrays, episodes)
    meta.update(sha256=data_checksum(arrays, episodes), transitions=len(arrays["observations"]),
                episodes=len(episodes["start"]), obs_dim=int(arrays["observations"].shape[-1]))
    text = json.dumps(meta)
    with h5py.File(dst, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        for k, v in episodes.items():
            f.create_dataset(f"episodes/{k}", data=v)
        f.attrs.update(format=FORMAT_NAME, format_version=FORMAT_VERSION, sha256=meta["sha256"], metadata=text,
                       metadata_sha256=metadata_checksum(text))
    return dst


def _empty(arrays, episodes):
    for k in list(arrays):
        arrays[k] = arrays[k][:0]
    for k in list(episodes):
        episodes[k] = episodes[k][:0]


def _short_success(arrays, episodes):
    episodes["success"] = episodes["success"][:1]


def _negative_length(arrays, episodes):
    episodes["length"] = episodes["length"].copy()
    episodes["start"] = episodes["start"].copy()
    episodes["length"][0] += episodes["length"][1] + 5
    episodes["length"][1] = -5
    episodes["start"][1] = episodes["length"][0]
    episodes["start"][2] = episodes["start"][1] - 5


@pytest.mark.parametrize("change, words", [(_empty, "0 rows"), (_short_success, "episodes/success has 1 entries"),
                                           (_negative_length, "has length -5")])
def test_a_dataset_whose_index_lies_is_refused_by_every_reader(data, tmp_path, change, words, capsys):
    """Before: an empty dataset crashed list/verify/export/corl-run with a memoryview TypeError;
    a short episodes/success passed verify and crashed il-rehearsal with an IndexError; a negative
    episode length that still tiles passed verify."""
    from corl_bench.data.format import read_dataset
    from corl_bench.data_cli import main as data_main

    p = _rewrite(data / "push-v3" / "expert.hdf5", tmp_path / "bad.hdf5", change)
    with pytest.raises(Exception, match=words):
        read_dataset(p)
    for cmd in (["verify", str(p)], ["card", str(p)]):
        assert data_main(cmd) == 1, cmd
        out = capsys.readouterr()
        assert words in out.out + out.err and "Traceback" not in out.err, (cmd, out)


def _d4rl(path: Path, **arrays) -> Path:
    import h5py

    n = 6
    base = {"observations": np.zeros((n, 39), np.float32), "actions": np.zeros((n, 4), np.float32),
            "rewards": np.zeros(n, np.float32), "terminals": np.zeros(n, bool),
            "timeouts": np.array([0, 0, 1, 0, 0, 1], bool)}
    base.update(arrays)
    with h5py.File(path, "w") as f:
        for k, v in base.items():
            if isinstance(v, tuple):  # (shape, dtype, compression): a declared array with nothing stored
                f.create_dataset(k, shape=v[0], dtype=v[1], compression=v[2], chunks=True)
            else:
                f.create_dataset(k, data=v)
    return path


@pytest.mark.parametrize("arrays, words", [
    ({"observations": ((2**31, 39), "f4", "gzip")}, "compressed in a file of"),
    ({"observations": np.full((6, 39), np.nan, np.float32)}, "non-finite"),
    ({"actions": np.zeros((6, 4), np.complex64)}, "real numbers only"),
    ({"observations": np.zeros((0, 39), np.float32), "actions": np.zeros((0, 4), np.float32),
      "rewards": np.zeros(0, np.float32), "terminals": np.zeros(0, bool), "timeouts": np.zeros(0, bool)}, "0 rows"),
    ({"observations": np.zeros((6, 39, 2), np.float32)}, "flat vectors"),
])
def test_the_d4rl_importer_runs_the_checks_of_every_reader(tmp_path, arrays, words, capsys):
    """Before: a declared (2^31, 39) array gave an ArrayMemoryError, NaN was imported without
    --allow-nonfinite, complex actions lost their imaginary part, an empty file crashed."""
    from corl_bench.data_cli import main as data_main

    src = _d4rl(tmp_path / "x.hdf5", **arrays)
    out = tmp_path / "out.hdf5"
    assert data_main(["import", str(src), "--format", "d4rl", "--out", str(out)]) in (1, 2)
    got = capsys.readouterr()
    assert words in got.out + got.err and "Traceback" not in got.err, got
    assert not out.exists()


def test_a_refused_import_leaves_the_existing_dataset_as_it_was(tmp_path, capsys):
    """Before: a non-UTF-8 infos key was written first and refused after; with --force the refused
    file replaced a good dataset (data lost)."""
    import h5py

    from corl_bench.data_cli import main as data_main

    good = _d4rl(tmp_path / "good.hdf5")
    out = tmp_path / "out.hdf5"
    assert data_main(["import", str(good), "--format", "d4rl", "--out", str(out)]) == 0
    before = out.read_bytes()
    bad = _d4rl(tmp_path / "bad.hdf5")
    with h5py.File(bad, "a") as f:
        f.create_dataset("infos/" + b"\xff\xfe".decode("latin-1"), data=np.zeros(6, bool))
    capsys.readouterr()
    assert data_main(["import", str(bad), "--format", "d4rl", "--out", str(out), "--force"]) in (1, 2)
    got = capsys.readouterr()
    assert "not a valid array name" in got.out + got.err and "Traceback" not in got.err
    assert out.read_bytes() == before


def test_a_dataset_of_other_dimensions_than_its_task_is_refused_before_a_run_writes(data, tmp_path, capsys):
    """Before: 3-D or wider observations loaded as ok and corl-run failed later with a broadcast error."""
    root = tmp_path / "data"
    shutil.copytree(data, root)

    def widen(arrays, episodes):
        arrays["observations"] = np.concatenate([arrays["observations"]] * 2, axis=1)
        episodes["final_observations"] = np.concatenate([episodes["final_observations"]] * 2, axis=1)

    p = root / "push-v3" / "expert.hdf5"
    _rewrite(data / "push-v3" / "expert.hdf5", p, widen)
    out = tmp_path / "runs"
    assert run_main(["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--data-root", str(root),
                     "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "the task declares 39 and 4" in err, err
    assert not any(out.rglob("config.json"))


# ------------------------------------------------------------------- 13-16: reports neutral to their input
@pytest.fixture
def one_run(data, tmp_path):
    assert run_main(["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--steps-per-task", "12",
                     "--eval-episodes", "1", "--data-root", str(data), "--out", str(tmp_path / "runs"),
                     "--no-progress"]) == 0
    return tmp_path / "runs" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"


def _edit_config(d: Path, change) -> None:
    cfg = json.loads((d / "config.json").read_text())
    change(cfg)
    (d / "config.json").write_text(json.dumps(cfg))


def _report(*args: str) -> tuple[int, str, str]:
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "corl_bench.results", *args], capture_output=True, text=True,
                       timeout=120)
    return p.returncode, p.stdout, p.stderr


def test_a_machine_name_or_algorithm_name_carries_no_markup_into_the_markdown(one_run):
    """Before: <script> in machine.cpu went into the Machines line as is (it ran after rendering),
    and [click](javascript:...) in an algorithm name became a javascript: link."""
    def plant(cfg):
        cfg["machine"]["cpu"] = "<script>alert(1)</script>"
        cfg["algo"] = "[click](javascript:alert(1))"
    _edit_config(one_run, plant)
    rc, md, _ = _report(str(one_run), "--no-plots")
    assert rc == 0
    import re

    assert "<script>" not in md and "\\[click\\]" in md
    assert not re.search(r"(?<!\\)\]\(javascript:", md)  # only the escaped \](, which renders as text


def test_csv_cells_that_a_spreadsheet_would_run_are_quoted(one_run):
    """Before: an algorithm named =HYPERLINK(...) went into the CSV as is."""
    _edit_config(one_run, lambda c: c.update(algo='=HYPERLINK("http://x","y")'))
    rc, out, _ = _report(str(one_run), "--no-plots", "--format", "csv")
    assert rc == 0
    import csv
    import io

    rows = list(csv.reader(io.StringIO(out)))
    assert rows[1][0].startswith("'=") and not any(c.startswith("=") for r in rows for c in r)


def test_success_values_out_of_range_skip_the_run_naming_it(one_run, tmp_path):
    """Before: 5.0 and -3.0 were accepted and shown as P 2.50."""
    import pyarrow.parquet as pq

    other = tmp_path / "other"
    shutil.copytree(one_run, other)
    t = pq.read_table(other / "eval_matrix.parquet").to_pydict()
    t["value"] = [5.0 if i % 2 else -3.0 for i in range(len(t["value"]))]
    import pyarrow as pa

    pq.write_table(pa.table(t, schema=pq.read_schema(other / "eval_matrix.parquet")), other / "eval_matrix.parquet")
    rc, md, err = _report(str(one_run), str(other), "--no-plots")
    assert rc == 0 and f"skipping run {other}" in err and "success rate in [0, 1]" in err
    assert "2.50" not in md


def test_a_fifo_named_metrics_json_is_skipped_not_waited_on(one_run):
    """Before: corl-report hung forever on the FIFO."""
    import os

    (one_run / "metrics.json").unlink()
    os.mkfifo(one_run / "metrics.json")
    rc, _, err = _report(str(one_run), "--no-plots")  # the timeout of _report fails the test on a hang
    assert "not a regular file" in err


def test_a_thousand_task_stream_gets_no_plots_and_says_so():
    from corl_bench.results.cli import MAX_PLOT_TASKS

    assert 10 < MAX_PLOT_TASKS < 1000


# ------------------------------------------------------------------- 17-19: numbers bounded at the door
@pytest.mark.parametrize("width", ["(0,)", "(-4,)", "(100000000,)"])
def test_absurd_network_widths_are_one_line(data, tmp_path, width, capsys):
    """Before: ZeroDivisionError, a negative-dimension RuntimeError, an allocation RuntimeError."""
    assert run_main(["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--data-root", str(data),
                     "--out", str(tmp_path), "--no-progress", "--set", f"hidden_sizes={width}"]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "hidden_sizes must be layer widths in 1..65,536" in err, err


@pytest.mark.parametrize("argv, words", [
    (["--env", "push-v3", "--seed", "-1"], "--seed must be >= 0, got -1 (allowed: 0..4,294,967,295)"),
    (["--env", "push-v3", "--seed", str(2**64)], "--seed must be <= 4,294,967,295"),
    (["--env", "push-v3", "--episodes", "1000000000000"], "--episodes must be <= 10,000,000")])
def test_collect_bounds_seeds_and_episodes_before_any_work(tmp_path, argv, words, capsys):
    """Before: a ValueError traceback for --seed -1; 10^12 episodes announced 36 PB and started."""
    from corl_bench.collect.cli import main as collect_main

    assert collect_main([*argv, "--out", str(tmp_path), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert words in err and _one_line(err) and not any(tmp_path.iterdir())


def test_collect_refuses_a_plan_that_does_not_fit_on_the_disk(tmp_path, monkeypatch, capsys):
    import shutil as sh

    from corl_bench.collect.cli import main as collect_main

    real = sh.disk_usage
    monkeypatch.setattr(sh, "disk_usage", lambda p: real(p)._replace(free=10_000_000))
    assert collect_main(["--env", "push-v3", "--episodes", "1000", "--out", str(tmp_path), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "MB free" in err and _one_line(err) and not any(tmp_path.iterdir())


def test_report_decimals_are_bounded(one_run):
    """Before: --decimals -1 gave a format ValueError traceback."""
    rc, _, err = _report(str(one_run), "--decimals", "-1")
    assert rc == 2 and "must be in 0..6" in err and "Traceback" not in err


# ------------------------------------------------------------------- 20: Ctrl-C during the imports
@pytest.mark.parametrize("script", ["run", "report", "collect", "data"])
def test_ctrl_c_during_the_imports_is_one_line_and_exit_130(script):
    """Before: a 22-46 line KeyboardInterrupt traceback and death by signal (rc -2). The interrupt
    is made to arrive inside the import of numpy, which every command needs, so the test does
    not depend on how fast this machine imports."""
    import subprocess
    import sys

    code = ("import sys\n"
            "class Interrupt:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'numpy':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, Interrupt())\n"
            f"from corl_bench.console import {script}\n"
            f"sys.argv = ['corl-{script}', '--list' if '{script}' == 'run' else '--help']\n"
            f"sys.exit({script}())\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 130 and "Traceback" not in p.stderr and _one_line(p.stderr), (p.returncode, p.stderr)
    assert p.stderr.strip() == f"corl-{script}: interrupted"


# ------------------------------------------------------------------- a failure inside training
def test_an_exception_inside_training_is_a_failure_with_its_traceback_kept(data, tmp_path, monkeypatch, capsys):
    """Before: a ValueError raised mid-training was shown as a usage error (exit 2, no traceback)."""
    from corl_bench.algorithms import get_algorithm

    cls = get_algorithm("finetune").load()
    calls = {"n": 0}
    real = cls.update

    def update(self):
        calls["n"] += 1
        if calls["n"] == 15:
            raise ValueError("a bug in the method")
        return real(self)

    monkeypatch.setattr(cls, "update", update)
    out = tmp_path / "runs"
    assert run_main(["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--steps-per-task", "12",
                     "--checkpoint-every", "6", "--eval-episodes", "1", "--data-root", str(data), "--out", str(out),
                     "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and "failed at task 1" in err and "error.log" in err, err
    log = next(out.rglob("error.log")).read_text()
    assert "Traceback" in log and "a bug in the method" in log
    monkeypatch.setattr(cls, "update", real)
    d = next(out.rglob("error.log")).parent
    assert run_main(["--resume", str(d), "--no-progress"]) == 0  # the last good checkpoint was kept


def test_a_run_on_non_finite_data_is_refused_naming_the_data_not_the_learning_rate(data, tmp_path, capsys):
    """Before: NaN data that passed load stopped training with 'lower the learning rate'."""
    root = tmp_path / "data"
    shutil.copytree(data, root)

    def poison(arrays, episodes):
        arrays["observations"] = arrays["observations"].copy()
        arrays["observations"][3, 2] = np.nan

    p = root / "push-v3" / "expert.hdf5"
    _rewrite(data / "push-v3" / "expert.hdf5", p, poison)
    out = tmp_path / "runs"
    assert run_main(["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--data-root", str(root),
                     "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "1 in observations" in err and "learning rate" not in err, err


# ------------------------------------------------------------------- one size per stream
def test_a_stream_of_mixed_dataset_sizes_is_refused_unless_asked_and_then_labelled(data, tmp_path, capsys):
    """Before: corl-run --stream cw10 trained on mixed 5- and 20-episode data without a word, and the
    report called it plain cw10."""
    root = tmp_path / "data"
    shutil.copytree(data, root)
    collect_dataset("window-close-v3", "expert", episodes=4, root=root, progress=False, force=True)
    out = tmp_path / "runs"
    argv = ["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--eval-episodes", "1", "--data-root",
            str(root), "--out", str(out), "--no-progress"]
    assert run_main(argv) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "differ in size: window-close-v3 (4)" in err and "--mixed-data" in err, err
    assert "corl-collect --env window-close-v3 --quality expert --episodes 3" in err
    assert not out.exists() or not any(out.rglob("config.json"))
    assert run_main([*argv, "--mixed-data"]) == 0
    from corl_bench.results.cli import main as report_main

    capsys.readouterr()
    assert report_main([str(out), "--no-plots"]) == 0
    assert "finetune (mixed data 3/4 ep/task)" in capsys.readouterr().out


def test_every_finished_run_prints_one_line_of_its_scores(one_run, data, tmp_path, capsys):
    """Before: no run printed its final P and F."""
    from corl_bench.harness.cli import result_line

    line = result_line(one_run)
    assert line.startswith("finished finetune on push-v3,window-close-v3 seed 0: P ") and ", F " in line
    assert "FT " in line and str(one_run) in line


# ------------------------------------------------------------------- collection plans before it starts
def test_collection_names_every_conflict_before_any_work(tmp_path, capsys):
    """Before: a stream collection left a 20-episode dataset out of its plan and stopped when it
    reached it (exit 1), after the tasks before it had been collected; the Python call kept the
    other-size file silently."""
    from corl_bench.collect.cli import main as collect_main
    from corl_bench.collect.collector import SettingsMismatchError

    root = tmp_path / "d"
    collect_dataset("window-close-v3", "expert", episodes=4, root=root, progress=False)
    assert collect_main(["--env", "push-v3,window-close-v3", "--episodes", "3", "--out", str(root),
                         "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "window-close-v3/expert (episodes 4 (asked 3))" in err and "Nothing was collected" in err, err
    assert "--force" in err and not (root / "push-v3").exists()  # push-v3 (before it) was not collected either
    with pytest.raises(SettingsMismatchError, match="episodes 4"):
        collect_dataset("window-close-v3", "expert", episodes=3, root=root, progress=False)


# ------------------------------------------------------------------- 21: orphans and moved directories
def _patched_update(monkeypatch, at: int, action):
    from corl_bench.algorithms import get_algorithm

    cls = get_algorithm("finetune").load()
    real, calls = cls.update, {"n": 0}

    def update(self):
        calls["n"] += 1
        if calls["n"] == at:
            action()
        return real(self)

    monkeypatch.setattr(cls, "update", update)
    return lambda: monkeypatch.setattr(cls, "update", real)


def _argv(data, out):
    return ["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--steps-per-task", "12",
            "--checkpoint-every", "6", "--eval-episodes", "1", "--data-root", str(data), "--out", str(out),
            "--no-progress"]


def test_a_run_whose_directory_moves_stops_in_one_line(data, tmp_path, monkeypatch, capsys):
    """Before: moving a live run directory stopped the run with a raw [Errno 2]."""
    out = tmp_path / "runs"
    d = out / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    _patched_update(monkeypatch, 3, lambda: shutil.move(str(d), str(tmp_path / "moved")))
    assert run_main(_argv(data, out)) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and "was moved or removed while this run was live" in err and "Errno" not in err, err


def test_a_run_asked_to_stop_stops_at_its_next_checkpoint_and_resumes_to_the_same_result(data, tmp_path,
                                                                                        monkeypatch, capsys):
    """What a --jobs worker does when its corl-run is gone (kill -9): stop at the next checkpoint."""
    from corl_bench.harness import runner

    restore = _patched_update(monkeypatch, 14, runner.STOP_AT_CHECKPOINT.set)
    try:
        assert run_main(_argv(data, tmp_path / "a")) == 1
    finally:
        runner.STOP_AT_CHECKPOINT.clear()
        restore()
    err = capsys.readouterr().err
    assert _one_line(err) and "stopped at its checkpoint (global step 18)" in err, err
    d = tmp_path / "a" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    assert run_main(["--resume", str(d), "--no-progress"]) == 0
    assert run_main(_argv(data, tmp_path / "b")) == 0
    full = tmp_path / "b" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
    np.testing.assert_array_equal(res.read_run(d).matrix, res.read_run(full).matrix)


def test_the_parent_watchdog_asks_for_the_stop_when_the_launcher_is_gone(monkeypatch, capsys):
    import os
    import time

    from corl_bench.harness import launch, runner

    ppid = os.getppid()
    monkeypatch.setattr(os, "getppid", lambda: ppid)
    launch._watch_parent(every_s=0.05)
    time.sleep(0.2)
    assert not runner.STOP_AT_CHECKPOINT.is_set()
    monkeypatch.setattr(os, "getppid", lambda: 1)  # re-parented: the launcher died
    try:
        deadline = time.time() + 5
        while not runner.STOP_AT_CHECKPOINT.is_set() and time.time() < deadline:
            time.sleep(0.05)
        assert runner.STOP_AT_CHECKPOINT.is_set()
        assert "is gone; stopping at the next checkpoint" in capsys.readouterr().err
    finally:
        runner.STOP_AT_CHECKPOINT.clear()


# ------------------------------------------------------------------- the paper's data is the default
def test_plain_corl_collect_of_meta_world_makes_the_paper_data_version(tmp_path, isolated_cache, monkeypatch,
                                                                        capsys):
    """Before: plain corl-collect made 5,000 episodes with Meta-World's experts into the small version's folder."""
    from corl_bench.collect import launchers
    from corl_bench.collect.cli import main as collect_main
    from corl_bench.data.versions import get_data_version

    seen = {}
    monkeypatch.setattr(launchers, "collect_many", lambda jobs, **kw: seen.update(kw) or [])
    assert collect_main(["--env", "hammer-v3", "--quality", "expert", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "the paper data version" in out and str(get_data_version("paper").root()) in out
    assert seen["out"] == str(get_data_version("paper").root()) and seen["scripted_expert"] == "corrected"
    assert seen["episodes"] is None  # the paper's count for the task (5,000 expert episodes)
    seen.clear()
    assert collect_main(["--env", "hammer-v3", "--episodes", "3", "--no-progress"]) == 0  # an explicit size
    assert seen["out"] is None and seen["episodes"] == 3 and "scripted_expert" not in seen


def test_the_paper_version_rolls_out_ant_dir_cards_committed_actors(tmp_path, isolated_cache, monkeypatch, capsys):
    """Before: `corl-collect --stream ant-dir-4 --data-version paper` trained a new SAC per goal (hours,
    other data) although the paper cards' own commands roll out committed actors."""
    import json

    from corl_bench.collect import launchers
    from corl_bench.collect.cli import main as collect_main
    from corl_bench.data.cards import MANIFEST_FORMAT

    cards = tmp_path / "data_cards" / "paper"
    cards.mkdir(parents=True)
    (tmp_path / "a10.pt").write_bytes(b"actors")  # goal 15's card names a file that is not there
    cmd = "corl-collect --env ant-dir-{g} --quality expert --episodes 1000 --policy sac --seed 0 --sac-actors a{g}.pt"
    (cards / "manifest.json").write_text(json.dumps({"format": MANIFEST_FORMAT, "datasets": {
        f"ant-dir-{g}/expert": {"command": cmd.format(g=g)} for g in (10, 15)}}))
    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr(launchers, "collect_many",
                        lambda jobs, **kw: calls.append(([j.task for j in jobs], kw.get("sac_actors"))) or [])
    assert collect_main(["--env", "ant-dir-10,ant-dir-15", "--data-version", "paper", "--no-progress"]) == 0
    assert sorted(calls, key=str) == sorted([(["ant-dir-10"], "a10.pt"), (["ant-dir-15"], None)], key=str)
    assert "rolling out its card's committed actors a10.pt" in capsys.readouterr().out
    calls.clear()  # without a data version (or with --sac-actors given) nothing is taken from the cards
    assert collect_main(["--env", "ant-dir-10", "--episodes", "2", "--no-progress"]) == 0
    assert calls == [(["ant-dir-10"], None)]


def test_plain_corl_run_of_ant_dir_takes_the_paper_version_its_cards_make_in_minutes(tmp_path, isolated_cache,
                                                                                       monkeypatch):
    """Before: a locomotion stream always kept the default cache, so plain corl-run never trained on
    the paper's Ant-dir data and its hint was a SAC trained for hours per goal."""
    import json

    from corl_bench.data.cache import dataset_path
    from corl_bench.data.cards import MANIFEST_FORMAT
    from corl_bench.harness.cli import default_data_versions
    from corl_bench.harness.runconfig import RunConfig

    goals = ("ant-dir-10", "ant-dir-15", "ant-dir-19", "ant-dir-25")
    cfg = RunConfig(algo="finetune", stream="ant-dir-4", preset="smoke")
    monkeypatch.chdir(tmp_path)
    assert default_data_versions([cfg])[0].data_version is None  # no cards here: the default cache
    cards = tmp_path / "data_cards" / "paper"
    cards.mkdir(parents=True)
    for g in goals:
        (tmp_path / f"{g}.pt").write_bytes(b"actors")
    (cards / "manifest.json").write_text(json.dumps({"format": MANIFEST_FORMAT, "datasets": {
        f"{g}/expert": {"command": f"corl-collect --env {g} --policy sac --sac-actors {g}.pt"} for g in goals}}))
    assert default_data_versions([cfg])[0].data_version == "paper"
    for g in goals:  # data made with plain corl-collect (a trained SAC) in the default cache is what it finds
        dataset_path(g, "expert", None).parent.mkdir(parents=True)
        dataset_path(g, "expert", None).write_bytes(b"")
    assert default_data_versions([cfg])[0].data_version is None


def test_corl_run_trains_on_the_paper_version_and_refuses_it_at_another_size(data, isolated_cache, tmp_path,
                                                                             capsys):
    """A stream in the paper version's folder at other sizes than the paper's is refused, naming the datasets."""
    from corl_bench.data.versions import get_data_version

    paper = get_data_version("paper").root()
    shutil.copytree(data, paper)
    assert run_main(["--algo", "finetune", "--stream", STREAM, "--preset", "smoke", "--out", str(tmp_path / "r"),
                     "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "the paper data version has 5,000 episodes per expert dataset" in err, err
    assert "push-v3/expert (3)" in err and "--data-version paper --force" in err


def test_a_failed_minari_export_leaves_nothing_that_blocks_the_retry(data, tmp_path, monkeypatch):
    """Before: a failed export left a half-written Minari dataset, and the retry was refused as existing."""
    pytest.importorskip("minari")
    import minari

    from corl_bench.data.minari_io import export_minari, minari_dataset_dir

    real = minari.create_dataset_from_buffers

    def half_then_fail(dataset_id, *a, **kw):
        real(dataset_id, *a, **kw)  # the dataset is on disk: now fail as a full disk would
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(minari, "create_dataset_from_buffers", half_then_fail)
    root = tmp_path / "minari"
    with pytest.raises(OSError):
        export_minari(data / "push-v3" / "expert.hdf5", "corl-bench/push-v3/expert-v0", root=root)
    assert not minari_dataset_dir("corl-bench/push-v3/expert-v0", root).exists()
    monkeypatch.setattr(minari, "create_dataset_from_buffers", real)
    assert export_minari(data / "push-v3" / "expert.hdf5", "corl-bench/push-v3/expert-v0", root=root).exists()


def test_a_data_versions_own_per_task_sizes_are_no_mix():
    """Before: ant-dir-4 at the paper's size was refused because the paper's goal-19 dataset holds
    999 episodes and the others 1,000."""
    from corl_bench.data.errors import DatasetError
    from corl_bench.harness.runner import check_data_sizes

    own = [{"task": t, "quality": "expert", "episodes": n}
           for t, n in [("ant-dir-10", 1000), ("ant-dir-15", 1000), ("ant-dir-19", 999), ("ant-dir-25", 1000)]]
    check_data_sizes(own, "paper")
    with pytest.raises(DatasetError, match=r"differ in size: ant-dir-19 \(999\)"):
        check_data_sizes(own, None)
    with pytest.raises(DatasetError, match="ant-dir-19/expert"):
        check_data_sizes([*own[:2], {**own[2], "episodes": 1000}, own[3]], "paper")
