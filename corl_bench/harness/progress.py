"""A run's progress that counts training and evaluation: one display per run, with an honest ETA.

A run's wall time is training steps plus evaluations (on the `cpu` protocol of a cw10 CoD run the
evaluations are most of it), so the display counts both: `RunSchedule` lists every evaluation the
protocol will make (the start evaluation, each p_i(start), the in-task and end-of-task ones), and
`RunProgress` times training steps and each kind of evaluation as they happen. The time left is
steps left x measured seconds per step + evaluations left x measured seconds per evaluation, and
the bar's fraction is the elapsed share of elapsed + left. It says what the run is doing now (task,
train or eval phase), the mean over the tasks trained so far of the latest evaluation, and the loss.

- On a terminal: a live tqdm bar (`tqdm.auto`: a widget in a notebook).
- Written to a file or a pipe: one plain, uncut line every `LINE_EVERY_S` seconds.
- With `CORL_BENCH_PROGRESS_FILE=1` (what `--jobs` sets in its workers) the run also keeps
  `progress.json` in its directory up to date every few seconds, which the launching process reads
  to show every run's progress (`render_status`).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

#: Seconds between the plain lines of a run written to a file or pipe.
LINE_EVERY_S = 30.0
#: Seconds between refreshes of a live bar, and between writes of `progress.json`.
REFRESH_S = 1.0
STATUS_EVERY_S = 3.0
STATUS_FILE = "progress.json"
STATUS_ENV = "CORL_BENCH_PROGRESS_FILE"


@dataclass(frozen=True)
class RunSchedule:
    """The protocol's work of one run: training steps and evaluations (all positions, or one)."""

    n_tasks: int
    steps_per_task: int
    eval_steps: tuple[int, ...]
    trains_jointly: bool = False

    @property
    def total_steps(self) -> int:
        return self.n_tasks * self.steps_per_task

    def total_evals(self) -> tuple[int, int]:
        """(evaluations of every position, evaluations of one position) the run makes in all."""
        return 1 + self.n_tasks * len(self.eval_steps), 1 if self.trains_jointly else self.n_tasks

    def done_evals(self, state: Mapping[str, Any]) -> tuple[int, int]:
        """(full, single) evaluations done at a checkpoint's harness `state`."""
        if state.get("phase", "start") == "start":
            return 0, 0
        task, s = int(state["task"]), int(state["step_in_task"])
        full = 1 + task * len(self.eval_steps) + sum(1 for e in self.eval_steps if e <= s and e != self.steps_per_task)
        started = {int(r["eval_task"]) for r in state.get("start", [])}
        single = sum(1 for i in started if i <= task and not (self.trains_jointly and i > 0))
        return full, single


