"""The continual protocol every algorithm goes through.

For each task of the stream: `begin_task`, `steps_per_task` calls of `update()`, `end_task`.
The protocol preset owns the budget: one `steps_per_task` for every algorithm (overridable with
`--steps-per-task`), never an algorithm preset's. Every task of the stream (future ones too) is
evaluated before any training (row k = -1 of the matrix), every `eval_every` steps (curves) and
at the end of each task (matrix rows); task i alone also right after `begin_task(i)`, before its
first update (p_i(start), for the paper's forward transfer). Joint learners (`trains_jointly`)
get every task's data before step 0 and run the same clock. Checkpoints at every task boundary
and every `checkpoint_every` steps; `resume(run_dir)` continues a killed run to the same
results. The harness owns the clock; algorithms never evaluate themselves or write results.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import platform
import resource
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from corl_bench import results
from corl_bench.algorithms import Algorithm, get_algorithm
from corl_bench.config import from_dict, to_dict
from corl_bench.data.checks import check_structure, nonfinite_counts
from corl_bench.data.errors import DatasetError
from corl_bench.fsutil import atomic_write_text
from corl_bench.harness.checkpoint import CheckpointStore
from corl_bench.harness.evaluation import BatchedEvaluator
from corl_bench.harness.identity import NOT_IDENTITY, IdentityMismatch, check_identity, run_identity
from corl_bench.harness.lock import check_free, run_lock
from corl_bench.harness.runconfig import (  # the run's definition and checks, re-exported here
    CPU_STEPS_PER_TASK,
    MAX_BATCH,
    PAPER_STEPS_PER_TASK,
    PROTOCOLS,
    Protocol,
    RunConfig,
    algorithm_config,
    build_stream,
    check_data_sizes,
    check_device,
    check_trackers,
    parse_obs_noise,
    tracker_names,
)
from corl_bench.jsonutil import loads
from corl_bench.machine import cpu_model, cpu_vector_isa
from corl_bench.metrics import FT_P0

LOG_FILE = "log.jsonl"


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


class RunFailed(RuntimeError):
    """An exception inside training or evaluation (a bug, not a usage error): its traceback is in
    the run's `error.log`, the last good checkpoint is kept, the message is one line pointing there."""


ERROR_FILE = "error.log"

#: Set (by a `--jobs` worker's watchdog, when the process that launched it is gone) to stop the run
#: in this process at its next checkpoint: an orphan does not train on unseen for hours.
STOP_AT_CHECKPOINT = threading.Event()


class RunStopped(RuntimeError):
    """The run stopped at a checkpoint on request (its launcher is gone); it resumes as any other."""


class RunDirectoryMoved(RuntimeError):
    """The run's directory was moved or removed while the run was live: it stops, in one line."""


