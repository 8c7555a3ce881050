"""Experiment trackers beside `log.jsonl`: TensorBoard and Weights & Biases, both optional.

A run always writes `log.jsonl`; a tracker receives its records as scalars a researcher reads
(`scalars`): evaluations by task name (`eval/success/hammer-v3`, `eval_start/success/hammer-v3`)
with the mean over the tasks trained so far (`eval/success/mean_trained`), the update's loss terms
with the learning rate and gradient norm (`update/loss`, `update/lr`, `update/grad_norm`) and the
seconds per training step (`update/step_time_s`, timed by the tracker: wall time is not part of
the log's deterministic update records), evaluation timing, and the final metrics (`done/...`).
Bookkeeping (seed, number of tasks, whether p_i(start) was reused, resumes) is no metric: it is in
the run's config (W&B config: `config.json`) and the W&B summary.

- `tensorboard` (`pip install "corl-bench[tensorboard]"`): `torch.utils.tensorboard.SummaryWriter`
  under `<run>/tensorboard/`.
- `wandb` (`pip install "corl-bench[wandb]"`): online when the user's W&B environment says so
  (`WANDB_MODE`, or an API key: `WANDB_API_KEY` or `wandb login`'s netrc entry), offline otherwise
  (`wandb sync <run>/wandb/offline-run-*` uploads later). Project, entity, group and tags come from
  `corl-run --wandb-project/--wandb-entity/--wandb-group/--wandb-tags` or the environment
  (`WANDB_PROJECT`, `WANDB_ENTITY`, `WANDB_RUN_GROUP`, `WANDB_TAGS`); the group defaults to the
  run's folder without its seed (`cw10/cod/cpu`), so the seeds of one setting group together. The
  run id is derived from the run directory, so a resumed run logs into the same id.

After a resume the harness redoes the steps since the checkpoint; `log.jsonl` is cut back, and
each tracker skips the records it already logged (it keeps the position of its last record in
`.corl-logged.json` in its own folder), so nothing is logged twice.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import netrc
import os
import re
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

TRACKERS = ("tensorboard", "wandb")
_EXTRA = {"tensorboard": "tensorboard", "wandb": "wandb"}
#: Record keys that are the record's coordinates, not values to plot.
_COORDINATES = {"event", "step", "task", "after_task"}
#: Record keys that are bookkeeping (in config.json or the summary), never plotted.
BOOKKEEPING = {"seed", "n_tasks", "normalized", "reused", "env_steps", "step_in_task", "episodes"}
#: Events that carry nothing to plot (a resume is counted in the W&B summary).
_NOT_PLOTTED = {"resume"}
#: The order of records at one global step (the harness logs them so): the key of a tracker's position.
_RANK = {"update": 0, "eval": 1, "eval_start": 2, "done": 3}
MARK_FILE = ".corl-logged.json"
#: Where the W&B settings of a run are kept (in `<run>/wandb/`), so a resume continues with the same ones.
WANDB_SETTINGS_FILE = ".corl-wandb.json"
WANDB_ENV = {"project": "WANDB_PROJECT", "entity": "WANDB_ENTITY", "group": "WANDB_RUN_GROUP", "tags": "WANDB_TAGS"}
DEFAULT_PROJECT = "corl-bench"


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


def _number(v: Any) -> float | None:
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)) and math.isfinite(v):
        return float(v)
    return None


def scalars(record: Mapping[str, Any], tasks: Sequence[str] = (),
            metric: str = "success") -> Iterator[tuple[str, float]]:
    """(name, value) of what a `log.jsonl` record says worth plotting: evaluations by task name
    (position number when `tasks` is not given), the mean over trained tasks, loss terms (a term
    equal to the total when it is the only one, BC's `bc_loss`, is left out), timing; no bookkeeping."""
    event = str(record.get("event", "log"))
    if event in _NOT_PLOTTED:
        return
    kind = "success" if metric == "success" else "return"

    def task_name(j: int) -> str:
        return tasks[j] if 0 <= j < len(tasks) else str(j)

    if event == "eval":
        vals = record.get("values") or []
        for j, v in enumerate(vals):
            if (x := _number(v)) is not None:
                yield f"eval/{kind}/{task_name(j)}", x
        upto = record.get("task")
        if isinstance(upto, int) and upto >= 0 and vals:
            trained = [x for v in vals[: upto + 1] if (x := _number(v)) is not None]
            if trained:
                yield f"eval/{kind}/mean_trained", sum(trained) / len(trained)
        for key in ("seconds", "env_steps_per_s"):
            if (x := _number(record.get(key))) is not None:
                yield f"eval/{key}", x
        return
    if event == "eval_start":
        j = record.get("task")
        if isinstance(j, int) and (x := _number(record.get("value"))) is not None:
            yield f"eval_start/{kind}/{task_name(j)}", x
        if not record.get("reused") and (x := _number(record.get("seconds"))) is not None:
            yield "eval_start/seconds", x
        return
    terms = [k for k in record if k.endswith("_loss")] if event == "update" else []
    skip = {terms[0]} if len(terms) == 1 and record.get(terms[0]) == record.get("loss") else set()
    for key, value in record.items():
        if key in _COORDINATES or key in BOOKKEEPING or key in skip:
            continue
        if (x := _number(value)) is not None:
            yield f"{event}/{key}", x
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                if (x := _number(v)) is not None:
                    yield f"{event}/{key}/{i}", x


def _optimizers(obj: Any) -> Iterator[tuple[str, Any]]:
    """(attribute name, optimizer) of the torch optimizers among `obj`'s own attributes (the
    learner core's is `optimizer`; a plugin's, such as a generator's, are not the learner's)."""
    import torch

    for name, value in vars(obj).items() if hasattr(obj, "__dict__") else ():
        if isinstance(value, torch.optim.Optimizer):
            yield name, value


def optimizer_stats(algo: Any) -> dict[str, float]:
    """`lr` and `grad_norm` of the algorithm's main optimizer (the attribute named `optimizer`, else
    the first found): its first group's learning rate and the L2 norm of the gradients it last
    stepped with (the parameters' `.grad`, read after `update()`; nothing is changed). Empty when
    the algorithm has no torch optimizer."""
    import torch

    found = list(_optimizers(algo))
    if not found:
        return {}
    opt = next((o for n, o in found if n == "optimizer"), found[0][1])
    out = {"lr": float(opt.param_groups[0]["lr"])}
    grads = [p.grad.detach() for g in opt.param_groups for p in g["params"] if p.grad is not None]
    if grads:
        with torch.no_grad():
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(x.float()) for x in grads]))
        out["grad_norm"] = float(norm)
    return out


