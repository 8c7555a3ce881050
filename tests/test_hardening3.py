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

from corl_bench import results as res
from corl_bench.collect import collect_dataset
from corl_bench.harness.checkpoint import CheckpointStore, load_checkpoint
from corl_bench.harness.cli import main as run_main
from corl_bench.harness.runner import RunConfig, run

STREAM = "push-v3,window-close-v3"


def _one_line(err: str) -> bool:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith(("INFO ", "WARNING ", "warning: "))]
    return len(lines) == 1 and "Traceback" not in err


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    r = tmp_path_factory.mktemp("h3data")
    for t in STREAM.split(","):
        collect_dataset(t, "expert", episodes=3, root=r, progress=False)
    return r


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
    root = tmp_path / "data"
    for t in STREAM.split(","):
        collect_dataset(t, "expert", episodes=3, root=root, progress=False)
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