def _peak_memory_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def _machine(device: str) -> dict[str, Any]:
    """Where the run ran (for the leaderboard's machine column): OS, CPU model, its vector
    instruction sets and count, GPU."""
    cpu = cpu_model()
    out: dict[str, Any] = {"platform": platform.platform(), "cpu": cpu, "cpu_isa": cpu_vector_isa(),
                           "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    if device.startswith("cuda") and torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return out


def _set_threads() -> None:
    """Torch intra-op threads for the run: `CORL_BENCH_THREADS` (default 1).

    The evaluator calls `act` with small batches every environment step; there, extra OpenMP
    threads cost more than they give, and on a shared CPU they spin (measured: a BC `act` at
    2 ms with one thread, 93 ms with two, while other processes held both cores).
    """
    n = int(os.environ.get("CORL_BENCH_THREADS", "1"))
    if n > 0 and torch.get_num_threads() != n:
        torch.set_num_threads(n)


class Run:
    """One run in one directory: build, train, evaluate, checkpoint, resume."""

    def __init__(self, cfg: RunConfig) -> None:
        if cfg.ft_p0 not in FT_P0:
            raise ValueError(f"ft_p0 must be one of {', '.join(FT_P0)}; got {cfg.ft_p0!r}")
        if not cfg.algo:
            raise ValueError("RunConfig.algo is empty: name a registered algorithm (corl-run --list shows them)")
        self.cfg = cfg
        self.dir = cfg.run_dir()
        self.spec = get_algorithm(cfg.algo)
        self.protocol = cfg.protocol()
        if self.protocol.steps_per_task < 1:
            raise ValueError(f"steps per task must be >= 1; got {self.protocol.steps_per_task}")
        self.steps_per_task = int(self.protocol.steps_per_task)
        self.algo_config = algorithm_config(self.spec, cfg.preset, cfg.overrides, self.steps_per_task)
        self.stream = build_stream(cfg)
        self.n = len(self.stream)
        ev = max(1, self.protocol.evals_per_task)
        self.eval_steps = sorted({max(1, round(self.steps_per_task * (k + 1) / ev)) for k in range(ev)})
        self.checkpoint_every = self.protocol.checkpoint_every or max(1, self.steps_per_task // 2)
        self.evaluator = BatchedEvaluator(self.stream.tasks, self.protocol.eval_episodes, cfg.seed)
        self.algo: Algorithm | None = None
        self.state: dict[str, Any] = {"task": 0, "step_in_task": 0, "global_step": 0, "phase": "start",
                                      "matrix": [], "curves": [], "start": [], "wall_time_s": 0.0, "began": [],
                                      "log_bytes": 0}
        self._log_file = None
        self._trackers: list[Any] = []
        self.store = CheckpointStore(self.dir / "checkpoints")
        self._held = contextlib.ExitStack()
        self._identity: dict[str, Any] | None = None
        #: Set by `reevaluate`: the run whose checkpoints this one evaluates (recorded in config.json).
        self.reevaluated_from: dict[str, Any] | None = None

    # ----------------------------------------------------------------- setup
    def numerics(self) -> dict[str, Any]:
        """The precision each phase actually uses (never just 'auto') and the CPU's vector ISA."""
        assert self.algo is not None
        d = self.algo.run_details()
        ac = d.get("bf16_autocast") or {}
        return {"requested": d.get("precision", "fp32"), "train": "bf16" if ac.get("train") else "fp32",
                "sample": "bf16" if ac.get("sample") else "fp32", "cpu_isa": cpu_vector_isa(),
                "torch_threads": torch.get_num_threads()}

    def config_record(self) -> dict[str, Any]:
        assert self.algo is not None
        return {"algo": self.cfg.algo, "stream": self.cfg.stream, "seed": self.cfg.seed, "preset": self.cfg.preset,
                "tasks": self.stream.task_names, "qualities": self.stream.qualities, "setting": self.stream.setting,
                "metric": self.stream.metric, "steps_per_task": self.steps_per_task,
                "eval_episodes": self.protocol.eval_episodes, "kept_data_fraction": self.algo.kept_data_fraction,
                "ft_p0": self.cfg.ft_p0, "algo_config": to_dict(self.algo_config), "protocol": to_dict(self.protocol),
                "run_config": to_dict(self.cfg), "eval_steps_in_task": self.eval_steps,
                "eval_seeds": {"base": int(self.evaluator.run_seed), "per_position": self.evaluator.seeds},
                "train_data": [], "device": self.cfg.device, "machine": _machine(self.cfg.device),
                "numerics": self.numerics(), "data_version": self.cfg.data_version or "small",
                "obs_noise": self.cfg.obs_noise,
                "python": platform.python_version(),
                "torch": torch.__version__, "command": " ".join(sys.argv),
                **({"reevaluated_from": self.reevaluated_from} if self.reevaluated_from else {})}

    def _check_seeds_disjoint(self, record: dict[str, Any]) -> None:
        eval_seeds = self.evaluator.all_seeds()
        for e in self.stream:
            d = e.dataset()
            try:
                check_structure(d.num_transitions, d.observations, d.actions, d.episode_index,
                                task_dims=(e.task.obs_dim, e.task.act_dim))
            except ValueError as exc:
                raise DatasetError(f"{d.path}: {exc}: not {e.name}'s data; nothing was written") from None
            bad = nonfinite_counts({"observations": d.observations, "actions": d.actions, "rewards": d.rewards})
            if bad:  # imported with --allow-nonfinite: training would diverge and blame the learning rate
                counts = ", ".join(f"{v:,} in {k}" for k, v in bad.items())
                raise DatasetError(f"{d.path} holds non-finite values ({counts}), which no method trains on; "
                                   "nothing was written")
            seeds = set(d.episode_index["seed"].tolist()) - {-1}
            overlap = eval_seeds & seeds
            if overlap:
                raise RuntimeError(f"evaluation seeds overlap the training data of {e.name} ({len(overlap)} "
                                   "episodes): choose another run seed")
            record["train_data"].append({"position": e.index, "task": e.name, "quality": e.quality,
                                         "path": d.path, "sha256": d.metadata.get("sha256"),
                                         "episodes": d.num_episodes, "collection_seed": d.metadata.get("seed")})
        if not self.cfg.mixed_data:
            check_data_sizes(record["train_data"], self.cfg.data_version)

    def identity_of(self, record: dict[str, Any]) -> dict[str, Any]:
        """This run's identity (corl_bench.harness.identity): its config as resolved, the data's sha256s
        (from `record`'s train_data), the code's results version."""
        return run_identity(to_dict(self.cfg), to_dict(self.algo_config), to_dict(self.protocol),
                            [d["sha256"] for d in record["train_data"]])

    def _check_config_json(self, record: dict[str, Any]) -> None:
        """config.json must still say what its own run_config resolves to: an edited label, config or
        data record would be published under this run's name."""
        stored = results.read_json(self.dir / results.CONFIG_FILE)

        known = set(stored.get("run_config") or {})  # a field added since the run started is not an edit

        def norm(rec: dict[str, Any], key: str) -> Any:
            v = rec.get(key)
            if key == "run_config" and isinstance(v, dict):
                v = {k: x for k, x in v.items() if k not in NOT_IDENTITY and k in known}
            if key == "train_data" and isinstance(v, list):
                v = [{k: x for k, x in d.items() if k != "path"} for d in v if isinstance(d, dict)]
            return json.loads(json.dumps(v, default=str))

        for key in ("algo", "stream", "seed", "preset", "tasks", "qualities", "steps_per_task", "eval_episodes",
                    "ft_p0", "algo_config", "protocol", "run_config", "data_version", "obs_noise", "train_data"):
            if norm(stored, key) != norm(record, key):
                if key == "train_data":
                    raise IdentityMismatch(f"{self.dir / results.CONFIG_FILE} records other training data than is on "
                                           "disk now (the datasets changed since the run started): it was not "
                                           "resumed and nothing was changed; restore the data, or start the run again")
                raise IdentityMismatch(f"{self.dir / results.CONFIG_FILE} was edited: its {key!r} is not what its "
                                       f"run_config resolves to; it was not resumed and nothing was changed; "
                                       f"restore config.json or start the run again")
        if isinstance(stored.get("identity"), dict) and stored["identity"].get("hash") != self._identity["hash"]:
            raise IdentityMismatch(f"{self.dir / results.CONFIG_FILE} records identity "
                                   f"{str(stored['identity'].get('hash'))[:12]}..., this run resolves to "
                                   f"{self._identity['hash'][:12]}...: it was not resumed and nothing was changed")

    def _build_algo(self) -> Algorithm:
        torch.manual_seed(self.cfg.seed)  # only for libraries that ignore per-object generators
        return self.spec.build(self.stream.info(), self.algo_config, device=self.cfg.device, seed=self.cfg.seed)

    # --------------------------------------------------------------- logging
    @property
    def log_path(self) -> Path:
        return self.dir / LOG_FILE

    def _log(self, record: dict[str, Any], tracked: dict[str, Any] | None = None) -> None:
        """One record in log.jsonl (what the algorithm logged: the golden files compare it bit for
        bit) and, with the harness's own measurements `tracked` (learning rate, gradient norm)
        added, in every tracker."""
        if self._log_file is None:
            self._log_file = open(self.log_path, "a")  # noqa: SIM115 - closed in close()
        self._log_file.write(json.dumps(record) + "\n")
        self._log_file.flush()
        for t in self._trackers:  # the same record, under the same names (corl_bench.harness.tracking)
            t.log({**record, **tracked} if tracked else record)

    def _truncate_log(self) -> None:
        """Cut log.jsonl back to what it held at the checkpoint, so that the steps redone after a
        resume are logged once (checkpoints older than this rule: drop records past its step)."""
        path = self.log_path
        if not path.exists():
            return
        size = self.state.get("log_bytes")
        if size is not None:
            with open(path, "r+b") as fh:
                if path.stat().st_size > size:
                    fh.truncate(size)
                size = min(size, path.stat().st_size)
                if size:  # never leave a broken last line: cut back to the last whole record
                    fh.seek(max(0, size - 65536))
                    tail = fh.read(size - max(0, size - 65536))
                    if not tail.endswith(b"\n"):
                        fh.truncate(max(0, size - 65536) + tail.rfind(b"\n") + 1)
            return
        g = self.state["global_step"]
        keep = [ln for ln in path.read_text().splitlines(keepends=True)
                if ln.strip() and json.loads(ln).get("step", 0) <= g]
        atomic_write_text(path, "".join(keep))

    def close(self) -> None:
        """Close the log, the trackers and the evaluation workers; the directory's lock is released
        whatever else fails (a notebook that keeps the process must not keep the lock)."""
        try:
            if self._log_file is not None:
                self._log_file.close()
                self._log_file = None
            trackers, self._trackers = self._trackers, []
            for t in trackers:
                t.close()
            self.evaluator.close()
        finally:
            self._held.close()

    def lock(self) -> None:
        """Own the run directory until `close` (RunDirectoryBusy if another process does)."""
        self._held.enter_context(run_lock(self.dir))

    def _clear_unstarted(self) -> None:
        """Remove what a start that died before its first checkpoint left (its rows would be
        appended to, its log doubled): with no checkpoint there is nothing to continue."""
        import shutil

        for name in (results.CURVES_FILE, results.MATRIX_FILE, results.START_FILE, results.METRICS_FILE,
                     results.SUMMARY_FILE, LOG_FILE):
            with contextlib.suppress(FileNotFoundError):
                (self.dir / name).unlink()
        shutil.rmtree(self.dir / "tensorboard", ignore_errors=True)
        shutil.rmtree(self.dir / "wandb", ignore_errors=True)

    # ------------------------------------------------------------ evaluation
    def _evaluate(self, after_task: int | None, train_task: int) -> np.ndarray:
        """Evaluate every position; a curve point of window `train_task` (-1: before any training,
        never part of a window) and, with `after_task`, a matrix row."""
        assert self.algo is not None
        res = self.evaluator.evaluate(self.algo)
        g = self.state["global_step"]
        names = self.stream.task_names
        curve = [{"step": g, "train_task": train_task, "eval_task": j, "task_name": names[j],
                  "value": float(res.values[j])} for j in range(self.n)]
        self.state["curves"] = [r for r in self.state["curves"] if r["step"] != g] + curve
        results.append_curves(self.dir, curve)
        if after_task is not None:
            rows = [{"after_task": after_task, "eval_task": j, "task_name": names[j], "value": float(res.values[j]),
                     "step": g, "episodes": self.evaluator.episodes} for j in range(self.n)]
            self.state["matrix"] = [r for r in self.state["matrix"] if r["after_task"] != after_task] + rows
            results.append_matrix(self.dir, rows)
        self._log({"event": "eval", "step": g, "task": train_task, "after_task": after_task,
                   "values": [float(v) for v in res.values], "env_steps": res.env_steps,
                   "env_steps_per_s": res.env_steps / max(res.seconds, 1e-9), "seconds": res.seconds})
        return res.values

    def _evaluate_start(self, i: int) -> float:
        """p_i(start): position i after `begin_task(i)` (data attached, normalizer fitted), before
        its first update. A joint learner has had every task's data since step 0, so for i > 0 its
        start is the end-of-window evaluation of position i - 1 (the same weights, same step)."""
        assert self.algo is not None
        g = self.state["global_step"]
        reused = self.algo.trains_jointly and i > 0
        if reused:
            value = next(r["value"] for r in self.state["matrix"] if r["after_task"] == i - 1 and r["eval_task"] == i)
            seconds, env_steps = 0.0, 0
        else:
            res = self.evaluator.evaluate(self.algo, positions=[i])
            value, seconds, env_steps = float(res.values[i]), res.seconds, res.env_steps
        row = {"eval_task": i, "task_name": self.stream.task_names[i], "value": value, "step": g,
               "episodes": self.evaluator.episodes}
        self.state["start"] = [r for r in self.state["start"] if r["eval_task"] != i] + [row]
        results.append_start(self.dir, [row])
        self._log({"event": "eval_start", "step": g, "task": i, "value": value, "reused": reused,
                   "env_steps": env_steps, "seconds": seconds})
        return value

    # ----------------------------------------------------------- checkpoints
    def _checkpoint(self, tag: str) -> Path:
        """latest.pt (and taskNN.pt at a task's end), verified, with latest.json describing it."""
        assert self.algo is not None
        if not self.dir.exists():
            raise RunDirectoryMoved(f"{self.dir} was moved or removed while this run was live, so it stopped before "
                                    "its next checkpoint; continue it where it now is with corl-run --resume NEW_DIR")
        self.state["log_bytes"] = self.log_path.stat().st_size if self.log_path.exists() else 0
        assert self._identity is not None
        payload = {"harness": self.state, "algo": self.algo.state_dict(), "run_config": to_dict(self.cfg),
                   "identity": self._identity}
        info = {"tag": tag, "task": self.state["task"], "step_in_task": self.state["step_in_task"],
                "global_step": self.state["global_step"], "phase": self.state["phase"], "n_tasks": self.n,
                "identity": self._identity["hash"]}
        saved = self.store.save(payload, info, task_file=f"{tag}.pt" if tag.startswith("task") else None)
        if STOP_AT_CHECKPOINT.is_set() and self.state["task"] < self.n:
            raise RunStopped(f"{self.dir}: stopped at its checkpoint (global step {self.state['global_step']}) because "
                             f"the corl-run that launched it is gone; continue with corl-run --resume {self.dir}")
        return saved

    # ------------------------------------------------------------------ main
    def _refuse_existing(self) -> None:
        if self.store.exists():
            raise FileExistsError(f"{self.dir} already holds a run; continue it with: corl-run --resume {self.dir} "
                                  "(or pick another --out or --tag)")

    def start(self) -> None:
        check_free(self.dir)  # a directory in use stops this run before it loads its data
        self._refuse_existing()
        check_trackers(self.cfg)
        self.algo = self._build_algo()
        record = self.config_record()
        self._check_seeds_disjoint(record)  # loads every dataset: nothing is written before they are good
        record["identity"] = self._identity = self.identity_of(record)
        self.lock()  # from here on this process owns the directory
        self._refuse_existing()  # another run may have checkpointed here while this one loaded its data
        self._clear_unstarted()
        results.write_config(self.dir, record)
        self._begin_trackers()

    def _begin_trackers(self) -> None:
        names = tracker_names(self.cfg)
        if names:
            from corl_bench.harness.tracking import open_trackers

            self._trackers = open_trackers(names, self.dir, results.read_json(self.dir / results.CONFIG_FILE))

    def load(self, previous: bool = False, trust: bool = False) -> None:
        """Restore from the latest checkpoint, verified (with `previous`, first make the previous
        one the latest again); the caller then calls `train`. The checkpoint must be this run's: its
        identity is checked against config.json and the datasets on disk before anything is changed
        (`trust` admits one that carries no identity or no sha256 record, written before they
        existed). The log is cut back to the checkpoint."""
        check_trackers(self.cfg)
        self.lock()
        if previous:
            self.store.restore_previous()
        ckpt = self.store.load(trust=trust)
        self.algo = self._build_algo()
        record = self.config_record()
        self._check_seeds_disjoint(record)  # the datasets on disk now, checksummed on load
        self._identity = self.identity_of(record)
        saved = ckpt.get("identity") if isinstance(ckpt.get("identity"), dict) else None
        if saved is not None or not trust:
            check_identity(saved, self._identity, str(self.store.dir / self.store.LATEST))
        self._check_config_json(record)
        self.state = ckpt["harness"]
        self.state.setdefault("start", [])
        self._truncate_log()
        # the algorithm's data references are re-established by begin_task, then its state is loaded
        for i in self.state["began"]:
            self.algo.begin_task(i, self.stream[i].task, self.stream[i].dataset())
        self.algo.load_state_dict(ckpt["algo"])
        self._begin_trackers()
        self._log({"event": "resume", "step": self.state["global_step"], "task": self.state["task"],
                   "step_in_task": self.state["step_in_task"]})

    def train(self, progress: bool = True) -> Path:
        """Train and evaluate to the end of the stream (from wherever the state is); an exception
        that is not an interrupt or a divergence becomes RunFailed, its traceback kept in error.log."""
        try:
            return self._train(progress)
        except OSError as exc:
            if not self.dir.exists():
                raise RunDirectoryMoved(f"{self.dir} was moved or removed while this run was live, so it stopped "
                                        "(its files go where the directory went); continue it there with "
                                        "corl-run --resume NEW_DIR") from exc
            raise
        except (KeyboardInterrupt, TrainingDiverged, RunStopped, RunDirectoryMoved):
            raise
        except Exception as exc:
            import traceback

            path = self.dir / ERROR_FILE
            atomic_write_text(path, "".join(traceback.format_exception(exc)))
            where = f"task {self.state['task']}, step {self.state['step_in_task']}"
            raise RunFailed(f"{self.cfg.algo} failed at {where} ({type(exc).__name__}: "
                            f"{' '.join(str(exc).split())[:200]}); the traceback is in {path}; the last good "
                            f"checkpoint is kept (corl-run --resume {self.dir} once it is fixed)") from exc

    def _train(self, progress: bool = True) -> Path:
        assert self.algo is not None
        from corl_bench.harness.progress import RunProgress
        from corl_bench.harness.tracking import optimizer_stats

        algo = self.algo
        st = self.state
        t_start = time.perf_counter() - st["wall_time_s"]
        bar = RunProgress(self, disable=not progress)  # training and evaluations, one display
        self._trackers.append(bar)  # it reads the loss and the evaluations from the log's records
        try:
            if st["phase"] == "start":
                self._evaluate(after_task=-1, train_task=-1)
                st["phase"] = "train"
                if algo.trains_jointly:
                    for e in self.stream:
                        algo.begin_task(e.index, e.task, e.dataset())
                    st["began"] = list(range(self.n))
                self._checkpoint("start")
            while st["task"] < self.n:
                i = st["task"]
                entry = self.stream[i]
                if st["step_in_task"] == 0:
                    if not algo.trains_jointly and i not in st["began"]:
                        algo.begin_task(i, entry.task, entry.dataset())
                        st["began"] = [i]
                    if all(r["eval_task"] != i for r in st["start"]):
                        self._evaluate_start(i)
                while st["step_in_task"] < self.steps_per_task:
                    logs = algo.update()
                    loss = float(logs.get("loss", 0.0))
                    st["step_in_task"] += 1
                    st["global_step"] += 1
                    s, g = st["step_in_task"], st["global_step"]
                    if not math.isfinite(loss):
                        raise TrainingDiverged(
                            f"{self.cfg.algo}: loss became {loss} at task {i} ({entry.name}), step {s}. The last "
                            f"good checkpoint is kept in {self.dir / 'checkpoints'}; lower the learning rate "
                            f"(--set lr=...) or check the data, then corl-run --resume {self.dir}")
                    bar.update(1)
                    if g % self.protocol.log_every == 0 or s == self.steps_per_task:
                        self._log({"event": "update", "step": g, "task": i, **{k: float(v) for k, v in logs.items()}},
                                  tracked=optimizer_stats(algo))
                    if s in self.eval_steps and s != self.steps_per_task:
                        self._evaluate(after_task=None, train_task=i)
                    if s == self.steps_per_task:
                        break
                    st["wall_time_s"] = time.perf_counter() - t_start
                    if g % self.checkpoint_every == 0:
                        self._checkpoint("periodic")
                    if self.cfg.stop_after_steps is not None and g >= self.cfg.stop_after_steps:
                        raise KeyboardInterrupt(f"stop_after_steps={self.cfg.stop_after_steps}")
                if not algo.trains_jointly:
                    algo.end_task(i, entry.task, entry.dataset())
                    st["began"] = []
                elif i == self.n - 1:
                    for e in self.stream:
                        algo.end_task(e.index, e.task, e.dataset())
                self._evaluate(after_task=i, train_task=i)
                st["task"] += 1
                st["step_in_task"] = 0
                st["wall_time_s"] = time.perf_counter() - t_start
                self._checkpoint(f"task{i:02d}")
                if self.cfg.stop_after_steps is not None and st["global_step"] >= self.cfg.stop_after_steps \
                        and st["task"] < self.n:
                    raise KeyboardInterrupt(f"stop_after_steps={self.cfg.stop_after_steps}")
        finally:
            bar.close()
        st["phase"] = "done"
        wall = time.perf_counter() - t_start
        metrics = results.write_metrics(self.dir, ft_p0=self.cfg.ft_p0)
        results.write_summary(self.dir, {"wall_time_s": round(wall, 2), "peak_memory_mb": round(_peak_memory_mb(), 1),
                                         "global_steps": st["global_step"], "parameters": algo.num_parameters(),
                                         **({"algorithm": d} if (d := algo.run_details()) else {}),
                                         "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        self._log({"event": "done", "step": st["global_step"], "wall_time_s": wall,
                   **{k: v for k, v in metrics.items() if isinstance(v, (int, float))}})
        return self.dir

    def evaluate_checkpoints(self, source: CheckpointStore, progress: bool = True) -> Path:
        """Evaluate, instead of training, the weights of another run's task-boundary checkpoints
        (`source`: each verified, and carrying the identity `reevaluated_from` names): the
        evaluation before training and p_0(start) with the freshly built learner (the same seed
        builds the same weights), p_i(start) from task i-1's checkpoint after `begin_task(i)`, and
        matrix row i from task i's, each at the source's global step. Writes this run's matrix,
        start evaluations, metrics and summary."""
        from corl_bench.harness.progress import RunProgress

        st = self.state
        total = self.n * self.steps_per_task
        st["global_step"] = total  # no training here: the display counts evaluations only
        self.algo = self._build_algo()
        bar = RunProgress(self, disable=not progress)
        self._trackers.append(bar)
        t0 = time.perf_counter()
        want = (self.reevaluated_from or {}).get("identity")

        def load(i: int) -> None:
            name = f"task{i:02d}.pt"
            ckpt = source.load_task_file(name)
            ident = ckpt.get("identity") if isinstance(ckpt.get("identity"), dict) else {}
            if want is not None and ident.get("hash") != want:
                raise IdentityMismatch(f"{source.dir / name} was written by another run than the one its "
                                       "config.json describes (identity hash differs); it was not evaluated")
            self.algo = self._build_algo()
            for j in ckpt["harness"]["began"]:
                self.algo.begin_task(j, self.stream[j].task, self.stream[j].dataset())
            self.algo.load_state_dict(ckpt["algo"])
            st["global_step"] = int(ckpt["harness"]["global_step"])

        try:
            st["global_step"] = 0
            self._evaluate(after_task=-1, train_task=-1)
            st["phase"] = "train"
            if self.algo.trains_jointly:
                for e in self.stream:
                    self.algo.begin_task(e.index, e.task, e.dataset())
            for i in range(self.n):
                st["task"] = i
                if not self.algo.trains_jointly:
                    if i > 0:  # loaded again for row i-1, whose evaluation here moved the sampler
                        load(i - 1)  # state the source's p_i(start) continued
                    self.algo.begin_task(i, self.stream[i].task, self.stream[i].dataset())
                self._evaluate_start(i)
                load(i)
                self._evaluate(after_task=i, train_task=i)
        finally:
            bar.close()
        st["task"], st["phase"] = self.n, "done"
        wall = time.perf_counter() - t0
        metrics = results.write_metrics(self.dir, ft_p0=self.cfg.ft_p0)
        results.write_summary(self.dir, {"wall_time_s": round(wall, 2), "peak_memory_mb": round(_peak_memory_mb(), 1),
                                         "global_steps": total, "parameters": self.algo.num_parameters(),
                                         "reevaluated_from": self.reevaluated_from,
                                         "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        self._log({"event": "done", "step": total, "wall_time_s": wall, "reevaluation": True,
                   **{k: v for k, v in metrics.items() if isinstance(v, (int, float))}})
        return self.dir


def run(cfg: RunConfig, progress: bool = True) -> Path:
    """Run `cfg` from the start; returns the run directory."""
    _set_threads()
    r = Run(cfg)
    try:
        r.start()
        return r.train(progress=progress)
    finally:
        r.close()


def read_run_config(run_dir: str | os.PathLike) -> RunConfig:
    """The `RunConfig` stored in a run directory."""
    record = loads((Path(run_dir) / "config.json").read_text(), f"{run_dir}/config.json")
    cfg = from_dict(RunConfig, record["run_config"])
    # the run continues in place, wherever the directory now lives
    return dataclasses.replace(cfg, out=str(Path(run_dir).parent), name=Path(run_dir).name,
                               stop_after_steps=None)


def launch_name(run_dir: str | os.PathLike) -> Path:
    """The run's path relative to the `--out` it was launched under (`<stream>/<algo>/<preset>-seed<seed>`
    or its `name`), wherever the directory now lives: where `--publish` puts it."""
    record = loads((Path(run_dir) / "config.json").read_text(), f"{run_dir}/config.json")
    cfg = from_dict(RunConfig, record["run_config"])
    return cfg.run_dir().relative_to(Path(cfg.out))


def is_finished(run_dir: str | os.PathLike) -> bool:
    """True when the run trained every task and wrote its metrics and summary."""
    run_dir = Path(run_dir)
    marker = run_dir / "checkpoints" / "latest.json"
    if not ((run_dir / results.SUMMARY_FILE).exists() and (run_dir / results.METRICS_FILE).exists()
            and marker.exists() and (run_dir / results.CONFIG_FILE).exists()):
        return False
    try:
        latest = loads(marker.read_text())
        n = len(loads((run_dir / results.CONFIG_FILE).read_text())["tasks"])
    except (OSError, ValueError, KeyError):
        return False
    return int(latest.get("task", -1)) >= n


def reevaluation_config(source: str | os.PathLike, overrides: list[str] | tuple[str, ...] = (),
                        eval_episodes: int | None = None, out: str | os.PathLike | None = None) -> RunConfig:
    """The `RunConfig` of a re-evaluation of the finished run `source`: its own, with `overrides`
    of the algorithm's `evaluation_fields` (and another `eval_episodes`) added, in a sibling folder
    named after them (`<stream>/<algo>/temperature0/<preset>-seed<k>`; a source in a folder of its
    own gets `<folder>-temperature0`), under `out`
    (default: where the source was launched). ValueError naming the fix for a field training reads."""
    source = Path(source)
    if not (source / results.CONFIG_FILE).exists():
        raise FileNotFoundError(f"{source} holds no run (no config.json there); give a run directory, "
                                "e.g. runs/cw10/cod/cpu-seed0")
    if not is_finished(source):
        raise ValueError(f"{source} is not a finished run (no metrics.json, or checkpoints short of its last task); "
                         f"finish it first with corl-run --resume {source}")
    cfg = read_run_config(source)
    spec = get_algorithm(cfg.algo)
    allowed = spec.load().evaluation_fields
    spec.make_config(cfg.preset, list(cfg.overrides) + list(overrides))  # unknown keys: close-match suggestions
    keys = [o.split("=", 1)[0].strip() for o in overrides]
    bad = [k for k in keys if k not in allowed]
    if bad:
        can = f"those of {cfg.algo} are {', '.join(sorted(allowed))}" if allowed else f"{cfg.algo} has none"
        raise ValueError(f"--reevaluate changes only settings that training never reads; {', '.join(bad)} "
                         f"{'is' if len(bad) == 1 else 'are'} read in training ({can}); train a new run for it")
    if eval_episodes is not None and eval_episodes < 1:
        raise ValueError("--eval-episodes must be >= 1")
    parts = [f"{k}{o.split('=', 1)[1].strip()}" for k, o in zip(keys, overrides)]
    if eval_episodes is not None:
        parts.append(f"eval_episodes{eval_episodes}")
    folder = "-".join(parts) or "reevaluated"
    rel = launch_name(source)
    root = Path(out) if out is not None else source.resolve().parents[len(rel.parts) - 1]
    if len(rel.parts) >= 4:  # already in a folder of its own (a sweep point, a tag)
        name = rel.parent.parent / f"{rel.parent.name}-{folder}" / rel.name
    else:
        name = rel.parent / folder / rel.name
    return dataclasses.replace(cfg, overrides=tuple(cfg.overrides) + tuple(overrides), out=str(root), name=str(name),
                               eval_episodes=eval_episodes if eval_episodes is not None else cfg.eval_episodes,
                               stop_after_steps=None)


def reevaluate(source: str | os.PathLike, overrides: list[str] | tuple[str, ...] = (),
               eval_episodes: int | None = None, out: str | os.PathLike | None = None,
               progress: bool = True) -> Path:
    """Evaluate a finished run's weights again with evaluation-time settings changed (a sampler's
    temperature, more evaluation episodes), in a run directory of its own (`reevaluation_config`):
    the same weights on the same evaluation episodes, so it pairs with the source by seed and by
    weights. A deterministic learner evaluated with nothing changed gives the source's numbers
    exactly; a sampling planner gives a fresh draw of its sampling noise. A re-evaluation already
    finished is left as it is; one interrupted starts again (it only evaluates)."""
    source = Path(source)
    cfg = reevaluation_config(source, overrides, eval_episodes, out)
    record = results.read_json(source / results.CONFIG_FILE)
    origin = {"run": str(launch_name(source)), "identity": (record.get("identity") or {}).get("hash"),
              "changed": list(overrides) + ([f"eval_episodes={eval_episodes}"] if eval_episodes is not None else [])}
    target = cfg.run_dir()
    if (target / results.METRICS_FILE).exists() and (target / results.SUMMARY_FILE).exists():
        done = results.read_json(target / results.CONFIG_FILE).get("reevaluated_from") or {}
        if done.get("identity") == origin["identity"]:
            return target
    _set_threads()
    r = Run(cfg)
    r.reevaluated_from = origin
    try:
        r.start()
        return r.evaluate_checkpoints(CheckpointStore(source / "checkpoints"), progress=progress)
    finally:
        r.close()


def resume(run_dir: str | os.PathLike, progress: bool = True, stop_after_steps: int | None = None,
           previous_checkpoint: bool = False, trust_checkpoint: bool = False) -> Path:
    """Continue a killed run from its latest checkpoint (verified; with `previous_checkpoint`, from
    the one before it); ends with the results of an unbroken run. A finished run is left as it is
    (nothing is rewritten or logged)."""
    run_dir = Path(run_dir)
    if not CheckpointStore(run_dir / "checkpoints").exists():
        raise FileNotFoundError(f"{run_dir} has no checkpoint to resume from (expected checkpoints/latest.pt)")
    if is_finished(run_dir) and not previous_checkpoint:
        return run_dir
    _set_threads()
    cfg = dataclasses.replace(read_run_config(run_dir), stop_after_steps=stop_after_steps)
    check_device(cfg.device)  # a run recorded on a GPU, resumed where there is none: one line, nothing touched
    r = Run(cfg)
    try:
        r.load(previous=previous_checkpoint, trust=trust_checkpoint)
        return r.train(progress=progress)
    finally:
        r.close()


__all__ = ["CPU_STEPS_PER_TASK", "ERROR_FILE", "LOG_FILE", "MAX_BATCH", "PAPER_STEPS_PER_TASK", "PROTOCOLS", "Protocol",
           "Run", "RunConfig", "RunDirectoryMoved", "RunFailed", "RunStopped", "STOP_AT_CHECKPOINT", "TrainingDiverged",
           "algorithm_config", "build_stream", "check_data_sizes", "check_device", "check_trackers", "is_finished",
           "launch_name", "parse_obs_noise", "read_run_config", "reevaluate", "reevaluation_config", "resume", "run",
           "tracker_names"]