def _key(record: Mapping[str, Any]) -> tuple[int, int] | None:
    """A record's position in the run's stream of records: (global step, rank of its event)."""
    rank = _RANK.get(str(record.get("event")))
    return None if rank is None else (int(record.get("step", 0)), rank)


class Tracker:
    """One tracker of a run: `log(record)` for every `log.jsonl` record, then `close()`. It logs a
    record only past the last one it logged (kept in `<folder>/.corl-logged.json`): the steps a
    resume redoes are logged once. It also times training steps between update records."""

    def __init__(self, folder: Path, config: Mapping[str, Any]) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.tasks = [str(t) for t in config.get("tasks") or []]
        self.metric = str(config.get("metric") or "success")
        try:
            mark = json.loads((folder / MARK_FILE).read_text())["last"]
            self.mark: tuple[int, int] | None = (int(mark[0]), int(mark[1]))
        except (OSError, ValueError, KeyError, TypeError, IndexError):
            self.mark = None
        self._ref: tuple[float, int] | None = None  # (time, global step) of the last record

    def log(self, record: Mapping[str, Any]) -> None:
        now = time.perf_counter()
        values = dict(scalars(record, self.tasks, self.metric))
        step = int(record.get("step", 0))
        # records are logged as their work ends: the time since the previous record (an evaluation's
        # end, a resume) over the steps since it is training time per step, evaluations left out
        if record.get("event") == "update" and self._ref is not None and step > self._ref[1]:
            values["update/step_time_s"] = max(now - self._ref[0], 0.0) / (step - self._ref[1])
        self._ref = (now, step)
        key = _key(record)
        if key is None:
            self.note(record)
            return
        if self.mark is not None and key <= self.mark:
            return  # logged before the resume
        self.write(record, values)
        self.mark = key
        self.flush()
        tmp = self.folder / f".{MARK_FILE}.tmp"
        tmp.write_text(json.dumps({"last": list(key)}))
        os.replace(tmp, self.folder / MARK_FILE)

    def write(self, record: Mapping[str, Any], values: dict[str, float]) -> None:
        raise NotImplementedError

    def note(self, record: Mapping[str, Any]) -> None:
        """A record with nothing to plot (a resume)."""

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


class TensorBoardTracker(Tracker):
    def __init__(self, run_dir: Path, config: Mapping[str, Any]) -> None:
        from torch.utils.tensorboard import SummaryWriter

        super().__init__(run_dir / "tensorboard", config)
        self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def write(self, record: Mapping[str, Any], values: dict[str, float]) -> None:
        step = int(record.get("step", 0))
        for name, value in values.items():
            self.writer.add_scalar(name, value, step)

    def flush(self) -> None:
        self.writer.flush()  # the mark never runs ahead of what is on disk

    def close(self) -> None:
        self.writer.close()


