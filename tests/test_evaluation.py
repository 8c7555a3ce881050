"""The batched evaluator: environments stepped in a worker process give the same episodes as
environments stepped in this process (the `act` schedule does not depend on where they step)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

import corl_bench
from corl_bench.algorithms import get_algorithm
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.evaluation import BatchedEvaluator, default_env_workers
from corl_bench.streams import Stream

TASKS = ("reach-v3", "window-close-v3")


def _data(obs_dim: int, act_dim: int) -> OfflineDataset:
    rng = np.random.default_rng(0)
    n = 4 * 50
    timeouts = np.zeros(n, bool)
    timeouts[49::50] = True
    return OfflineDataset({"observations": rng.normal(size=(n, obs_dim)).astype(np.float32),
                           "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                           "rewards": np.zeros(n, np.float32), "timeouts": timeouts})


def _stochastic_agent():
    """A smoke-size CoD: its plans draw from a random stream, so the call schedule shows. It replans
    every 4th step (a quarter of the planning time); the evaluator calls it every step either way."""
    tasks = [corl_bench.get_task(t) for t in TASKS]
    spec = get_algorithm("cod")
    config = dataclasses.replace(spec.make_config("smoke"), actions_per_plan=4)
    agent = spec.build(Stream("t", tasks, ["expert"] * 2, "DICORL").info(), config, seed=0)
    data = _data(tasks[0].obs_dim, tasks[0].act_dim)
    for j, t in enumerate(tasks):
        agent.begin_task(j, t, data)
        for _ in range(3):
            agent.update()
        agent.end_task(j, t, data)
    return tasks, agent


def test_worker_process_gives_the_same_episodes_as_in_process():
    tasks, agent = _stochastic_agent()
    state = agent.state_dict()
    results = []
    for workers in (0, 1, 2):
        agent.load_state_dict(state)  # the same sampler state for both
        ev = BatchedEvaluator(tasks, 2, run_seed=5, env_workers=workers)
        try:
            results.append(ev.evaluate(agent))
            results.append(ev.evaluate(agent, positions=[1]))  # a second call reuses the environments
        finally:
            ev.close()
    for a, b in ((results[0], results[2]), (results[1], results[3]), (results[0], results[4]),
                 (results[1], results[5])):
        assert a.env_steps == b.env_steps > 0
        np.testing.assert_array_equal(a.lengths, b.lengths)
        np.testing.assert_array_equal(a.successes, b.successes)
        np.testing.assert_array_equal(a.returns, b.returns)  # bit-identical: same actions, same envs
    assert np.isnan(results[1].returns[0]).all() and not np.isnan(results[1].returns[1]).any()


def test_a_failing_environment_in_the_worker_is_reported():
    bad = dataclasses.replace(corl_bench.get_task("reach-v3"), suite="no-such-suite")
    ev = BatchedEvaluator([bad], 1, run_seed=0, env_workers=1)
    try:
        with pytest.raises(RuntimeError, match="worker process(.|\n)*no-such-suite"):
            ev.start()
    finally:
        ev.close()


def test_ctrl_c_while_the_workers_build_stops_them_without_a_traceback(monkeypatch, capfd):
    """Before: a Ctrl-C while a worker built its environments left it running; it then wrote two
    BrokenPipe tracebacks under corl-run's one-line message."""
    from corl_bench.harness import evaluation as ev

    made: list = []
    init = ev._Worker.__init__

    def spy(self, specs):
        init(self, specs)
        made.append(self)

    def interrupted(self, conn):
        raise KeyboardInterrupt

    monkeypatch.setattr(ev._Worker, "__init__", spy)
    monkeypatch.setattr(ev._Workers, "_answer", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ev._Workers([(corl_bench.get_task("reach-v3"), 0)], 1)
    assert made and all(w.proc.poll() is not None for w in made)  # stopped, not left behind
    assert "Traceback" not in capfd.readouterr().err


def test_a_pipe_cut_mid_message_kills_the_worker_at_once():
    """A Ctrl-C inside a send leaves half a message in the pipe: closing must not wait on it."""
    import threading

    from corl_bench.harness import evaluation as ev

    w = ev._Worker([(corl_bench.get_task("reach-v3"), 0)])
    assert w.recv() == ("ready", None)
    w._mid = True  # as after an exception inside send: a header announcing 4 KiB, no body
    os.write(w.send_conn.fileno(), (4096).to_bytes(4, "big"))
    t = threading.Thread(target=w.close, daemon=True)
    t.start()
    t.join(20)
    if t.is_alive():  # the old close waited for an answer the worker could never send
        w.proc.kill()
    assert not t.is_alive() and w.proc.poll() is not None


def test_default_env_workers(monkeypatch):
    monkeypatch.setenv("CORL_BENCH_ENV_WORKERS", "0")
    assert default_env_workers(100) == 0
    monkeypatch.setenv("CORL_BENCH_ENV_WORKERS", "two")
    with pytest.raises(ValueError, match="CORL_BENCH_ENV_WORKERS"):
        default_env_workers(100)
    monkeypatch.delenv("CORL_BENCH_ENV_WORKERS")
    assert default_env_workers(2) == 0  # too few environments to overlap
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert [default_env_workers(n) for n in (7, 8, 15, 16, 200)] == [0, 1, 1, 2, 2]  # one per CPU at most
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert default_env_workers(200) == 0
