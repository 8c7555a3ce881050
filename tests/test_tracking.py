"""Trackers beside log.jsonl: TensorBoard and W&B offline get the log's records, named by task."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from corl_bench.collect import collect_dataset
from corl_bench.harness.cli import main as run_main
from corl_bench.harness.tracking import check_tracker, scalars


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    r = tmp_path_factory.mktemp("trackdata")
    for t in ("push-v3", "window-close-v3"):
        collect_dataset(t, "expert", episodes=2, root=r, progress=False)
    return r


def _run(data: Path, out: Path, *flags: str) -> Path:
    assert run_main(["--algo", "finetune", "--stream", "push-v3,window-close-v3", "--preset", "smoke",
                     "--steps-per-task", "10", "--eval-episodes", "1", "--data-root", str(data), "--out", str(out),
                     "--no-progress", *flags]) == 0
    return out / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"


def _log_names(d: Path) -> set[str]:
    names = set()
    cfg = json.loads((d / "config.json").read_text())
    for line in (d / "log.jsonl").read_text().splitlines():
        names |= {n for n, _ in scalars(json.loads(line), cfg["tasks"], cfg["metric"])}
    return names


def test_scalars_are_the_records_values_under_their_event():
    rec = {"event": "update", "step": 20, "task": 1, "loss": 0.5, "flag": True, "note": "text", "bad": float("nan"),
           "terms": [1.0, 2.0]}
    assert dict(scalars(rec)) == {"update/loss": 0.5, "update/terms/0": 1.0, "update/terms/1": 2.0}


def test_tensorboard_gets_every_log_record(data, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    d = _run(data, tmp_path, "--tensorboard")
    acc = EventAccumulator(str(d / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"update/loss", "eval/success/push-v3", "eval/success/window-close-v3", "eval_start/success/push-v3",
            "done/performance"} <= tags
    # the step time is the tracker's own clock; learning rate and gradient norm the harness's own
    # measurements, which go to the trackers and not into log.jsonl (the golden files compare it)
    assert tags == _log_names(d) | {"update/step_time_s", "update/lr", "update/grad_norm"}
    losses = [json.loads(x)["loss"] for x in (d / "log.jsonl").read_text().splitlines() if '"update"' in x]
    assert [e.value for e in acc.Scalars("update/loss")] == pytest.approx(losses)


def test_wandb_offline_needs_no_account_and_logs_the_same_names(data, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    for k in ("WANDB_API_KEY", "WANDB_MODE", "WANDB_DIR"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no ~/.netrc, no login
    d = _run(data, tmp_path / "runs", "--wandb")
    runs = list((d / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1
    blob = runs[0].read_bytes()
    for name in ("update/loss", "eval/success/window-close-v3", "performance", "global_step"):
        assert name.encode() in blob, name
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["run_config"]["wandb"] is True


@pytest.mark.parametrize("name", ["tensorboard", "wandb"])
def test_a_missing_tracker_is_one_line_before_anything_is_written(name, data, tmp_path, monkeypatch, capsys):
    import builtins

    real = builtins.__import__
    blocked = "torch.utils.tensorboard" if name == "tensorboard" else "wandb"

    def no(mod, *a, **k):
        if mod == blocked or mod.startswith(blocked + "."):
            raise ImportError(mod)
        return real(mod, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no)
    with pytest.raises(ImportError, match=rf'corl-bench\[{name}\]'):
        check_tracker(name)
    out = tmp_path / "out"
    assert run_main(["--algo", "finetune", "--stream", "push-v3", "--preset", "smoke", "--data-root", str(data),
                     "--out", str(out), f"--{name}"]) == 2
    assert f"corl-bench[{name}]" in capsys.readouterr().err and not out.exists()