def _clock(seconds: float | None) -> str:
    """`1:02:03`, `4:05`, or `?` for an unknown duration."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(round(max(seconds, 0.0)))
    h, rem = divmod(s, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}" if h else f"{rem // 60}:{rem % 60:02d}"


def _in_notebook() -> bool:
    """True inside a Jupyter kernel, where `tqdm.auto` draws a widget."""
    ip = sys.modules.get("IPython")
    try:
        shell = ip.get_ipython() if ip is not None else None  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - any odd IPython: no widget
        return False
    return shell is not None and "IPKernelApp" in getattr(shell, "config", {})


class _Display:
    """Where a progress text goes: a live tqdm bar (terminal, notebook) or plain timed lines."""

    def __init__(self, desc: str, stream: IO[str] | None, disable: bool, position: int | None = None) -> None:
        self.position = position
        self.stream = sys.stderr if stream is None else stream
        self.disable = disable
        self.desc = desc
        self.bar: Any = None
        self.last_line = -math.inf
        if disable:
            return
        live = _in_notebook() or (hasattr(self.stream, "isatty") and self.stream.isatty())
        if live:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=1000, desc=desc, file=self.stream, dynamic_ncols=True, position=position,
                            leave=position is None, bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")

    def show(self, fraction: float, short: str, line: str, force: bool = False) -> None:
        """Update the bar (or, piped, write `line` when `LINE_EVERY_S` has passed or `force`)."""
        if self.disable:
            return
        if self.bar is not None:
            self.bar.n = int(round(1000 * min(max(fraction, 0.0), 1.0)))
            self.bar.set_postfix_str(short, refresh=True)
            return
        now = time.monotonic()
        if force or now - self.last_line >= LINE_EVERY_S:
            self.last_line = now
            self.stream.write(line + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class RunProgress:
    """The progress of one run (`corl_bench.harness.runner.Run`): steps through `update`,
    evaluations as the run's evaluator's observer, loss and evaluations as `log.jsonl` records
    (`log`, the tracker interface). Nothing it does changes what the run computes."""

    def __init__(self, run: Any, disable: bool = False, stream: IO[str] | None = None,
                 status_file: bool | None = None) -> None:
        st = run.state
        self.algo_name, self.seed = str(run.cfg.algo), int(run.cfg.seed)
        self.stream_name = str(run.cfg.stream)
        self.tasks = list(run.stream.task_names)
        self.schedule = RunSchedule(run.n, int(run.steps_per_task), tuple(run.eval_steps),
                                    bool(getattr(run.algo, "trains_jointly", False)))
        self.state = st
        self.steps_done = int(st["global_step"])
        self.full_done, self.single_done = self.schedule.done_evals(st)
        self.wall_before = float(st.get("wall_time_s", 0.0))
        self.t0 = time.perf_counter()
        self.train_s = 0.0
        self.train_steps = 0
        self.tick: float | None = None
        self.eval_times: dict[str, list[float]] = {"full": [], "single": []}
        self.current: tuple[str, float] | None = None  # (kind, start time) of the evaluation under way
        self.current_fraction = 0.0
        self.mean_trained: float | None = None
        self.loss: float | None = None
        self.metric = str(getattr(run.stream, "metric", "success"))
        self.display = _Display(f"{self.algo_name} seed {self.seed}", stream, disable)
        self.last_refresh = -math.inf
        path = Path(run.dir) / STATUS_FILE
        want = os.environ.get(STATUS_ENV) == "1" if status_file is None else status_file
        self.status_path = path if want else None
        self.last_status = -math.inf
        self.closed = False
        run.evaluator.observer = self
        self._evaluator = run.evaluator

    # ------------------------------------------------------------------ inputs
    def update(self, n: int = 1) -> None:
        """`n` training steps done (tqdm's signature, so the runner's loop reads as before)."""
        now = time.perf_counter()
        if self.tick is not None:
            self.train_s += now - self.tick
            self.train_steps += n
        self.tick = now
        self.steps_done += n
        self.refresh()

    def set_postfix_str(self, *_a: Any, **_k: Any) -> None:
        """Ignored: the display composes its own text from what it counts."""

    def log(self, record: Mapping[str, Any]) -> None:
        """A `log.jsonl` record: the loss of an update, the values of an evaluation."""
        if record.get("event") == "update" and isinstance(record.get("loss"), (int, float)):
            self.loss = float(record["loss"])
        elif record.get("event") == "eval":
            vals = record.get("values") or []
            upto = int(record.get("task", -1))
            if upto >= 0 and vals:
                self.mean_trained = float(sum(vals[: upto + 1]) / (upto + 1))

    def eval_begun(self, positions: Sequence[int], episodes: int, every: bool) -> None:
        """An evaluation starts: of every position (`every`) or of p_i(start)'s one."""
        self.current = ("full" if every else "single", time.perf_counter())
        self.current_fraction = 0.0
        self.refresh(force=True)

    def eval_progress(self, fraction: float) -> None:
        self.current_fraction = fraction
        self.refresh()

    def eval_ended(self, positions: Sequence[int], result: Any) -> None:
        if self.current is None:
            return
        kind, t = self.current
        self.eval_times[kind].append(time.perf_counter() - t)
        if kind == "full":
            self.full_done += 1
        else:
            self.single_done += 1
        self.current = None
        self.tick = None  # the next step's time starts after the evaluation
        self.refresh(force=True)

    # ----------------------------------------------------------------- outputs
    def _eval_s(self, kind: str) -> float | None:
        """Measured mean seconds of an evaluation of `kind`; the other kind scaled when unmeasured."""
        times = self.eval_times[kind]
        if times:
            return sum(times) / len(times)
        other = self.eval_times["single" if kind == "full" else "full"]
        if not other:
            return None
        m = sum(other) / len(other)
        n = max(1, self.schedule.n_tasks)
        return m / n if kind == "single" else m * n

    def seconds_left(self) -> float | None:
        """Training steps left x seconds per step + evaluations left x seconds per evaluation (None
        until both are measured)."""
        full_total, single_total = self.schedule.total_evals()
        steps_left = self.schedule.total_steps - self.steps_done
        step_s = self.train_s / self.train_steps if self.train_steps else None
        left = 0.0
        for kind, todo in (("full", full_total - self.full_done), ("single", single_total - self.single_done)):
            if todo <= 0:
                continue
            est = self._eval_s(kind)
            if est is None:
                return None
            if self.current is not None and self.current[0] == kind:
                left += max(est - (time.perf_counter() - self.current[1]), est * (1 - self.current_fraction) * 0.1)
                todo -= 1
            left += todo * est
        if steps_left > 0:
            if step_s is None:
                return None
            left += steps_left * step_s
        return left

    def elapsed(self) -> float:
        return self.wall_before + time.perf_counter() - self.t0

    def fraction(self, left: float | None) -> float:
        """The elapsed share of the run's time (by counts while the time left is unknown)."""
        if left is not None:
            el = self.elapsed()
            return el / (el + left) if el + left > 0 else 1.0
        full_total, single_total = self.schedule.total_evals()
        units = self.schedule.total_steps + (full_total + single_total) * max(1, self.schedule.steps_per_task // 10)
        done = self.steps_done + (self.full_done + self.single_done) * max(1, self.schedule.steps_per_task // 10)
        return done / units if units else 1.0

    def finished(self) -> bool:
        """Every step trained and every evaluation of every position made."""
        return self.steps_done >= self.schedule.total_steps and self.full_done >= self.schedule.total_evals()[0]

    def status(self) -> dict[str, Any]:
        """What the run is doing now, as `render_status` and `progress.json` hold it."""
        left = self.seconds_left()
        st = self.state
        i = min(int(st["task"]), self.schedule.n_tasks - 1)
        phase = "eval" if self.current is not None else ("done" if self.finished() else "train")
        if phase == "eval" and self.current is not None:
            what = {"full": "eval all tasks", "single": "eval p(start)"}[self.current[0]]
            if self.full_done == 0 and st.get("phase") == "start":
                what = "eval before training"
        else:
            what = phase
        return {"algo": self.algo_name, "stream": self.stream_name, "seed": self.seed, "task": i,
                "n_tasks": self.schedule.n_tasks, "task_name": self.tasks[i] if self.tasks else "",
                "phase": phase, "doing": what, "step_in_task": int(st.get("step_in_task", 0)),
                "steps_per_task": self.schedule.steps_per_task, "global_step": self.steps_done,
                "evals_done": self.full_done + self.single_done, "evals_total": sum(self.schedule.total_evals()),
                "mean_trained": self.mean_trained, "metric": self.metric, "loss": self.loss,
                "fraction": self.fraction(left), "elapsed_s": self.elapsed(), "left_s": left,
                "updated": time.time(), "pid": os.getpid()}

    def refresh(self, force: bool = False) -> None:
        """Redraw (at most every `REFRESH_S` unless `force`) and keep `progress.json` current."""
        now = time.monotonic()
        if self.closed or (not force and now - self.last_refresh < REFRESH_S):
            return
        self.last_refresh = now
        s = self.status()
        self.display.show(s["fraction"], short_text(s), render_status(s), force=False)
        if self.status_path is not None and (force or now - self.last_status >= STATUS_EVERY_S):
            self.last_status = now
            write_status(self.status_path, s)

    def close(self) -> None:
        """The last line (piped) or the finished bar; idempotent (the run closes it as a tracker too)."""
        if self.closed:
            return
        self.last_refresh = -math.inf
        s = self.status()
        self.display.show(s["fraction"], short_text(s), render_status(s), force=True)
        self.closed = True
        self.display.close()
        if self._evaluator.observer is self:
            self._evaluator.observer = None
        if self.status_path is not None:
            if self.finished():
                self.status_path.unlink(missing_ok=True)
            else:
                write_status(self.status_path, s)


def _metric_name(status: Mapping[str, Any]) -> str:
    return "success" if status.get("metric", "success") == "success" else "return"


def short_text(s: Mapping[str, Any]) -> str:
    """The live bar's text: `task 3/10 hammer-v3 train 1,200/3,000 | P(trained) 0.85 | loss 0.012 [4:10<12:30]`."""
    parts = [f"task {s['task'] + 1}/{s['n_tasks']} {s['task_name']} {s['doing']}"]
    if s["phase"] == "train":
        parts[0] += f" {s['step_in_task']:,}/{s['steps_per_task']:,}"
    if s.get("mean_trained") is not None:
        parts.append(f"{_metric_name(s)} so far {s['mean_trained']:.2f}")
    if s.get("loss") is not None:
        parts.append(f"loss {s['loss']:.3g}")
    return " | ".join(parts) + f" [{_clock(s['elapsed_s'])}<{_clock(s.get('left_s'))}]"


def render_status(s: Mapping[str, Any]) -> str:
    """One plain, uncut line of a run's status (piped output, `--jobs`)."""
    head = f"{s['algo']} on {s['stream']} seed {s['seed']}: {100 * s['fraction']:.0f}%"
    return (f"{head}, {short_text(s).rsplit(' [', 1)[0]}, evaluations {s['evals_done']}/{s['evals_total']}, "
            f"{_clock(s['elapsed_s'])} elapsed, {_clock(s.get('left_s'))} left")


def write_status(path: Path, status: Mapping[str, Any]) -> None:
    """`progress.json`, replaced whole (a reader never sees half of it); a failure is not the run's."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(status))
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)


def read_status(run_dir: Path) -> dict[str, Any] | None:
    """A run's `progress.json`, or None (not started, finished, or unreadable)."""
    try:
        return json.loads((Path(run_dir) / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return None


class JobsProgress:
    """`--jobs N`: every running run's progress, read from its `progress.json`; a live bar per run on
    a terminal (or notebook), else one plain line per running run every `LINE_EVERY_S` seconds."""

    def __init__(self, run_dirs: Sequence[Path], stream: IO[str] | None = None, disable: bool = False) -> None:
        self.dirs = [Path(d) for d in run_dirs]
        self.stream = sys.stderr if stream is None else stream
        self.disable = disable
        self.live = not disable and (_in_notebook() or (hasattr(self.stream, "isatty") and self.stream.isatty()))
        self.bars: dict[Path, _Display] = {}
        self.finished: set[Path] = set()
        self.last_lines = -math.inf

    def done(self, run_dir: Path) -> None:
        """A run finished: its bar goes."""
        d = Path(run_dir)
        self.finished.add(d)
        bar = self.bars.pop(d, None)
        if bar is not None:
            bar.close()

    def poll(self) -> None:
        """Read every unfinished run's status and show it."""
        if self.disable:
            return
        running = [(d, s) for d in self.dirs if d not in self.finished and (s := read_status(d)) is not None]
        if self.live:
            for d, s in running:
                bar = self.bars.get(d)
                if bar is None:
                    free = sorted(set(range(len(self.bars) + 1)) - {b.position for b in self.bars.values()})
                    bar = self.bars[d] = _Display(f"{s['algo']} seed {s['seed']}", self.stream, False,
                                                  position=free[0])
                bar.show(s["fraction"], short_text(s), "")
            return
        now = time.monotonic()
        if not running or now - self.last_lines < LINE_EVERY_S:
            return
        self.last_lines = now
        n_done = len(self.finished)
        self.stream.write(f"corl-run: {n_done}/{len(self.dirs)} runs done, {len(running)} running\n")
        for _d, s in running:
            self.stream.write(f"  {render_status(s)}\n")
        self.stream.flush()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars.clear()

