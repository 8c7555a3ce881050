"""Experiment trackers beside `log.jsonl`: TensorBoard and Weights & Biases (offline), both optional.

A run always writes `log.jsonl`; a tracker receives the same records under the same names: the
record's event and key joined by `/` (`update/loss`, `update/bc_loss`, `eval/values/3` (stream position
3; the task names are in the W&B summary), `eval_start/value`, `done/performance`), at the record's global
step. So a curve in TensorBoard or W&B is a column of `log.jsonl`, nothing more and nothing less.

- `tensorboard` (`pip install "corl-bench[tensorboard]"`): `torch.utils.tensorboard.SummaryWriter`
  under `<run>/tensorboard/`.
- `wandb` (`pip install "corl-bench[wandb]"`): `wandb.init(mode="offline")` under `<run>/wandb/`;
  no account and no network are needed, and `wandb sync <run>/wandb/offline-run-*` uploads it
  later. The W&B run id is derived from the run directory, so a resumed run logs into the same id.

Each is checked (importable) before anything is written, and a missing one is one line naming the
extra to install.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

TRACKERS = ("tensorboard", "wandb")
_EXTRA = {"tensorboard": "tensorboard", "wandb": "wandb"}
#: Record keys that are the record's coordinates, not values to plot.
_COORDINATES = {"event", "step", "task", "after_task"}


def check_tracker(name: str) -> None:
    """ImportError (one line naming the extra) when tracker `name` cannot run here."""
    if name not in TRACKERS:
        raise ValueError(f"unknown tracker {name!r}; corl-bench logs to {', '.join(TRACKERS)}")
    try:
        if name == "tensorboard":
            import torch.utils.tensorboard  # noqa: F401
        else:
            import wandb  # noqa: F401
    except ImportError:
        raise ImportError(f'--{name} needs the {name} package: pip install "corl-bench[{_EXTRA[name]}]" '
                          f"(or drop --{name})") from None


def scalars(record: Mapping[str, Any]) -> Iterator[tuple[str, float]]:
    """(name, value) of every number in a `log.jsonl` record: `<event>/<key>`, lists by index."""
    event = str(record.get("event", "log"))
    for key, value in record.items():
        if key in _COORDINATES:
            continue
        if isinstance(value, bool):
            value = float(value)
        if isinstance(value, (int, float)) and math.isfinite(value):
            yield f"{event}/{key}", float(value)
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                    yield f"{event}/{key}/{i}", float(v)


class Tracker:
    """One tracker of a run: `log(record)` for every `log.jsonl` record, then `close()`."""

    def log(self, record: Mapping[str, Any]) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


class TensorBoardTracker(Tracker):
    def __init__(self, run_dir: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, record: Mapping[str, Any]) -> None:
        step = int(record.get("step", 0))
        for name, value in scalars(record):
            self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        self.writer.close()


class WandbTracker(Tracker):
    def __init__(self, run_dir: Path, config: Mapping[str, Any]) -> None:
        import wandb

        run_id = hashlib.sha256(str(run_dir.resolve()).encode()).hexdigest()[:16]
        (run_dir / "wandb").mkdir(parents=True, exist_ok=True)
        self.run = wandb.init(mode="offline", dir=str(run_dir), project="corl-bench", id=run_id, resume="allow",
                              name="/".join(run_dir.parts[-3:]), config=dict(config),
                              settings=wandb.Settings(silent=True, console="off"))
        self.run.define_metric("*", step_metric="global_step")
        tasks = config.get("tasks") or []
        self.run.summary["tasks"] = {str(i): t for i, t in enumerate(tasks)}

    def log(self, record: Mapping[str, Any]) -> None:
        values = dict(scalars(record))
        if values:
            self.run.log({**values, "global_step": int(record.get("step", 0))})

    def close(self) -> None:
        self.run.finish()


def open_trackers(names: tuple[str, ...], run_dir: Path, config: Mapping[str, Any]) -> list[Tracker]:
    """The trackers `names` of the run in `run_dir` (already checked by `check_tracker`)."""
    out: list[Tracker] = []
    for n in names:
        out.append(TensorBoardTracker(run_dir) if n == "tensorboard" else WandbTracker(run_dir, config))
    return out