def _has_api_key(environ: Mapping[str, str], netrc_path: str | None = None) -> bool:
    """True when W&B would find an API key: `WANDB_API_KEY`, or a netrc entry for its host."""
    if environ.get("WANDB_API_KEY"):
        return True
    host = re.sub(r"^https?://", "", environ.get("WANDB_BASE_URL", "https://api.wandb.ai")).split("/")[0]
    path = netrc_path or environ.get("NETRC") or os.path.join(environ.get("HOME", os.path.expanduser("~")), ".netrc")
    try:
        return netrc.netrc(path).authenticators(host) is not None
    except (OSError, netrc.NetrcParseError):
        return False


def wandb_mode(environ: Mapping[str, str] | None = None, netrc_path: str | None = None) -> str:
    """`WANDB_MODE` when set; else online when an API key is there (logged in), offline otherwise."""
    env = os.environ if environ is None else environ
    mode = env.get("WANDB_MODE")
    if mode:
        return mode
    return "online" if _has_api_key(env, netrc_path) else "offline"


def launch_name(config: Mapping[str, Any]) -> str:
    """The run's folder under `--out` (`cw10/cod/cpu-seed0`, `cw10/cod/rehearsal_every2/cpu-seed0`)."""
    rc = config.get("run_config") or {}
    if rc.get("name"):
        return str(rc["name"])
    version = rc.get("data_version")
    stream = str(rc.get("stream", config.get("stream", ""))).replace(",", "+")
    stream += f"@{version}" if version not in (None, "small") else ""
    return f"{stream}/{rc.get('algo', config.get('algo'))}/{rc.get('preset', config.get('preset'))}-seed" \
           f"{rc.get('seed', config.get('seed'))}"


def wandb_settings(config: Mapping[str, Any], environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Project, entity, group, tags and name of a run's W&B run: the environment (what the
    `--wandb-*` options set) or the defaults (group: the run's folder without its seed)."""
    env = os.environ if environ is None else environ
    name = launch_name(config)
    group = re.sub(r"-seed\d+$", "", name)
    default_tags = [str(config.get(k)) for k in ("algo", "stream", "preset") if config.get(k) is not None]
    default_tags.append(f"data-{config.get('data_version') or 'small'}")
    extra = [t.strip() for t in env.get(WANDB_ENV["tags"], "").split(",") if t.strip()]
    return {"project": env.get(WANDB_ENV["project"]) or DEFAULT_PROJECT, "entity": env.get(WANDB_ENV["entity"]) or None,
            "group": env.get(WANDB_ENV["group"]) or group, "tags": list(dict.fromkeys(default_tags + extra)),
            "name": name}


class WandbTracker(Tracker):
    def __init__(self, run_dir: Path, config: Mapping[str, Any]) -> None:
        import wandb

        super().__init__(run_dir / "wandb", config)
        run_id = hashlib.sha256(str(run_dir.resolve()).encode()).hexdigest()[:16]
        kept = self.folder / WANDB_SETTINGS_FILE
        try:
            settings = json.loads(kept.read_text())  # a resume keeps the run's project, group and tags
        except (OSError, ValueError):
            settings = wandb_settings(config)
            kept.write_text(json.dumps(settings))
        self.settings = settings
        self.run = wandb.init(mode=wandb_mode(), dir=str(run_dir), id=run_id, resume="allow",
                              project=settings["project"], entity=settings["entity"], group=settings["group"],
                              tags=settings["tags"], name=settings["name"], config=dict(config),
                              settings=wandb.Settings(silent=True, console="off"))
        self.run.define_metric("*", step_metric="global_step")
        self.run.summary["tasks"] = {str(i): t for i, t in enumerate(self.tasks)}

    def write(self, record: Mapping[str, Any], values: dict[str, float]) -> None:
        if record.get("event") == "done":  # final results: the run's summary, not a one-point curve
            for k, v in values.items():
                self.run.summary[k.split("/", 1)[1]] = v
            return
        if values:
            self.run.log({**values, "global_step": int(record.get("step", 0))})

    def note(self, record: Mapping[str, Any]) -> None:
        if record.get("event") == "resume":
            with contextlib.suppress(Exception):
                self.run.summary["resumes"] = int(self.run.summary.get("resumes", 0) or 0) + 1

    def close(self) -> None:
        self.run.finish()


def open_trackers(names: tuple[str, ...], run_dir: Path, config: Mapping[str, Any]) -> list[Tracker]:
    """The trackers `names` of the run in `run_dir` (already checked by `check_tracker`)."""
    out: list[Tracker] = []
    for n in names:
        out.append(TensorBoardTracker(run_dir, config) if n == "tensorboard" else WandbTracker(run_dir, config))
    return out
