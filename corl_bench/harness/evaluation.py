"""The one evaluation protocol: every episode of every task steps together, and the algorithm's
`act` is called for whole batches of environments.

Environments are built once per run and reset with fixed evaluation seeds, disjoint from the
seeds of the training data, so every evaluation of a run sees the same starts and goals.
Success = `info["success"]` was ever 1 in the episode; return = undiscounted sum of rewards.
On success-metric tasks an episode stops at its first success: the metric is already decided,
so the remaining steps would cost time and change nothing (their returns are then partial).

Schedule. The evaluation episodes are dealt into `groups` fixed groups (episode r goes to group
r % groups). Each environment step is taken group by group: `act` on the group's live episodes,
then their environments step. With `env_workers >= 1` the environments live in worker processes
and a group's environments step there while `act` plans the next group, so planning and physics
overlap on two cores (a diffusion planner and Meta-World's physics cost about the same per step).
The sequence of `act` calls and their inputs does not depend on `env_workers`, so results are the
same with and without workers (tested); only the wall time changes.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import subprocess
import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from corl_bench.envs import episode_seed
from corl_bench.tasks import TaskSpec

EVAL_SEED_BASE = 1_000_003  # env seeds of evaluation; data collection uses small seeds (0, 1, ...)
MIN_ENVS_FOR_WORKERS = 8  # below this, a worker's messages cost more than the overlap gains
OBSERVE_EVERY_S = 1.0  # seconds between an evaluation's progress reports to its observer


def eval_episode_seeds(run_seed: int, position: int, episodes: int) -> list[int]:
    """The reset seeds of the evaluation episodes of stream position `position`."""
    return [episode_seed(EVAL_SEED_BASE + run_seed, position * 100_000 + e) for e in range(episodes)]


def default_env_workers(num_envs: int) -> int:
    """`CORL_BENCH_ENV_WORKERS` if set, else on a machine with >= 2 CPUs one worker process per CPU
    and per `MIN_ENVS_FOR_WORKERS` environments, else 0 (environments step in this process; also
    inside a daemonic process, which may not start children).

    Two workers on two CPUs, though the planner needs one of them too, because that was faster
    (`benchmarks/bench_eval.py`, 200 environments, idle 2-core AMD EPYC): BC 1,672 env steps/s
    against 1,059-1,295 with one worker; CoD replanning every 4th step 991 against 730, and
    every step 452 against 394-486 (the planner's own rate bounds that one)."""
    env = os.environ.get("CORL_BENCH_ENV_WORKERS")
    if env is not None:
        try:
            return max(0, int(env))
        except ValueError:
            raise ValueError(f"CORL_BENCH_ENV_WORKERS must be an integer, got {env!r}") from None
    if mp.current_process().daemon:  # e.g. a multiprocessing pool worker: it may not have children
        return 0
    cpus = os.cpu_count() or 1
    return min(cpus, num_envs // MIN_ENVS_FOR_WORKERS) if cpus >= 2 else 0


class EvalObserver(Protocol):
    """What an evaluator tells an observer (a progress display): begin, progress as a fraction, end."""

    def eval_begun(self, positions: Sequence[int], episodes: int, every: bool) -> None: ...

    def eval_progress(self, fraction: float) -> None: ...

    def eval_ended(self, positions: Sequence[int], result: EvalResult) -> None: ...


@dataclass
class EvalResult:
    """Per-task values (success rate or mean return) and per-episode details."""

    values: np.ndarray  # (I,)
    returns: np.ndarray  # (I, E)
    successes: np.ndarray  # (I, E) bool
    lengths: np.ndarray  # (I, E)
    env_steps: int
    seconds: float


def _step_envs(envs: list, rows: Sequence[int], actions: np.ndarray) -> tuple[np.ndarray, ...]:
    """Step `envs[r]` with `actions[k]` for the k-th row: (obs, reward, done, success) arrays."""
    obs, rew, done, succ = [], np.zeros(len(rows)), np.zeros(len(rows), bool), np.zeros(len(rows), bool)
    for k, r in enumerate(rows):
        o, reward, term, trunc, info = envs[r].step(actions[k])
        obs.append(o)
        rew[k], done[k], succ[k] = reward, term or trunc, info.get("success", 0.0) >= 1.0
    return np.stack(obs), rew, done, succ


def _env_worker(conn_in: Any, conn_out: Any) -> None:
    """A worker process: builds its environments, then answers reset/step/close messages. It
    ignores Ctrl-C (the parent stops it, and a traceback per worker would bury the parent's line)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        specs = conn_in.recv()
        envs = [task.make_env(seed=seed) for task, seed in specs]
        conn_out.send(("ready", None))
    except (EOFError, OSError):  # the parent is gone (Ctrl-C while the environments were built)
        return
    except Exception:  # noqa: BLE001 - the parent re-raises it with the worker's traceback
        with contextlib.suppress(OSError):
            conn_out.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            kind, payload = conn_in.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        try:
            try:
                if kind == "reset":
                    out: Any = np.stack([envs[r].reset(seed=s)[0] for r, s in payload])
                elif kind == "step":
                    out = _step_envs(envs, *payload)
                else:
                    for e in envs:
                        e.close()
                    conn_out.send(("ok", None))
                    return
                conn_out.send(("ok", out))
            except (BrokenPipeError, EOFError):
                raise
            except Exception:  # noqa: BLE001
                conn_out.send(("error", traceback.format_exc()))
        except (BrokenPipeError, EOFError):  # the parent stopped listening (Ctrl-C): nothing left to tell it
            return


class _Worker:
    """One environment worker: a fresh `python -m corl_bench.harness.evaluation` process talking
    over two pipes (not `multiprocessing.Process`: its spawn mode re-imports the caller's main
    script, which breaks scripts without a `__main__` guard, and forking a process that holds
    torch's thread pools is unsafe)."""

    def __init__(self, specs: list[tuple[TaskSpec, int]]) -> None:
        from multiprocessing.connection import Connection

        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        self.proc = subprocess.Popen([sys.executable, "-m", "corl_bench.harness.evaluation", "--worker",
                                      str(to_child_r), str(from_child_w)], pass_fds=(to_child_r, from_child_w),
                                     stdin=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        self.send_conn = Connection(to_child_w, readable=False)
        self.recv_conn = Connection(from_child_r, writable=False)
        self._mid = False  # True while a message is half in the pipe (see close)
        self.send(specs)

    def send(self, msg: Any) -> None:
        self._mid = True  # until the message is whole in the pipe: an exception here leaves it cut
        self.send_conn.send(msg)
        self._mid = False

    def recv(self) -> Any:
        self._mid = True
        out = self.recv_conn.recv()
        self._mid = False
        return out

    def close(self) -> None:
        """Ask the worker to close its environments and wait (10 s at most); a worker whose pipe was
        cut mid-message (Ctrl-C inside a send or receive) is killed instead, since the two ends no
        longer agree where a message starts."""
        if not self._mid:
            with contextlib.suppress(OSError, EOFError):
                self.send_conn.send(("close", None))
                if self.recv_conn.poll(10):
                    self.recv_conn.recv()
        self.send_conn.close()
        self.recv_conn.close()
        try:
            self.proc.wait(timeout=0 if self._mid else 10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class _Workers:
    """Environment worker processes; environment r of the evaluator lives in worker r % n."""

    def __init__(self, specs: list[tuple[TaskSpec, int]], n: int) -> None:
        self.n = n
        self.conns: list[_Worker] = []
        try:
            for w in range(n):
                self.conns.append(_Worker(specs[w::n]))
            for c in self.conns:
                self._answer(c)
        except BaseException:  # Ctrl-C or a failed build: no worker outlives its evaluator
            self.close()
            raise

    def _answer(self, conn: Any) -> Any:
        try:
            kind, payload = conn.recv()
        except EOFError:
            raise RuntimeError("an evaluation worker process died (out of memory or killed?)") from None
        if kind == "error":
            raise RuntimeError(f"an evaluation environment failed in its worker process:\n{payload}")
        return payload

    def local(self, rows: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """(worker, positions in `rows`) of the rows each worker holds."""
        return [(w, np.flatnonzero(rows % self.n == w)) for w in range(self.n) if np.any(rows % self.n == w)]

    def reset(self, rows: np.ndarray, seeds: Sequence[int]) -> np.ndarray:
        parts = self.local(rows)
        for w, pos in parts:
            self.conns[w].send(("reset", [(int(rows[p]) // self.n, int(seeds[p])) for p in pos]))
        obs = [None] * len(rows)
        for w, pos in parts:
            for p, o in zip(pos, self._answer(self.conns[w]), strict=True):
                obs[p] = o
        return np.stack(obs)

    def send_step(self, rows: np.ndarray, actions: np.ndarray) -> list[tuple[int, np.ndarray]]:
        parts = self.local(rows)
        for w, pos in parts:
            self.conns[w].send(("step", ([int(r) // self.n for r in rows[pos]], actions[pos])))
        return parts

    def receive_step(self, parts: list[tuple[int, np.ndarray]], size: int) -> tuple[np.ndarray, ...]:
        out: list[np.ndarray | None] = [None, None, None, None]
        for w, pos in parts:
            for k, arr in enumerate(self._answer(self.conns[w])):
                if out[k] is None:
                    out[k] = np.zeros((size,) + arr.shape[1:], arr.dtype)
                out[k][pos] = arr
        return tuple(out)  # type: ignore[return-value]

    def close(self) -> None:
        for c in self.conns:
            c.close()


class BatchedEvaluator:
    """Runs `episodes` evaluation episodes on each task of a stream, all in one batch.

    `groups` (default 2) fixes the `act` schedule (see the module docstring); `env_workers`
    (default `default_env_workers`) only decides where environments step.
    """

    def __init__(self, tasks: Sequence[TaskSpec], episodes: int, run_seed: int, stop_on_success: bool = True,
                 *, groups: int = 2, env_workers: int | None = None) -> None:
        if episodes < 1:
            raise ValueError("evaluation needs at least one episode per task")
        if groups < 1:
            raise ValueError("groups must be >= 1")
        self.tasks = list(tasks)
        self.episodes = episodes
        self.run_seed = run_seed
        self.stop_on_success = stop_on_success
        self.groups = groups
        n_envs = len(self.tasks) * episodes
        self.env_workers = default_env_workers(n_envs) if env_workers is None else max(0, int(env_workers))
        self.seeds = [eval_episode_seeds(run_seed, j, episodes) for j in range(len(self.tasks))]
        self._envs: list | None = None
        self._workers: _Workers | None = None
        self.task_index = np.repeat(np.arange(len(self.tasks)), episodes)
        #: Told when an evaluation begins, how far it is, and when it ends (`EvalObserver`), e.g. by
        #: the run's progress display; it only reads, so results do not depend on it.
        self.observer: EvalObserver | None = None

    def _env_specs(self) -> list[tuple[TaskSpec, int]]:
        return [(t, EVAL_SEED_BASE + self.run_seed) for t in self.tasks for _ in range(self.episodes)]

    @property
    def envs(self) -> list:
        """The environments in this process (built on first use)."""
        if self._envs is None:
            self._envs = [t.make_env(seed=s) for t, s in self._env_specs()]
        return self._envs

    def start(self) -> None:
        """Build the environments (in their worker processes, or here) before the first evaluation."""
        if self.env_workers and self._workers is None:
            self._workers = _Workers(self._env_specs(), self.env_workers)
        elif not self.env_workers:
            self.envs  # noqa: B018 - builds them

    def all_seeds(self) -> set[int]:
        return {s for row in self.seeds for s in row}

    def evaluate(self, algo, positions: Sequence[int] | None = None) -> EvalResult:
        """Evaluate `algo` on the given stream positions (default: all)."""
        t0 = time.perf_counter()
        n_tasks = len(self.tasks)
        every = positions is None
        positions = list(range(n_tasks)) if positions is None else list(positions)
        rows = np.concatenate([np.arange(j * self.episodes, (j + 1) * self.episodes) for j in positions])
        self.start()
        task_index = self.task_index[rows]
        seeds = [self.seeds[r // self.episodes][r % self.episodes] for r in rows]
        if self._workers is not None:
            obs = self._workers.reset(rows, seeds)
        else:
            obs = np.stack([self.envs[r].reset(seed=s)[0] for r, s in zip(rows, seeds, strict=True)])
        n = len(rows)
        active = np.ones(n, bool)
        ret = np.zeros(n)
        succ = np.zeros(n, bool)
        length = np.zeros(n, np.int64)
        stop_early = np.array([self.stop_on_success and self.tasks[j].metric == "success" for j in task_index])
        algo.reset_episodes(np.ones(n, bool))
        group_of = np.arange(n) % self.groups
        act_dim = self.tasks[0].act_dim
        pending: dict[int, tuple[np.ndarray, Any]] = {}
        steps = 0
        observer = self.observer
        horizon = np.array([self.tasks[j].max_episode_steps for j in task_index], np.float64)
        if observer is not None:
            observer.eval_begun(positions, n, every)
        told = time.perf_counter()

        def record(idx: np.ndarray, o: np.ndarray, r: np.ndarray, done: np.ndarray, s: np.ndarray) -> None:
            obs[idx] = o
            ret[idx] += r
            length[idx] += 1
            succ[idx] |= s
            active[idx] &= ~(done | (succ[idx] & stop_early[idx]))

        act = getattr(algo, "act_episodes", None) or (lambda o, t, _e: algo.act(o, t))
        g = 0
        while active.any() or pending:
            if g in pending:  # this group's environments stepped while the other groups planned
                idx, parts = pending.pop(g)
                record(idx, *self._workers.receive_step(parts, len(idx)))  # type: ignore[union-attr]
            idx = np.flatnonzero(active & (group_of == g))
            if idx.size:
                actions = np.asarray(act(obs[idx], task_index[idx], idx), np.float32)
                if actions.shape != (idx.size, act_dim):
                    raise ValueError(f"act() returned shape {actions.shape}, expected {(idx.size, act_dim)}")
                if self._workers is not None:
                    pending[g] = (idx, self._workers.send_step(rows[idx], actions))
                else:
                    record(idx, *_step_envs(self.envs, rows[idx], actions))
                steps += idx.size
            g = (g + 1) % self.groups
            if observer is not None and time.perf_counter() - told >= OBSERVE_EVERY_S:
                told = time.perf_counter()
                observer.eval_progress(float(np.where(active, np.minimum(length / horizon, 1.0), 1.0).mean()))
        values = np.zeros(n_tasks)
        shape = (len(positions), self.episodes)
        R, S, L = ret.reshape(shape), succ.reshape(shape), length.reshape(shape)
        for k, j in enumerate(positions):
            values[j] = S[k].mean() if self.tasks[j].metric == "success" else R[k].mean()
        full_r = np.full((n_tasks, self.episodes), np.nan)
        full_s = np.zeros((n_tasks, self.episodes), bool)
        full_l = np.zeros((n_tasks, self.episodes), np.int64)
        full_r[positions], full_s[positions], full_l[positions] = R, S, L
        result = EvalResult(values, full_r, full_s, full_l, steps, time.perf_counter() - t0)
        if observer is not None:
            observer.eval_ended(positions, result)
        return result

    def close(self) -> None:
        for e in self._envs or []:
            e.close()
        self._envs = None
        if self._workers is not None:
            self._workers.close()
            self._workers = None


if __name__ == "__main__":  # an environment worker started by `_Worker`
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        from multiprocessing.connection import Connection

        _env_worker(Connection(int(sys.argv[2]), writable=False), Connection(int(sys.argv[3]), readable=False))
